"""Tests of the compiled NOPS kernels (nops_planner._kernels) against the numpy reference and against
known answers: the plant step, the analytic Jacobians (and finite differences), the box QP, the
backward pass on a linear-quadratic problem (Riccati), whole inner solves on random problems, the
pinned objective, and the closed loop."""

import dataclasses

import numpy as np
import pytest

from arm_sim import ArmParams, PlantState, control_step, make_target_sets, start_state  # noqa: F401
from nops_planner import NOPSPlanner, NOPSSettings, box_qp, optimal_duration, solve_fixed_duration
from nops_planner import _kernels
from nops_planner.arm_model import linearize_analytic, pack_state
from nops_planner.inner import WarmStart, plant_constants, uses_compiled

P = ArmParams()
SETS = make_target_sets(P)
X0 = pack_state(P, start_state(P))[0]
COMPILED = NOPSSettings(backend="compiled")
NUMPY = NOPSSettings(backend="numpy")
PP, G = plant_constants(P)


def random_states(rng, B, margin=0.1):
    lo, hi = P.q_min_array, P.q_max_array
    q = lo + (hi - lo) * rng.uniform(margin, 1.0 - margin, size=(B, 2))
    return np.concatenate([q, rng.normal(0.0, 2.0, size=(B, 2))], axis=1)


def test_compiled_step_equals_control_step_including_the_stops():
    rng = np.random.default_rng(11)
    B = 200
    x = random_states(rng, B, margin=0.0)
    x[:, 2:4] *= 5.0                      # fast enough for many rows to hit a stop
    u = rng.uniform(-0.2, 1.2, size=(B, 6))   # outside [0, 1] too: both clip
    ref = control_step(P, PlantState(x[:, 0:2], x[:, 2:4], np.zeros((B, 6))), u)
    out = np.empty((B, 4))
    _kernels.step_batch(PP, G, P.substeps, x, u, out)
    hit = np.any((ref.q == P.q_min_array) | (ref.q == P.q_max_array), axis=1)
    assert hit.sum() >= 5
    np.testing.assert_allclose(out[:, 0:2], ref.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[:, 2:4], ref.qd, rtol=0, atol=1e-10)


def test_compiled_jacobians_equal_the_reference_and_finite_differences():
    rng = np.random.default_rng(12)
    B = 60
    x = random_states(rng, B)
    u = rng.uniform(0.01, 0.99, size=(B, 6))
    fx, fu = np.empty((B, 4, 4)), np.empty((B, 4, 6))
    _kernels.linearize_batch(PP, G, P.substeps, x, u, fx, fu)
    ref = linearize_analytic(P, x, u)
    np.testing.assert_allclose(fx, ref.fx, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fu, ref.fu, rtol=0, atol=1e-12)
    eps = 1e-6
    plus, minus = np.empty((B, 4)), np.empty((B, 4))
    for i in range(10):
        e = np.zeros(10)
        e[i] = eps
        _kernels.step_batch(PP, G, P.substeps, x + e[:4], u + e[4:], plus)
        _kernels.step_batch(PP, G, P.substeps, x - e[:4], u - e[4:], minus)
        col = (plus - minus) / (2 * eps)
        np.testing.assert_allclose(fx[:, :, i] if i < 4 else fu[:, :, i - 4], col, rtol=0, atol=1e-7)


def test_compiled_jacobian_at_a_joint_stop_equals_the_reference():
    x = np.array([[P.q_max[0] - 1e-4, 1.0, 3.0, 0.0], [0.5, P.q_min[1] + 1e-4, 0.0, -3.0]])
    u = np.full((2, 6), 0.3)
    fx, fu = np.empty((2, 4, 4)), np.empty((2, 4, 6))
    _kernels.linearize_batch(PP, G, P.substeps, x, u, fx, fu)
    ref = linearize_analytic(P, x, u)
    assert np.all(fx[0, [0, 2]] == 0.0) and np.all(fx[1, [1, 3]] == 0.0)
    np.testing.assert_allclose(fx, ref.fx, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fu, ref.fu, rtol=0, atol=1e-12)


