"""NOPS, the near-optimal planner: emergent movement duration and closed-loop re-planning.

Notation: k control steps of dt_c = params.dt_control (10 ms), gamma = params.gamma, N a plan's number of
control steps (duration T = N dt_c), x the planner state (arm_model: (q, qd) under the linear muscle
law, (q, qd, a) under the hill law), u (6,) commands in [0, 1], target (2,) the hand target in m.
The inner problem (inner.py) gives for each N the plan of minimal discounted effort E*(N) ending at rest
on the target; the outer problem picks the N minimising the task cost of that plan,
    J_plan(N) = alpha E*(N) - beta gamma^(N-1)     (settings.duration_objective = 'plan'), i.e. the
                design's maximisation of beta e^(-T/tau_gamma) - alpha E*(T) with the reward at N, or
    J_episode(N)                                   ('episode', the default): the same plan's cost as an
                episode, which ends, and is paid, at its first state in the goal set G (often a step or
                two before N).
Brent (scipy minimize_scalar, bounded) runs on log T with N = round(T / dt_c), then the integer
neighbours of the best N are checked until neither improves.  The closed loop re-solves from the state
reached at every control step (every ``replan_every``), warm-started from the shifted previous plan,
for N bracketed around the previous N* minus the steps elapsed (the bracket widens while a better N
sits on its edge), and applies the first command; the episode ends on entry into G or at params.t_max.
Task cost of an episode, as in arm_sim.task: J = sum_k gamma^k alpha |u_k|^2 dt_c - beta
gamma^(k_reach - 1).  Everything is deterministic (no randomness).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.optimize import minimize_scalar

from arm_sim.params import ArmParams
from arm_sim.plant import PlantState, control_step, hand_position, inverse_kinematics, start_state
from arm_sim.task import check_targets, episode_cost, in_goal

from . import _kernels, arm_model
from .inner import (InnerResult, WarmStart, estimate_effort, plant_constants, solve_fixed_duration,
                    uses_compiled)
from .settings import NOPSSettings

#: The effort scale E_s of a search is the estimate for a movement of this many control steps (0.5 s).
EFFORT_SCALE_STEPS = 50
#: A re-planning candidate replaces the shifted plan's step count only if better by this fraction of J.
REPLAN_TIE_RTOL = 1e-7
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_ZERO_COMMAND = np.zeros(6)

__all__ = ["DurationResult", "NOPSPlanner", "NOPSResult", "NOPSSettings", "optimal_duration",
           "relabel"]


@dataclass
class DurationResult:
    """Outcome of the outer problem from one state.

    n_steps N* and duration N* dt_c (s); plan the InnerResult at N*; objective its duration objective
    (settings.duration_objective);
    evaluated_steps (E,) and evaluated_objectives (E,) every N solved, in the order solved;
    plans {N: InnerResult} every plan solved; iterations the iLQR iterations over all solves;
    solve_time_s the wall time.
    """

    n_steps: int
    duration: float
    plan: InnerResult
    objective: float
    evaluated_steps: np.ndarray
    evaluated_objectives: np.ndarray
    plans: dict[int, InnerResult]
    iterations: int
    solve_time_s: float


@dataclass
class NOPSResult:
    """One closed-loop episode of the planner.

    J the task cost; reached; reach_step (1-based control step whose resulting state is in G, None if
    not reached); duration (s) steps taken times dt_c; effort the undiscounted sum |u|^2 dt_c;
    solve_time_s planner compute time; commands (K, 6); hand (K+1, 2) in m; states (K+1, n);
    planned_durations (K,) the remaining duration N* dt_c of the plan each command came from (s; 0 for
    a coasting command); iterations (K,) iLQR iterations spent before each command.
    """

    target: np.ndarray
    J: float
    reached: bool
    reach_step: Optional[int]
    duration: float
    effort: float
    solve_time_s: float
    commands: np.ndarray
    hand: np.ndarray
    states: np.ndarray
    planned_durations: np.ndarray
    iterations: np.ndarray


# ---------------------------------------------------------------------------------------------------
# Outer problem
# ---------------------------------------------------------------------------------------------------
def _as_state(params: ArmParams, start) -> np.ndarray:
    """Planner state (n,) of a PlantState (batch 1), a planner state array, or None (the task start)."""
    if start is None:
        start = start_state(params, 1)
    if isinstance(start, PlantState):
        return arm_model.pack_state(params, start)[0]
    x = np.asarray(start, dtype=float).reshape(-1)
    if x.shape != (arm_model.state_size(params),):
        raise ValueError(f"start state must have {arm_model.state_size(params)} entries, got {x.shape}")
    return x


def search_effort_scale(params: ArmParams, x0: np.ndarray, target: np.ndarray) -> np.ndarray:
    """E_s (B,) shared by every duration tried from x0 (B, n) to target (B, 2): the effort estimate
    of a EFFORT_SCALE_STEPS-step movement (one scale keeps warm-started multipliers consistent)."""
    x0 = np.atleast_2d(x0)
    q_target = inverse_kinematics(params, np.atleast_2d(target))
    return estimate_effort(params, x0, q_target, np.full(x0.shape[0], EFFORT_SCALE_STEPS))


def _nearest_warm(cache: dict[int, InnerResult], n: int) -> Optional[WarmStart]:
    """Warm start for n steps from the nearest solved step count whose plan reached and converged."""
    good = [m for m, r in cache.items() if r.reached and r.converged]
    if not good:
        return None
    return cache[min(good, key=lambda m: (abs(m - n), m))].warm_start()


def _suspect(result: InnerResult, cache: dict[int, InnerResult]) -> bool:
    """A plan worth re-solving cold: it failed, or a shorter plan needs less effort although
    E*(N) cannot increase with N (a shorter plan followed by rest at the target is feasible)."""
    if not (result.reached and result.converged):
        return True
    shorter = [r.effort for m, r in cache.items() if m < result.n_steps and r.reached]
    return bool(shorter) and result.effort > min(shorter) * (1.0 + 1e-3)


def _solve_candidates(params: ArmParams, x0: np.ndarray, targets: np.ndarray,
                      requests: Sequence[tuple[int, int]], caches: list[dict[int, InnerResult]],
                      settings: NOPSSettings, effort_scale: np.ndarray,
                      fallback: Sequence[Optional[WarmStart]]) -> int:
    """Solve the (row b, step count n) requests not yet in caches[b], all in one batch.

    Each is warm-started from its row's nearest good plan (else fallback[b], else cold); a warm
    solve that looks suspect is re-solved cold and the better of the two kept.  Returns the iLQR
    iterations spent.
    """
    todo = sorted({(int(b), int(n)) for b, n in requests if int(n) not in caches[int(b)]})
    if not todo:
        return 0
    bs = np.array([b for b, _ in todo])
    ns = [n for _, n in todo]
    warm = [_nearest_warm(caches[b], n) or fallback[b] for b, n in todo]
    results = solve_fixed_duration(params, x0[bs], targets[bs], ns, settings, warm=warm,
                                   effort_scale=effort_scale[bs])
    iterations = sum(r.iterations for r in results)
    retry = [i for i, (b, _) in enumerate(todo)
             if warm[i] is not None and _suspect(results[i], caches[b])]
    if retry:
        idx = np.array(retry)
        cold = solve_fixed_duration(params, x0[bs[idx]], targets[bs[idx]], [ns[i] for i in retry],
                                    settings, effort_scale=effort_scale[bs[idx]])
        for i, r in zip(retry, cold):
            iterations += r.iterations
            if (r.reached, -r.objective) > (results[i].reached, -results[i].objective):
                results[i] = r
    for (b, n), r in zip(todo, results):
        caches[b][n] = r
    return iterations


def optimal_duration(params: ArmParams, target: np.ndarray, start=None,
                     settings: Optional[NOPSSettings] = None,
                     bounds: Optional[tuple[float, float]] = None,
                     warm: Optional[InnerResult] = None,
                     effort_scale: Optional[float] = None) -> DurationResult:
    """Solve the outer problem from one state: the step count N* minimising the duration objective.

    target (2,) in m; start a PlantState of batch 1, a planner state (n,), or None (the task start);
    bounds (T_lo, T_hi) in s (default settings.t_min, t_max).  Brent (minimize_scalar, bounded) runs on
    the continuous log T with N = round(T / dt_c); every N is solved once (warm-started from the
    nearest N already solved, or from ``warm``, else cold; a suspect warm result is re-solved cold);
    then the integer neighbours of the best N are checked until neither improves.  effort_scale: E_s
    (default search_effort_scale).  Returns a DurationResult.
    """
    t0 = time.perf_counter()
    settings = settings or NOPSSettings()
    target = check_targets(params, target)[0]
    x0 = _as_state(params, start)
    t_lo, t_hi = bounds if bounds is not None else (settings.t_min, settings.t_max)
    dt_c = params.dt_control
    n_lo = max(1, int(math.ceil(t_lo / dt_c - 1e-9)))
    n_hi = max(n_lo, int(math.floor(t_hi / dt_c + 1e-9)))
    if effort_scale is None:
        effort_scale = float(search_effort_scale(params, x0[None, :], target[None, :])[0])
    caches: list[dict[int, InnerResult]] = [{}]
    cache = caches[0]
    order: list[int] = []
    iterations = 0
    x0b, tb, scale = x0[None, :], target[None, :], np.array([effort_scale])
    fallback = [warm.warm_start() if warm is not None else None]

    def solve(ns: Sequence[int]) -> None:
        nonlocal iterations
        new = [int(n) for n in dict.fromkeys(ns) if int(n) not in cache]
        iterations += _solve_candidates(params, x0b, tb, [(0, n) for n in new], caches, settings,
                                        scale, fallback)
        order.extend(sorted(new))

    def objective(log_t: float) -> float:
        n = int(min(max(round(math.exp(log_t) / dt_c), n_lo), n_hi))
        solve([n])
        return cache[n].objective

    if n_hi > n_lo:
        # Brent on log T: unimodality is kept and the first trial durations fall nearer to typical
        # optima (0.40 and 0.74 s for the default bounds instead of 0.86 and 1.29 s).
        minimize_scalar(objective, bounds=(math.log(n_lo * dt_c), math.log(n_hi * dt_c)),
                        method="bounded",
                        options={"xatol": settings.duration_rtol})
    else:
        solve([n_lo])
    best = min(cache, key=lambda n: (cache[n].objective, n))
    while True:
        neighbours = [n for n in (best - 1, best + 1) if n_lo <= n <= n_hi]
        solve(neighbours)
        new = min([best] + neighbours, key=lambda n: (cache[n].objective, n))
        if new == best:
            break
        best = new
    plan = cache[best]
    return DurationResult(n_steps=best, duration=best * dt_c, plan=plan, objective=plan.objective,
                          evaluated_steps=np.array(order, dtype=int),
                          evaluated_objectives=np.array([cache[n].objective for n in order]),
                          plans=dict(sorted(cache.items())), iterations=iterations,
                          solve_time_s=time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------------
@dataclass
class _Episode:
    """The planner's changing state during one episode."""

    target: np.ndarray
    plan: Optional[InnerResult] = None
    since: int = 0                 # commands sent from the current plan
    step: int = 0                  # commands sent in this episode
    effort_scale: Optional[float] = None
    last_iterations: int = 0
    last_planned_duration: float = 0.0
    solve_time_s: float = 0.0


