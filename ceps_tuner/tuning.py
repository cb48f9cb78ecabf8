"""CEPS on the XCSF reaching policy: batched model rollouts as the cost, classifier masks for LCEPS.

`PolicyEvaluator` turns a policy and the plant into the callables the searches take:
    evaluate(thetas (S, D), targets (M, 2)) -> J (S, M): all S x M episodes in one batched rollout,
        episode (s, m) running theta_s on target m (XCSF predict_with_params: matching once per state,
        only matched (state, classifier) pairs evaluated);
    matched(theta (D,), target (2,)) -> w (D,): 1 on the weights of every classifier that matched a
        state of theta's episode to the target, else 0 (the paper's LCEPS weighting).
`tune(...)` runs GCEPS, LCEPS or active LCEPS with a budget and returns the tuned policy and a record.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from arm_sim import ArmParams, parallel, rollout

from .cem import CEMSettings
from .protected import PROTECTED_RATIO, REFERENCE_TOLERANCE, protected_space, reference_admissible
from .search import GCEPS, LCEPS, SearchResult, SearchSettings

METHODS = ("lceps", "gceps", "lceps-active")
#: LCEPS weightings: 'binary' (the paper: 1 if a classifier matched any state of the target's episode),
#: 'share' (ours: the classifier's matches on this episode over its matches on this episode plus the
#: mean policy's episodes to the reference targets, so classifiers every movement uses, near the start,
#: move little and the rest of the workspace keeps its behaviour).
#: 'exclusive' (ours): 1 only on classifiers this episode matched and none of the reference episodes
#: did, so the reference targets' episodes (and their costs) stay exactly as they were.
#: 'protected' (ours, ceps_tuner.protected): every classifier this episode matched, but perturbed only
#: in the directions of its weights that the reference episodes see protected_ratio times less than
#: this one, so the reference movements keep their commands while the shared classifiers still move;
#: its variance is refit per kept direction, a mean that raises the reference costs is undone and
#: the best evaluated sample is kept (see tune and ceps_tuner.protected).
WEIGHTINGS = ("binary", "share", "exclusive", "protected")



@dataclass(frozen=True)
class TuneProfile:
    """The settings of one tuning recipe: LCEPS weighting, search-cost shaping, budget and CEM."""

    weighting: str
    goal_weight: float
    iterations: int
    cem: CEMSettings


#: "default": what measures best (docs/tuning.md): protected LCEPS (every matched classifier moves,
#: only in directions the L movements do not see), the goal-distance term in the search cost
#: (a target nobody reaches yet still has a gradient), elites 0.2, 50 iterations and sigma2_0
#: 0.001: from the default policy it reaches the workspace-edge targets the policy misses within
#: 5 iterations with L unchanged (0.01 and 0.1 start further from the policy and end worse). The
#: paper's settings turn a missed target's J to 0 (the policy learns to stop moving) and, from
#: pi_dagger, make L 134 % worse.  "paper": Marin & Sigaud's (binary mask, rho 0.8, J alone).
TUNE_PROFILES = {
    "default": TuneProfile(weighting="protected", goal_weight=0.2, iterations=50,
                           cem=CEMSettings(n_samples=100, elite_fraction=0.2, sigma2_init=0.001,
                                           sigma2_noise=1e-4)),
    "paper": TuneProfile(weighting="binary", goal_weight=0.0, iterations=20, cem=CEMSettings()),
}


#: Fewest episodes a rollout thread gets: below that a batch is not split (a thread's own
#: per-step Python and start-up would cost more than the second core saves).
MIN_EPISODES_PER_THREAD = 1000


def default_threads() -> int:
    """Rollout threads by default: ADAPTIVE_REACH_THREADS if set, else the CPUs this process may run
    on (1 when pinned to one core, as the per-core benchmarks are)."""
    env = os.environ.get("ADAPTIVE_REACH_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"ADAPTIVE_REACH_THREADS must be a positive integer, got {env!r}") from None
        if n < 1:
            raise ValueError(f"ADAPTIVE_REACH_THREADS must be a positive integer, got {env!r}")
        return n
    return parallel.default_jobs()


def rollout_chunks(s: int, m: int, max_batch: int = 20000, threads: int = 1) -> list[tuple[int, int]]:
    """The parameter-vector ranges [a, b) of batched_rollouts: as few rollouts of at most ~max_batch
    episodes as possible, but at least one per thread when each then keeps MIN_EPISODES_PER_THREAD
    episodes; ranges of (nearly) equal sizes."""
    if s < 1:
        return []
    per = max(1, max_batch // max(1, m))       # parameter vectors per rollout at most
    n = -(-s // per)
    if threads > 1:
        n = max(n, min(threads, s, (s * m) // MIN_EPISODES_PER_THREAD))
    bounds = [s * i // n for i in range(n + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


def batched_rollouts(policy, params: ArmParams, thetas: np.ndarray, targets: np.ndarray,
                     max_batch: int = 20000, threads: Optional[int] = None):
    """Every (theta, target) episode, theta-major, in rollouts of at most ~max_batch episodes.

    Yields (a, b, RolloutResult) for thetas[a:b], each on every target: result row i * M + j is
    thetas[a + i] on targets[j]. threads (None: default_threads()): rollouts run side by side on
    that many threads (the matching kernels release the GIL; numpy's array loops too). Every
    episode is computed on its own, so the results are bit-identical whatever the threads and
    the split (tested)."""
    s, m = thetas.shape[0], targets.shape[0]
    threads = default_threads() if threads is None else max(1, int(threads))
    chunks = rollout_chunks(s, m, max_batch, threads)

    def run(a, b):
        sample = np.repeat(np.arange(b - a), m)
        return rollout(params, policy.with_samples(thetas[a:b], sample), np.tile(targets, (b - a, 1)))

    if threads == 1 or len(chunks) == 1:
        for a, b in chunks:
            yield a, b, run(a, b)
        return
    with ThreadPoolExecutor(max_workers=min(threads, len(chunks)),
                            thread_name_prefix="rollout") as pool:
        futures = [pool.submit(run, a, b) for a, b in chunks]
        try:
            for (a, b), fut in zip(chunks, futures):
                yield a, b, fut.result()
        finally:
            for fut in futures:
                fut.cancel()


class PolicyEvaluator:
    """Scores parameter vectors of an XCSFPolicy with batched in-process rollouts on the plant model."""

    def __init__(self, policy, params: Optional[ArmParams] = None, max_batch: int = 20000,
                 weighting: str = "binary", reference_targets: Optional[np.ndarray] = None,
                 goal_weight: float = 0.0, guard_targets: Optional[np.ndarray] = None,
                 guard_weight: float = 0.0, protected_ratio: float = PROTECTED_RATIO,
                 reference_tolerance: Optional[float] = REFERENCE_TOLERANCE,
                 threads: Optional[int] = None):
        if weighting not in WEIGHTINGS:
            raise ValueError(f"unknown weighting {weighting!r} (one of {', '.join(WEIGHTINGS)})")
        if weighting in ("share", "exclusive", "protected") and reference_targets is None:
            raise ValueError(f"the {weighting!r} weighting needs reference targets (e.g. the learning set L)")
        self.policy = policy
        self.params = params or policy.params
        self.max_batch = int(max_batch)
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self.weighting = weighting
        self.reference_targets = None if reference_targets is None else np.asarray(reference_targets, float)
        self.goal_weight = float(goal_weight)
        self.protected_ratio = float(protected_ratio)
        self.episodes = 0
        # The protected weighting's reference check: the reference movements' costs under the
        # policy's own parameters (where the search starts); a mean whose reference episodes (run
        # anyway to find its space) cost more than reference_tolerance x that is not admissible
        # (None: no check). The baseline is the first space's when that is at the policy's own
        # parameters (LCEPS's first is), else run once (baseline_episodes).
        self.reference_tolerance = None if reference_tolerance is None else float(reference_tolerance)
        self.checks_references = weighting == "protected" and self.reference_tolerance is not None
        self.reference_baseline = None
        self.baseline_episodes = 0
        self._theta_start = policy.get_param_vector().copy()
        # Guard (ours): every candidate also runs on guard_targets, and its search cost grows by
        # guard_weight x the mean increase of J there over the starting policy's (never a bonus), so a
        # search on one target pays for what it breaks elsewhere.
        self.guard_weight = float(guard_weight)
        self.guard_targets = None
        if guard_targets is not None and self.guard_weight > 0:
            self.guard_targets = np.asarray(guard_targets, dtype=float).reshape(-1, 2)
            self.guard_ref = rollout(self.params, policy, self.guard_targets).J

    def evaluate(self, thetas: np.ndarray, targets: np.ndarray) -> np.ndarray:
        thetas = np.asarray(thetas, dtype=float)
        targets = np.asarray(targets, dtype=float).reshape(-1, 2)
        m = targets.shape[0]
        guard = self.guard_targets
        run = targets if guard is None else np.vstack([targets, guard])
        out = np.empty((thetas.shape[0], m))
        for a, b, res in batched_rollouts(self.policy, self.params, thetas, run, self.max_batch,
                                          self.threads):
            n = b - a
            # Search cost: J, plus (optionally) goal_weight times the episode's closest approach to the
            # goal set (m; 0 when it reaches), which gives the sparse reward a gradient when no sample
            # reaches: passing nearer and slower scores better. Reported costs stay the task's J.
            cost = (res.J + self.goal_weight * res.goal_gap).reshape(n, -1)
            out[a:b] = cost[:, :m]
            if guard is not None:
                harm = np.maximum(res.J.reshape(n, -1)[:, m:] - self.guard_ref, 0.0).mean(axis=1)
                out[a:b] += self.guard_weight * harm[:, None]
            self.episodes += res.J.size
        return out

    def episode(self, theta: np.ndarray, target: np.ndarray):
        """One recorded episode of theta on target (RolloutResult)."""
        return rollout(self.params, self.policy.with_samples(theta[None, :], np.zeros(1, dtype=np.int64)),
                       np.asarray(target, dtype=float).reshape(1, 2), record=True)

    def _match_counts(self, theta: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(M, n_classifiers): states of theta's episode to each target that each classifier matched."""
        self.episodes += len(targets)
        return np.array([self.policy.model.match(x).sum(axis=0)
                         for x in self.policy.episode_inputs(theta, targets, self.params)], dtype=float)

    def matched(self, theta: np.ndarray, target: np.ndarray) -> np.ndarray:
        """LCEPS weights w (D,) of theta's episode to target (see WEIGHTINGS); for 'protected' a
        ceps_tuner.protected.LocalSpace (weights and a projection of the perturbations)."""
        target = np.asarray(target, dtype=float).reshape(1, 2)
        if self.weighting == "protected":
            self.episodes += 1 + len(self.reference_targets)   # protected_space's two rollouts
            space = protected_space(self.policy, theta, target, self.reference_targets,
                                    self.protected_ratio, self.params)
            if self.checks_references:
                if self.reference_baseline is None and np.array_equal(theta, self._theta_start):
                    self.reference_baseline = space.reference_costs.copy()
                space.admissible = reference_admissible(space.reference_costs, self._baseline(),
                                                        self.reference_tolerance)
            return space
        own = self._match_counts(theta, target)[0]
        if self.weighting == "binary":
            per_classifier = (own > 0).astype(float)
        else:
            ref = self._match_counts(theta, self.reference_targets).sum(axis=0)
            if self.weighting == "exclusive":
                per_classifier = ((own > 0) & (ref == 0)).astype(float)
            else:
                with np.errstate(invalid="ignore", divide="ignore"):
                    per_classifier = np.where(own > 0, own / (own + ref), 0.0)
        size = self.policy.model.n_out * (self.policy.model.n_in + 1)
        return np.repeat(per_classifier, size)

    def _reference_costs(self, theta: np.ndarray) -> np.ndarray:
        """J (n_ref,) of theta on the reference targets (len(reference_targets) episodes)."""
        ref = self.reference_targets
        self.episodes += len(ref)
        sample = np.zeros(len(ref), dtype=np.int64)
        return rollout(self.params, self.policy.with_samples(np.asarray(theta, dtype=float)[None, :],
                                                             sample), ref).J

    def _baseline(self) -> np.ndarray:
        """The reference costs of the policy's own parameters (run here if no space gave them)."""
        if self.reference_baseline is None:
            self.reference_baseline = self._reference_costs(self._theta_start)
            self.baseline_episodes += len(self.reference_targets)
        return self.reference_baseline

    def admissible(self, theta: np.ndarray) -> bool:
        """Whether theta keeps the reference movements (the protected weighting's reference check;
        len(reference_targets) episodes); True when there is no check."""
        if not self.checks_references:
            return True
        baseline = self._baseline()
        return reference_admissible(self._reference_costs(theta), baseline, self.reference_tolerance)

    def costs(self, theta: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """J (M,) of one theta on each target."""
        return self.evaluate(np.asarray(theta)[None, :], targets)[0]


def tune(policy, method: str, targets: np.ndarray, rng: np.random.Generator,
         iterations: int = 0, time_limit: float = 0.0, cem: Optional[CEMSettings] = None,
         reference_costs: Optional[np.ndarray] = None,
         progress: Optional[Callable] = None, cancel: Optional[Callable[[], bool]] = None,
         var0: Optional[np.ndarray] = None, weighting: str = "binary",
         reference_targets: Optional[np.ndarray] = None,
         goal_weight: float = 0.0, on_iteration: Optional[Callable] = None,
         guard_targets: Optional[np.ndarray] = None, guard_weight: float = 0.0,
         protected_ratio: float = PROTECTED_RATIO,
         reference_tolerance: Optional[float] = REFERENCE_TOLERANCE,
         keep_best: Optional[bool] = None,
         threads: Optional[int] = None) -> tuple[np.ndarray, SearchResult]:
    """Run one search on policy's parameters; returns (theta after, SearchResult). The policy is unchanged.

    method: 'lceps' (sweep over targets), 'lceps-active' (bandit target choice), 'gceps'.
    Budget: iterations and/or time_limit (seconds); 0 = no limit for that one (one must be set).
    weighting, reference_targets: LCEPS weights (see WEIGHTINGS). goal_weight: the search cost is
    J + goal_weight * (closest approach to the goal set, m) so that a target nobody reaches yet still
    has a gradient (0 = the paper's cost). guard_targets, guard_weight: the search cost also pays
    guard_weight x the mean rise of J on guard_targets (see PolicyEvaluator). protected_ratio: the
    'protected' weighting's eigenvalue threshold (ceps_tuner.protected). on_iteration(record,
    mean): see ceps_tuner.search.

    reference_tolerance ('protected' only; None = off): the reference check. The reference
    episodes are run at every mean anyway (to find its space), so their costs come free: a mean
    whose mean J over the reference targets rose by more than reference_tolerance x |its starting
    value| is not admissible, and LCEPS goes back to the last admissible mean
    (SearchResult.reverted counts them); the returned mean is admissible. The Gram protection is
    first order in the commands, while J has a threshold (the reward for entering the goal set): a
    reference episode that only just reached its goal can be tipped out of it by a command change
    of 1e-4, which the check catches. Its baseline is the reference costs of the first space (at
    the policy's own parameters), so it costs no episode.

    keep_best (default: on for 'protected' LCEPS on one target): the result is the evaluated
    parameter vector of lowest search cost (a sample or a mean, SearchResult.best_theta) instead of
    the final mean mu_K when it is cheaper than mu_K (one more episode to cost mu_K) and, with the
    reference check, admissible (len(reference_targets) more episodes). Episodes are deterministic,
    so its cost is exact, not a lucky draw: CEM's mean averages the elites, and where only a few
    samples reach the goal set (a threshold) the average of the elites may not. The extra episodes
    are added to SearchResult.total_episodes.

    threads (None: default_threads()): threads of the batched rollouts (see batched_rollouts; GCEPS
    over many targets uses them, the small batches of LCEPS do not); the result does not depend
    on them.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (one of {', '.join(METHODS)})")
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    if iterations <= 0 and time_limit <= 0:
        raise ValueError("give a budget: iterations > 0 or time_limit > 0")
    cem = cem or CEMSettings()
    search = SearchSettings(max_iterations=int(max(0, iterations)), time_limit=float(max(0.0, time_limit)),
                            target_selection="active" if method == "lceps-active" else "sweep")
    evaluator = PolicyEvaluator(policy, weighting=weighting, reference_targets=reference_targets,
                                goal_weight=goal_weight, guard_targets=guard_targets,
                                guard_weight=guard_weight, protected_ratio=protected_ratio,
                                reference_tolerance=reference_tolerance, threads=threads)
    theta0 = policy.get_param_vector().copy()
    if method == "gceps":
        result = GCEPS(theta0, targets, cem=cem, search=search, var0=var0).run(
            evaluator.evaluate, rng, progress=progress, cancel=cancel, on_iteration=on_iteration)
    else:
        result = LCEPS(theta0, targets, cem=cem, search=search, var0=var0,
                       reference_costs=reference_costs).run(
            evaluator.evaluate, evaluator.matched, rng, progress=progress, cancel=cancel,
            on_iteration=on_iteration)
    theta = result.theta.copy()
    result.total_episodes += evaluator.baseline_episodes   # 0 when LCEPS's first space gave it
    if keep_best is None:
        keep_best = method == "lceps" and weighting == "protected"
    if keep_best and result.best_theta is not None:
        episodes = evaluator.episodes
        if result.best_cost < evaluator.evaluate(theta[None], targets)[0, 0] \
                and evaluator.admissible(result.best_theta):
            theta = result.best_theta.copy()
        result.total_episodes += evaluator.episodes - episodes
    return theta, result


def evaluate_theta(policy, theta: np.ndarray, targets: np.ndarray) -> dict:
    """Mean/std J, success, per-target J of theta on targets (one batched rollout)."""
    evaluator = PolicyEvaluator(policy)
    res = rollout(evaluator.params, policy.with_samples(np.asarray(theta)[None, :],
                                                        np.zeros(len(targets), dtype=np.int64)),
                  np.asarray(targets, dtype=float).reshape(-1, 2))
    return {"J_mean": float(res.J.mean()), "J_std": float(res.J.std()), "success": float(res.reached.mean()),
            "J": res.J.tolist(), "reached": res.reached.tolist(), "duration": res.duration.tolist()}


def evaluate_thetas(policy, thetas: np.ndarray, targets: np.ndarray, threads: Optional[int] = None) -> dict:
    """J (S, M) and reached (S, M) of each of S parameter vectors on each target (batched rollouts on
    threads, see batched_rollouts)."""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    s, m = thetas.shape[0], targets.shape[0]
    J, reached = np.empty((s, m)), np.empty((s, m), dtype=bool)
    for a, b, res in batched_rollouts(policy, policy.params, thetas, targets, threads=threads):
        J[a:b], reached[a:b] = res.J.reshape(b - a, m), res.reached.reshape(b - a, m)
    return {"J": J, "reached": reached}
