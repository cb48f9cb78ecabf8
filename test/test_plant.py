"""Known-answer and property tests of the arm plant, the task and the target sets."""

import json
import math

import numpy as np
import pytest

from arm_sim import (ArmParams, PlantState, control_step, forward_dynamics, hand_position,
                     hand_velocity, in_goal, inverse_kinematics, jacobian, kinetic_energy,
                     make_target_sets, mass_matrix, plant_step, reachable, rest_state, rollout,
                     start_state)
from arm_sim import task as task_mod
from arm_sim.plant import activation_rate, coriolis, hill_torque, muscle_lengths

P = ArmParams()


def random_states(rng, n):
    lo, hi = P.q_min_array, P.q_max_array
    q = lo + (hi - lo) * rng.uniform(0.05, 0.95, size=(n, 2))
    qd = rng.normal(0.0, 2.0, size=(n, 2))
    return q, qd


def test_params_defaults_match_the_reference():
    assert (P.l1, P.l2, P.m2, P.s2, P.i1, P.i2) == (0.30, 0.33, 1.1, 0.16, 0.025, 0.045)
    assert P.dt == 0.002 and P.dt_control == pytest.approx(0.01, abs=1e-15)
    assert P.gamma == pytest.approx(math.exp(-0.01), abs=1e-15)
    assert P.max_steps == 200
    k1, k2, k3 = P.inertia_constants
    assert k1 == pytest.approx(0.025 + 0.045 + 1.1 * 0.09, abs=1e-15)
    assert k2 == pytest.approx(1.1 * 0.30 * 0.16, abs=1e-15)
    assert k3 == 0.045


def test_params_validation_and_round_trip():
    d = P.to_dict()
    assert ArmParams.from_dict(json.loads(json.dumps(d))) == P
    with pytest.raises(ValueError, match="unknown"):
        ArmParams.from_dict({**d, "gravity": 9.81})
    with pytest.raises(ValueError, match="newer"):
        ArmParams.from_dict({**d, "version": 99})
    with pytest.raises(ValueError):
        ArmParams(dt=-1.0)
    with pytest.raises(ValueError):
        ArmParams(l1=float("nan"))
    with pytest.raises(ValueError):
        ArmParams(muscle_law="spring")
    with pytest.raises(ValueError):
        ArmParams(f_max=(1.0, 2.0))