def _compiled_box_qp(H, g, lo, hi, x0, rhs):
    x, gain = np.empty(6), np.empty((6, 4))
    _kernels.box_qp(H, g, lo, hi, x0, rhs, 50, 1e-9, x, gain, np.empty((4, 6)),
                    np.empty((2, 6), np.bool_), np.empty((4, 6, 6)), np.empty(6, np.int64))
    return x, gain


def test_compiled_box_qp_equals_the_reference_on_random_problems():
    rng = np.random.default_rng(13)
    Pn = 200
    A = rng.normal(size=(Pn, 6, 6))
    H = A @ A.swapaxes(1, 2) + 0.05 * np.eye(6)
    g = rng.normal(size=(Pn, 6)) * 3.0
    lo = -rng.uniform(0.0, 1.0, size=(Pn, 6))
    hi = lo + 1.0
    x0 = rng.uniform(-1.0, 1.0, size=(Pn, 6))
    rhs = rng.normal(size=(Pn, 6, 4))
    ref = box_qp(H, g, lo, hi, x0=x0, rhs=rhs)
    active = 0
    for p in range(Pn):
        x, gain = _compiled_box_qp(H[p], g[p], lo[p], hi[p], x0[p], rhs[p])
        np.testing.assert_allclose(x, ref.x[p], rtol=0, atol=1e-9)
        np.testing.assert_allclose(gain, ref.gain[p], rtol=0, atol=1e-8)
        active += np.sum((x <= lo[p]) | (x >= hi[p]))
    assert active > Pn                    # bounds are active in most problems


def test_compiled_box_qp_diagonal_known_answer():
    h = np.array([1.0, 2.0, 4.0, 0.5, 3.0, 1.0])
    g = np.array([-3.0, 1.0, -1.0, 0.2, -0.6, 0.5])
    lo, hi = np.array([0.0, 0.0, 0.0, -1.0, 0.0, -2.0]), np.ones(6)
    x, gain = _compiled_box_qp(np.diag(h), g, lo, hi, np.zeros(6), np.ones((6, 4)))
    np.testing.assert_allclose(x, np.clip(-g / h, lo, hi), rtol=0, atol=1e-12)
    free = (x > lo) & (x < hi)
    np.testing.assert_allclose(gain[free], -(1.0 / h[free])[:, None] * np.ones((free.sum(), 4)),
                               rtol=0, atol=1e-12)
    assert np.all(gain[~free] == 0.0)