def _fit_length(warm: WarmStart, n: int) -> WarmStart:
    """The shifted plan as a guess for n steps: truncated, or followed by rest (zero commands), which
    keeps a plan that ends at rest on the target feasible at the same effort."""
    K = warm.commands.shape[0]
    commands = (warm.commands[:n] if n <= K
                else np.concatenate([warm.commands, np.zeros((n - K, warm.commands.shape[1]))]))
    return WarmStart(commands=commands, multipliers=warm.multipliers, penalty=warm.penalty)


class NOPSPlanner:
    """Closed-loop NOPS: re-plans from the state reached and applies the first command.

    ``reset(target)`` starts an episode; ``command(state)`` returns the command (6,) for the current
    state (call it once per control step, e.g. from a ROS node against a simulator); ``run(target)``
    runs a whole episode in process on arm_sim's plant and returns a NOPSResult.
    """

    def __init__(self, params: Optional[ArmParams] = None, settings: Optional[NOPSSettings] = None):
        self.params = params or ArmParams()
        self.settings = settings or NOPSSettings()
        self._episode: Optional[_Episode] = None

    @property
    def plan(self) -> Optional[InnerResult]:
        """The plan the last command came from (None before the first command)."""
        return None if self._episode is None else self._episode.plan

    @property
    def plan_index(self) -> int:
        """Index in ``plan`` of the next command the plan would give (commands sent from it so far)."""
        return 0 if self._episode is None else self._episode.since

    def advance(self, steps: int) -> None:
        """Record that ``steps`` control steps passed without a call to command (e.g. a real-time
        caller applied fallback commands); the next re-plan shifts the plan by them too."""
        if self._episode is None:
            raise RuntimeError("NOPSPlanner.advance called before reset(target)")
        self._episode.since += int(steps)
        self._episode.step += int(steps)

    def reset(self, target: np.ndarray, start: Optional[PlantState] = None) -> None:
        """Start an episode towards target (2,) in m (checked finite and reachable).

        With ``start`` (a PlantState of batch 1) the first plan, a full duration search taking about
        a second, is computed now rather than by the first command (useful against a wall clock).
        """
        self._episode = _Episode(target=check_targets(self.params, target)[0])
        if start is not None:
            t0 = time.perf_counter()
            self._search(arm_model.pack_state(self.params, start)[0], self.params.max_steps)
            self._episode.solve_time_s += time.perf_counter() - t0

    def command(self, state: PlantState) -> np.ndarray:
        """The command u (6,) in [0, 1] to apply at ``state`` (a PlantState of batch 1)."""
        ep = self._episode
        if ep is None:
            raise RuntimeError("NOPSPlanner.command called before reset(target)")
        if state.batch != 1:
            raise ValueError(f"NOPSPlanner.command takes a state of batch 1, got {state.batch}")
        t0 = time.perf_counter()
        p, s = self.params, self.settings
        ep.last_iterations = 0
        if s.coast_check and self._coasts_into_goal(state, ep.target):
            # Coasting one step enters G: reward now at zero effort, the best possible outcome.
            u = np.zeros(6)
            ep.last_planned_duration = 0.0
            if ep.plan is not None:
                ep.since += 1
        else:
            x = arm_model.pack_state(p, state)[0]
            remaining = max(1, p.max_steps - ep.step)
            if ep.plan is None or ep.since >= ep.plan.n_steps:
                self._search(x, remaining)
            elif ep.since >= s.replan_every:
                self._replan(x, remaining)
                if (s.zero_when_unprofitable and s.research_when_unprofitable
                        and ep.plan.objective > 0.0):
                    self._search(x, remaining)
            plan = ep.plan
            if s.zero_when_unprofitable and plan.objective > 0.0:
                # Reaching costs more than it pays: do nothing now and search again next step.
                u = np.zeros(6)
                ep.plan = None
                ep.last_planned_duration = 0.0
            else:
                dx = x - plan.states[ep.since]
                u = np.clip(plan.commands[ep.since] + plan.gains[ep.since] @ dx, 0.0, 1.0)
                ep.last_planned_duration = (plan.n_steps - ep.since) * p.dt_control
                ep.since += 1
        ep.step += 1
        ep.solve_time_s += time.perf_counter() - t0
        return u

    def _coasts_into_goal(self, state: PlantState, target: np.ndarray) -> bool:
        """True if one control step of zero commands from state enters G (compiled when the
        compiled backend applies: numpy's per-call overhead is most of a re-plan's otherwise)."""
        p = self.params
        if uses_compiled(p, self.settings):
            pp, G = plant_constants(p)
            x = np.concatenate([state.q[0], state.qd[0]])
            out = np.empty(4)
            _kernels.step(pp, G, p.substeps, x, _ZERO_COMMAND, out)
            return bool(_kernels.in_goal(pp, out, float(target[0]), float(target[1])))
        return bool(in_goal(p, control_step(p, state, np.zeros((1, 6))), target[None, :])[0])

    def _search(self, x: np.ndarray, remaining: int) -> None:
        """Full duration search from x (the first command, or a plan that ran out)."""
        ep, p, s = self._episode, self.params, self.settings
        t_hi = min(s.t_max, remaining * p.dt_control)
        t_lo = s.t_min if ep.step == 0 else p.dt_control
        res = optimal_duration(p, ep.target, x, s, bounds=(min(t_lo, t_hi), t_hi),
                               effort_scale=ep.effort_scale)
        if ep.effort_scale is None:
            ep.effort_scale = res.plan.effort_scale
        ep.plan, ep.since = res.plan, 0
        ep.last_iterations += res.iterations

    def _replan(self, x: np.ndarray, remaining: int) -> None:
        """Re-solve from x for step counts bracketing the shifted plan's, warm-started from it."""
        ep, p, s = self._episode, self.params, self.settings
        n_prev = ep.plan.n_steps - ep.since
        shifted = ep.plan.warm_start(shift=ep.since, gamma=p.gamma)
        cache: dict[int, InnerResult] = {}
        lo, hi = max(1, n_prev - s.replan_bracket), min(remaining, n_prev + s.replan_bracket)
        lo = min(lo, hi)
        todo = list(range(lo, hi + 1))
        while todo:
            warm = [_fit_length(shifted, n) for n in todo]
            results = solve_fixed_duration(p, x, ep.target, todo, s, warm=warm,
                                           effort_scale=ep.effort_scale, warm_iterations=True)
            for n, r in zip(todo, results):
                cache[n] = r
                ep.last_iterations += r.iterations
            best = min(cache, key=lambda n: (cache[n].objective, abs(n - n_prev)))
            if n_prev in cache:
                ref = cache[n_prev].objective
                if cache[best].objective >= ref - REPLAN_TIE_RTOL * abs(ref):
                    best = n_prev      # no real improvement: keep the shifted plan's step count
            # Widen the bracket while a better step count sits on its edge.
            todo = []
            if best != n_prev and best in (min(cache), max(cache)):
                n = best - 1 if best == min(cache) else best + 1
                if 1 <= n <= remaining and n not in cache:
                    todo = [n]
        ep.plan, ep.since = cache[best], 0

    def run(self, target: np.ndarray, start: Optional[PlantState] = None) -> NOPSResult:
        """One closed-loop episode from start (default: the task start) on arm_sim's plant."""
        p = self.params
        self.reset(target)
        ep = self._episode
        state = start_state(p, 1) if start is None else start.copy()
        if state.batch != 1:
            raise ValueError(f"start state must have batch 1, got {state.batch}")
        states = [arm_model.pack_state(p, state)[0]]
        commands, durations, iters = [], [], []
        reach_step = None
        for k in range(p.max_steps):
            u = self.command(state)
            state = control_step(p, state, u[None, :])
            commands.append(u)
            durations.append(ep.last_planned_duration)
            iters.append(ep.last_iterations)
            states.append(arm_model.pack_state(p, state)[0])
            if bool(in_goal(p, state, ep.target[None, :])[0]):
                reach_step = k + 1
                break
        U = np.array(commands).reshape(-1, 6)
        X = np.array(states)
        return NOPSResult(
            target=ep.target.copy(), J=episode_cost(p, U, reach_step), reached=reach_step is not None,
            reach_step=reach_step, duration=U.shape[0] * p.dt_control,
            effort=float(np.sum(U * U) * p.dt_control), solve_time_s=ep.solve_time_s, commands=U,
            hand=hand_position(p, X[:, 0:2]), states=X, planned_durations=np.array(durations),
            iterations=np.array(iters, dtype=int))


