"""Tests of the near-optimal planner core: derivatives, box QP, iLQR known answers, the inner problem
against SLSQP, a pinned objective, the duration search, the closed loop and DAgger relabelling."""

import dataclasses
import json
import math

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import lsq_linear, minimize

from arm_sim import (ArmParams, PlantState, control_step, in_goal, inverse_kinematics,
                     make_target_sets, start_state)
from nops_planner import (CostDerivatives, ILQRSettings, Linearization, NOPSPlanner, NOPSSettings,
                          TrajectoryProblem, box_qp, ilqr, optimal_duration, relabel,
                          solve_fixed_duration)
from nops_planner.arm_model import linearize_analytic, linearize_fd, pack_state, step
from nops_planner.inner import resample_commands

P = ArmParams()
SETS = make_target_sets(P)
X0 = pack_state(P, start_state(P))[0]
#: Tight inner-solver settings, for comparisons with independent solvers and the pinned value.
TIGHT = NOPSSettings(terminal_tol=1e-3, tol_rel=1e-12, tol_abs=1e-14, max_iterations=300,
                     al_max_outer=30, max_total_iterations=5000)


def central_differences(params, x, u, eps=1e-6):
    """Reference Jacobians of control_step by central differences, one perturbation at a time."""
    n, m = x.shape[1], u.shape[1]
    fx = np.zeros((x.shape[0], n, n))
    fu = np.zeros((x.shape[0], n, m))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        fx[:, :, i] = (step(params, x + e, u) - step(params, x - e, u)) / (2 * eps)
    for i in range(m):
        e = np.zeros(m)
        e[i] = eps
        fu[:, :, i] = (step(params, x, u + e) - step(params, x, u - e)) / (2 * eps)
    return fx, fu


# ---------------------------------------------------------------------------------------------------
# Dynamics derivatives
# ---------------------------------------------------------------------------------------------------
def test_analytic_jacobians_match_finite_differences_of_control_step():
    rng = np.random.default_rng(1)
    B = 40
    lo, hi = P.q_min_array, P.q_max_array
    q = lo + (hi - lo) * rng.uniform(0.1, 0.9, size=(B, 2))
    x = np.concatenate([q, rng.normal(0.0, 2.0, size=(B, 2))], axis=1)
    u = rng.uniform(0.01, 0.99, size=(B, 6))
    lin = linearize_analytic(P, x, u)
    fx, fu = lin.fx, lin.fu
    gx, gu = central_differences(P, x, u)
    assert fx.shape == (B, 4, 4) and fu.shape == (B, 4, 6)
    np.testing.assert_allclose(fx, gx, rtol=0, atol=1e-7)
    np.testing.assert_allclose(fu, gu, rtol=0, atol=1e-7)
    # The batched finite differences of the planner agree too.
    fd = linearize_fd(P, x, u)
    np.testing.assert_allclose(fd.fx, gx, rtol=0, atol=1e-7)
    np.testing.assert_allclose(fd.fu, gu, rtol=0, atol=1e-7)


def test_analytic_jacobian_at_a_joint_stop_zeroes_the_stopped_joint():
    # Elbow at its lower stop and driven into it: q2 and qd2 of the next state are constants.
    x = np.array([[0.5, 0.0, 0.0, -3.0]])
    u = np.array([[0.0, 0.0, 0.0, 0.5, 0.0, 0.0]])
    lin = linearize_analytic(P, x, u)
    assert np.all(lin.fx[0, [1, 3]] == 0.0) and np.all(lin.fu[0, [1, 3]] == 0.0)


def test_finite_difference_jacobians_of_the_hill_law():
    ph = ArmParams(muscle_law="hill")
    rng = np.random.default_rng(2)
    B = 5
    q = ph.q_min_array + (ph.q_max_array - ph.q_min_array) * rng.uniform(0.2, 0.8, size=(B, 2))
    x = np.concatenate([q, rng.normal(0.0, 1.0, size=(B, 2)), rng.uniform(0.1, 0.9, size=(B, 6))],
                       axis=1)
    u = rng.uniform(0.05, 0.95, size=(B, 6))
    lin = linearize_fd(ph, x, u)
    fx, fu = lin.fx, lin.fu
    gx, gu = central_differences(ph, x, u)
    assert fx.shape == (B, 10, 10) and fu.shape == (B, 10, 6)
    np.testing.assert_allclose(fx, gx, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fu, gu, rtol=0, atol=1e-6)


