"""Control-limited iLQR (Tassa, Erez & Todorov 2012, 2014) for a batch of trajectory problems.

Notation (P problems solved together, common horizon N, state size n, control size m):
    x_k  (P, n)         state at step k = 0..N,    X (P, N+1, n)
    u_k  (P, m)         control at step k = 0..N-1, U (P, N, m), with u_lower <= u_k <= u_upper
    x_{k+1} = f(x_k, u_k, k)                        discrete dynamics, linearised as
    dx_{k+1} = f_x dx_k + f_u du_k                  f_x (P, N, n, n), f_u (P, N, n, m)
    cost = sum_k l(x_k, u_k, k) + l_N(x_N)          with derivatives lx, lxx (P, N+1, ...) where index N
                                                    holds the terminal term, and lu, luu, lux (P, N, ...)
Problems of different lengths can share one horizon by padding (done by the problem, e.g. the arm's
ReachProblem): a padded step has identity dynamics, no cost and controls fixed at zero (u_lower =
u_upper = 0), so the terminal cost at index N sees the problem's own final state.

The backward pass solves at each step the box-constrained QP
    min_du 0.5 du' Q_uu du + Q_u' du,  u_lower - u_k <= du <= u_upper - u_k
by projected Newton (:func:`box_qp`); the feedback gain K acts on the free controls only.  Regularisation
is Tassa's state-space one (V_xx + mu I inside Q_uu and Q_ux) with the Levenberg-Marquardt schedule of
the 2012 paper; the line search (on the true cost) keeps the largest step size alpha whose actual
cost reduction is positive and at least ``armijo`` times the predicted one, trying the first alpha
alone (it is accepted most of the time) and then all the others in one batched forward pass.
:func:`solve_augmented_lagrangian` wraps the solver for terminal equality constraints h(x_N) = 0 with
multipliers and a penalty weight per problem.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass
from typing import Optional

import numpy as np

from arm_sim.settings import SettingsMixin, setting


@dataclass(frozen=True)
class ILQRSettings(SettingsMixin):
    """Constants of the iLQR solver and of its augmented-Lagrangian wrapper."""

    max_iterations: int = setting(100, "iLQR iterations per call at most", "", 1, 100000)
    tol_rel: float = setting(1e-7, "stop when the cost decrease is below tol_rel |J| + tol_abs",
                             "", 0.0, 1.0)
    tol_abs: float = setting(1e-9, "absolute part of the cost-decrease tolerance", "", 0.0, 1e6)
    tol_grad: float = setting(1e-6, "stop when mean_k max_i |k_i| / (|u_i| + 1) is below this "
                              "(Tassa's gradient criterion)", "", 0.0, 1.0)
    reg_init: float = setting(1e-4, "initial regularisation mu", "", 0.0, 1e10)
    reg_min: float = setting(1e-8, "smallest nonzero regularisation", "", 0.0, 1e10)
    reg_max: float = setting(1e8, "regularisation above which a problem gives up", "", 1e-6, 1e20)
    reg_factor: float = setting(1.6, "Levenberg-Marquardt schedule factor delta_0", "", 1.01, 100.0)
    line_search: tuple = setting((1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.001),
                                 "line-search step sizes alpha, tried together", "", 0.0, 1.0)
    armijo: float = setting(0.0, "accept a step if actual reduction > armijo * predicted", "", 0.0, 1.0)
    qp_max_iterations: int = setting(50, "projected-Newton iterations of the box QP at most", "",
                                     1, 1000)
    qp_tol: float = setting(1e-9, "box QP: stop when the free gradient norm is below qp_tol (1 + |g|)",
                            "", 0.0, 1.0)
    al_max_outer: int = setting(12, "augmented-Lagrangian multiplier updates at most", "", 1, 1000)
    max_total_iterations: int = setting(100000, "iLQR iterations over all augmented-Lagrangian stages "
                                        "after which a problem stops (checked between stages)", "",
                                        1, 10 ** 9)
    al_penalty_init: float = setting(1e-2, "initial augmented-Lagrangian penalty weight", "",
                                     1e-12, 1e12)
    al_penalty_growth: float = setting(10.0, "penalty growth when the residual did not shrink enough",
                                       "", 1.0, 1e6)
    al_penalty_max: float = setting(1e6, "largest penalty weight", "", 1e-12, 1e16)
    al_shrink: float = setting(0.25, "residual shrink factor expected per multiplier update", "",
                               0.0, 1.0)
    constraint_tol: float = setting(1.0, "terminal residual |h|_inf accepted (h is scaled by the "
                                    "problem)", "", 0.0, 1e6)


@dataclass
class CostDerivatives:
    """First and second derivatives of the cost along a batch of trajectories.

    lx (P, N+1, n), lxx (P, N+1, n, n) with the terminal term at index N; lu (P, N, m), luu (P, N, m, m),
    lux (P, N, m, n).
    """

    lx: np.ndarray
    lxx: np.ndarray
    lu: np.ndarray
    luu: np.ndarray
    lux: np.ndarray


@dataclass
class Linearization:
    """Dynamics Jacobians along a batch of trajectories: fx (P, N, n, n), fu (P, N, n, m)."""

    fx: np.ndarray
    fu: np.ndarray


class TrajectoryProblem(abc.ABC):
    """A batch of P discrete-time optimal control problems on a common horizon N.

    Subclasses set ``n_x``, ``n_u``, ``horizon``, ``batch`` and the control bounds ``u_lower``,
    ``u_upper`` (P, N, m), and implement the four methods below.  ``rows`` (R,) maps each row of a batch
    of trajectories to its problem (the line search evaluates several candidates per problem).
    """

    n_x: int
    n_u: int
    horizon: int
    batch: int
    u_lower: np.ndarray
    u_upper: np.ndarray

    @abc.abstractmethod
    def dynamics(self, x: np.ndarray, u: np.ndarray, k: int, rows: np.ndarray) -> np.ndarray:
        """x_{k+1} (R, n) from x_k (R, n) and u_k (R, m) for the problems ``rows``."""

    @abc.abstractmethod
    def linearize(self, X: np.ndarray, U: np.ndarray) -> Linearization:
        """f_x, f_u along X (P, N+1, n), U (P, N, m)."""

    @abc.abstractmethod
    def cost(self, X: np.ndarray, U: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Total cost (R,) of trajectories X (R, N+1, n), U (R, N, m) of the problems ``rows``."""

    @abc.abstractmethod
    def cost_derivatives(self, X: np.ndarray, U: np.ndarray) -> CostDerivatives:
        """Cost derivatives along X (P, N+1, n), U (P, N, m)."""


