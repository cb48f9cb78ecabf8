"""arm_sim.perturbation: the changed plant's parameters, validation, JSON round trip."""

import json
import math

import numpy as np
import pytest

from arm_sim import ArmParams, make_target_sets, rollout
from arm_sim.perturbation import PlantChange, parse_change, payload_inertia_terms
from arm_sim.plant import mass_matrix, start_state


def test_identity_returns_the_base():
    p = ArmParams()
    assert PlantChange().is_identity
    assert PlantChange().apply(p) is p


def test_payload_moves_mass_centre_and_inertia():
    p = ArmParams()
    c = PlantChange(payload_kg=0.5)
    p2 = c.apply(ArmParams())
    assert p2.m2 == pytest.approx(1.6)
    assert p2.s2 == pytest.approx((1.1 * 0.16 + 0.5 * 0.33) / 1.6)
    assert p2.i2 == pytest.approx(0.045 + 0.5 * 0.33 ** 2)
    # The inertia constants move linearly with the payload (what identification relies on).
    k0, k1 = np.array(ArmParams().inertia_constants), np.array(p2.inertia_constants)
    np.testing.assert_allclose(k1 - k0, 0.5 * payload_inertia_terms(ArmParams()), rtol=1e-12)


def test_payload_equals_a_point_mass_at_the_hand():
    """M(q) of the loaded arm = the arm's + the point mass's m J^T J at the hand."""
    p = ArmParams()
    mp = 0.8
    p2 = PlantChange(payload_kg=mp).apply(p)
    rng = np.random.default_rng(0)
    q = rng.uniform([-0.5, 0.1], [2.4, 2.7], size=(20, 2))
    from arm_sim.plant import jacobian
    jac = jacobian(p, q)
    expected = mass_matrix(p, q) + mp * np.einsum("bki,bkj->bij", jac, jac)
    np.testing.assert_allclose(mass_matrix(p2, q), expected, rtol=1e-12, atol=1e-14)


def test_force_and_damping_scales():
    p = ArmParams()
    s = (1.0, 1.0, 0.5, 1.0, 1.0, 2.0)
    p2 = PlantChange(force_scale=s, damping_scale=2.0).apply(p)
    np.testing.assert_allclose(p2.f_max_array, p.f_max_array * np.array(s))
    np.testing.assert_allclose(p2.damping_array, 2.0 * p.damping_array)
    assert p2.m2 == p.m2 and p2.i2 == p.i2


def test_a_heavier_arm_moves_slower_under_the_same_commands():
    p = ArmParams()
    u = np.full((1, 6), 0.0)
    u[0, 0] = 0.3
    from arm_sim.plant import control_step
    s0 = s1 = start_state(p)
    p1 = PlantChange(payload_kg=1.0).apply(p)
    for _ in range(10):
        s0 = control_step(p, s0, u)
        s1 = control_step(p1, s1, u)
    assert abs(s1.qd[0, 0]) < abs(s0.qd[0, 0])


@pytest.mark.parametrize("kwargs, words", [
    ({"payload_kg": -0.1}, "payload_kg"),
    ({"payload_kg": math.nan}, "payload_kg"),
    ({"payload_kg": 1e3}, "payload_kg"),
    ({"damping_scale": -1.0}, "damping_scale"),
    ({"damping_scale": math.inf}, "damping_scale"),
    ({"force_scale": (1.0,) * 5}, "6 values"),
    ({"force_scale": (1.0, 1.0, -0.5, 1.0, 1.0, 1.0)}, "elbow_flexor"),
    ({"force_scale": (1.0, 1.0, 1.0, 1.0, 1.0, math.nan)}, "biarticular_extensor"),
    ({"force_scale": "abc"}, "6 numbers"),
    ({"payload_kg": "heavy"}, "numbers"),
])
def test_bad_values_are_refused_clearly(kwargs, words):
    with pytest.raises(ValueError, match=words):
        PlantChange(**kwargs)