def test_step_of_a_few_rows_equals_the_batched_control_step():
    rng = np.random.default_rng(3)
    x = np.concatenate([np.array([[0.6, 0.8]] * 5) + rng.normal(0, 0.1, (5, 2)),
                        rng.normal(0, 1, (5, 2))], axis=1)
    u = rng.uniform(0, 1, (5, 6))
    s = control_step(P, PlantState(x[:, :2], x[:, 2:], np.zeros((5, 6))), u)
    np.testing.assert_allclose(step(P, x, u), np.concatenate([s.q, s.qd], axis=1), rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------------------------------
# Box QP and iLQR on known answers
# ---------------------------------------------------------------------------------------------------
def test_box_qp_diagonal_known_answer():
    h = np.array([[1.0, 2.0, 4.0, 0.5]])
    g = np.array([[-3.0, 1.0, -1.0, 0.2]])
    lo, hi = np.array([[0.0, 0.0, 0.0, -1.0]]), np.array([[1.0, 1.0, 1.0, 1.0]])
    res = box_qp(h[:, :, None] * np.eye(4), g, lo, hi)
    np.testing.assert_allclose(res.x, np.clip(-g / h, lo, hi), rtol=0, atol=1e-12)
    assert res.free.tolist() == [[False, False, True, True]]


def test_box_qp_matches_active_set_enumeration():
    rng = np.random.default_rng(4)
    m, P_ = 4, 30
    A = rng.normal(size=(P_, m, m))
    H = A @ A.swapaxes(1, 2) + 0.1 * np.eye(m)
    g = rng.normal(size=(P_, m)) * 3
    lo, hi = -np.ones((P_, m)), np.ones((P_, m))
    res = box_qp(H, g, lo, hi, rhs=np.eye(m)[None].repeat(P_, 0))
    for p in range(P_):
        # Exact answer: the best point over all 3^m choices of (lower, free, upper) per dimension.
        best, best_val = None, np.inf
        for code in range(3 ** m):
            state = [(code // 3 ** i) % 3 for i in range(m)]
            x = np.array([-1.0 if s_ == 0 else (1.0 if s_ == 2 else 0.0) for s_ in state])
            f = np.array([s_ == 1 for s_ in state])
            if f.any():
                x[f] = np.linalg.solve(H[p][np.ix_(f, f)], -(g[p][f] + H[p][np.ix_(f, ~f)] @ x[~f]))
            if np.any(x < -1 - 1e-12) or np.any(x > 1 + 1e-12):
                continue
            val = 0.5 * x @ H[p] @ x + g[p] @ x
            if val < best_val:
                best, best_val = x, val
        np.testing.assert_allclose(res.x[p], best, rtol=0, atol=1e-9)
        f = res.free[p]
        expected_gain = np.zeros((m, m))
        expected_gain[np.ix_(f, np.arange(m))] = -np.linalg.solve(H[p][np.ix_(f, f)], np.eye(m)[f])
        np.testing.assert_allclose(res.gain[p], expected_gain, rtol=0, atol=1e-9)


class LQProblem(TrajectoryProblem):
    """x_{k+1} = A x + B u, cost sum_k 0.5 (x'Qx + u'Ru) + 0.5 x_N' Qf x_N, bounds on u."""

    def __init__(self, A, B, Q, R, Qf, N, batch, lower=-np.inf, upper=np.inf):
        self.A, self.B, self.Q, self.R, self.Qf = A, B, Q, R, Qf
        self.n_x, self.n_u, self.horizon, self.batch = A.shape[0], B.shape[1], N, batch
        self.u_lower = np.full((batch, N, B.shape[1]), lower)
        self.u_upper = np.full((batch, N, B.shape[1]), upper)

    def dynamics(self, x, u, k, rows):
        return x @ self.A.T + u @ self.B.T

    def linearize(self, X, U):
        P_, N = U.shape[:2]
        return Linearization(fx=np.broadcast_to(self.A, (P_, N) + self.A.shape).copy(),
                             fu=np.broadcast_to(self.B, (P_, N) + self.B.shape).copy())

    def cost(self, X, U, rows):
        run = 0.5 * (np.einsum("rki,ij,rkj->r", X[:, :-1], self.Q, X[:, :-1])
                     + np.einsum("rki,ij,rkj->r", U, self.R, U))
        return run + 0.5 * np.einsum("ri,ij,rj->r", X[:, -1], self.Qf, X[:, -1])

    def cost_derivatives(self, X, U):
        P_, N, m = U.shape
        n = X.shape[2]
        lxx = np.broadcast_to(self.Q, (P_, N + 1, n, n)).copy()
        lxx[:, N] = self.Qf
        return CostDerivatives(lx=np.einsum("pkij,pkj->pki", lxx, X), lxx=lxx,
                               lu=U @ self.R.T, luu=np.broadcast_to(self.R, (P_, N, m, m)).copy(),
                               lux=np.zeros((P_, N, m, n)))


def lq_data():
    rng = np.random.default_rng(5)
    n, m = 4, 2
    A = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = 0.1 * rng.normal(size=(n, m))
    Q = np.diag([1.0, 2.0, 0.5, 1.5])
    R = np.diag([0.3, 0.7])
    return A, B, Q, R


def riccati(A, B, Q, R, Qf, N):
    """Finite-horizon discrete Riccati recursion: gains K_k with u_k = -K_k x_k."""
    Pm = Qf
    gains = []
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ Pm @ B, B.T @ Pm @ A)
        Pm = Q + A.T @ Pm @ (A - B @ K)
        gains.append(K)
    return gains[::-1]


def test_ilqr_on_a_linear_quadratic_problem_equals_the_riccati_solution():
    A, B, Q, R = lq_data()
    Qf = 5.0 * np.eye(4)
    N = 30
    x0 = np.array([[1.0, -0.5, 0.3, 0.8], [-0.2, 0.4, 1.0, 0.0]])
    prob = LQProblem(A, B, Q, R, Qf, N, batch=2)
    res = ilqr(prob, x0, np.zeros((2, N, 2)), ILQRSettings(reg_init=0.0, reg_min=0.0, tol_rel=1e-14,
                                                          tol_abs=0.0))
    gains = riccati(A, B, Q, R, Qf, N)
    for p in range(2):
        x = x0[p]
        for k in range(N):
            u = -gains[k] @ x
            np.testing.assert_allclose(res.U[p, k], u, rtol=0, atol=1e-10)
            np.testing.assert_allclose(res.K[p, k], -gains[k], rtol=0, atol=1e-10)
            x = A @ x + B @ u
    assert np.all(res.converged)


def test_ilqr_long_horizon_gain_equals_the_infinite_horizon_lqr_gain():
    A, B, Q, R = lq_data()
    Pinf = scipy.linalg.solve_discrete_are(A, B, Q, R)
    Kinf = np.linalg.solve(R + B.T @ Pinf @ B, B.T @ Pinf @ A)
    N = 200
    prob = LQProblem(A, B, Q, R, Pinf, N, batch=1)
    res = ilqr(prob, np.array([[1.0, 0.0, -1.0, 0.5]]), np.zeros((1, N, 2)),
               ILQRSettings(reg_init=0.0, reg_min=0.0))
    # With the terminal weight P_inf every stage's gain is the stationary one.
    np.testing.assert_allclose(res.K[0, 0], -Kinf, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.K[0, N // 2], -Kinf, rtol=0, atol=1e-9)


def test_ilqr_with_active_bounds_equals_the_bounded_least_squares_solution():
    A, B, Q, R = lq_data()
    Qf = 5.0 * np.eye(4)
    N = 15
    x0 = np.array([3.0, -2.0, 1.0, 2.0])
    bound = 0.5
    prob = LQProblem(A, B, Q, R, Qf, N, batch=1, lower=-bound, upper=bound)
    res = ilqr(prob, x0[None], np.zeros((1, N, 2)), ILQRSettings(tol_rel=1e-15, tol_abs=0.0,
                                                                 max_iterations=200))
    # Condensed problem: X = S x0 + T U; cost = 0.5 U'HU + g'U + const, H = LL', solved exactly as
    # the bounded least squares min |L'U + L^-1 g|^2.
    n, m = 4, 2
    S = np.zeros(((N + 1) * n, n))
    T = np.zeros(((N + 1) * n, N * m))
    S[:n] = np.eye(n)
    for k in range(N):
        S[(k + 1) * n:(k + 2) * n] = A @ S[k * n:(k + 1) * n]
        T[(k + 1) * n:(k + 2) * n] = A @ T[k * n:(k + 1) * n]
        T[(k + 1) * n:(k + 2) * n, k * m:(k + 1) * m] = B
    Qbig = scipy.linalg.block_diag(*([Q] * N + [Qf]))
    H = T.T @ Qbig @ T + scipy.linalg.block_diag(*([R] * N))
    g = T.T @ Qbig @ S @ x0
    L = np.linalg.cholesky(H)
    ls = lsq_linear(L.T, -np.linalg.solve(L, g), bounds=(-bound, bound), tol=1e-15, method="bvls")
    assert np.any(np.abs(ls.x) >= bound - 1e-9)          # the bounds are active
    np.testing.assert_allclose(res.U[0].ravel(), ls.x, rtol=0, atol=1e-7)


def test_batch_of_one_equals_a_row_of_a_batch():
    one = solve_fixed_duration(P, X0, SETS["A"], [30])[0]
    batch = solve_fixed_duration(P, np.repeat(X0[None], 2, 0), np.stack([SETS["A"], SETS["B"]]),
                                 [30, 50])
    np.testing.assert_allclose(batch[0].commands, one.commands, rtol=0, atol=1e-12)
    assert batch[0].effort == pytest.approx(one.effort, rel=1e-12)
    assert batch[0].iterations == one.iterations


# ---------------------------------------------------------------------------------------------------
# Inner problem
# ---------------------------------------------------------------------------------------------------
def slsqp_effort(target, N):
    """Minimal discounted effort to rest at the target in N steps by SLSQP single shooting from tiny
    commands; the terminal constraint's Jacobian by central differences of batched rollouts."""
    qs = inverse_kinematics(P, target[None])[0]
    disc = P.gamma ** np.arange(N) * P.dt_control
    s0 = start_state(P)

    def terminal(Z):
        st = PlantState(np.repeat(s0.q, Z.shape[0], 0), np.repeat(s0.qd, Z.shape[0], 0),
                        np.zeros((Z.shape[0], 6)))
        U = Z.reshape(-1, N, 6)
        for k in range(N):
            st = control_step(P, st, U[:, k])
        return np.concatenate([st.q - qs, st.qd], axis=1)

    def jac(z, h=1e-7):
        d = z.size
        r = terminal(z[None] + h * np.vstack([np.eye(d), -np.eye(d)]))
        return ((r[:d] - r[d:]) / (2 * h)).T

    res = minimize(lambda z: float(np.sum(disc[:, None] * z.reshape(N, 6) ** 2)), np.full(6 * N, 1e-3),
                   jac=lambda z: (2 * disc[:, None] * z.reshape(N, 6)).ravel(), method="SLSQP",
                   bounds=[(0.0, 1.0)] * (6 * N),
                   constraints=[{"type": "eq", "fun": lambda z: terminal(z[None])[0], "jac": jac}],
                   options={"maxiter": 500, "ftol": 1e-14})
    assert res.success and np.max(np.abs(terminal(res.x[None]))) < 1e-9
    return res.fun


@pytest.mark.parametrize("name,N", [("A", 20), ("L0", 25), ("L9", 25)])
@pytest.mark.slow
def test_inner_problem_matches_slsqp_single_shooting(name, N):
    target = SETS["A"] if name == "A" else SETS["L"][int(name[1:])]
    plan = solve_fixed_duration(P, X0, target, [N], TIGHT)[0]
    assert plan.converged and plan.reached
    reference = slsqp_effort(target, N)
    assert plan.effort == pytest.approx(reference, rel=1e-2)
    # In fact much closer than 1 %: the only difference is the terminal tolerance.
    assert plan.effort == pytest.approx(reference, rel=1e-4)


def test_pinned_objective_target_A_half_a_second():
    # Minimal discounted effort from the start to rest at A in N = 50 steps (0.5 s), TIGHT settings.
    # Obtained once with this code (iLQR + augmented Lagrangian, 30 iterations) and cross-checked:
    # SLSQP single shooting (slsqp_effort(A, 50), 47 iterations, 19 s) gave 1.1447842e-4, 3e-5 above
    # (its terminal state is exact, ours within 6e-7 rad); the design note quotes ~1.15e-4.
    plan = solve_fixed_duration(P, X0, SETS["A"], [50], TIGHT)[0]
    assert plan.effort == pytest.approx(1.1447508495012368e-4, rel=1e-6)
    assert plan.reach_step == 49
    assert plan.episode_objective == pytest.approx(-0.00917415404048288, rel=1e-6)


def test_inner_plan_has_little_co_contraction_and_a_bell_shaped_speed():
    plan = solve_fixed_duration(P, X0, SETS["A"], [30])[0]
    u = plan.commands
    # Antagonist pairs (flexor, extensor) are almost never both active.
    for a, b in ((0, 1), (2, 3), (4, 5)):
        assert np.mean(np.minimum(u[:, a], u[:, b])) < 0.05 * np.mean(np.maximum(u[:, a], u[:, b]))
    from arm_sim import hand_velocity
    speed = np.linalg.norm(hand_velocity(P, plan.states[:, :2], plan.states[:, 2:4]), axis=1)
    peak = int(np.argmax(speed))
    assert 0.25 * 30 < peak < 0.75 * 30
    assert speed[0] == 0.0 and speed[-1] < 0.01 * speed[peak]


def test_resample_commands_keeps_the_distance_of_a_double_integrator():
    u = np.linspace(0.1, 0.3, 10)[:, None] * np.ones((1, 6))
    v = resample_commands(u, 20)
    assert v.shape == (20, 6)

    def distance(a, dt=0.01):
        return np.sum(np.cumsum(a, axis=0) * dt, axis=0) * dt

    # Twice the duration at a quarter of the amplitude covers (nearly) the same distance.
    np.testing.assert_allclose(distance(v), distance(u), rtol=0.1)


# ---------------------------------------------------------------------------------------------------
# Duration search and closed loop
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def durations():
    centre = np.array([0.0, 0.44])
    return {name: optimal_duration(P, target)
            for name, target in (("A", SETS["A"]), ("L", centre), ("B", SETS["B"]))}


def test_durations_increase_with_distance(durations):
    # Emergent durations, measured: A (10 cm) 0.25 s, L centre (30 cm) 0.47 s, B (60 cm) 0.84 s.
    tA, tL, tB = (durations[k].duration for k in "ALB")
    assert tA < tL < tB
    assert 0.2 <= tA <= 0.32 and 0.4 <= tL <= 0.6 and 0.7 <= tB <= 1.0
    for res in durations.values():
        assert res.plan.reached and res.plan.converged and res.objective < 0.0
        # The result is an integer local minimum of the objective.
        for n in (res.n_steps - 1, res.n_steps + 1):
            assert res.plans[n].objective >= res.objective


def test_plans_stay_inside_the_joint_ranges(durations):
    margin = NOPSSettings().joint_margin
    for res in durations.values():
        q = res.plan.states[:, :2]
        assert np.all(q >= P.q_min_array + margin - 1e-3) and np.all(q <= P.q_max_array - margin + 1e-3)
    # A target near the elbow's upper stop (from the test set T) and one near the shoulder's lower.
    T = SETS["T"]
    qT = inverse_kinematics(P, T)
    for i in (int(np.argmax(qT[:, 1])), int(np.argmin(qT[:, 0]))):
        plan = solve_fixed_duration(P, X0, T[i], [80])[0]
        q = plan.states[:, :2]
        assert np.all(q >= P.q_min_array - 1e-9) and np.all(q <= P.q_max_array + 1e-9)
        assert plan.reached


def test_plan_to_B_keeps_off_the_stops_and_replays_to_the_goal():
    # An unconstrained minimum-effort plan to B swings the elbow far out of its range; the joint-range
    # penalty keeps the plan off the stops, so the plant with its stops follows it to the goal.
    margin = NOPSSettings().joint_margin
    plan = solve_fixed_duration(P, X0, SETS["B"], [85])[0]
    q = plan.states[:, :2]
    assert np.all(q >= P.q_min_array + margin - 1e-3) and np.all(q <= P.q_max_array - margin + 1e-3)
    state = start_state(P)
    for u in plan.commands:
        state = control_step(P, state, u[None])
    assert bool(in_goal(P, state, SETS["B"][None])[0])


def test_closed_loop_reaches_A():
    res = NOPSPlanner(P).run(SETS["A"])
    assert res.reached and res.J < 0.0
    assert res.commands.shape == (res.reach_step, 6) and res.hand.shape == (res.reach_step + 1, 2)
    assert np.linalg.norm(res.hand[-1] - SETS["A"]) <= P.goal_radius
    # Near-optimal: the same J as the open-loop plan found from the start, within 1 %.
    ol = optimal_duration(P, SETS["A"])
    assert res.J <= ol.objective + 0.01 * abs(ol.objective)


def test_closed_loop_reaches_B():
    res = NOPSPlanner(P).run(SETS["B"])
    assert res.reached and res.J < 0.0
    q = res.states[:, :2]
    assert np.all(q >= P.q_min_array) and np.all(q <= P.q_max_array)


def test_closed_loop_with_sparse_replanning_reaches_A():
    res = NOPSPlanner(P, NOPSSettings(replan_every=5)).run(SETS["A"])
    assert res.reached


def test_command_interface_equals_run_and_is_deterministic():
    planner = NOPSPlanner(P)
    ref = planner.run(SETS["L"][1])
    planner.reset(SETS["L"][1])
    state = start_state(P)
    for k in range(ref.commands.shape[0]):
        u = planner.command(state)
        np.testing.assert_array_equal(u, ref.commands[k])
        state = control_step(P, state, u[None])
    assert bool(in_goal(P, state, SETS["L"][1][None])[0])
    # The first plan can be computed at reset; the commands are the same.
    planner.reset(SETS["L"][1], start=start_state(P))
    assert planner.plan is not None and planner.plan_index == 0
    np.testing.assert_array_equal(planner.command(start_state(P)), ref.commands[0])
    with pytest.raises(RuntimeError):
        NOPSPlanner(P).command(start_state(P))
    with pytest.raises(ValueError, match="outside the reachable workspace"):
        planner.reset(np.array([2.0, 2.0]))


# ---------------------------------------------------------------------------------------------------
# Relabelling
# ---------------------------------------------------------------------------------------------------
def test_relabel_on_the_planner_trajectory_and_at_odd_states():
    res = NOPSPlanner(P).run(SETS["A"])
    labels = relabel(P, res.states[[0, 5, 10]], SETS["A"])
    np.testing.assert_allclose(labels, res.commands[[0, 5, 10]], rtol=0, atol=3e-3)
    qA = inverse_kinematics(P, SETS["A"][None])[0]
    odd = np.array([[*qA, 0.0, 0.0],                   # at the target at rest: coast
                    [*qA, 2.0, -1.0],                  # on the target, moving fast
                    [*(qA + [-0.3, 0.2]), -3.0, 2.0]])  # past it, moving away
    labels = relabel(P, odd, SETS["A"])
    assert labels.shape == (3, 6) and np.all(labels >= 0.0) and np.all(labels <= 1.0)
    assert np.all(labels[0] == 0.0) and np.any(labels[1:] > 0.0)
    np.testing.assert_array_equal(relabel(P, odd[1:2], SETS["A"]), labels[1:2])


# ---------------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------------
def test_settings_round_trip_and_validation():
    s = NOPSSettings(replan_every=3, line_search=(1.0, 0.1), derivatives="fd")
    d = json.loads(json.dumps(s.to_dict()))
    assert d["class"] == "NOPSSettings" and d["version"] == 1
    assert NOPSSettings.from_dict(d) == s
    for f in dataclasses.fields(NOPSSettings):
        assert f.metadata["description"]
    with pytest.raises(ValueError, match="unknown"):
        NOPSSettings.from_dict({**d, "bogus": 1})
    with pytest.raises(ValueError):
        NOPSSettings(replan_every=0)
    with pytest.raises(ValueError):
        NOPSSettings(derivatives="symbolic")
    with pytest.raises(ValueError):
        NOPSSettings(t_min=2.0, t_max=1.0)
    assert ILQRSettings.from_dict(s.ilqr_settings().to_dict()) == s.ilqr_settings()


@pytest.mark.slow
def test_hill_law_inner_problem_reaches():
    ph = ArmParams(muscle_law="hill")
    x0 = pack_state(ph, start_state(ph))[0]
    assert x0.shape == (10,)
    plan = solve_fixed_duration(ph, x0, SETS["A"], [40])[0]
    assert plan.states.shape == (41, 10) and plan.reached
    assert math.isfinite(plan.objective)