class TerminalConstrainedProblem(TrajectoryProblem):
    """A problem with terminal equality constraints h(x_N) = 0 (P, c) handled by an augmented Lagrangian.

    The subclass adds lambda' h + 0.5 penalty |h|^2 to its terminal cost, reading ``multipliers``
    (P, c) and ``penalty`` (P,), which :func:`solve_augmented_lagrangian` updates.
    """

    multipliers: np.ndarray
    penalty: np.ndarray

    @abc.abstractmethod
    def terminal_residual(self, X: np.ndarray) -> np.ndarray:
        """h(x_N) (P, c) of trajectories X (P, N+1, n)."""


@dataclass
class BoxQPResult:
    """Solution of a batch of box QPs: x (P, m), free (P, m) controls off their bounds, gain (P, m, r)
    = -H_ff^-1 rhs_f on the free rows (zero rows for clamped ones), iterations (P,), converged (P,)."""

    x: np.ndarray
    free: np.ndarray
    gain: Optional[np.ndarray]
    iterations: np.ndarray
    converged: np.ndarray


@dataclass
class ILQRResult:
    """Outcome of :func:`ilqr` for P problems.

    X (P, N+1, n), U (P, N, m) the final trajectories; cost (P,); iterations (P,) accepted or rejected
    iterations spent; converged (P,); reg (P,) final regularisation; k (P, N, m) and K (P, N, m, n) the
    feedforward and feedback terms (du = alpha k + K dx) of the last backward pass, which ran about the
    previous iterate (one step stale when that pass's step was accepted).
    """

    X: np.ndarray
    U: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    reg: np.ndarray
    k: np.ndarray
    K: np.ndarray


