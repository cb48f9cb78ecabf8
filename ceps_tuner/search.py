"""Cross-entropy policy search over a policy's parameter vector: GCEPS (Alg. 2) and LCEPS (Alg. 3).

Notation as in :mod:`ceps_tuner.cem` (D parameters, N samples, mu/sigma2 the search distribution), plus

    M        number of targets; targets (M, 2) are hand target positions (m)
    S        rows of a batch handed to ``evaluate``: the N samples, then (when
             ``SearchSettings.evaluate_mean``) the current mean mu_k as row N, so S = N or N + 1
    J_m(th)  cost of one episode of policy th on target m (the discounted return; lower is better)

The caller owns the rollouts and provides two callables:

    evaluate(thetas (S, D), targets (M', 2)) -> costs (S, M')
        one episode per (row, target) pair, run as one batch; costs[i, j] = J_targets[j](thetas[i]).
        GCEPS calls it once per iteration with all M targets; LCEPS once per iteration with the one
        picked target, targets[m][None] (M' = 1). The arrays passed in are read-only.
    matched(theta_mean (D,), target (2,)) -> w (D,) in [0, 1]          (LCEPS only)
        runs one episode of the mean policy on the target and returns, per parameter, the weight of
        its classifier (the paper: 1 if the classifier matched any state of that trajectory, else 0,
        expanded over the classifier's slice of theta). Counted as one episode. It may instead
        return an object with `weights` (D,) and `project(deltas (N, D)) -> (N, D)`
        (ceps_tuner.protected.LocalSpace): the samples' perturbations from the mean are then
        projected before they are evaluated (and its `episodes`, if present, is the count). Such an
        object may also have `pool_variance(var (D,), sigma2_noise) -> var (D,)` (the fitted
        variance is refit per direction of the subspace, see ceps_tuner.cem.weighted_update) and
        `admissible` (True / False, or None for not judged; see the guard below).

GCEPS iteration k: samples theta_i ~ N(mu_k, sigma2_k); J(theta_i) = (1/M) sum_m J_m(theta_i); CEM
update of every parameter (w = 1).

LCEPS iteration k: pick a target m; w = matched(mu_k, target_m); samples with sigma = 0 where w = 0;
J(theta_i) = J_m(theta_i); CEM update restricted to w > 0, then blended with w (the variance of a
parameter the target does not touch keeps its own value, so each region keeps its own exploration
state). Both are :func:`ceps_tuner.cem.weighted_update` through one :class:`ceps_tuner.cem.CEM`.

LCEPS's guard (when matched's spaces judge their mean, `admissible` not None): a space whose mean is
not admissible (e.g. the protected movements' costs rose, ceps_tuner.tuning) means the last update
broke a constraint the samples are not checked against; the mean goes back to the last admissible
one (its variance stays) and the iteration samples around it. The final mean mu_K is judged too (one
more matched call), and SearchResult.theta is the last admissible mean. On one target LCEPS also
keeps the evaluated parameter vector (sample or mean) of lowest cost (SearchResult.best_theta): all
costs are then of the same deterministic episode, so they are exact and comparable.

Target choice for LCEPS (``SearchSettings.target_selection``): "sweep" takes targets 0, 1, ..., M-1,
0, ... in turn; "active" is :class:`ActiveTargetSelector` (a UCB rule on expected improvement, see
there).

Budget: at most ``max_iterations`` iterations and/or ``time_limit`` seconds of wall time (0 = no
limit on that one; at least one is set). Between iterations the search stops when ``cancel()`` returns
True, when the iterations are spent, or when the next iteration would not fit: one starts only if the
elapsed time plus the longest iteration so far stays within the time limit.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, ClassVar

import numpy as np

from arm_sim.settings import SettingsMixin, setting

from .cem import CEM, CEMSettings, Distribution

__all__ = ["SearchSettings", "IterationRecord", "SearchResult", "GCEPS", "LCEPS",
           "ActiveTargetSelector", "SweepSelector", "expected_improvement"]

Evaluate = Callable[[np.ndarray, np.ndarray], np.ndarray]
Matched = Callable[[np.ndarray, np.ndarray], np.ndarray]
Progress = Callable[[int, float, float, float], None]
Cancel = Callable[[], bool]
#: on_iteration(record, mu_{k+1}): after each iteration, with the updated mean (read-only; copy to keep)
OnIteration = Callable[["IterationRecord", np.ndarray], None]


@dataclass(frozen=True)
class SearchSettings(SettingsMixin):
    """Budget and bookkeeping of one search, and LCEPS's target selection."""

    max_iterations: int = setting(100, "iterations at most (0 = no iteration limit)", "", 0,
                                  100_000_000)
    time_limit: float = setting(0.0, "wall-time limit (0 = none); an iteration starts only if the "
                                "longest one so far still fits", "s", 0.0, 1e9)
    evaluate_mean: bool = setting(True, "also run the mean policy mu_k in each iteration's batch "
                                  "(one more row; its cost goes into the history)")
    target_selection: str = setting("sweep", "LCEPS target order: 'sweep' (0, 1, ..., M-1, 0, ...) "
                                    "or 'active' (UCB on expected improvement)",
                                    choices=("sweep", "active"))
    exploration: float = setting(1.0, "active selection: weight c of the exploration bonus, in "
                                 "units of the largest improvement estimate", "", 0.0, 1e3)
    improvement_rate: float = setting(0.5, "active selection: rate alpha of the exponential "
                                      "average of each target's improvement estimate; must be > 0",
                                      "", 0.0, 1.0)

    def __post_init__(self):
        super().__post_init__()
        if self.max_iterations == 0 and self.time_limit == 0.0:
            raise ValueError("SearchSettings needs max_iterations > 0 or time_limit > 0")
        if self.improvement_rate <= 0.0:
            raise ValueError("SearchSettings.improvement_rate must be > 0")
        if self.target_selection == "active" and not self.evaluate_mean:
            raise ValueError("active target selection needs evaluate_mean = True")


