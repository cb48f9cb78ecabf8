"""The tuner's watch on the arm, live: notice that real episodes cost other than the model
predicts, identify the changed arm from those episodes' bags, adapt the policy on the identified
model and judge the real check episodes (no ROS here; ceps_tuner.node runs the episodes and
publishes).

1. `DriftMonitor.observe` takes each /arm/episode_result of the policy node and predicts its cost
   in-process: the same target, the tuner's weights of the same policy version, on the arm the
   tuner believes in (the nominal arm until a change has been identified and adapted to).  In
   lockstep the prediction is exact; an episode whose real cost differs from it by more than
   `tolerance` is a mismatch, and `episodes` mismatches in a row say the arm is not the one the
   model assumes (a single odd episode, e.g. one whose parameters changed mid-way, does not).
   Both directions count: a model that is wrong is wrong for the search either way.
2. `episodes_of` reads those episodes' bags (the result's bag_path: the states and the commands the
   simulator applied; never the change it recorded, which is the truth).
3. `propose` identifies the arm from them (arm_sim.identify) and searches the output adapter of
   reach_cli.adaptation on the identified model over a subset of L (virtual rollouts), from the
   best on the model of: the running policy, and the inverse map of the identified force scales
   and damping relative to the arm believed so far.  It returns the candidate with its predicted
   costs on the check targets: the mismatching episodes' targets, whose real cost under the
   running version is already known, so the check needs no "before" episodes.
4. `judge` accepts the candidate only if its real check episodes cost less than the running
   version's did there and reach at least as many of those targets as the running version reached,
   and at least min_success of those it reached on the believed arm.  The node then saves and
   publishes it as an ordinary version (ceps_tuner.online.OnlineAdapter.accept) and the monitor
   adopts the identified arm as its model.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from arm_sim import ArmParams, bags, make_target_sets, rollout
from arm_sim.identify import IdentificationResult, NotIdentifiable, identify
from arm_sim.perturbation import MAX_DAMPING_SCALE, MAX_FORCE_SCALE, PlantChange

from . import adaptation as ad

#: Outcomes whose cost is a whole episode's (a pre-empted or cancelled one stopped part-way).
WHOLE_OUTCOMES = ("reached", "timeout")


@dataclass(frozen=True)
class DriftSettings:
    """The live loop's settings (the tuner node's drift.* parameters).

    tolerance: |real - predicted| J beyond which an episode is a mismatch (J of L is about
    -0.008; a 1 kg payload moves it by +0.006, damping x2 by +0.001; lockstep predictions are
    exact to 1e-12); episodes: mismatches in a row that start an adaptation; identify_episodes:
    the most recent mismatching episodes kept for identification; iterations, samples,
    search_targets: the search on the identified model (CEM iterations, candidates per iteration,
    L targets spread over L: 10 of 50 gives L's J within 6 % of NOPS's on the four tested changes
    in 12-16 s, where all 50 take five times as long for 1-2 % more); check_episodes: real
    episodes checking a candidate (the most recent mismatching targets); min_success,
    max_candidates: as reach_cli.adaptation."""

    tolerance: float = field(default=1e-3, metadata={
        "description": "an episode whose real J differs from the model's prediction by more "
                       "than this is a mismatch"})
    episodes: int = field(default=3, metadata={
        "description": "mismatching episodes in a row that start an adaptation to a changed arm"})
    identify_episodes: int = field(default=10, metadata={
        "description": "the most recent mismatching episodes whose bags identify the arm"})
    iterations: int = field(default=15, metadata={
        "description": "CEM iterations on the identified model"})
    samples: int = field(default=50, metadata={"description": "candidates per CEM iteration"})
    search_targets: int = field(default=10, metadata={
        "description": "L targets (spread over L) the search scores candidates on"})
    check_episodes: int = field(default=5, metadata={
        "description": "real episodes checking a candidate (the most recent mismatching targets)"})
    min_success: float = field(default=0.95, metadata={
        "description": "a candidate must reach this share of the check targets the policy "
                       "reached before"})
    max_candidates: int = field(default=2, metadata={
        "description": "candidates per adaptation at most (a rejected one adds its episodes to "
                       "the data)"})

    def __post_init__(self):
        if not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"drift.tolerance must be > 0, got {self.tolerance!r}")
        for name, low in (("episodes", 1), ("identify_episodes", 1), ("iterations", 1),
                          ("samples", 2), ("search_targets", 1), ("check_episodes", 1),
                          ("max_candidates", 1)):
            value = getattr(self, name)
            if int(value) != value or value < low:
                raise ValueError(f"drift.{name} must be an integer >= {low}, got {value!r}")
        if not 0.0 <= self.min_success <= 1.0:
            raise ValueError(f"drift.min_success must be in [0, 1], got {self.min_success!r}")
        if self.identify_episodes < self.episodes:
            raise ValueError(f"drift.identify_episodes ({self.identify_episodes}) must be >= "
                             f"drift.episodes ({self.episodes}): the episodes that start an "
                             f"adaptation identify the arm")


@dataclass
class Observation:
    """One real episode of the running version and what the model predicted for it."""

    episode_id: int
    target: np.ndarray
    policy_version: int
    cost: float
    reached: bool
    predicted: float
    predicted_reached: bool
    bag_path: str

    @property
    def excess(self) -> float:
        """real - predicted cost (> 0: the episode cost more than the model said)."""
        return self.cost - self.predicted


class DriftMonitor:
    """Compares each real episode of the running version with the model's prediction.

    base: the nominal arm (the policy's plant parameters); the model is base changed by `change`,
    the arm identified and adapted to so far (none at first)."""

    def __init__(self, base: ArmParams, settings: DriftSettings = DriftSettings(),
                 controller: str = "policy"):
        self.base = base
        self.settings = settings
        self.controller = controller
        self.change = PlantChange()
        self.model = base
        self.streak: list[Observation] = []
        self.observed = 0
        self.last: Optional[Observation] = None

    def adopt(self, change: PlantChange) -> None:
        """The arm is now believed to be base changed by change (after a version adapted to it)."""
        self.change = change
        self.model = change.apply(self.base)
        self.streak.clear()

    def reset(self) -> None:
        """Forget the current run of mismatches (an adaptation used them, or gave up on them)."""
        self.streak.clear()

    def predict(self, policy, target: np.ndarray) -> tuple[float, bool]:
        """The model's (cost, reached) of policy's episode to target."""
        res = rollout(self.model, policy, np.asarray(target, dtype=float).reshape(1, 2))
        return float(res.J[0]), bool(res.reached[0])

    def observe(self, policy, *, episode_id: int, target, cost: float, reached: bool,
                controller: str, policy_version: int, outcome: str,
                bag_path: str = "") -> Optional[list]:
        """One /arm/episode_result.  Returns the mismatching episodes (the most recent
        identify_episodes of the run) once `episodes` of them came in a row, else None.

        Only whole episodes of the policy node's controller whose version is policy's are compared
        (another version's weights are not the tuner's to predict)."""
        if controller != self.controller or outcome not in WHOLE_OUTCOMES:
            return None
        if not math.isfinite(cost):
            return None
        if int(policy_version) != int(policy.version):
            return None
        target = np.asarray(target, dtype=float).reshape(2)
        try:
            predicted, predicted_reached = self.predict(policy, target)
        except ValueError:                        # a target outside the model's workspace
            return None
        obs = Observation(int(episode_id), target, int(policy_version), float(cost), bool(reached),
                          predicted, predicted_reached, str(bag_path))
        self.observed += 1
        self.last = obs
        if abs(obs.excess) > self.settings.tolerance:
            self.streak.append(obs)
            del self.streak[:-self.settings.identify_episodes]
        else:
            self.streak.clear()
        if len(self.streak) >= self.settings.episodes:
            return list(self.streak)
        return None


# ------------------------------------------------------------------------------------------------
# Identification data
# ------------------------------------------------------------------------------------------------
def episodes_of(observations: Sequence) -> list:
    """The recorded episodes (bags.Episode) of observations (anything with episode_id and
    bag_path); NotIdentifiable if one was not recorded or its bag does not hold it whole."""
    out = []
    for o in observations:
        if not o.bag_path:
            raise NotIdentifiable(f"episode {o.episode_id} was not recorded (the simulator's "
                                  f"bag_dir is empty): no data to identify the arm from")
        try:
            found = bags.read_episodes(o.bag_path, complete_only=True, allow_damaged=False)
            eps = [e for e in found if e.episode_id == o.episode_id]
        except (bags.BagError, OSError) as exc:
            raise NotIdentifiable(f"episode {o.episode_id}'s bag {o.bag_path}: {exc}") from None
        if not eps:
            raise NotIdentifiable(f"episode {o.episode_id} is not whole in its bag {o.bag_path}")
        out.append(eps[0])
    return out


# ------------------------------------------------------------------------------------------------
# The candidate
# ------------------------------------------------------------------------------------------------
@dataclass
class ChangedArmCandidate:
    """A version proposed for the identified arm, before its real check."""

    theta: np.ndarray
    phi: np.ndarray
    base_version: int
    identification: IdentificationResult
    start: str                          # where the search started
    model_cost: float                   # search cost of theta on the identified model
    check_targets: np.ndarray           # (C, 2)
    before_costs: np.ndarray            # (C,) real costs of the running version there
    before_reached: np.ndarray          # (C,) bool
    expected_reached: np.ndarray        # (C,) bool: the running version's, on the model
    predicted_costs: np.ndarray         # (C,) theta's on the identified model
    virtual_episodes: int
    search: list = field(default_factory=list)
    elapsed: float = 0.0

    @property
    def cost_before(self) -> float:
        return float(np.mean(self.before_costs))

    @property
    def predicted_cost(self) -> float:
        return float(np.mean(self.predicted_costs))


def check_observations(streak: Sequence[Observation], settings: DriftSettings) -> list:
    """The observations whose targets check a candidate: the most recent check_episodes."""
    return list(streak)[-int(settings.check_episodes):]


def search_targets(base: ArmParams, n: int) -> np.ndarray:
    """n targets spread over L (every len(L)/n-th, L itself if n >= len(L))."""
    return ad.spread_targets(make_target_sets(base)["L"], int(n))


def relative_change(believed: PlantChange, new: PlantChange) -> PlantChange:
    """The force scales and damping of new relative to believed (payload left out: the adapter's
    start does not use it), clipped into PlantChange's ranges."""
    f_old = np.maximum(believed.force_scale_array, 1e-6)
    d_old = max(believed.damping_scale, 1e-6)
    force = np.clip(new.force_scale_array / f_old, 0.0, MAX_FORCE_SCALE)
    damping = float(np.clip(new.damping_scale / d_old, 0.0, MAX_DAMPING_SCALE))
    return PlantChange(force_scale=tuple(force), damping_scale=damping)


def same_arm(a: IdentificationResult, believed: PlantChange, min_difference: float = 1e-3) -> bool:
    """True when the estimate is within three standard errors (and min_difference) of the arm
    believed so far: the mismatch is not a change of the arm the model could learn."""
    diff = np.abs(a.change.vector() - believed.vector())
    return bool(np.all(diff <= np.maximum(3.0 * a.std_error, min_difference)))


def propose(policy, monitor: DriftMonitor, episodes: list, check: Sequence[Observation],
            rng: np.random.Generator, settings: DriftSettings = DriftSettings(),
            phi_start: Optional[np.ndarray] = None, progress: Optional[Callable] = None
            ) -> ChangedArmCandidate:
    """Identify the arm from episodes, search the adapter on the identified model; the candidate
    and its predicted costs on the check observations' targets.  NotIdentifiable when the data do
    not determine the arm, or when the estimate is the arm the monitor believes in already."""
    t0 = time.perf_counter()
    ident = identify(monitor.base, episodes)
    if same_arm(ident, monitor.change):
        raise NotIdentifiable(f"the episodes show the arm the model already has "
                              f"({ident.change.describe()}): the mismatch is not a change of "
                              f"the arm")
    model = ad.Arm(policy, ident.params(monitor.base))
    targets = search_targets(monitor.base, settings.search_targets)
    starts = {"the running policy": np.zeros(ad.N_PHI),
              "the identified inverse map": ad.model_based_start(
                  policy, monitor.model, relative_change(monitor.change, ident.change))}
    if phi_start is not None:
        starts["the previous candidate"] = np.asarray(phi_start, dtype=float)
    names = list(starts)
    costs = model.costs(np.stack([starts[n] for n in names]), targets)
    start = names[int(np.argmin(costs))]
    cem = dataclasses.replace(ad.ADAPT_CEM, n_samples=int(settings.samples))
    phi, cost, records = ad.search(model, targets, rng, settings.iterations, phi0=starts[start],
                                   cem=cem, progress=progress)
    check_targets = np.stack([o.target for o in check])
    predicted = model.run(phi, check_targets).J
    return ChangedArmCandidate(
        theta=ad.adapted_theta(policy, phi), phi=phi, base_version=int(policy.version),
        identification=ident, start=start, model_cost=float(cost), check_targets=check_targets,
        before_costs=np.array([o.cost for o in check]),
        before_reached=np.array([o.reached for o in check]),
        expected_reached=np.array([o.predicted_reached for o in check]),
        predicted_costs=np.asarray(predicted, dtype=float), virtual_episodes=model.episodes,
        search=records, elapsed=time.perf_counter() - t0)


def judge(cand: ChangedArmCandidate, costs: Sequence[float], reached: Sequence[bool],
          min_success: float = 0.95) -> tuple[bool, str]:
    """(accepted, why) from the candidate's real check episodes (costs, reached; NaN for an episode
    that did not run whole)."""
    costs = np.asarray(costs, dtype=float)
    reached = np.asarray(reached, dtype=bool)
    n = cand.check_targets.shape[0]
    if costs.shape != (n,) or reached.shape != (n,):
        raise ValueError(f"{n} check episodes expected, got {costs.shape[0]}")
    if not np.all(np.isfinite(costs)):
        return False, f"{int((~np.isfinite(costs)).sum())} of {n} check episodes did not run whole"
    need = max(int(cand.before_reached.sum()),
               math.ceil(min_success * cand.expected_reached.sum() - 1e-9))
    got, mean = int(reached.sum()), float(costs.mean())
    if got < need:
        return False, f"the check episodes reached {got} of {n} targets (needed {need})"
    if not mean < cand.cost_before:
        return False, (f"the check episodes cost {mean:+.5f}, not less than the running version's "
                       f"{cand.cost_before:+.5f}")
    return True, (f"the check episodes cost {mean:+.5f} (running version {cand.cost_before:+.5f}, "
                  f"predicted {cand.predicted_cost:+.5f}), {got} of {n} reached")


# ------------------------------------------------------------------------------------------------
# The identified arm across restarts
# ------------------------------------------------------------------------------------------------
ARM_FILE = "identified_arm.json"


def save_identified_arm(save_dir, version: int, change: PlantChange,
                        ident: IdentificationResult) -> None:
    """Record, next to the saved versions, the arm that version `version` was adapted to (written
    atomically), so a restarted tuner resuming that version predicts with the same model."""
    import json
    import os
    from pathlib import Path
    path = Path(save_dir) / ARM_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"class": "IdentifiedArm", "version": 1,
                               "policy_version": int(version), "change": change.to_dict(),
                               "identification": ident.to_dict()}, indent=1, sort_keys=True))
    os.replace(tmp, path)


def load_identified_arm(save_dir, version: int) -> Optional[PlantChange]:
    """The arm recorded for policy version `version` in save_dir (None if none is, or the file is
    for another version); ValueError for a file that is not one."""
    import json
    from pathlib import Path
    path = Path(save_dir) / ARM_FILE
    if not path.exists():
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not isinstance(d, dict) or d.get("class") != "IdentifiedArm":
        raise ValueError(f"{path}: not an identified arm")
    if int(d.get("policy_version", -1)) != int(version):
        return None
    return PlantChange.from_dict(d["change"])