@dataclass
class ALResult:
    """Outcome of :func:`solve_augmented_lagrangian`: the last iLQR result, the terminal residual
    (P, c), its infinity norm (P,), the multiplier updates done (P,), the total iLQR iterations (P,)
    and converged (P,): residual within constraint_tol and the last iLQR call converged."""

    ilqr: ILQRResult
    residual: np.ndarray
    residual_norm: np.ndarray
    outer_iterations: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


# ---------------------------------------------------------------------------------------------------
# Box QP
# ---------------------------------------------------------------------------------------------------
_QP_STEPS = 0.5 ** np.arange(12)


def _free_set(x: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              fixed: Optional[np.ndarray]) -> np.ndarray:
    """Dimensions not held at a bound by a gradient pointing outwards, (P, m) bool."""
    free = ((x > lower) | (grad <= 0.0)) & ((x < upper) | (grad >= 0.0))
    return free if fixed is None else free & ~fixed


def box_qp(H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray,
           x0: Optional[np.ndarray] = None, rhs: Optional[np.ndarray] = None,
           max_iterations: int = 50, tol: float = 1e-9) -> BoxQPResult:
    """Solve min 0.5 x'Hx + g'x s.t. lower <= x <= upper for a batch by projected Newton.

    H (P, m, m) symmetric positive definite, g, lower, upper, x0 (P, m) (bounds may be +-inf; a
    dimension with lower >= upper is fixed at lower).  rhs (P, m, r), optional: also return
    gain = -H_ff^-1 rhs_f on the free set of the solution (the iLQR feedback gain).  Each iteration
    clamps the dimensions at a bound whose gradient points outwards and takes the Newton step on the
    free ones; a step that leaves the box is projected on it and backtracked (Armijo, all step sizes
    at once).  Stops when |grad_free| <= tol (1 + |g|), or when a Newton step kept the free set (its
    solve then gives the exact minimiser and gain).
    """
    P, m = g.shape
    eye = np.eye(m)
    fixed = upper <= lower
    fixed = fixed if fixed.any() else None
    x = np.zeros_like(g) if x0 is None else np.minimum(np.maximum(x0, lower), upper)
    if fixed is not None:
        x = np.where(fixed, lower, x)
    scale2 = (tol * (1.0 + np.sqrt(np.einsum("pi,pi->p", g, g)))) ** 2
    grad = g + (H @ x[..., None])[..., 0]
    free = _free_set(x, grad, lower, upper, fixed)
    free_out = free
    converged = np.zeros(P, dtype=bool)
    iterations = np.zeros(P, dtype=int)
    gain = None
    for it in range(max_iterations):
        gfree = np.where(free, grad, 0.0)
        # H_f = H on free x free, identity elsewhere: its solve gives H_ff^-1 b_f on the free rows.
        Hf = np.where(free[:, :, None] & free[:, None, :], H, eye)
        b = gfree[..., None] if rhs is None else np.concatenate([gfree[..., None], rhs], axis=2)
        try:
            sol = np.linalg.solve(Hf, b)
        except np.linalg.LinAlgError:
            # Positive definite but numerically singular (a stiff terminal penalty): a relative
            # jitter of 1e-13 of the largest diagonal keeps the solve defined.
            jitter = 1e-13 * np.max(np.abs(np.diagonal(Hf, axis1=1, axis2=2)), axis=1)
            sol = np.linalg.solve(Hf + jitter[:, None, None] * eye, b)
        if rhs is not None:
            new_gain = -np.where(free[..., None], sol[..., 1:], 0.0)
            gain = new_gain if gain is None else np.where(converged[:, None, None], gain, new_gain)
        if it > 0:
            free_out = np.where(converged[:, None], free_out, free)
        converged |= np.einsum("pi,pi->p", gfree, gfree) <= scale2
        if converged.all():
            break
        active = ~converged
        iterations += active
        direction = -sol[..., 0]
        xt = x + direction
        xn = np.minimum(np.maximum(xt, lower), upper)
        if fixed is not None:
            xn = np.where(fixed, lower, xn)
        # An unprojected Newton step on a convex quadratic always decreases it; a projected one
        # is backtracked along the projected path.
        clipped = active & np.any(xn != xt, axis=1)
        if clipped.any():
            idx = np.flatnonzero(clipped)
            cand = np.clip(x[idx, None, :] + _QP_STEPS[None, :, None] * direction[idx, None, :],
                           lower[idx, None, :], upper[idx, None, :])
            if fixed is not None:
                cand = np.where(fixed[idx, None, :], lower[idx, None, :], cand)
            dc = cand - x[idx, None, :]
            predc = np.einsum("psi,pi->ps", dc, grad[idx])
            changec = predc + 0.5 * np.einsum("psi,pij,psj->ps", dc, H[idx], dc)
            okc = (changec <= 0.1 * predc) & (predc < 0.0)
            found = okc.any(axis=1)
            first = np.argmax(okc, axis=1)
            xn[idx] = np.where(found[:, None], cand[np.arange(idx.size), first], x[idx])
            # No decrease along the projected path: optimal to machine precision.
            converged[idx[~found]] = True
        x = np.where(active[:, None], xn, x)
        grad = g + (H @ x[..., None])[..., 0]
        new_free = _free_set(x, grad, lower, upper, fixed)
        # Same free set as the solve just done, which was then exact: its x and gain are the answer.
        converged |= active & ~clipped & np.all(new_free == free, axis=1)
        free = new_free
        if converged.all():
            break
    return BoxQPResult(x=x, free=free_out, gain=gain, iterations=iterations, converged=converged)