@dataclass(frozen=True)
class IterationRecord:
    """One iteration of a search.

    iteration: 0-based k (samples drawn from mu_k, sigma2_k). target: index into targets (LCEPS),
    -1 for GCEPS (all targets). best_cost, mean_cost: lowest and mean finite sample cost J (mean over
    targets for GCEPS; NaN when no parameter was active). mean_policy_cost: J(mu_k) on the same
    target(s), NaN when not evaluated. n_active: parameters with w > 0. n_nonfinite: samples with a
    non-finite cost. elapsed: s since the run started, at the end of this iteration. episodes: run in
    this iteration; total_episodes: run since the start (including an initial evaluation).
    """

    iteration: int
    target: int
    best_cost: float
    mean_cost: float
    mean_policy_cost: float
    n_active: int
    n_nonfinite: int
    elapsed: float
    episodes: int
    total_episodes: int


@dataclass
class SearchResult:
    """Outcome of a search.

    theta (D,): the final mean mu_K (the policy to use, as in the paper; with LCEPS's guard, the
    last admissible mean, see LCEPS); var (D,): the final
    sigma2_K (pass it back as var0 to continue with each region's exploration state). history: one
    IterationRecord per iteration. iterations, total_episodes, elapsed (s). stopped_by: 'iterations',
    'time' or 'cancelled'. target_costs (M,): latest measured cost of the mean policy per target (NaN
    where never measured). best_mean_theta / best_mean_cost / best_mean_iteration: GCEPS only (costs
    of the evaluated means are comparable there): the evaluated mu_k of lowest J; None / NaN / -1
    otherwise. best_theta / best_cost / best_iteration: LCEPS on one target (every cost is then of
    the same episode, and episodes are deterministic, so each is exact): the evaluated parameter
    vector, sample or mean, of lowest cost and the iteration that drew it; None / NaN / -1 otherwise.
    reverted: LCEPS iterations whose mean was not admissible and was replaced by the last admissible
    one (see LCEPS).
    """

    VERSION: ClassVar[int] = 2

    theta: np.ndarray
    var: np.ndarray
    history: list
    iterations: int
    total_episodes: int
    elapsed: float
    stopped_by: str
    target_costs: np.ndarray
    best_mean_theta: np.ndarray | None = None
    best_mean_cost: float = math.nan
    best_mean_iteration: int = -1
    best_theta: np.ndarray | None = None
    best_cost: float = math.nan
    best_iteration: int = -1
    reverted: int = 0

    def to_dict(self) -> dict:
        """A JSON-able dict (arrays as lists) with 'class' and 'version' keys."""
        return {"class": type(self).__name__, "version": self.VERSION,
                "theta": self.theta.tolist(), "var": self.var.tolist(),
                "history": [asdict(r) for r in self.history], "iterations": self.iterations,
                "total_episodes": self.total_episodes, "elapsed": self.elapsed,
                "stopped_by": self.stopped_by, "target_costs": self.target_costs.tolist(),
                "best_mean_theta": (None if self.best_mean_theta is None
                                    else self.best_mean_theta.tolist()),
                "best_mean_cost": self.best_mean_cost,
                "best_mean_iteration": self.best_mean_iteration,
                "best_theta": None if self.best_theta is None else self.best_theta.tolist(),
                "best_cost": self.best_cost, "best_iteration": self.best_iteration,
                "reverted": self.reverted}

    @classmethod
    def from_dict(cls, d) -> "SearchResult":
        """Inverse of to_dict; a foreign class, a newer version or an unknown key raises ValueError."""
        d = dict(d)
        if d.pop("class", cls.__name__) != cls.__name__:
            raise ValueError(f"not {cls.__name__} data")
        version = d.pop("version", cls.VERSION)
        if not isinstance(version, int) or version > cls.VERSION:
            raise ValueError(f"{cls.__name__} version {version!r} is newer than this software")
        names = {"theta", "var", "history", "iterations", "total_episodes", "elapsed", "stopped_by",
                 "target_costs", "best_mean_theta", "best_mean_cost", "best_mean_iteration",
                 "best_theta", "best_cost", "best_iteration", "reverted"}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {unknown}")
        best = d.get("best_mean_theta")
        best_sample = d.get("best_theta")
        return cls(theta=np.asarray(d["theta"], dtype=np.float64),
                   var=np.asarray(d["var"], dtype=np.float64),
                   history=[IterationRecord(**r) for r in d["history"]],
                   iterations=int(d["iterations"]), total_episodes=int(d["total_episodes"]),
                   elapsed=float(d["elapsed"]), stopped_by=str(d["stopped_by"]),
                   target_costs=np.asarray(d["target_costs"], dtype=np.float64),
                   best_mean_theta=None if best is None else np.asarray(best, dtype=np.float64),
                   best_mean_cost=float(d.get("best_mean_cost", math.nan)),
                   best_mean_iteration=int(d.get("best_mean_iteration", -1)),
                   best_theta=None if best_sample is None else np.asarray(best_sample, dtype=np.float64),
                   best_cost=float(d.get("best_cost", math.nan)),
                   best_iteration=int(d.get("best_iteration", -1)),
                   reverted=int(d.get("reverted", 0)))


