"""arm_sim.identify and `adaptive-reach identify`: the changed arm from synthetic episodes and bags."""

import json

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout
from arm_sim.identify import NotIdentifiable, identify, recorded_change, regressor, steps_from_episodes
from arm_sim.perturbation import PlantChange

P = ArmParams()
CHANGES = [PlantChange(payload_kg=0.5), PlantChange(payload_kg=1.0), PlantChange(damping_scale=2.0),
           PlantChange(force_scale=(0.5, 1, 1, 1, 1, 1)),
           PlantChange(payload_kg=0.7, force_scale=(1, 0.8, 0.5, 1, 1.2, 1), damping_scale=1.5)]


@pytest.fixture(scope="module")
def policy():
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.policy import XCSFPolicy
    return XCSFPolicy.load(DEFAULT_POLICY)


def episodes_on(change, policy, n=10, noise=0.0, rng=None):
    p = change.apply(P)
    targets = make_target_sets(P)["L"][:n]
    res = rollout(p, policy, targets, record=True)
    eps = bags.episodes_from_rollout(p, res, "policy")
    if noise:
        for e in eps:
            e.q = e.q + rng.normal(0, noise, e.q.shape)
            e.qd = e.qd + rng.normal(0, noise, e.qd.shape)
    return eps


@pytest.mark.parametrize("change", CHANGES, ids=lambda c: c.describe())
def test_the_change_is_identified_from_ten_policy_episodes(change, policy):
    r = identify(P, episodes_on(change, policy, 10))
    # The goal: payload and force scales within 5 %; noise-free recordings give far better.
    np.testing.assert_allclose(r.theta, change.vector(), rtol=0, atol=1e-6)
    assert r.change.payload_kg == pytest.approx(change.payload_kg, abs=1e-6)
    assert r.condition < 100 and r.samples > 300
    # The equation-error estimate alone is already close (the refinement removes the midpoint error)
    assert np.abs(r.linear_theta - change.vector()).max() < 0.1


def test_with_measurement_noise_the_errors_match_the_standard_errors(policy):
    rng = np.random.default_rng(3)
    change = PlantChange(payload_kg=0.5, force_scale=(1, 1, 0.5, 1, 1, 1))
    r = identify(P, episodes_on(change, policy, 10, noise=2e-5, rng=rng))
    err = r.theta - change.vector()
    assert np.all(r.std_error > 0)
    assert np.all(np.abs(err) < 5 * r.std_error + 1e-9), (err, r.std_error)
    assert abs(err[0]) < 0.05 * 0.5 and np.all(np.abs(err[2:] / change.vector()[2:]) < 0.05)


def test_holding_parameters_fits_only_the_others(policy):
    change = PlantChange(payload_kg=0.5)
    r = identify(P, episodes_on(change, policy, 3), fit=["payload"])
    assert r.fitted == ("payload_kg",)
    assert r.theta[0] == pytest.approx(0.5, abs=1e-6)
    np.testing.assert_array_equal(r.theta[1:], np.r_[1.0, np.ones(6)])
    assert np.all(r.std_error[1:] == 0)
    with pytest.raises(ValueError, match="unknown parameter"):
        identify(P, episodes_on(change, policy, 1), fit=["weight"])


class _Ep:
    def __init__(self, q, qd, u, info=None):
        self.q, self.qd, self.u, self.info = q, qd, u, info or {}


def _open_loop(u):
    from arm_sim.plant import control_step, start_state
    s = start_state(P)
    q, qd = [s.q[0]], [s.qd[0]]
    for k in range(u.shape[0]):
        s = control_step(P, s, u[k:k + 1])
        q.append(s.q[0])
        qd.append(s.qd[0])
    return _Ep(np.array(q), np.array(qd), u)


def test_a_muscle_never_commanded_is_refused_with_its_name():
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 0.2, size=(60, 6))
    u[:, 3] = 0.0
    with pytest.raises(NotIdentifiable, match="elbow_extensor.*never commanded"):
        identify(P, [_open_loop(u)])
    # Held at nominal, the other seven are determined
    r = identify(P, [_open_loop(u)], fit=["payload", "damping", "shoulder_flexor", "shoulder_extensor",
                                          "elbow_flexor", "biarticular_flexor", "biarticular_extensor"])
    np.testing.assert_allclose(r.theta, np.r_[0, 1, np.ones(6)], atol=1e-6)


def test_muscles_commanded_alike_cannot_be_told_apart_and_are_refused():
    # Every muscle gets the same command at every step: six force scales, two torques' worth of data.
    a = 0.1 + 0.1 * np.sin(np.arange(60) * 0.3)
    u = np.repeat(a[:, None], 6, axis=1)
    with pytest.raises(NotIdentifiable, match="condition number"):
        identify(P, [_open_loop(u)])


def test_too_few_steps_and_empty_data_are_refused():
    u = np.full((3, 6), 0.1)
    with pytest.raises(NotIdentifiable, match="usable steps"):
        identify(P, [_open_loop(u)])
    with pytest.raises(NotIdentifiable, match="no recorded steps"):
        identify(P, [_Ep(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((0, 6)))])


def test_steps_at_a_joint_stop_are_left_out():
    u = np.zeros((80, 6))
    u[:, 2] = 0.6            # elbow flexor alone: the elbow runs into its upper stop
    e = _open_loop(u)
    data = steps_from_episodes(P, [e])
    assert data.dropped_at_stops > 0 and data.n + data.dropped_at_stops == 80
    phi, y = regressor(P, data)
    assert phi.shape == (2 * data.n, 8) and np.all(np.isfinite(phi))


def test_the_hill_law_is_refused():
    import dataclasses
    with pytest.raises(ValueError, match="linear muscle law"):
        identify(dataclasses.replace(P, muscle_law="hill"), [])


# ---- from the simulator's bags, through the command ----
def _record(tmp_path, change, policy, n):
    from arm_sim.simulator import Simulator
    sim = Simulator(P, bag_dir=tmp_path, background=False, change=change)
    for t in make_target_sets(P)["L"][:n]:
        sim.reset(t, controller="policy")
        while sim.running:
            sim.apply(policy.command(sim.state.q[0], sim.state.qd[0], t), "policy")
    sim.close()


def test_the_command_identifies_the_arm_from_simulator_bags(tmp_path, policy, capsys):
    from reach_cli.main import main
    change = PlantChange(payload_kg=1.0, force_scale=(1, 1, 0.5, 1, 1, 1))
    _record(tmp_path / "bags", change, policy, 4)
    eps = bags.read_episodes(tmp_path / "bags")
    assert recorded_change(eps) == change
    out = tmp_path / "id.json"
    assert main(["identify", str(tmp_path / "bags"), "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert PlantChange.from_dict(d["change"]).payload_kg == pytest.approx(1.0, abs=1e-4)
    assert d["parameters"]["force_scale.elbow_flexor"]["estimate"] == pytest.approx(0.5, abs=1e-4)
    assert d["recorded_change"]["payload_kg"] == 1.0
    assert ArmParams.from_dict(d["params"]).m2 == pytest.approx(2.1, abs=1e-4)
    text = capsys.readouterr().out
    assert "payload_kg" in text and "recorded" in text
    # Refused data: a clear error and exit code 1
    assert main(["identify", str(tmp_path / "bags"), "--fit", "nonsense"]) == 1
    assert "unknown parameter" in capsys.readouterr().err