# ---------------------------------------------------------------------------------------------------
# Relabelling (DAgger)
# ---------------------------------------------------------------------------------------------------
def relabel(params: ArmParams, states, targets: np.ndarray,
            settings: Optional[NOPSSettings] = None) -> np.ndarray:
    """Near-optimal commands (B, 6) at arbitrary states: a cold duration search from each.

    states: a PlantState of batch B or planner states (B, n); targets (B, 2) or (2,) in m.  Where
    coasting one step enters G the label is zero (exactly optimal), and so it is where no plan has a
    negative task cost (settings.zero_when_unprofitable: doing nothing costs 0).  The durations are
    searched for all states at once by a batched golden-section search over the step count in
    [1, params.max_steps], each candidate warm-started from the state's nearest solved step count
    (a suspect warm result is re-solved cold), then the integer neighbours of each best are checked.
    Deterministic: the same states give the same labels.
    """
    settings = settings or NOPSSettings()
    p = params
    if isinstance(states, PlantState):
        x0 = arm_model.pack_state(p, states)
    else:
        x0 = np.atleast_2d(np.asarray(states, dtype=float))
    B = x0.shape[0]
    targets = check_targets(p, targets)
    if targets.shape[0] == 1 and B > 1:
        targets = np.repeat(targets, B, axis=0)
    if targets.shape[0] != B:
        raise ValueError(f"{targets.shape[0]} targets for {B} states")
    labels = np.zeros((B, 6))
    rows = np.arange(B)
    if settings.coast_check:
        coast = in_goal(p, control_step(p, arm_model.unpack_state(p, x0), np.zeros((B, 6))), targets)
        rows = rows[~coast]
    if rows.size == 0:
        return labels
    plans = _batched_duration_search(p, x0[rows], targets[rows], settings, 1, p.max_steps)
    for i, r in enumerate(rows):
        if not (settings.zero_when_unprofitable and plans[i].objective > 0.0):
            labels[r] = plans[i].commands[0]
    return labels