# ---------------------------------------------------------------------------------------------------
# iLQR
# ---------------------------------------------------------------------------------------------------
@dataclass
class _BackwardPass:
    k: np.ndarray
    K: np.ndarray
    dV1: np.ndarray
    dV2: np.ndarray


def _backward_pass(lin: Linearization, cd: CostDerivatives, reg: np.ndarray, du_lower: np.ndarray,
                   du_upper: np.ndarray, k_warm: np.ndarray, settings: ILQRSettings) -> _BackwardPass:
    """Riccati-like sweep with a box QP per step; returns k (P, N, m), K (P, N, m, n), dV1, dV2 (P,).

    With F_t = [f_x | f_u] (n, n+m), one product per step gives every Q term:
    [Q | q] = [l'' | l'] + F_t' [V_xx F_t | V_x], where Q = [[Q_xx, Q_xu], [Q_ux, Q_uu]] and
    q = [Q_x; Q_u]; the regularised Q_uu, Q_ux add mu F_t' F_t (computed for all steps at once).
    """
    fx, fu = lin.fx, lin.fu
    P, N, n, m = fu.shape[0], fu.shape[1], fu.shape[2], fu.shape[3]
    d = n + m
    F = np.concatenate([fx, fu], axis=3)                              # (P, N, n, d)
    FT = np.ascontiguousarray(F.swapaxes(-1, -2))                     # (P, N, d, n)
    laug = np.empty((P, N, d, d + 1))
    laug[:, :, :n, :n] = cd.lxx[:, :N]
    laug[:, :, n:, :n] = cd.lux
    laug[:, :, :n, n:d] = cd.lux.swapaxes(-1, -2)
    laug[:, :, n:, n:d] = cd.luu
    laug[:, :, :n, d] = cd.lx[:, :N]
    laug[:, :, n:, d] = cd.lu
    regu = reg[:, None, None, None] * (FT[:, :, n:] @ F)    # (P, N, m, d) = mu [f_u'f_x | f_u'f_u]
    Vx = cd.lx[:, N].copy()
    Vxx = cd.lxx[:, N].copy()
    k_out = np.zeros((P, N, m))
    K_out = np.zeros((P, N, m, n))
    qu_out = np.zeros((P, N, m))
    quuk_out = np.zeros((P, N, m))
    cols = np.r_[0:n, d]
    qp_iter, qp_tol = settings.qp_max_iterations, settings.qp_tol
    for t in range(N - 1, -1, -1):
        Q = laug[:, t] + FT[:, t] @ np.concatenate([Vxx @ F[:, t], Vx[..., None]], axis=2)
        Qu = Q[:, n:, d]
        Qr = Q[:, n:, :d] + regu[:, t]
        qp = box_qp(Qr[:, :, n:], Qu, du_lower[:, t], du_upper[:, t], x0=k_warm[:, t],
                    rhs=Qr[:, :, :n], max_iterations=qp_iter, tol=qp_tol)
        Kk = np.concatenate([qp.gain, qp.x[..., None]], axis=2)        # (P, m, n+1) = [K | k]
        QuuKk = Q[:, n:, n:d] @ Kk
        # [V_xx | V_x] = [Q_xx | Q_x] + K' (Q_uu [K | k] + [Q_ux | Q_u]) + Q_ux' [K | k]
        S = Q[:, :n, cols] + Kk[:, :, :n].swapaxes(-1, -2) @ (QuuKk + Q[:, n:, cols]) \
            + Q[:, n:, :n].swapaxes(-1, -2) @ Kk
        Vxx = 0.5 * (S[:, :, :n] + S[:, :, :n].swapaxes(-1, -2))
        Vx = S[:, :, n]
        k_out[:, t] = qp.x
        K_out[:, t] = qp.gain
        qu_out[:, t] = Qu
        quuk_out[:, t] = QuuKk[:, :, n]
    dV1 = np.sum(k_out * qu_out, axis=(1, 2))
    dV2 = 0.5 * np.sum(k_out * quuk_out, axis=(1, 2))
    return _BackwardPass(k=k_out, K=K_out, dV1=dV1, dV2=dV2)