def test_json_round_trip():
    c = PlantChange(payload_kg=0.5, force_scale=(1, 0.5, 1, 1, 1, 1), damping_scale=2)
    text = c.to_json()
    assert PlantChange.from_json(text) == c
    assert PlantChange.from_dict(json.loads(text)) == c
    assert PlantChange.from_vector(c.vector()) == c
    assert json.loads(text)["class"] == "PlantChange"


@pytest.mark.parametrize("text, words", [
    ('{"payload_kg": 1, "mass": 2}', "unknown PlantChange keys"),
    ('{"class": "ArmParams"}', "not PlantChange"),
    ('{"version": 99}', "newer"),
    ("{not json", "JSON"),
    ("[1, 2]", "JSON object"),
])
def test_bad_json_is_refused(text, words):
    with pytest.raises(ValueError, match=words):
        PlantChange.from_json(text)


def test_parse_change():
    assert parse_change("") == PlantChange()
    assert parse_change("none") == PlantChange()
    assert parse_change("payload=1") == PlantChange(payload_kg=1.0)
    assert parse_change("damping=2, elbow_flexor=0.5") == PlantChange(
        damping_scale=2.0, force_scale=(1, 1, 0.5, 1, 1, 1))
    assert parse_change("muscle0=0.5").force_scale[0] == 0.5
    assert parse_change(PlantChange(payload_kg=0.3).to_json()) == PlantChange(payload_kg=0.3)
    for bad, words in (("payload", "key=value"), ("payload=x", "not a number"), ("weight=2", "unknown key"),
                       ("muscle7=0.5", "unknown key"), ("payload=-1", "payload_kg")):
        with pytest.raises(ValueError, match=words):
            parse_change(bad)


def test_describe():
    assert PlantChange().describe() == "no change"
    assert PlantChange(payload_kg=0.5, damping_scale=2).describe() == "payload 0.5 kg, damping x2"


def test_changed_params_are_valid_arm_params_and_roll_out():
    p = ArmParams()
    p2 = PlantChange(payload_kg=1.0, force_scale=(0.5,) + (1.0,) * 5, damping_scale=2).apply(p)
    assert ArmParams.from_dict(p2.to_dict()) == p2
    L = make_target_sets(p)["L"][:3]
    res = rollout(p2, lambda s, t, r, k: np.full((s.batch, 6), 0.05), L, max_steps=5)
    assert np.all(np.isfinite(res.J))


# ---- the simulator core and its node ----
def _open_loop_episode(sim, target, commands):
    sim.reset(target, controller="test")
    for u in commands:
        rep = sim.apply(u, "test")
        if rep.finished is not None:
            break
    return sim


def test_simulator_runs_the_changed_plant_and_records_it(tmp_path):
    from arm_sim import bags
    from arm_sim.plant import control_step
    from arm_sim.simulator import Simulator
    p = ArmParams()
    change = PlantChange(payload_kg=0.5, damping_scale=2.0)
    sim = Simulator(p, bag_dir=tmp_path, background=False, change=change)
    rng = np.random.default_rng(1)
    commands = rng.uniform(0.0, 0.3, size=(8, 6))
    _open_loop_episode(sim, (0.0, 0.45), commands)
    sim.end_episode("cancelled")
    ref = start_state(p)
    for u in commands:
        ref = control_step(change.apply(p), ref, u[None, :])
    np.testing.assert_allclose(sim.state.q, ref.q, atol=1e-12)
    # An idle change holds at once; its episodes' bags record the plant and the change
    assert sim.change_plant(PlantChange(force_scale=(0.5, 1, 1, 1, 1, 1)))
    _open_loop_episode(sim, (0.0, 0.45), commands[:3])
    sim.end_episode("cancelled")
    sim.close()
    eps = bags.read_episodes(tmp_path)
    assert len(eps) == 2
    assert eps[0].params() == change.apply(p)
    assert PlantChange.from_dict(eps[0].info["plant_change"]) == change
    assert ArmParams.from_dict(eps[0].info["plant_base"]) == p
    assert eps[1].params().f_max[0] == pytest.approx(350.0)