def _batched_duration_search(params: ArmParams, x0: np.ndarray, targets: np.ndarray,
                             settings: NOPSSettings, n_lo: int, n_hi: int) -> list[InnerResult]:
    """Best plan per row of x0 (B, n) / targets (B, 2) over N in [n_lo, n_hi]: a golden-section search
    on log N for every row at once (one batched inner solve per round), then every N left in each
    bracket, then the integer neighbours of each best until none improves."""
    B = x0.shape[0]
    scale = search_effort_scale(params, x0, targets)
    caches: list[dict[int, InnerResult]] = [dict() for _ in range(B)]
    fallback = [None] * B

    def solve(requests: list[tuple[int, int]]) -> None:
        _solve_candidates(params, x0, targets, requests, caches, settings, scale, fallback)

    def f(b: int, n: int) -> float:
        return caches[b][n].objective

    # Golden-section search on y = log N, as optimal_duration's Brent runs on log T.
    def steps(y: float) -> int:
        return int(min(max(round(math.exp(y)), n_lo), n_hi))

    lo = np.full(B, math.log(n_lo))
    hi = np.full(B, math.log(n_hi))
    c = hi - _GOLDEN * (hi - lo)
    d = lo + _GOLDEN * (hi - lo)
    solve([(b, steps(c[b])) for b in range(B)] + [(b, steps(d[b])) for b in range(B)])
    while True:
        live = [b for b in range(B) if steps(hi[b]) - steps(lo[b]) > 3]
        if not live:
            break
        req = []
        for b in live:
            if f(b, steps(c[b])) <= f(b, steps(d[b])):
                hi[b], d[b] = d[b], c[b]
                c[b] = hi[b] - _GOLDEN * (hi[b] - lo[b])
                req.append((b, steps(c[b])))
            else:
                lo[b], c[b] = c[b], d[b]
                d[b] = lo[b] + _GOLDEN * (hi[b] - lo[b])
                req.append((b, steps(d[b])))
        solve(req)
    # Finish: every step count left in the bracket, then walk to a local minimum.
    solve([(b, n) for b in range(B) for n in range(steps(lo[b]), steps(hi[b]) + 1)])
    best = [min(caches[b], key=lambda n, b=b: (f(b, n), n)) for b in range(B)]
    while True:
        req = [(b, n) for b in range(B) for n in (best[b] - 1, best[b] + 1)
               if n_lo <= n <= n_hi and n not in caches[b]]
        if not req:
            break
        solve(req)
        best = [min(caches[b], key=lambda n, b=b: (f(b, n), n)) for b in range(B)]
    return [caches[b][best[b]] for b in range(B)]