# ------------------------------------------------------------------------------ target selection
def expected_improvement(mean_cost: float, sample_costs) -> float:
    """Monte-Carlo expected improvement of a perturbed policy over the mean: mean_i max(0, J(mu) - J_i).

    sample_costs (N,); non-finite sample costs improve by 0. A non-finite J(mu) is replaced by the
    worst finite sample cost (a failed mean episode is judged against what the samples achieved).
    """
    c = np.asarray(sample_costs, dtype=np.float64)
    finite = np.isfinite(c)
    if not finite.any():
        return 0.0
    if not math.isfinite(mean_cost):
        mean_cost = float(c[finite].max())
    return float(np.maximum(mean_cost - c[finite], 0.0).sum() / c.size)


class SweepSelector:
    """Targets 0, 1, ..., M-1, 0, 1, ... in turn."""

    def __init__(self, n_targets: int):
        self.n_targets = n_targets
        self.pulls = np.zeros(n_targets, dtype=np.int64)
        self._next = 0

    def select(self) -> int:
        """The next target index."""
        return self._next

    def update(self, target: int, mean_cost: float, sample_costs) -> None:
        """Record that target was used (costs are ignored)."""
        self.pulls[target] += 1
        self._next = (target + 1) % self.n_targets


class ActiveTargetSelector:
    """UCB over targets on the expected improvement of an LCEPS iteration.

    The rule (a UCB1-style bandit, one arm per target, one pull = one LCEPS iteration = N + 2
    episodes on that target, so improvement per pull is improvement per evaluation up to a constant):

        g_m       improvement estimate of target m. Prior g_m = max(0, J_m(mu_0) - J_ref_m), the gap
                  to a reference cost (e.g. the NOPS planner's), 0 without references (a non-finite
                  gap counts as the largest finite one). Each pull
                  observes EI = mean_i max(0, J_m(mu_k) - J_m(theta_i)) (:func:`expected_improvement`:
                  how much the samples around the mean beat it, i.e. the descent still available
                  there; 0 at a local optimum of a smooth cost) and sets g_m <- (1 - alpha) g_m +
                  alpha EI, so the gap prior fades and recent improvements count most.
        index_m   = g_m + c * s * sqrt(ln(t) / n_m), n_m pulls of m, t pulls in all, s = max_m |g_m|
                  (the bonus is in units of the best estimate, so c is dimensionless).
        choice    every target once first, largest prior first; then argmax index_m; ties to the
                  target with fewer pulls, then the lower index.

    With c > 0 the bonus of a target grows like sqrt(ln t) while it waits, so no target starves
    (each is picked again after a number of pulls that grows with t); c = 0 is pure exploitation. The
    choice depends on ratios of differences of costs only, so it is unchanged by a scale or shift of
    the costs' units. When every estimate is 0 it reduces to least-pulled-first, i.e. the sweep.
    """

    def __init__(self, n_targets: int, exploration: float = 1.0, rate: float = 0.5, prior=None):
        self.n_targets = n_targets
        self.exploration = float(exploration)
        self.rate = float(rate)
        self.pulls = np.zeros(n_targets, dtype=np.int64)
        self.gain = np.zeros(n_targets)
        if prior is not None:
            prior = np.asarray(prior, dtype=np.float64)
            if prior.shape != (n_targets,):
                raise ValueError(f"prior must have shape ({n_targets},), got {prior.shape}")
            finite = np.isfinite(prior)
            largest = float(prior[finite].max()) if finite.any() else 0.0
            self.gain[:] = np.maximum(np.where(finite, prior, largest), 0.0)

    def index(self) -> np.ndarray:
        """index_m (M,) for the targets pulled at least once (+inf for the others)."""
        t = max(int(self.pulls.sum()), 1)
        scale = float(np.abs(self.gain).max())
        with np.errstate(divide="ignore"):
            bonus = self.exploration * scale * np.sqrt(math.log(t) / self.pulls)
        return np.where(self.pulls > 0, self.gain + bonus, np.inf)

    def select(self) -> int:
        """The next target index."""
        fresh = np.flatnonzero(self.pulls == 0)
        if fresh.size:
            return int(fresh[np.argmax(self.gain[fresh])])
        idx = self.index()
        return int(np.lexsort((np.arange(self.n_targets), self.pulls, -idx))[0])

    def update(self, target: int, mean_cost: float, sample_costs) -> None:
        """Record one pull of target with J(mu_k) and the samples' costs (N,) on it."""
        ei = expected_improvement(mean_cost, sample_costs)
        self.gain[target] = (1.0 - self.rate) * self.gain[target] + self.rate * ei
        self.pulls[target] += 1


