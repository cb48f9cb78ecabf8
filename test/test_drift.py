"""The live loop of adaptation to a changed arm (reach_cli.drift and the tuner node): mismatches
between real and predicted costs, identification from the episodes, the candidate and its real
check; on loopback, a 1 kg payload put on the running arm is noticed, identified and adapted to,
and the published version's episodes cost less on the changed arm than the version before."""

import math

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout
from arm_sim.identify import NotIdentifiable
from arm_sim.perturbation import PlantChange
from reach_cli import drift
from helpers import ROS


@pytest.fixture(scope="module")
def policy():
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.policy import XCSFPolicy

    return XCSFPolicy.load(DEFAULT_POLICY)


P = ArmParams()
L = make_target_sets(P)["L"]
TINY = drift.DriftSettings(iterations=3, samples=20, search_targets=3, check_episodes=3)


def _observe(monitor, policy, params, targets, first_id=1, **overrides):
    """Feed monitor the real episodes of policy to targets on the arm params; returns the last
    observe() result and the rollout."""
    res = rollout(params, policy, targets)
    out = None
    for b, t in enumerate(targets):
        fields = dict(
            episode_id=first_id + b,
            target=t,
            cost=float(res.J[b]),
            reached=bool(res.reached[b]),
            controller="policy",
            policy_version=policy.version,
            outcome="reached",
            bag_path="",
        )
        fields.update(overrides)
        out = monitor.observe(policy, **fields)
    return out, res


def test_episodes_on_the_modelled_arm_are_no_mismatch_and_three_on_a_changed_one_are(policy):
    monitor = drift.DriftMonitor(P, drift.DriftSettings())
    out, _ = _observe(monitor, policy, P, L[:5])
    assert out is None and monitor.streak == [] and monitor.observed == 5
    assert abs(monitor.last.excess) < 1e-12  # the model is the arm: exact
    true = PlantChange(payload_kg=1.0).apply(P)
    out, _ = _observe(monitor, policy, true, L[:2])
    assert out is None and len(monitor.streak) == 2  # two in a row: not yet
    out, res = _observe(monitor, policy, true, L[2:3], first_id=3)
    assert [o.episode_id for o in out] == [1, 2, 3]
    assert all(o.excess > monitor.settings.tolerance for o in out)
    # One episode on the modelled arm breaks the run
    monitor.reset()
    _observe(monitor, policy, true, L[:2])
    _observe(monitor, policy, P, L[3:4])
    assert monitor.streak == []


def test_only_whole_episodes_of_the_running_version_of_the_policy_count(policy):
    true = PlantChange(payload_kg=1.0).apply(P)
    for override in (
        {"controller": "nops"},
        {"controller": "ceps_check"},
        {"outcome": "preempted"},
        {"policy_version": policy.version + 1},
        {"cost": math.nan},
    ):
        monitor = drift.DriftMonitor(P, drift.DriftSettings(episodes=1))
        out, _ = _observe(monitor, policy, true, L[:3], **override)
        assert out is None and monitor.observed == 0, override


def test_a_monitor_that_adopted_the_changed_arm_predicts_it(policy):
    change = PlantChange(payload_kg=1.0)
    monitor = drift.DriftMonitor(P, drift.DriftSettings(episodes=1))
    monitor.adopt(change)
    out, _ = _observe(monitor, policy, change.apply(P), L[:4])
    assert out is None and abs(monitor.last.excess) < 1e-12


def test_settings_refuse_what_cannot_work():
    for bad in (
        {"tolerance": 0.0},
        {"episodes": 0},
        {"samples": 1},
        {"min_success": 1.5},
        {"episodes": 5, "identify_episodes": 3},
        {"iterations": 2.5},
    ):
        with pytest.raises(ValueError, match="drift"):
            drift.DriftSettings(**bad)


