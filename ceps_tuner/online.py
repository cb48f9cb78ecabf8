"""Online adaptation core of the tuner node: one target at a time, candidate, check, accept, persist.

No ROS here.  For a target: score the running theta on the model (cost_before), run the search
(LCEPS by default) for a budget, score the candidate (cost_after); a candidate that does not improve on
the model is rejected.  An improving candidate is then checked by one real episode (the node runs it
through the simulator) and accepted only if that episode also improves on cost_before; an accepted
version is saved atomically (policies/versions/policy_vNNNN.npz) before it is published, so a crash
never leaves a half-written policy and a rejected update leaves the running policy untouched.

Versions: the policy node is their authority.  The adapter learns the running version from it
(observe_running_version, from /policy/version) and numbers a new version past the running one, its
own and every version saved in save_dir (so later runs continue the numbering and never replace a
saved file), within the node's bounds (xcsf_policy.runtime.check_update_bounds).  While its weights are
those of the running version, an update is sparse against it; otherwise (the node runs a version the
adapter did not make) the update carries every weight.  A restarted tuner (the node's resume parameter)
starts from the latest saved version and sends it (every weight) to a policy node running an older one,
so a version saved just before a crash is neither lost nor numbered twice.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from xcsf_policy.files import highest_saved_version
from xcsf_policy.runtime import MAX_ABS_WEIGHT, MAX_VERSION_JUMP, check_update_bounds

from .cem import CEMSettings
from .tuning import METHODS, WEIGHTINGS, PolicyEvaluator, tune


@dataclass
class Candidate:
    """The outcome of tuning for one target (before the real check)."""

    target: np.ndarray
    method: str
    theta: np.ndarray
    base_version: int
    cost_before: float
    cost_after: float
    iterations: int
    elapsed: float
    history: list = field(default_factory=list)
    cancelled: bool = False

    @property
    def improves(self) -> bool:
        return bool(self.cost_after < self.cost_before - 1e-12)


class OnlineAdapter:
    """Holds the tuner's copy of the policy and turns targets into accepted versions."""

    def __init__(self, policy, save_dir: str | Path, cem: Optional[CEMSettings] = None, seed: int = 0,
                 weighting: str = "binary", goal_weight: float = 0.0):
        """weighting, goal_weight: the LCEPS weights and the search-cost shaping (see ceps_tuner.tuning);
        'share' needs the learning targets L, taken from the policy's plant parameters."""
        from arm_sim import make_target_sets
        if weighting not in WEIGHTINGS:
            raise ValueError(f"unknown weighting {weighting!r} (one of {', '.join(WEIGHTINGS)})")
        self.policy = policy
        self.weighting = weighting
        self.goal_weight = float(goal_weight)
        self.reference_targets = make_target_sets(policy.params)["L"] if weighting != "binary" else None
        self.save_dir = Path(save_dir)
        self.cem = cem or CEMSettings()
        self.rng = np.random.default_rng(seed)
        self.lock = threading.Lock()
        self.accepted: list[dict] = []
        self.rejected: list[dict] = []
        #: the policy node's running version (None until heard), and whether the adapter's weights are
        #: that version's (then updates are sparse against it)
        self.node_version: Optional[int] = None
        self.synced = True
        #: the running version the last accepted version's sparse update is against (None: send every
        #: weight, the adapter did not hold the running version's weights)
        self.update_base: Optional[int] = None

    @property
    def version(self) -> int:
        return self.policy.version

    def observe_running_version(self, version: int) -> None:
        """The policy node's running version (its latched /policy/version)."""
        with self.lock:
            self.node_version = int(version)
            self.synced = self.node_version == self.policy.version

    def next_version(self) -> int:
        """The version a newly accepted candidate gets: past the running, the adapter's own and every
        saved version, within the policy node's jump bound."""
        running = self.node_version if self.node_version is not None else self.policy.version
        v = max(self.policy.version, running, highest_saved_version(self.save_dir)) + 1
        return min(v, running + MAX_VERSION_JUMP)

    def model_cost(self, theta: np.ndarray, target: np.ndarray) -> float:
        return float(PolicyEvaluator(self.policy).costs(theta, np.asarray(target).reshape(1, 2))[0])

    def propose(self, target, method: str = "lceps", iterations: int = 20, time_limit: float = 0.0,
                progress: Optional[Callable] = None, cancel: Optional[Callable[[], bool]] = None) -> Candidate:
        """Tune for one target on the model; returns the candidate (the policy itself is unchanged)."""
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}")
        target = np.asarray(target, dtype=float).reshape(2)
        with self.lock:
            theta0 = self.policy.get_param_vector().copy()
            base = self.version
        t0 = time.perf_counter()
        before = self.model_cost(theta0, target)
        theta, result = tune(self.policy, "lceps" if method == "lceps-active" else method, target[None, :],
                             self.rng, iterations=iterations, time_limit=time_limit, cem=self.cem,
                             progress=progress, cancel=cancel, weighting=self.weighting,
                             reference_targets=self.reference_targets, goal_weight=self.goal_weight)
        after = self.model_cost(theta, target)
        if after >= before:
            # The search's mean may end worse than where it started: keep the best evaluated mean.
            best = result.best_mean_theta
            if best is not None:
                best_cost = self.model_cost(best, target)
                if best_cost < after:
                    theta, after = best, best_cost
        return Candidate(target=target, method=method, theta=theta, base_version=base, cost_before=before,
                         cost_after=after, iterations=result.iterations,
                         elapsed=time.perf_counter() - t0,
                         history=[r.__dict__ for r in result.history],
                         cancelled=result.stopped_by == "cancelled")

    def accept(self, cand: Candidate, checked_cost: float) -> tuple[Optional[int], str]:
        """Accept an improving, checked candidate: new version saved atomically; (version, reason)."""
        if not cand.improves:
            self.rejected.append({"target": cand.target.tolist(), "reason": "no model improvement"})
            return None, f"no improvement on the model ({cand.cost_after:+.5f} >= {cand.cost_before:+.5f})"
        if not np.isfinite(checked_cost) or checked_cost >= cand.cost_before:
            self.rejected.append({"target": cand.target.tolist(), "reason": "check episode"})
            return None, f"the check episode did not improve ({checked_cost:+.5f} >= {cand.cost_before:+.5f})"
        with self.lock:
            if self.version != cand.base_version:
                return None, f"the policy moved on (version {self.version}, candidate from {cand.base_version})"
            version = self.next_version()
            running = self.node_version if self.node_version is not None else self.policy.version
            refusal = check_update_bounds(version, running, theta=cand.theta)
            if refusal:
                self.rejected.append({"target": cand.target.tolist(), "reason": refusal})
                return None, f"the policy node would refuse it: {refusal} (|w| <= {MAX_ABS_WEIGHT:g})"
            new = self.policy.copy()
            new.set_param_vector(cand.theta)
            new.version = version
            new.provenance = {**new.provenance, "last_update": {
                "method": cand.method, "target": cand.target.tolist(), "cost_before": cand.cost_before,
                "cost_after": cand.cost_after, "checked_cost": checked_cost, "iterations": cand.iterations}}
            path, n = self.save_dir / f"policy_v{version:04d}.npz", 2
            while path.exists():                   # never replace a saved version
                path, n = self.save_dir / f"policy_v{version:04d}-{n}.npz", n + 1
            path = new.save(path)
            self.update_base = running if self.synced else None
            self.policy = new
        self.accepted.append({"version": new.version, "target": cand.target.tolist(), "path": str(path),
                              "cost_before": cand.cost_before, "cost_after": cand.cost_after,
                              "checked_cost": checked_cost})
        return new.version, f"accepted as version {new.version} ({path})"

    def sparse_update(self, old_theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices, values) where the running theta differs from old_theta."""
        theta = self.policy.get_param_vector()
        idx = np.flatnonzero(theta != old_theta)
        return idx.astype(np.uint32), theta[idx].copy()