# ---------------------------------------------------------------------------------------- searches
def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _costs(evaluate: Evaluate, thetas: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """evaluate(thetas (S, D), targets (M, 2)) checked to be (S, M)."""
    costs = np.asarray(evaluate(_read_only(thetas), _read_only(targets.copy())), dtype=np.float64)
    expected = (thetas.shape[0], targets.shape[0])
    if costs.shape != expected:
        raise ValueError(f"evaluate(thetas {thetas.shape}, targets {targets.shape}) must return "
                         f"costs of shape (S, M) = {expected}, got {costs.shape}")
    return costs


def _ask_batch(cem: CEM, rng, weights, with_mean: bool) -> tuple[np.ndarray, np.ndarray]:
    """(batch (S, D), samples (N, D)): the N samples, then the mean mu_k as row N when with_mean.

    samples is a view of the batch's first N rows (no copy of N x D numbers).
    """
    n, mean = cem.settings.n_samples, cem.distribution.mean
    batch = np.empty((n + int(with_mean), mean.size))
    samples = cem.ask(rng, weights, out=batch[:n])
    if with_mean:
        batch[n] = mean
    return batch, samples


class _Search:
    """The loop shared by GCEPS and LCEPS: budget, cancellation, progress and history."""

    def __init__(self, theta0, targets, cem: CEMSettings, search: SearchSettings, var0):
        theta0 = np.array(theta0, dtype=np.float64)
        if theta0.ndim != 1 or theta0.size == 0 or not np.isfinite(theta0).all():
            raise ValueError(f"theta0 must be a finite vector (D,), got shape {theta0.shape}")
        targets = np.array(targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[1] != 2 or targets.shape[0] < 1:
            raise ValueError(f"targets must have shape (M >= 1, 2), got {targets.shape}")
        if not np.isfinite(targets).all():
            raise ValueError("targets must be finite")
        self.theta0, self.targets = theta0, targets
        self.cem_settings, self.settings = cem, search
        self.var0 = None if var0 is None else np.array(var0, dtype=np.float64)
        if self.var0 is not None:
            Distribution(theta0, self.var0)  # raises now, not at run time, on a bad var0

    def _loop(self, step, cem: CEM, rng, progress, cancel, episodes0: int,
              target_costs: np.ndarray, t0: float, track_best_mean: bool,
              on_iteration: OnIteration | None = None) -> SearchResult:
        """Iterate step(cem, rng) -> IterationRecord fields until the budget, or cancel, stops it."""
        s = self.settings
        history, longest, total = [], 0.0, episodes0
        best_theta, best_cost, best_iteration = None, math.nan, -1
        while True:
            if cancel is not None and cancel():
                stopped_by = "cancelled"
                break
            if s.max_iterations and len(history) >= s.max_iterations:
                stopped_by = "iterations"
                break
            if s.time_limit and time.perf_counter() - t0 + longest > s.time_limit:
                stopped_by = "time"
                break
            start, k = time.perf_counter(), len(history)
            mean_k = cem.distribution.mean  # read-only; tell() replaces it, never writes it
            fields = step(cem, rng)
            total += fields["episodes"]
            cost = fields["mean_policy_cost"]
            if track_best_mean and math.isfinite(cost) and (best_iteration < 0 or cost < best_cost):
                best_theta, best_cost, best_iteration = mean_k, cost, k
            now = time.perf_counter()
            longest = max(longest, now - start)
            record = IterationRecord(iteration=k, elapsed=now - t0, total_episodes=total, **fields)
            history.append(record)
            if progress is not None:
                progress(k, record.best_cost, record.mean_cost, record.elapsed)
            if on_iteration is not None:
                on_iteration(record, cem.distribution.mean)
        dist = cem.distribution
        return SearchResult(theta=dist.mean.copy(), var=dist.var.copy(), history=history,
                            iterations=len(history), total_episodes=total,
                            elapsed=time.perf_counter() - t0, stopped_by=stopped_by,
                            target_costs=target_costs,
                            best_mean_theta=None if best_theta is None else best_theta.copy(),
                            best_mean_cost=best_cost, best_mean_iteration=best_iteration)


class GCEPS(_Search):
    """Global CEPS (Alg. 2): CEM on the mean cost over all targets.

    Args:
        theta0: (D,) initial policy parameters mu_0 (copied).
        targets: (M, 2) the target set.
        cem: CEMSettings. search: SearchSettings (target selection fields unused).
        var0: optional (D,) initial variances (default cem.sigma2_init everywhere).
    """

    def __init__(self, theta0, targets, cem: CEMSettings = CEMSettings(),
                 search: SearchSettings = SearchSettings(), var0=None):
        super().__init__(theta0, targets, cem, search, var0)

    def run(self, evaluate: Evaluate, rng: np.random.Generator, progress: Progress | None = None,
            cancel: Cancel | None = None, on_iteration: OnIteration | None = None) -> SearchResult:
        """Run the search from (theta0, var0).

        evaluate(thetas (S, D), targets (M, 2)) -> costs (S, M), called once per iteration;
        progress(iteration, best_cost, mean_cost, elapsed) after each iteration (lowest and mean
        cost of its samples, s since the start); cancel() -> True stops between iterations;
        on_iteration(record, mu_{k+1}) after each (e.g. to keep snapshots of the mean for a cost-vs-time
        curve). All randomness comes from rng.
        """
        t0 = time.perf_counter()
        cem = CEM(self.theta0, self.cem_settings, self.var0)
        with_mean = self.settings.evaluate_mean
        target_costs = np.full(self.targets.shape[0], math.nan)

        def step(cem, rng):
            batch, samples = _ask_batch(cem, rng, None, with_mean)
            n = samples.shape[0]
            costs = _costs(evaluate, batch, self.targets)
            j = costs.mean(axis=1)  # J(theta) = (1/M) sum_m J_m(theta)
            mean_cost = math.nan
            if with_mean:
                mean_cost = float(j[n])
                target_costs[:] = costs[n]
            rec = cem.tell(samples, j[:n])
            return {"target": -1, "best_cost": rec.best_cost, "mean_cost": rec.mean_cost,
                    "mean_policy_cost": mean_cost, "n_active": rec.n_active,
                    "n_nonfinite": rec.n_nonfinite, "episodes": costs.size}

        return self._loop(step, cem, rng, progress, cancel, 0, target_costs, t0, True, on_iteration)


class LCEPS(_Search):
    """Local CEPS (Alg. 3): one target per iteration, updating only what its trajectory matched.

    Args:
        theta0: (D,) initial policy parameters mu_0 (copied).
        targets: (M, 2) the targets to pick from.
        cem: CEMSettings. search: SearchSettings (including target_selection).
        var0: optional (D,) initial variances (default cem.sigma2_init everywhere); pass a previous
            result's var to continue with each region's exploration state.
        reference_costs: optional (M,) reference cost per target (e.g. the NOPS planner's episode
            cost) for active selection: it seeds each target's estimate with the gap J_m(mu_0) -
            J_ref_m, which costs one evaluation of mu_0 on all M targets before the first iteration.
    """

    def __init__(self, theta0, targets, cem: CEMSettings = CEMSettings(),
                 search: SearchSettings = SearchSettings(), var0=None, reference_costs=None):
        super().__init__(theta0, targets, cem, search, var0)
        if reference_costs is not None:
            reference_costs = np.array(reference_costs, dtype=np.float64)
            if reference_costs.shape != (self.targets.shape[0],):
                raise ValueError(f"reference_costs must have shape ({self.targets.shape[0]},), "
                                 f"got {reference_costs.shape}")
        self.reference_costs = reference_costs

    def run(self, evaluate: Evaluate, matched: Matched, rng: np.random.Generator,
            progress: Progress | None = None, cancel: Cancel | None = None,
            on_iteration: OnIteration | None = None) -> SearchResult:
        """Run the search from (theta0, var0).

        matched(theta_mean (D,), target (2,)) -> w (D,) in [0, 1], once per iteration;
        evaluate(thetas (S, D), target[None] (1, 2)) -> costs (S, 1), once per iteration (plus, with
        active selection and reference costs, once before the first with (1, D) and all targets);
        progress(iteration, best_cost, mean_cost, elapsed) after each iteration (lowest and mean
        cost of its samples, s since the start); cancel() -> True stops between iterations;
        on_iteration(record, mu_{k+1}) after each (before the guard judges it). All randomness
        comes from rng. With the guard (module docstring), one more matched call judges mu_K.
        """
        t0 = time.perf_counter()
        s = self.settings
        m_targets, dim = self.targets.shape[0], self.theta0.size
        cem = CEM(self.theta0, self.cem_settings, self.var0)
        target_costs = np.full(m_targets, math.nan)
        episodes0 = 0
        if s.target_selection == "active":
            prior = None
            if self.reference_costs is not None and not (cancel is not None and cancel()):
                target_costs[:] = _costs(evaluate, self.theta0[None].copy(), self.targets)[0]
                episodes0 = m_targets
                prior = target_costs - self.reference_costs
            selector = ActiveTargetSelector(m_targets, s.exploration, s.improvement_rate, prior)
        else:
            selector = SweepSelector(m_targets)

        single = m_targets == 1
        best = {"theta": None, "cost": math.inf, "iteration": -1, "k": 0}
        # the guard (module docstring): the last admissible mean, its space and that space's target
        good = {"mean": None, "space": None, "target": -1, "reverted": 0, "guarded": False}

        def local_space(mean, m):
            space = matched(mean, _read_only(self.targets[m].copy()))
            project = getattr(space, "project", None)
            w = np.asarray(space.weights if project is not None else space, dtype=np.float64)
            if w.shape != (dim,):
                raise ValueError(f"matched must return weights of shape ({dim},), got {w.shape}")
            if not np.isfinite(w).all() or (w < 0.0).any() or (w > 1.0).any():
                raise ValueError("matched must return weights in [0, 1]")
            return space, project, w, int(getattr(space, "episodes", 1))

        def step(cem, rng):
            k = best["k"]
            best["k"] += 1
            m = selector.select()
            target = self.targets[m].copy()
            space, project, w, episodes = local_space(cem.distribution.mean, m)
            if getattr(space, "admissible", None) is not None:
                good["guarded"] = True
                if space.admissible or good["mean"] is None:
                    good.update(mean=cem.distribution.mean, space=space, target=m)
                else:   # the last update broke the reference movements: back to the last good mean
                    good["reverted"] += 1
                    cem.recentre(good["mean"])
                    if good["target"] == m:
                        space = good["space"]
                        project, w = space.project, np.asarray(space.weights, dtype=np.float64)
                    else:
                        space, project, w, more = local_space(cem.distribution.mean, m)
                        episodes += more
                        good.update(space=space, target=m)
            if not (w > 0.0).any():  # the mean's trajectory matched nothing: nothing to tune
                selector.update(m, math.nan, np.empty(0))
                return {"target": m, "best_cost": math.nan, "mean_cost": math.nan,
                        "mean_policy_cost": math.nan, "n_active": 0, "n_nonfinite": 0,
                        "episodes": episodes}
            batch, samples = _ask_batch(cem, rng, w, s.evaluate_mean)
            n = samples.shape[0]
            if project is not None:   # perturbations restricted to a subspace (ceps_tuner.protected)
                mean = cem.distribution.mean
                samples[:] = mean + project(samples - mean)
            costs = _costs(evaluate, batch, target[None])[:, 0]
            mean_cost = math.nan
            if s.evaluate_mean:
                mean_cost = target_costs[m] = float(costs[n])
            if single:   # every row is an exact cost of the same episode: keep the best evaluated
                finite = np.where(np.isfinite(costs), costs, np.inf)
                i = int(np.argmin(finite))
                if finite[i] < best["cost"]:
                    best.update(theta=batch[i].copy(), cost=float(finite[i]), iteration=k)
            rec = cem.tell(samples, costs[:n], w, getattr(space, "pool_variance", None))
            selector.update(m, mean_cost, costs[:n])
            return {"target": m, "best_cost": rec.best_cost, "mean_cost": rec.mean_cost,
                    "mean_policy_cost": mean_cost, "n_active": rec.n_active,
                    "n_nonfinite": rec.n_nonfinite, "episodes": costs.size + episodes}

        result = self._loop(step, cem, rng, progress, cancel, episodes0, target_costs, t0,
                            False, on_iteration)
        if good["guarded"] and result.iterations:
            # mu_K itself: admissible, or the last admissible mean (one more space, 1 + n_ref episodes)
            m = int(result.history[-1].target)
            space, _, _, more = local_space(result.theta, m)
            result.total_episodes += more
            if space.admissible is False and good["mean"] is not None:
                result.theta = good["mean"].copy()
                good["reverted"] += 1
        if best["theta"] is not None:
            result.best_theta, result.best_cost = best["theta"], best["cost"]
            result.best_iteration = best["iteration"]
        result.reverted = good["reverted"]
        result.elapsed = time.perf_counter() - t0
        return result