def test_compiled_backward_pass_equals_the_riccati_recursion():
    # Linear dynamics x' = A x + B u, stage cost wu_t |u|^2, terminal 0.5 pen |hs (x - xt)|^2 + mult'h:
    # the discrete Riccati recursion with each step's box QP (du in [-u_t, 1 - u_t]) written out here.
    # Its solution satisfies the KKT conditions, the gains act on the free controls and V follows.
    rng = np.random.default_rng(14)
    N = 25
    A = np.eye(4) + 0.05 * rng.normal(size=(4, 4))
    Bm = 0.1 * rng.normal(size=(4, 6))
    wu = rng.uniform(0.01, 0.03, size=N)
    hs = np.array([3.0, 2.0, 1.0, 0.5])
    pen, mult = 4.0, rng.normal(size=4) * 0.1
    X = rng.normal(size=(N + 1, 4)) * 0.01
    xt = X[N] + rng.normal(size=4) * 1e-3
    U = rng.uniform(0.2, 0.8, size=(N, 6))
    fx, fu = np.repeat(A[None], N, 0), np.repeat(Bm[None], N, 0)
    k, K = np.empty((N, 6)), np.empty((N, 6, 4))
    wide = np.array([-10.0, -10.0]), np.array([10.0, 10.0])
    _kernels.backward_pass(fx, fu, X, U, N, wu, wide[0], wide[1], 0.0, xt, hs, mult, pen, 0.0,
                           np.zeros((N, 6)), 50, 1e-12, k, K)
    Vxx = pen * np.diag(hs ** 2)
    Vx = hs * (mult + pen * hs * (X[N] - xt))
    n_free = n_clamped = 0
    for t in range(N - 1, -1, -1):
        Quu = 2.0 * wu[t] * np.eye(6) + Bm.T @ Vxx @ Bm
        Qux = Bm.T @ Vxx @ A
        Qu = 2.0 * wu[t] * U[t] + Bm.T @ Vx
        Qx = A.T @ Vx
        lo, hi = -U[t], 1.0 - U[t]
        grad = Quu @ k[t] + Qu
        free = (k[t] > lo + 1e-12) & (k[t] < hi - 1e-12)
        assert np.all(k[t] >= lo - 1e-12) and np.all(k[t] <= hi + 1e-12)
        np.testing.assert_allclose(grad[free], 0.0, rtol=0, atol=1e-10)
        assert np.all(grad[~free & (k[t] <= lo + 1e-12)] >= -1e-10)
        assert np.all(grad[~free & (k[t] >= hi - 1e-12)] <= 1e-10)
        Kt = np.zeros((6, 4))
        Kt[free] = -np.linalg.solve(Quu[np.ix_(free, free)], Qux[free])
        np.testing.assert_allclose(K[t], Kt, rtol=0, atol=1e-10)
        kt = k[t]
        Vx = Qx + Kt.T @ Quu @ kt + Kt.T @ Qu + Qux.T @ kt
        Vxx = A.T @ Vxx @ A + Kt.T @ Quu @ Kt + Kt.T @ Qux + Qux.T @ Kt
        Vxx = 0.5 * (Vxx + Vxx.T)
        n_free += free.sum()
        n_clamped += (~free).sum()
    assert n_free > 0 and n_clamped > 0      # both kinds of controls occur


def _same_plan(a, b, atol=1e-7):
    assert a.n_steps == b.n_steps
    assert a.iterations == b.iterations
    assert a.converged == b.converged and a.reached == b.reached and a.reach_step == b.reach_step
    np.testing.assert_allclose(a.commands, b.commands, rtol=0, atol=atol)
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=atol)
    assert a.effort == pytest.approx(b.effort, rel=1e-6, abs=1e-12)
    assert a.objective == pytest.approx(b.objective, rel=1e-6, abs=1e-12)
    np.testing.assert_allclose(a.multipliers, b.multipliers, rtol=1e-5, atol=1e-8)
    assert a.penalty == pytest.approx(b.penalty, rel=1e-12)


@pytest.mark.slow
def test_compiled_inner_solve_equals_the_reference_on_random_problems():
    rng = np.random.default_rng(15)
    pool = np.concatenate([SETS["L"], SETS["T"]])
    targets = pool[rng.choice(pool.shape[0], size=6, replace=False)]
    n_steps = rng.integers(15, 90, size=6)
    # A batch: the reference pads it to its longest problem (the compiled path is told so).
    ref = solve_fixed_duration(P, X0, targets, n_steps, NUMPY)
    fast = solve_fixed_duration(P, X0, targets, n_steps, COMPILED)
    for a, b in zip(fast, ref):
        _same_plan(a, b)
    # Gains: alone (the reference's batch returns zero gains for a problem finished in an earlier
    # augmented-Lagrangian stage than the others).
    for i in range(2):
        a = solve_fixed_duration(P, X0, targets[i], [n_steps[i]], COMPILED)[0]
        b = solve_fixed_duration(P, X0, targets[i], [n_steps[i]], NUMPY)[0]
        _same_plan(a, b)
        np.testing.assert_allclose(a.gains, b.gains, rtol=0, atol=1e-5)