def _streak(policy, change, targets):
    """Observations and recorded episodes of policy on the changed arm (what the node reads from
    the bags)."""
    true = change.apply(P)
    res = rollout(true, policy, targets, record=True)
    eps = bags.episodes_from_rollout(true, res, "policy")
    monitor = drift.DriftMonitor(P, TINY)
    obs = []
    for b, t in enumerate(targets):
        got = monitor.observe(
            policy,
            episode_id=b + 1,
            target=t,
            cost=float(res.J[b]),
            reached=bool(res.reached[b]),
            controller="policy",
            policy_version=policy.version,
            outcome="reached",
            bag_path="x",
        )
        obs = got or obs
    return monitor, obs, eps


@pytest.mark.slow
def test_propose_identifies_the_arm_and_its_candidate_passes_the_check_on_the_true_arm(policy):
    change = PlantChange(payload_kg=1.0)
    targets = drift.search_targets(P, 3)
    monitor, obs, eps = _streak(policy, change, targets)
    assert len(obs) == 3
    cand = drift.propose(
        policy, monitor, eps, drift.check_observations(obs, TINY), np.random.default_rng(0), TINY
    )
    np.testing.assert_allclose(cand.identification.theta, change.vector(), atol=1e-6)
    assert cand.predicted_cost < cand.cost_before
    assert cand.virtual_episodes > 0 and len(cand.search) == TINY.iterations
    # The real check on the true arm is what the identified model predicted
    real = rollout(
        change.apply(P),
        policy.with_samples(cand.theta[None], np.zeros(3, dtype=np.int64)),
        cand.check_targets,
    )
    np.testing.assert_allclose(real.J, cand.predicted_costs, atol=1e-9)
    ok, why = drift.judge(cand, real.J, real.reached)
    assert ok, why
    # ... and a check costing more than the running version, reaching fewer, or cut short is
    # refused
    assert not drift.judge(cand, cand.before_costs + 1e-4, real.reached)[0]
    assert "reached 2 of 3" in drift.judge(cand, real.J, [True, True, False])[1]
    assert (
        "did not run whole" in drift.judge(cand, [real.J[0], math.nan, real.J[2]], real.reached)[1]
    )


def test_propose_refuses_when_the_episodes_show_the_modelled_arm(policy):
    targets = drift.search_targets(P, 3)
    res = rollout(P, policy, targets, record=True)
    eps = bags.episodes_from_rollout(P, res, "policy")
    monitor = drift.DriftMonitor(P, TINY)
    with pytest.raises(NotIdentifiable, match="already has"):
        drift.propose(policy, monitor, eps, [], np.random.default_rng(0), TINY)


def test_episodes_without_bags_are_not_identifiable(tmp_path):
    with pytest.raises(NotIdentifiable, match="not recorded"):
        drift.episodes_of([drift.Observation(4, np.zeros(2), 0, 0.0, True, 0.0, True, "")])
    with pytest.raises(NotIdentifiable, match="episode 4"):
        drift.episodes_of(
            [drift.Observation(4, np.zeros(2), 0, 0.0, True, 0.0, True, str(tmp_path / "nothing"))]
        )


def test_the_identified_arm_is_kept_for_its_version(tmp_path, policy):
    change = PlantChange(payload_kg=0.5)
    monitor, obs, eps = _streak(policy, change, drift.search_targets(P, 3))
    from arm_sim.identify import identify

    ident = identify(P, eps)
    drift.save_identified_arm(tmp_path, 7, ident.change, ident)
    assert drift.load_identified_arm(tmp_path, 7) == ident.change
    assert drift.load_identified_arm(tmp_path, 8) is None
    assert drift.load_identified_arm(tmp_path / "none", 7) is None
    (tmp_path / drift.ARM_FILE).write_text("[1, 2]")
    with pytest.raises(ValueError, match="not an identified arm"):
        drift.load_identified_arm(tmp_path, 7)