def test_a_change_during_an_episode_waits_for_its_end(tmp_path):
    from arm_sim import bags
    from arm_sim.simulator import Simulator
    p = ArmParams()
    sim = Simulator(p, bag_dir=tmp_path, background=False)
    sim.reset((0.0, 0.45), controller="test")
    sim.apply(np.full(6, 0.1), "test")
    assert not sim.change_plant(PlantChange(payload_kg=1.0))
    assert sim.params == p and sim.pending_change == PlantChange(payload_kg=1.0)
    sim.apply(np.full(6, 0.1), "test")
    sim.reset((0.0, 0.45), controller="test")      # pre-empts the first episode: the change holds
    assert sim.params.m2 == pytest.approx(2.1) and sim.pending_change is None
    sim.end_episode("cancelled")
    assert sim.change_plant(PlantChange())          # back to the nominal arm
    assert sim.params == p
    sim.close()
    eps = bags.read_episodes(tmp_path)
    assert eps[0].params() == p and PlantChange.from_dict(eps[0].info["plant_change"]).is_identity
    assert eps[1].params().m2 == pytest.approx(2.1)
    with pytest.raises(ValueError, match="PlantChange"):
        sim.change_plant({"payload_kg": 1.0})


needs_ros = pytest.mark.skipif(not __import__("helpers").ROS, reason="rclpy or the built interfaces are absent")


@needs_ros
@pytest.mark.ros
def test_the_node_changes_the_arm_by_service_and_start_parameters(ros_context, tmp_path):
    from helpers import Spinner, make_sim, wait_for
    from reach_cli.ros_client import RosClient
    from adaptive_reach.srv import ChangeArm
    from arm_sim import bags
    from arm_sim.plant import control_step

    sim = make_sim(tmp_path, **{"change.payload_kg": 0.5})
    spin = Spinner(sim)
    client = RosClient("test_change_client")
    change_cli = client.node.create_client(ChangeArm, "arm/change")

    def call(text):
        req = ChangeArm.Request()
        req.change = text
        fut = client._call(change_cli.call_async, req)
        assert client.wait(fut.done, 10.0)
        return fut.result()

    try:
        assert client.wait_for_simulator(10.0)
        assert change_cli.wait_for_service(timeout_sec=10.0)
        now = call("")
        assert now.success and PlantChange.from_json(now.change_json) == PlantChange(payload_kg=0.5)
        bad = call("payload=-3")
        assert not bad.success and "payload_kg" in bad.message
        res = call("elbow_flexor=0.5, damping=2")
        assert res.success and not res.pending
        want = PlantChange(force_scale=(1, 1, 0.5, 1, 1, 1), damping_scale=2.0)
        assert PlantChange.from_json(res.change_json) == want
        assert ArmParams.from_dict(__import__("json").loads(res.params_json)) == want.apply(ArmParams())
        # The episode that follows runs on the changed arm, step for step
        r = client.reset((0.0, 0.45), controller="test")
        ref = start_state(ArmParams())
        for k in range(5):
            u = np.full(6, 0.2)
            n = len(client.states)
            client.command(u, "test", 0, r.episode_id, k)
            assert wait_for(lambda: len(client.states) > n and client.states[-1].step == k + 1, 5.0)
            ref = control_step(want.apply(ArmParams()), ref, u[None, :])
        np.testing.assert_allclose(client.states[-1].q, ref.q[0], atol=1e-12)
        pend = call("none")
        assert pend.success and pend.pending          # the episode still runs
        client.reset(controller="test")               # ends it: the nominal arm from here
        assert wait_for(lambda: sim.sim.params == ArmParams(), 5.0)
    finally:
        client.close()
        spin.stop()
        sim.shutdown()
        sim.destroy_node()
    eps = bags.read_episodes(tmp_path / "bags")
    assert eps[-1].params() == want.apply(ArmParams())