def test_linear_law_torques_known_answer():
    # tau = A diag(F_max) u: the shoulder flexor alone gives 0.04 m * 700 N at the shoulder only.
    tau = np.eye(6) @ P.torque_map
    np.testing.assert_allclose(tau[0], [28.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tau[1], [-0.04 * 382.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tau[4], [0.028 * 159.0, 0.028 * 159.0], atol=1e-12)
    np.testing.assert_allclose(tau[5], [-0.035 * 318.0, -0.035 * 318.0], atol=1e-12)


def test_static_equilibrium_co_contraction_stays_at_rest():
    # Shoulder flexor/extensor and elbow flexor/extensor pairs with cancelling torques.
    u = np.array([[0.382 * 0.5, 0.700 * 0.5, 0.445 * 0.5, 0.572 * 0.5, 0.0, 0.0]])
    tau = u @ P.torque_map
    np.testing.assert_allclose(tau, 0.0, atol=1e-12)
    s = start_state(P, 1)
    qdd = forward_dynamics(P, s.q, s.qd, u)
    np.testing.assert_allclose(qdd, 0.0, atol=1e-12)
    s2 = s
    for _ in range(50):
        s2 = control_step(P, s2, u)
    np.testing.assert_allclose(s2.q, s.q, atol=1e-12)
    np.testing.assert_allclose(s2.qd, 0.0, atol=1e-12)


def test_zero_input_from_rest_stays_at_rest_exactly():
    rng = np.random.default_rng(1)
    q, _ = random_states(rng, 20)
    s = rest_state(P, q)
    for _ in range(30):
        s = control_step(P, s, np.zeros((20, 6)))
    np.testing.assert_array_equal(s.q, q)
    np.testing.assert_array_equal(s.qd, 0.0)


def test_forward_dynamics_against_independent_evaluation():
    rng = np.random.default_rng(2)
    q, qd = random_states(rng, 50)
    u = rng.uniform(0, 1, size=(50, 6))
    k1 = P.i1 + P.i2 + P.m2 * P.l1 ** 2
    k2 = P.m2 * P.l1 * P.s2
    k3 = P.i2
    bmat = np.array([[0.05, 0.025], [0.025, 0.05]])
    amat = np.array([[0.04, -0.04, 0, 0, 0.028, -0.035], [0, 0, 0.025, -0.025, 0.028, -0.035]])
    fmax = np.array([700, 382, 572, 445, 159, 318.0])
    expected = []
    for i in range(50):
        c2, s2 = math.cos(q[i, 1]), math.sin(q[i, 1])
        m = np.array([[k1 + 2 * k2 * c2, k3 + k2 * c2], [k3 + k2 * c2, k3]])
        c = k2 * s2 * np.array([-qd[i, 1] * (2 * qd[i, 0] + qd[i, 1]), qd[i, 0] ** 2])
        tau = amat @ (fmax * u[i])
        expected.append(np.linalg.solve(m, tau - c - bmat @ qd[i]))
    np.testing.assert_allclose(forward_dynamics(P, q, qd, u), np.array(expected), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(mass_matrix(P, q)[3], [[k1 + 2 * k2 * math.cos(q[3, 1]), k3 + k2 * math.cos(q[3, 1])],
                                                     [k3 + k2 * math.cos(q[3, 1]), k3]], atol=1e-12)
    np.testing.assert_allclose(coriolis(P, q, qd)[0],
                               k2 * math.sin(q[0, 1]) * np.array([-qd[0, 1] * (2 * qd[0, 0] + qd[0, 1]), qd[0, 0] ** 2]),
                               atol=1e-12)


def test_commands_are_clipped():
    rng = np.random.default_rng(3)
    q, qd = random_states(rng, 5)
    u = rng.uniform(-2, 3, size=(5, 6))
    np.testing.assert_allclose(forward_dynamics(P, q, qd, u), forward_dynamics(P, q, qd, np.clip(u, 0, 1)),
                               atol=1e-12)


def test_jacobian_against_finite_differences():
    rng = np.random.default_rng(4)
    q, qd = random_states(rng, 20)
    jac = jacobian(P, q)
    h = 1e-6
    for j in range(2):
        dq = np.zeros(2)
        dq[j] = h
        fd = (hand_position(P, q + dq) - hand_position(P, q - dq)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-8)
    np.testing.assert_allclose(hand_velocity(P, q, qd), np.einsum("bij,bj->bi", jac, qd), atol=1e-12)


def test_inverse_kinematics_inverts_forward_kinematics_over_the_workspace():
    q1 = np.linspace(P.q_min[0], P.q_max[0], 25)
    q2 = np.linspace(P.q_min[1] + 1e-3, P.q_max[1], 25)
    qq = np.stack(np.meshgrid(q1, q2), axis=-1).reshape(-1, 2)
    xy = hand_position(P, qq)
    np.testing.assert_allclose(inverse_kinematics(P, xy), qq, atol=1e-7)
    assert np.all(reachable(P, xy))
    # The start: hand at rest at (0.30, 0.50).
    q0 = inverse_kinematics(P, np.array([[0.30, 0.50]]))
    np.testing.assert_allclose(q0, [[0.622, 0.778]], atol=1e-3)


@pytest.mark.parametrize("xy", [(1.0, 1.0), (0.0, 0.0), (0.05, 0.0), (0.0, -0.5), (np.nan, 0.3), (0.3, np.inf)])
def test_unreachable_targets_refused(xy):
    with pytest.raises(ValueError, match="reachable|finite"):
        inverse_kinematics(P, np.array([xy]))
    with pytest.raises(ValueError, match="reachable|finite"):
        rollout(P, lambda s, t, r, k: np.zeros((s.batch, 6)), np.array([xy]))
    assert not reachable(P, np.array(xy))


def test_kinetic_energy_never_increases_without_input():
    rng = np.random.default_rng(5)
    q, qd = random_states(rng, 64)
    s = PlantState(q, qd, np.zeros((64, 6)))
    e_prev = kinetic_energy(P, s.q, s.qd)
    free = np.ones(64, dtype=bool)
    for _ in range(100):
        s = control_step(P, s, np.zeros((64, 6)))
        e = kinetic_energy(P, s.q, s.qd)
        # The clamp-and-zero joint stop is not an energy-consistent impulse: only free motion counts.
        free &= np.all((s.q > P.q_min_array) & (s.q < P.q_max_array), axis=1)
        # Semi-implicit Euler is not exactly energy-monotone: allow O(dt) relative slack per period.
        assert np.all(e[free] <= e_prev[free] * (1 + 5 * P.dt) + 1e-12)
        e_prev = e
    assert free.sum() > 32
    assert np.all(e[free] < 0.9 * kinetic_energy(P, q, qd)[free])


def test_batch_of_one_equals_a_row_of_a_batch():
    rng = np.random.default_rng(6)
    q, qd = random_states(rng, 7)
    u = rng.uniform(0, 1, size=(7, 6))
    for law in ("linear", "hill"):
        p = ArmParams(muscle_law=law)
        batch = PlantState(q.copy(), qd.copy(), rng.uniform(0, 1, size=(7, 6)))
        one = batch.take(slice(3, 4)).copy()
        for _ in range(20):
            batch = control_step(p, batch, u)
            one = control_step(p, one, u[3:4])
        np.testing.assert_allclose(one.q, batch.q[3:4], rtol=0, atol=1e-13)
        np.testing.assert_allclose(one.qd, batch.qd[3:4], rtol=0, atol=1e-13)
        np.testing.assert_allclose(one.a, batch.a[3:4], rtol=0, atol=1e-13)


def test_scalar_hand_kinematics_agree_with_the_batched_ones():
    """plant.hand_kinematics_single (the simulator's per-step kinematics) against hand_kinematics and
    hand_position / hand_velocity: the same expressions, math's sines against numpy's (equal here,
    within 2 ulp wherever they might differ)."""
    from arm_sim.plant import hand_kinematics, hand_kinematics_single
    p = ArmParams()
    rng = np.random.default_rng(16)
    q, qd = rng.uniform(-3.5, 3.5, (5000, 2)), rng.uniform(-15.0, 15.0, (5000, 2))
    batched = np.stack(hand_kinematics(p, q, qd), axis=-1)
    scalar = np.array([hand_kinematics_single(p, *q[i], *qd[i]) for i in range(len(q))])
    np.testing.assert_array_max_ulp(scalar, batched, maxulp=2)
    np.testing.assert_array_max_ulp(scalar[:, :2], hand_position(p, q), maxulp=2)
    np.testing.assert_array_max_ulp(scalar[:, 2:], hand_velocity(p, q, qd), maxulp=2)


def test_control_step_equals_substeps_of_plant_step():
    rng = np.random.default_rng(7)
    q, qd = random_states(rng, 5)
    u = rng.uniform(0, 1, size=(5, 6))
    s = PlantState(q, qd, np.zeros((5, 6)))
    ref = s
    for _ in range(P.substeps):
        ref = plant_step(P, ref, u)
    fast = control_step(P, s, u)
    np.testing.assert_allclose(fast.q, ref.q, atol=1e-13)
    np.testing.assert_allclose(fast.qd, ref.qd, atol=1e-13)


def test_joint_stops_clamp_and_zero_velocity():
    q = np.array([[P.q_max[0] - 1e-4, P.q_min[1] + 1e-4]])
    s = PlantState(q, np.array([[5.0, -5.0]]), np.zeros((1, 6)))
    s2 = control_step(P, s, np.zeros((1, 6)))
    np.testing.assert_allclose(s2.q, [[P.q_max[0], P.q_min[1]]], atol=0)
    np.testing.assert_array_equal(s2.qd, [[0.0, 0.0]])
    # A command pushing into the stop keeps the arm at the stop.
    s3 = s2
    for _ in range(10):
        s3 = control_step(P, s3, np.array([[1.0, 0, 0, 1.0, 0, 0]]))
    assert s3.q[0, 0] == P.q_max[0] and s3.q[0, 1] == P.q_min[1]


def test_hill_law_activation_dynamics_and_torques():
    p = ArmParams(muscle_law="hill")
    a0 = np.zeros((1, 6))
    # Rising from zero at full command: da/dt = 1 / t_act.
    np.testing.assert_allclose(activation_rate(p, np.ones((1, 6)), a0), 1.0 / p.t_act, rtol=1e-12)
    # Falling: da/dt = -a / t_deact.
    np.testing.assert_allclose(activation_rate(p, a0, np.full((1, 6), 0.5)), -0.5 / p.t_deact, rtol=1e-12)
    s = start_state(p, 1)
    for _ in range(30):
        s = control_step(p, s, np.ones((1, 6)))
    assert np.all(s.a > 0.95) and np.all(s.a <= 1.0)
    # Lengths at the joint limits are the table's values; a flexor is longest at the lower limit.
    length, v = muscle_lengths(p, np.array([p.q_min]), np.zeros((1, 2)))
    np.testing.assert_allclose(length[0], [1.2, 0.7, 1.1, 0.8, 1.1, 0.85], atol=1e-12)
    np.testing.assert_array_equal(v, 0.0)
    length, _ = muscle_lengths(p, np.array([p.q_max]), np.zeros((1, 2)))
    np.testing.assert_allclose(length[0], [0.7, 1.1, 0.6, 1.24, 0.6, 1.2], atol=1e-12)
    # Shoulder flexor activation alone flexes the shoulder.
    a = np.zeros((1, 6))
    a[0, 0] = 1.0
    q = inverse_kinematics(p, np.array([[0.0, 0.44]]))
    tau = hill_torque(p, q, np.zeros((1, 2)), a)
    assert tau[0, 0] > 1.0 and abs(tau[0, 1]) < 1e-6 + abs(tau[0, 0])


def test_target_sets_counts_and_reachability():
    sets = make_target_sets(P)
    assert sets["L"].shape == (50, 2) and sets["T"].shape == (94, 2) and sets["W"].shape == (80, 2)
    np.testing.assert_allclose(sets["A"], [0.20, 0.50])
    np.testing.assert_allclose(sets["B"], [-0.30, 0.50])
    for name in ("L", "T", "W"):
        assert np.all(reachable(P, sets[name]))
    assert np.all(sets["T"][:, 1] > 0) and np.all(sets["W"][:, 1] > 0)
    # W lies between T's targets: no W target within 3 cm of a T target, and it spans the same region.
    gap = np.linalg.norm(sets["W"][:, None] - sets["T"][None], axis=2).min()
    assert gap > 0.03
    assert np.all(np.abs(sets["W"].min(axis=0) - sets["T"].min(axis=0)) < 0.1)
    assert np.all(np.abs(sets["W"].max(axis=0) - sets["T"].max(axis=0)) < 0.1)
    # The shipped L file is the documented draw.
    regen = task_mod.generate_learning_targets(P, np.random.default_rng(task_mod.LEARNING_SEED))
    np.testing.assert_array_equal(regen, sets["L"])
    assert abs(sets["L"][:, 0].mean()) < 0.03 and abs(sets["L"][:, 1].mean() - 0.44) < 0.03


def test_rollout_cost_accounting_known_answer():
    # A constant command, never reaching: J = sum_k gamma^k |u|^2 dt over 200 steps.
    u = np.full(6, 0.01)
    res = rollout(P, task_mod.open_loop_policy(np.tile(u, (200, 1))), np.array([[-0.3, 0.5]]))
    expected = sum(P.gamma ** k for k in range(200)) * float(u @ u) * P.dt_control
    assert not res.reached[0] and res.steps[0] == 200 and res.duration[0] == pytest.approx(2.0)
    assert res.J[0] == pytest.approx(expected, rel=1e-12)
    assert res.effort[0] == pytest.approx(200 * float(u @ u) * P.dt_control, rel=1e-12)


def test_rollout_reaches_when_starting_in_the_goal_and_pays_the_reward_once():
    start = start_state(P, 1)
    res = rollout(P, lambda s, t, r, k: np.zeros((s.batch, 6)), np.array([P.start_xy]), start=start,
                  record=True)
    assert res.reached[0] and res.steps[0] == 1
    assert res.J[0] == pytest.approx(-P.beta, abs=1e-15)
    tr = res.trajectories.episode(0, 1)
    assert tr["u"].shape == (1, 6) and tr["hand"].shape == (2, 2)


def test_rollout_batch_rows_and_recording():
    sets = make_target_sets(P)
    rng = np.random.default_rng(8)
    cmds = rng.uniform(0, 0.2, size=(200, 6))
    targets = sets["T"][:10]
    res = rollout(P, task_mod.open_loop_policy(cmds), targets, record=True)
    one = rollout(P, task_mod.open_loop_policy(cmds), targets[4:5], record=True)
    assert res.J[4] == pytest.approx(one.J[0], rel=1e-12)
    np.testing.assert_allclose(res.trajectories.hand[4], one.trajectories.hand[0], atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(res.trajectories.hand[:, 0], np.tile(P.start_xy, (10, 1)), atol=1e-12)
    assert np.all(in_goal(P, start_state(P, 1), np.array([P.start_xy])))


def test_goal_gap_is_the_closest_approach_to_the_goal_set_and_zero_on_reaching():
    from arm_sim.plant import hand_velocity
    from arm_sim.task import goal_excess, rollout

    def policy(state, target, rows, k):   # a fixed push: never reaches, passes somewhere
        return np.tile([0.3, 0.0, 0.2, 0.0, 0.1, 0.0], (state.batch, 1))

    targets = np.array([[0.0, 0.45], [0.1, 0.4]])
    res = rollout(P, policy, targets, record=True)
    tr = res.trajectories
    for b in range(2):
        k = int(res.steps[b])
        q, qd = tr.q[b, 1:k + 1], tr.qd[b, 1:k + 1]
        d = np.linalg.norm(hand_position(P, q) - targets[b], axis=1)
        v = np.linalg.norm(hand_velocity(P, q, qd), axis=1)
        gap = np.maximum(d - P.goal_radius, 0) + P.goal_radius / P.goal_speed * np.maximum(v - P.goal_speed, 0)
        assert res.goal_gap[b] == pytest.approx(gap.min(), rel=1e-12)
    at_start = PlantState(*(np.repeat(x, 1, axis=0) for x in task_mod.start_state(P, 1)))
    inside, g = goal_excess(P, at_start, np.array([P.start_xy]))
    assert inside[0] and g[0] == 0.0
    far = goal_excess(P, at_start, np.array([[P.start_xy[0] - 0.05, P.start_xy[1]]]))[1][0]
    assert far == pytest.approx(0.04, abs=1e-9)