def simulate(problem: TrajectoryProblem, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """States X (P, N+1, n) of the problems from x0 (P, n) under controls U (P, N, m), clipped to the
    problem's bounds."""
    P, N = U.shape[0], U.shape[1]
    rows = np.arange(P)
    U = np.clip(U, problem.u_lower, problem.u_upper)
    X = np.empty((P, N + 1, x0.shape[1]))
    X[:, 0] = x0
    x = x0
    for t in range(N):
        x = problem.dynamics(x, U[:, t], t, rows)
        X[:, t + 1] = x
    return X


@dataclass
class _Rollouts:
    """Candidate trajectories X (R, A, N+1, n), U (R, A, N, m) and their costs (R, A)."""

    X: np.ndarray
    U: np.ndarray
    cost: np.ndarray


def _forward_pass(problem: TrajectoryProblem, X: np.ndarray, U: np.ndarray, k: np.ndarray,
                  K: np.ndarray, alphas: np.ndarray, rows: np.ndarray) -> _Rollouts:
    """Roll out u = U + alpha k + K (x - X) for every alpha at once, for the problems ``rows``
    (R = len(rows), A = len(alphas))."""
    R, A = rows.size, alphas.size
    N = U.shape[1]
    r = np.repeat(rows, A)
    al = np.tile(alphas, R)
    Xr, Ur, Kr = X[r], U[r], K[r]
    kr = k[r] * al[:, None, None]
    lo, hi = problem.u_lower[r], problem.u_upper[r]
    Xn = np.empty_like(Xr)
    Un = np.empty_like(Ur)
    x = Xr[:, 0].copy()
    Xn[:, 0] = x
    for t in range(N):
        u = Ur[:, t] + kr[:, t] + (Kr[:, t] @ (x - Xr[:, t])[..., None])[..., 0]
        u = np.minimum(np.maximum(u, lo[:, t]), hi[:, t])
        x = problem.dynamics(x, u, t, r)
        Xn[:, t + 1] = x
        Un[:, t] = u
    cost = problem.cost(Xn, Un, r)
    n, m = X.shape[2], U.shape[2]
    return _Rollouts(X=Xn.reshape(R, A, N + 1, n), U=Un.reshape(R, A, N, m), cost=cost.reshape(R, A))


@dataclass
class _LineSearch:
    found: np.ndarray
    X: np.ndarray
    U: np.ndarray
    cost: np.ndarray


def _line_search(problem: TrajectoryProblem, X: np.ndarray, U: np.ndarray, J: np.ndarray,
                 bp: _BackwardPass, alphas: np.ndarray, rows: np.ndarray, armijo: float) -> _LineSearch:
    """Largest accepted step size per problem of ``rows``: the first alpha is tried alone (it is
    accepted most of the time), the others together for the problems where it failed."""
    R = rows.size
    found = np.zeros(R, dtype=bool)
    Xo = np.empty((R,) + X.shape[1:])
    Uo = np.empty((R,) + U.shape[1:])
    Jo = np.full(R, np.inf)
    pending = np.arange(R)
    for group in (alphas[:1], alphas[1:]):
        if pending.size == 0 or group.size == 0:
            break
        sub = rows[pending]
        cand = _forward_pass(problem, X, U, bp.k, bp.K, group, sub)
        Xc, Uc, Jc = cand.X, cand.U, cand.cost
        expected = -(group[None, :] * bp.dV1[sub, None] + group[None, :] ** 2 * bp.dV2[sub, None])
        actual = J[sub, None] - Jc
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(expected > 0.0, actual / expected, np.where(actual > 0.0, 1.0, -1.0))
        ok = (actual > 0.0) & (z > armijo) & np.isfinite(Jc)
        hit = ok.any(axis=1)
        first = np.argmax(ok, axis=1)
        idx = np.flatnonzero(hit)
        dest = pending[idx]
        found[dest] = True
        Xo[dest] = Xc[idx, first[idx]]
        Uo[dest] = Uc[idx, first[idx]]
        Jo[dest] = Jc[idx, first[idx]]
        pending = pending[~hit]
    return _LineSearch(found=found, X=Xo, U=Uo, cost=Jo)


def ilqr(problem: TrajectoryProblem, x0: np.ndarray, U0: np.ndarray,
         settings: Optional[ILQRSettings] = None, reg: Optional[np.ndarray] = None,
         active: Optional[np.ndarray] = None, k_warm: Optional[np.ndarray] = None) -> ILQRResult:
    """Minimise the cost of every problem of the batch by control-limited iLQR.

    x0 (P, n) initial states; U0 (P, N, m) initial controls (clipped to the bounds); reg (P,) initial
    regularisation (default settings.reg_init); active (P,) bool, problems to optimise (the others are
    returned as simulated from U0); k_warm (P, N, m) warm start of the box QPs.  Returns an ILQRResult.
    """
    settings = settings or ILQRSettings()
    P, N, m = U0.shape
    U = np.clip(np.asarray(U0, dtype=float), problem.u_lower, problem.u_upper)
    X = simulate(problem, np.asarray(x0, dtype=float), U)
    rows_all = np.arange(P)
    J = problem.cost(X, U, rows_all)
    reg = np.full(P, settings.reg_init) if reg is None else np.array(reg, dtype=float)
    delta = np.ones(P)
    todo = np.ones(P, dtype=bool) if active is None else np.array(active, dtype=bool)
    converged = ~todo
    iterations = np.zeros(P, dtype=int)
    k_ff = np.zeros((P, N, m)) if k_warm is None else np.array(k_warm, dtype=float)
    K_fb = np.zeros((P, N, m, X.shape[2]))
    alphas = np.asarray(settings.line_search, dtype=float)
    d0 = settings.reg_factor
    lin = cd = None
    for _ in range(settings.max_iterations):
        run = todo & ~converged
        if not run.any():
            break
        iterations += run
        if lin is None:
            # Derivatives change only where a step was accepted; after rejections only mu changed.
            lin = problem.linearize(X, U)
            cd = problem.cost_derivatives(X, U)
        bp = _backward_pass(lin, cd, reg, problem.u_lower - U, problem.u_upper - U, k_ff, settings)
        k_ff = np.where(run[:, None, None], bp.k, k_ff)
        K_fb = np.where(run[:, None, None, None], bp.K, K_fb)
        # Tassa's gradient criterion: the feedforward step is negligible.
        gnorm = np.mean(np.max(np.abs(bp.k) / (np.abs(U) + 1.0), axis=2), axis=1)
        small = run & (gnorm < settings.tol_grad) & (reg < 1e-5)
        converged |= small
        run &= ~small
        if not run.any():
            break
        rows = np.flatnonzero(run)
        step = _line_search(problem, X, U, J, bp, alphas, rows, settings.armijo)
        for i, p in enumerate(rows):
            if step.found[i]:
                dJ = J[p] - step.cost[i]
                X[p], U[p], J[p] = step.X[i], step.U[i], step.cost[i]
                delta[p] = min(1.0 / d0, delta[p] / d0)
                reg[p] = reg[p] * delta[p] if reg[p] * delta[p] > settings.reg_min else 0.0
                if dJ < settings.tol_rel * abs(J[p]) + settings.tol_abs:
                    converged[p] = True
            else:
                delta[p] = max(d0, delta[p] * d0)
                reg[p] = max(settings.reg_min, reg[p] * delta[p])
                if reg[p] > settings.reg_max:
                    # No descent even with a huge regularisation: a (local) optimum to precision.
                    converged[p] = True
        if step.found.any():
            lin = cd = None
    return ILQRResult(X=X, U=U, cost=J, iterations=iterations, converged=converged, reg=reg,
                      k=k_ff, K=K_fb)


def solve_augmented_lagrangian(problem: TerminalConstrainedProblem, x0: np.ndarray, U0: np.ndarray,
                               settings: Optional[ILQRSettings] = None,
                               max_iterations: Optional[int] = None,
                               max_outer: Optional[int] = None) -> ALResult:
    """Minimise cost subject to h(x_N) = 0 by iLQR on the augmented Lagrangian.

    After each iLQR solve (at most max_iterations iterations, default settings.max_iterations) the
    multipliers are updated, lambda += penalty h, and the penalty grows by al_penalty_growth where
    |h|_inf did not shrink by al_shrink.  A problem is done when |h|_inf <= constraint_tol and its
    last iLQR call converged; it stops unconverged once it has spent max_total_iterations.
    problem.multipliers and problem.penalty are read as the warm start and left at their final
    values.  Returns an ALResult.
    """
    settings = settings or ILQRSettings()
    max_outer = settings.al_max_outer if max_outer is None else max_outer
    inner = (settings if max_iterations is None
             else dataclasses.replace(settings, max_iterations=max_iterations))
    P = U0.shape[0]
    U = np.asarray(U0, dtype=float)
    done = np.zeros(P, dtype=bool)
    outer = np.zeros(P, dtype=int)
    total = np.zeros(P, dtype=int)
    prev_norm = np.full(P, np.inf)
    reg = None
    k_warm = None
    res = None
    h = None
    hnorm = None
    stopped = np.zeros(P, dtype=bool)
    for _ in range(max_outer):
        res = ilqr(problem, x0, U, inner, reg=reg, active=~(done | stopped), k_warm=k_warm)
        total += res.iterations
        # Keep a small regularisation for the next stage, never one that made a stage give up.
        U, reg, k_warm = res.U, np.minimum(res.reg, settings.reg_init), res.k
        h = problem.terminal_residual(res.X)
        hnorm = np.max(np.abs(h), axis=1)
        done |= (hnorm <= settings.constraint_tol) & res.converged & ~stopped
        stopped |= ~done & (total >= settings.max_total_iterations)
        if (done | stopped).all():
            break
        upd = ~(done | stopped)
        outer += upd
        problem.multipliers = np.where(upd[:, None], problem.multipliers + problem.penalty[:, None] * h,
                                       problem.multipliers)
        grow = upd & (hnorm > settings.al_shrink * prev_norm)
        problem.penalty = np.where(grow, np.minimum(problem.penalty * settings.al_penalty_growth,
                                                    settings.al_penalty_max), problem.penalty)
        prev_norm = np.where(upd, hnorm, prev_norm)
    if not done.all():
        # The multipliers changed after the last solve: re-evaluate the cost of the final controls.
        res.cost = problem.cost(res.X, res.U, np.arange(P))
    return ALResult(ilqr=res, residual=h, residual_norm=hnorm, outer_iterations=outer,
                    iterations=total, converged=done)

