"""The fixed-duration inner problem of NOPS, solved for a batch of (start, target, duration) at once.

Notation: x (n,) planner state (arm_model), u_k (6,) commands in [0, 1], N the number of control steps
(duration T = N dt_c, dt_c = params.dt_control), gamma = params.gamma, q* = inverse_kinematics(target).
The problem is
    minimise   sum_{k<N} gamma^k |u_k|^2 dt_c / E_s  +  w_b sum_{k=1..N} |dist(q_k, [q_lo, q_hi])|^2
    subject to x_{k+1} = f(x_k, u_k),  0 <= u_k <= 1,  h(x_N) = S ((q_N, qd_N) - (q*, 0)) = 0
where E_s is an estimate of the minimal effort (so the effort term is of order 1), [q_lo, q_hi] the joint
ranges shrunk by settings.joint_margin (widened to contain the start and q*), and S = diag(1/s_q, 1/s_q,
1/s_qd, 1/s_qd) (settings.terminal_q_scale, terminal_qd_scale) expresses the terminal residual in units
of order one; a plan is accepted when |h|_inf <= settings.terminal_tol.  The terminal constraint is
handled by an augmented Lagrangian (ilqr), the joint ranges by the quadratic penalty.
Two task costs of a plan (u_0..u_{N-1}, x_0..x_N) can drive the duration search:
    J_plan(N)    = alpha E(N) - beta gamma^(N-1) 1[x_N in G],   E(N) = sum_{k<N} gamma^k |u_k|^2 dt_c,
                   the design's beta e^(-T/tau) - alpha E*(T) with the reward paid at step N;
    J_episode(N) = alpha sum_{k<K} gamma^k |u_k|^2 dt_c - beta gamma^(K-1),  K = the first k with x_k
                   in G: the task cost of the plan run as an episode (which ends on entry into G, often
                   a few steps before N); alpha E(N) when no planned state is in G.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from arm_sim.params import ArmParams
from arm_sim.plant import hand_position, hand_velocity, inverse_kinematics, mass_matrix
from arm_sim.task import in_goal

from . import _kernels, arm_model
from .ilqr import (CostDerivatives, Linearization, TerminalConstrainedProblem,
                   solve_augmented_lagrangian)
from .settings import NOPSSettings

#: Effort estimates below this (physical units, s) are raised to it before scaling.
EFFORT_SCALE_FLOOR = 1e-7


@dataclass
class WarmStart:
    """An initial guess for one inner problem: commands (K, 6) (resampled in time when K differs
    from the problem's N), terminal multipliers (4,) and penalty weight (None: the defaults)."""

    commands: np.ndarray
    multipliers: Optional[np.ndarray] = None
    penalty: Optional[float] = None


@dataclass
class InnerResult:
    """One fixed-duration plan.

    n_steps N; commands (N, 6); states (N+1, n); gains (N, 6, n) the iLQR feedback du = K dx;
    effort the discounted effort E(N) (s); plan_objective J_plan(N), episode_objective J_episode(N)
    and reach_step K (None if no planned state is in G) (module docstring); objective the one of the
    two that settings.duration_objective selects; cost the optimiser's scaled objective; iterations
    (iLQR, all stages); converged; reached (x_N in G);
    terminal_distance (m) and terminal_speed (m/s) of the hand at x_N; residual_norm |h|_inf;
    multipliers (4,), penalty and effort_scale E_s, for warm starts.
    """

    n_steps: int
    commands: np.ndarray
    states: np.ndarray
    gains: np.ndarray
    effort: float
    objective: float
    plan_objective: float
    episode_objective: float
    reach_step: Optional[int]
    cost: float
    iterations: int
    converged: bool
    reached: bool
    terminal_distance: float
    terminal_speed: float
    residual_norm: float
    multipliers: np.ndarray
    penalty: float
    effort_scale: float

    def warm_start(self, shift: int = 0, gamma: float = 1.0) -> WarmStart:
        """A WarmStart from this plan advanced by ``shift`` steps (the Lagrangian of the shifted problem
        is divided by gamma^shift, so the multipliers and penalty are too)."""
        commands = self.commands[shift:]
        if commands.shape[0] == 0:
            commands = self.commands[-1:]
        scale = gamma ** (-shift)
        return WarmStart(commands=commands.copy(), multipliers=self.multipliers * scale,
                         penalty=self.penalty * scale)


def resample_commands(commands: np.ndarray, n_steps: int) -> np.ndarray:
    """Commands (K, 6) stretched in time to (n_steps, 6), an initial guess for another duration.

    Linear interpolation over normalised time, and amplitudes times (K / n_steps)^2: a double
    integrator covers the same distance in s times the time with accelerations divided by s^2, and
    under the linear muscle law the accelerations are proportional to the commands.  Clipped to [0, 1].
    """
    commands = np.asarray(commands, dtype=float)
    K = commands.shape[0]
    if K == n_steps:
        return commands.copy()
    if K == 1:
        out = np.repeat(commands, n_steps, axis=0)
    else:
        src = (np.arange(K) + 0.5) / K
        dst = (np.arange(n_steps) + 0.5) / n_steps
        out = np.stack([np.interp(dst, src, commands[:, i]) for i in range(commands.shape[1])], axis=1)
    return np.clip(out * (K / n_steps) ** 2, 0.0, 1.0)


def estimate_effort(params: ArmParams, x0: np.ndarray, q_target: np.ndarray,
                    n_steps: np.ndarray) -> np.ndarray:
    """Order-of-magnitude minimal effort (P,) in s: per joint, a double integrator with the joint's
    inertia M_jj(q0) and muscle gain |G_:j| moving Delta = q*_j - q0_j from velocity v to rest in T:
    min int a^2 = (12 Delta^2 - 12 Delta v T + 4 v^2 T^2) / T^3 (a known answer), times
    (M_jj / |G_:j|)^2."""
    x0 = np.atleast_2d(x0)
    T = np.asarray(n_steps, dtype=float) * params.dt_control
    delta = q_target - x0[:, 0:2]
    v = x0[:, 2:4]
    inertia = np.diagonal(mass_matrix(params, x0[:, 0:2]), axis1=1, axis2=2)
    gain = np.linalg.norm(params.torque_map, axis=0)
    Tc = T[:, None]
    acc = (12.0 * delta ** 2 - 12.0 * delta * v * Tc + 4.0 * v ** 2 * Tc ** 2) / Tc ** 3
    return np.maximum(np.sum(acc * (inertia / gain) ** 2, axis=1), EFFORT_SCALE_FLOOR)


@dataclass
class JointRange:
    """Joint range plans keep to: lower (P, 2) and upper (P, 2) in rad."""

    lower: np.ndarray
    upper: np.ndarray


def allowed_range(params: ArmParams, settings: NOPSSettings, q0: np.ndarray,
                  q_target: np.ndarray) -> JointRange:
    """The stops shrunk by settings.joint_margin, widened to contain the start q0 (P, 2) and the
    target angles q_target (P, 2)."""
    lo = params.q_min_array + settings.joint_margin
    hi = params.q_max_array - settings.joint_margin
    return JointRange(lower=np.minimum(np.minimum(lo, q0), q_target),
                      upper=np.maximum(np.maximum(hi, q0), q_target))


class ReachProblem(TerminalConstrainedProblem):
    """P inner problems (module docstring), padded to the longest duration."""

    def __init__(self, params: ArmParams, x0: np.ndarray, q_target: np.ndarray, n_steps: np.ndarray,
                 effort_scale: np.ndarray, settings: NOPSSettings):
        self.params = params
        self.settings = settings
        self.n_steps = np.asarray(n_steps, dtype=int)
        P = self.n_steps.size
        N = int(self.n_steps.max())
        self.n_x, self.n_u, self.horizon, self.batch = arm_model.state_size(params), 6, N, P
        k = np.arange(N)
        self.live = k[None, :] < self.n_steps[:, None]
        self.u_lower = np.zeros((P, N, 6))
        self.u_upper = np.repeat(self.live[:, :, None].astype(float), 6, axis=2)
        disc = params.gamma ** k * params.dt_control
        # Padded steps get a unit weight: their controls are fixed at zero, the weight keeps Q_uu > 0.
        self.wu = np.where(self.live, disc[None, :] / np.asarray(effort_scale)[:, None], 1.0)
        kk = np.arange(N + 1)
        self.state_mask = ((kk[None, :] >= 1) & (kk[None, :] <= self.n_steps[:, None])).astype(float)
        joint_range = allowed_range(params, settings, x0[:, 0:2], q_target)
        self.q_lo, self.q_hi = joint_range.lower, joint_range.upper
        self.x_target = np.concatenate([q_target, np.zeros((P, 2))], axis=1)
        self.h_scale = np.array([1.0 / settings.terminal_q_scale] * 2
                                + [1.0 / settings.terminal_qd_scale] * 2)
        self.multipliers = np.zeros((P, 4))
        self.penalty = np.full(P, settings.al_penalty_init)
        mode = settings.derivatives
        if mode == "analytic" and params.muscle_law != "linear":
            raise ValueError("analytic derivatives need the linear muscle law")
        self.analytic = mode == "analytic" or (mode == "auto" and params.muscle_law == "linear")

    def dynamics(self, x: np.ndarray, u: np.ndarray, k: int, rows: np.ndarray) -> np.ndarray:
        xn = arm_model.step(self.params, x, u)
        dead = k >= self.n_steps[rows]
        if dead.any():
            xn[dead] = x[dead]
        return xn

    def linearize(self, X: np.ndarray, U: np.ndarray) -> Linearization:
        P, N, m = U.shape
        n = X.shape[2]
        xs, us = X[:, :N].reshape(-1, n), U.reshape(-1, m)
        if self.analytic:
            lin = arm_model.linearize_analytic(self.params, xs, us)
        else:
            lin = arm_model.linearize_fd(self.params, xs, us, self.settings.fd_eps)
        fx, fu = lin.fx.reshape(P, N, n, n), lin.fu.reshape(P, N, n, m)
        dead = ~self.live
        if dead.any():
            fx[dead] = np.eye(n)
            fu[dead] = 0.0
        return Linearization(fx=fx, fu=fu)

    def _violation(self, X: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Signed distance (R, N+1, 2) of q_k outside [q_lo, q_hi] (negative below, zero inside)."""
        q = X[..., 0:2]
        lo, hi = self.q_lo[rows][:, None, :], self.q_hi[rows][:, None, :]
        return np.minimum(q - lo, 0.0) + np.maximum(q - hi, 0.0)

    def _residual(self, X: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return self.h_scale * (X[:, -1, 0:4] - self.x_target[rows])

    def cost(self, X: np.ndarray, U: np.ndarray, rows: np.ndarray) -> np.ndarray:
        effort = np.sum(self.wu[rows] * np.sum(U * U, axis=2), axis=1)
        viol = self._violation(X, rows)
        barrier = self.settings.barrier_weight * np.sum(
            self.state_mask[rows] * np.sum(viol ** 2, axis=2), axis=1)
        h = self._residual(X, rows)
        terminal = np.sum(self.multipliers[rows] * h, axis=1) + 0.5 * self.penalty[rows] * np.sum(h * h,
                                                                                                 axis=1)
        return effort + barrier + terminal

    def cost_derivatives(self, X: np.ndarray, U: np.ndarray) -> CostDerivatives:
        P, N, m = U.shape
        n = X.shape[2]
        rows = np.arange(P)
        lu = 2.0 * self.wu[:, :, None] * U
        luu = 2.0 * self.wu[:, :, None, None] * np.eye(m)
        lux = np.zeros((P, N, m, n))
        lx = np.zeros((P, N + 1, n))
        lxx = np.zeros((P, N + 1, n, n))
        wb = 2.0 * self.settings.barrier_weight * self.state_mask[:, :, None]
        viol = self._violation(X, rows)
        lx[..., 0:2] = wb * viol
        curv = wb * (viol != 0.0)
        lxx[..., 0, 0] = curv[..., 0]
        lxx[..., 1, 1] = curv[..., 1]
        h = self._residual(X, rows)
        lx[:, N, 0:4] += self.h_scale * (self.multipliers + self.penalty[:, None] * h)
        for i in range(4):
            lxx[:, N, i, i] += self.penalty * self.h_scale[i] ** 2
        return CostDerivatives(lx=lx, lxx=lxx, lu=lu, luu=luu, lux=lux)

    def terminal_residual(self, X: np.ndarray) -> np.ndarray:
        return self._residual(X, np.arange(X.shape[0]))


def solve_fixed_duration(params: ArmParams, x0: np.ndarray, targets: np.ndarray,
                         n_steps: Sequence[int], settings: Optional[NOPSSettings] = None,
                         warm: Optional[Sequence[Optional[WarmStart]]] = None,
                         effort_scale: Optional[np.ndarray] = None,
                         warm_iterations: bool = False) -> list[InnerResult]:
    """Solve P inner problems at once.

    x0 (P, n) or (n,) start states (planner state, arm_model); targets (P, 2) or (2,) hand targets in m;
    n_steps (P,) control steps N of each problem (>= 1); warm: per problem a WarmStart or None (cold:
    settings.initial_command everywhere); effort_scale (P,) E_s (default :func:`estimate_effort`);
    warm_iterations: use settings.replan_iterations per stage instead of max_iterations.
    Returns one InnerResult per problem.
    """
    settings = settings or NOPSSettings()
    n_steps = np.atleast_1d(np.asarray(n_steps, dtype=int))
    if np.any(n_steps < 1):
        raise ValueError("every problem needs at least one control step")
    P = n_steps.size
    x0 = np.asarray(x0, dtype=float)
    x0 = np.repeat(x0[None, :], P, axis=0) if x0.ndim == 1 else x0
    targets = np.asarray(targets, dtype=float)
    targets = np.repeat(targets[None, :], P, axis=0) if targets.ndim == 1 else targets
    if x0.shape != (P, arm_model.state_size(params)) or targets.shape != (P, 2):
        raise ValueError(f"x0 {x0.shape} and targets {targets.shape} do not match {P} problems")
    q_target = inverse_kinematics(params, targets)
    if effort_scale is None:
        effort_scale = estimate_effort(params, x0, q_target, n_steps)
    effort_scale = np.broadcast_to(np.asarray(effort_scale, dtype=float), (P,)).copy()
    warm = warm if warm is not None else [None] * P
    if uses_compiled(params, settings):
        return _solve_compiled(params, settings, x0, targets, q_target, n_steps, effort_scale, warm,
                               warm_iterations)
    problem = ReachProblem(params, x0, q_target, n_steps, effort_scale, settings)
    N = problem.horizon
    U0 = np.where(problem.live[:, :, None], settings.initial_command, 0.0) * np.ones((P, N, 6))
    for p, w in enumerate(warm):
        if w is None:
            continue
        U0[p, :n_steps[p]] = resample_commands(w.commands, int(n_steps[p]))
        if w.multipliers is not None:
            problem.multipliers[p] = w.multipliers
        if w.penalty is not None:
            problem.penalty[p] = w.penalty
    al = solve_augmented_lagrangian(problem, x0, U0, settings.ilqr_settings(warm=warm_iterations))
    res = al.ilqr
    out = []
    gamma, dt_c = params.gamma, params.dt_control
    # gamma^k |u_k|^2 dt_c (P, N), zero on padded steps.
    step_effort = gamma ** np.arange(N)[None, :] * np.sum(res.U * res.U, axis=2) * dt_c
    for p in range(P):
        n = int(n_steps[p])
        U = res.U[p, :n].copy()
        X = res.X[p, :n + 1].copy()
        effort = float(np.sum(step_effort[p, :n]))
        final = arm_model.unpack_state(params, X[-1:])
        reached = bool(in_goal(params, final, targets[p:p + 1])[0])
        dist = float(np.linalg.norm(hand_position(params, final.q)[0] - targets[p]))
        speed = float(np.linalg.norm(hand_velocity(params, final.q, final.qd)[0]))
        plan_objective = params.alpha * effort - (params.beta * gamma ** (n - 1) if reached else 0.0)
        inside = in_goal(params, arm_model.unpack_state(params, X[1:]),
                         np.repeat(targets[p:p + 1], n, axis=0))
        if inside.any():
            K = int(np.argmax(inside)) + 1
            episode_objective = (params.alpha * np.sum(step_effort[p, :K])
                                 - params.beta * gamma ** (K - 1))
        else:
            K, episode_objective = None, params.alpha * effort
        objective = episode_objective if settings.duration_objective == "episode" else plan_objective
        out.append(InnerResult(
            n_steps=n, commands=U, states=X, gains=res.K[p, :n].copy(), effort=effort,
            objective=float(objective), plan_objective=float(plan_objective),
            episode_objective=float(episode_objective), reach_step=K,
            cost=float(res.cost[p]), iterations=int(al.iterations[p]),
            converged=bool(al.converged[p]), reached=reached, terminal_distance=dist,
            terminal_speed=speed, residual_norm=float(al.residual_norm[p]),
            multipliers=problem.multipliers[p].copy(), penalty=float(problem.penalty[p]),
            effort_scale=float(effort_scale[p])))
    return out


# ---------------------------------------------------------------------------------------------------
# Compiled backend
# ---------------------------------------------------------------------------------------------------
def uses_compiled(params: ArmParams, settings: NOPSSettings) -> bool:
    """True when settings select the compiled inner solver and it applies: the linear muscle law
    with analytic derivatives (the hill law and finite differences stay on the numpy path)."""
    return (settings.backend == "compiled" and params.muscle_law == "linear"
            and settings.derivatives in ("auto", "analytic"))


@functools.lru_cache(maxsize=16)
def plant_constants(params: ArmParams) -> tuple[np.ndarray, np.ndarray]:
    """(pp, G): the plant constants at _kernels.P_* and the torque map (6, 2) of params."""
    k1, k2, k3 = params.inertia_constants
    (b11, b12), (b21, b22) = params.damping
    (lo1, lo2), (hi1, hi2) = params.q_min, params.q_max
    pp = np.array([k1, k2, k3, b11, b12, b21, b22, params.dt, lo1, lo2, hi1, hi2, params.l1,
                   params.l2, params.goal_radius, params.goal_speed, params.gamma, params.dt_control,
                   params.alpha, params.beta], dtype=float)
    assert pp.size == _kernels.N_PP
    return pp, np.ascontiguousarray(params.torque_map, dtype=float)


@functools.lru_cache(maxsize=16)
def solver_constants(settings: NOPSSettings, substeps: int, warm: bool
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(fs, si, alphas, hs): float and integer solver settings at _kernels.F_* / S_*, the line-search
    step sizes and the terminal residual scale diag(S) (4,)."""
    il = settings.ilqr_settings(warm=warm)
    fs = np.array([il.tol_rel, il.tol_abs, il.tol_grad, il.reg_init, il.reg_min, il.reg_max,
                   il.reg_factor, il.armijo, il.qp_tol, il.al_penalty_growth, il.al_penalty_max,
                   il.al_shrink, il.constraint_tol, settings.barrier_weight,
                   1.0 / settings.terminal_q_scale, 1.0 / settings.terminal_q_scale,
                   1.0 / settings.terminal_qd_scale, 1.0 / settings.terminal_qd_scale], dtype=float)
    si = np.array([il.max_iterations, il.qp_max_iterations, il.al_max_outer, il.max_total_iterations,
                   substeps], dtype=np.int64)
    assert fs.size == _kernels.N_FS and si.size == _kernels.N_SI
    hs = np.array([1.0 / settings.terminal_q_scale] * 2 + [1.0 / settings.terminal_qd_scale] * 2)
    return fs, si, np.asarray(il.line_search, dtype=float), hs


def _solve_compiled(params: ArmParams, settings: NOPSSettings, x0: np.ndarray, targets: np.ndarray,
                    q_target: np.ndarray, n_steps: np.ndarray, effort_scale: np.ndarray,
                    warm: Sequence[Optional[WarmStart]], warm_iterations: bool) -> list[InnerResult]:
    """solve_fixed_duration by the compiled kernels (one call for the batch, the problems solved one
    after the other).  The reference solves a batch padded to its longest problem, and its gradient
    criterion averages over that horizon: the kernels get it as n_pad, so both take the same
    decisions."""
    pp, G = plant_constants(params)
    fs, si, alphas, hs = solver_constants(settings, params.substeps, bool(warm_iterations))
    joint_range = allowed_range(params, settings, x0[:, 0:2], q_target)
    P = n_steps.size
    n_pad = int(n_steps.max())
    disc = params.gamma ** np.arange(n_pad) * params.dt_control
    U = np.zeros((P, n_pad, 6))
    mult = np.zeros((P, 4))
    pen = np.full((P, 1), settings.al_penalty_init)
    for p, w in enumerate(warm):
        n = int(n_steps[p])
        if w is None:
            U[p, :n] = settings.initial_command
            continue
        U[p, :n] = resample_commands(w.commands, n)
        if w.multipliers is not None:
            mult[p] = w.multipliers
        if w.penalty is not None:
            pen[p, 0] = w.penalty
    xt = np.zeros((P, 4))
    xt[:, 0:2] = q_target
    X = np.zeros((P, n_pad + 1, 4))
    K = np.zeros((P, n_pad, 6, 4))
    info = np.empty((P, _kernels.N_INFO))
    summary = np.empty((P, 7))
    _kernels.solve_batch(pp, G, fs, si, alphas, np.ascontiguousarray(x0), xt,
                         np.ascontiguousarray(joint_range.lower),
                         np.ascontiguousarray(joint_range.upper), np.ascontiguousarray(targets),
                         n_steps.astype(np.int64), n_pad, disc, effort_scale, U, mult, pen, X, K,
                         info, summary)
    episode = settings.duration_objective == "episode"
    out = []
    for p in range(P):
        n = int(n_steps[p])
        sm, inf = summary[p].tolist(), info[p].tolist()
        out.append(InnerResult(
            n_steps=n, commands=U[p, :n], states=X[p, :n + 1], gains=K[p, :n], effort=sm[0],
            objective=sm[6] if episode else sm[5], plan_objective=sm[5], episode_objective=sm[6],
            reach_step=int(sm[4]) or None, cost=inf[_kernels.I_COST],
            iterations=int(inf[_kernels.I_ITER]), converged=bool(inf[_kernels.I_CONV]),
            reached=bool(sm[1]), terminal_distance=sm[2], terminal_speed=sm[3],
            residual_norm=inf[_kernels.I_HNORM], multipliers=mult[p], penalty=float(pen[p, 0]),
            effort_scale=float(effort_scale[p])))
    return out