# ------------------------------------------------------------------------------------------------
# Live, on loopback
# ------------------------------------------------------------------------------------------------
@pytest.mark.skipif(not ROS, reason="rclpy or the built adaptive_reach interfaces are absent")
@pytest.mark.ros
@pytest.mark.slow
def test_a_payload_put_on_the_running_arm_is_identified_and_adapted_to(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from adaptive_reach.srv import ChangeArm
    from ceps_tuner.node import CEPSTunerNode
    from helpers import Spinner, make_sim
    from reach_cli.ros_client import RosClient
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.node import XCSFPolicyNode
    from xcsf_policy.policy import XCSFPolicy

    policy_file = str(__import__("helpers").ROOT / DEFAULT_POLICY)
    sim = make_sim(tmp_path, mode="lockstep", idle_rate=10.0)
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=policy_file)])
    small = {
        "drift.iterations": 3,
        "drift.samples": 20,
        "drift.search_targets": 3,
        "drift.check_episodes": 3,
    }
    tuner = CEPSTunerNode(
        parameter_overrides=[
            Parameter("policy_file", value=policy_file),
            Parameter("online", value=False),
            Parameter("save_dir", value=str(tmp_path / "versions")),
            *(Parameter(k, value=v) for k, v in small.items()),
        ]
    )
    spin = Spinner(sim, pol, tuner)
    client = RosClient("test_drift_client")
    change_cli = client.node.create_client(ChangeArm, "arm/change")
    targets = drift.search_targets(P, 3)
    try:
        assert client.wait_for_simulator(10.0)
        assert change_cli.wait_for_service(timeout_sec=10.0)
        v0 = pol.runtime.version
        for t in targets[:2]:  # the nominal arm: as the model predicts
            ok, r = client.reach(t, controller="policy")
            assert ok and r.result.outcome == "reached"
        assert client.wait(lambda: tuner.drift.observed >= 2 or None, 10.0)
        assert tuner.drift.streak == [] and not tuner.drift_events
        req = ChangeArm.Request()
        req.change = "payload=1"
        fut = client._call(change_cli.call_async, req)
        assert client.wait(fut.done, 10.0) and fut.result().success
        before = {}
        for t in targets:  # the changed arm: each costs more than predicted
            ok, r = client.reach(t, controller="policy")
            assert ok and r.result.policy_version == v0
            before[tuple(t)] = r.result.cost
        assert client.wait(lambda: tuner.drift_events or None, 10.0), "the tuner did not notice"
        assert client.wait(lambda: "elapsed" in tuner.drift_events[0] or None, 120.0)
        event = tuner.drift_events[0]
        assert event["accepted"], event
        identified = PlantChange.from_dict(event["identified"])
        assert identified.payload_kg == pytest.approx(1.0, rel=0.05)
        np.testing.assert_allclose(identified.force_scale, 1.0, atol=0.05)
        v1 = event["version"]
        assert v1 == v0 + 1 and (tmp_path / "versions" / f"policy_v{v1:04d}.npz").exists()
        assert drift.load_identified_arm(tmp_path / "versions", v1) == identified
        assert client.wait(lambda: pol.runtime.version == v1 or None, 10.0)
        after = {}
        for t in targets:
            ok, r = client.reach(t, controller="policy")
            assert ok and r.result.policy_version == v1 and r.result.reached
            after[tuple(t)] = r.result.cost
        assert np.mean(list(after.values())) < np.mean(list(before.values())), (before, after)
        saved = XCSFPolicy.load(tmp_path / "versions" / f"policy_v{v1:04d}.npz")
        np.testing.assert_array_equal(
            saved.get_param_vector(), pol.runtime.policy.get_param_vector()
        )
        # The tuner now models the changed arm: the adapted version's episodes are no mismatch
        assert tuner.drift.change == identified and tuner.drift.streak == []
        assert len(tuner.drift_events) == 1
    finally:
        client.close()
        spin.stop()
        sim.shutdown()
        for n in (sim, pol, tuner):
            n.destroy_node()