def test_compiled_inner_solve_equals_the_reference_from_moving_states_and_warm_starts():
    rng = np.random.default_rng(16)
    x0 = random_states(rng, 4, margin=0.25)
    x0[:, 2:4] *= 0.3
    targets = SETS["L"][rng.choice(SETS["L"].shape[0], size=4, replace=False)]
    n_steps = [30, 41, 55, 62]
    cold = solve_fixed_duration(P, x0, targets, n_steps, NUMPY)
    warm = [WarmStart(c.commands[3:], c.multipliers * 1.1, c.penalty) for c in cold]
    for w_it in (False, True):
        ref = solve_fixed_duration(P, x0, targets, n_steps, NUMPY, warm=warm, warm_iterations=w_it)
        fast = solve_fixed_duration(P, x0, targets, n_steps, COMPILED, warm=warm,
                                    warm_iterations=w_it)
        for a, b in zip(fast, ref):
            _same_plan(a, b, atol=1e-6)


def test_compiled_pinned_objective_target_A_half_a_second():
    tight = NOPSSettings(backend="compiled", terminal_tol=1e-3, tol_rel=1e-12, tol_abs=1e-14,
                         max_iterations=300, al_max_outer=30, max_total_iterations=5000)
    plan = solve_fixed_duration(P, X0, SETS["A"], [50], tight)[0]
    assert plan.effort == pytest.approx(1.1447508495012368e-4, rel=1e-6)
    assert plan.reach_step == 49
    assert plan.episode_objective == pytest.approx(-0.00917415404048288, rel=1e-6)


def test_backend_selection():
    assert uses_compiled(P, COMPILED) and not uses_compiled(P, NUMPY)
    assert not uses_compiled(ArmParams(muscle_law="hill"), COMPILED)
    assert not uses_compiled(P, NOPSSettings(backend="compiled", derivatives="fd"))
    with pytest.raises(ValueError):
        NOPSSettings(backend="fortran")


def test_compiled_duration_search_equals_the_reference():
    ref = optimal_duration(P, SETS["A"], None, NUMPY)
    fast = optimal_duration(P, SETS["A"], None, COMPILED)
    assert fast.n_steps == ref.n_steps
    assert fast.objective == pytest.approx(ref.objective, rel=1e-6)


@pytest.mark.slow
def test_compiled_closed_loop_equals_the_reference_on_A():
    ref = NOPSPlanner(P, NUMPY).run(SETS["A"])
    fast = NOPSPlanner(P, COMPILED).run(SETS["A"])
    assert fast.reached and fast.reach_step == ref.reach_step
    assert fast.J == pytest.approx(ref.J, rel=1e-6)
    # Re-plans stop after a few iterations, which lets rounding differences grow a little.
    np.testing.assert_allclose(fast.commands, ref.commands, rtol=0, atol=1e-3)


def test_an_unprofitable_warm_replan_is_searched_again_before_zero_commands():
    class FailingReplan(NOPSPlanner):
        """A re-plan that returns a plan costing more than it pays (as a stopped solve can)."""

        def _replan(self, x, remaining):
            super()._replan(x, remaining)
            self._episode.plan = dataclasses.replace(self._episode.plan, objective=1.0)

    s = start_state(P, 1)
    out = {}
    for research in (True, False):
        planner = FailingReplan(P, NOPSSettings(research_when_unprofitable=research))
        planner.reset(SETS["A"])
        u0 = planner.command(s)
        s1 = control_step(P, s, u0[None, :])
        out[research] = planner.command(s1)
        if research:       # the full search found a plan that pays and the command is its first
            assert planner.plan.objective < 0.0
            np.testing.assert_allclose(out[True], planner.plan.commands[0], rtol=0, atol=1e-12)
        else:
            assert planner.plan is None
    assert np.all(out[False] == 0.0)
    assert np.sum(out[True]) > 0.05
