"""DAgger (Ross, Gordon & Bagnell 2011): the planner labels the states the learned policy visits.

Round 0 is plain cloning of the demonstrations (the paper's method).  Each later round runs the current
policy closed loop on the learning targets (one batched rollout), picks visited states (every state of
the final approach, where cloning fails, and a thinned sample of the rest, at most `max_states` per
round), has NOPS compute its near-optimal command at each (cold re-plans from those very states, in
parallel worker processes), records those episodes with their labels as bags (labeller "nops"), adds
the pairs to the training set and keeps training the same XCSF on the aggregate (the demonstrations stay
in it).  The policy returned is the best round's (success on the learning targets, then mean J): more
rounds are not always better, the GA keeps reshaping the population.  Work items carry their states,
so labels do not depend on the executor or worker count.

Orchestration across two cores (the planner labels, the learner trains), so it lives above both; no
ROS.  xcsf_policy.dagger keeps these names importable.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from arm_sim import ArmParams, bags, parallel, rollout
from arm_sim.plant import hand_velocity
from arm_sim.task import random_workspace_targets
from nops_planner.nops import relabel
from xcsf_policy.policy import PolicySettings, XCSFPolicy, samples_from_episodes, train_policy


@dataclass(frozen=True)
class RelabelItem:
    index: int
    x: np.ndarray          # planner states (S, 4)
    targets: np.ndarray    # (S, 2)
    params: dict


def relabel_item(item: RelabelItem) -> tuple[int, np.ndarray]:
    """Worker: NOPS commands (S, 6) at the item's states."""
    p = ArmParams.from_dict(item.params)
    return item.index, relabel(p, item.x, item.targets)


@dataclass
class DaggerOutcome:
    policy: XCSFPolicy
    rounds: list = field(default_factory=list)
    labelled_episodes: list = field(default_factory=list)


def select_states(steps: np.ndarray, reached: np.ndarray, approach: int, stride: int,
                  max_states: int, rng: np.random.Generator,
                  closest: Optional[np.ndarray] = None) -> list[np.ndarray]:
    """Per episode, the step indices to label: every `stride`-th state, plus, for an episode that
    failed, the `approach` states around its closest approach to the target (where a recovery is
    needed; default: its last states), thinned at random to at most max_states in all."""
    picks = []
    for b, n in enumerate(steps):
        n = int(n)
        idx = set(range(0, n, stride))
        if not reached[b]:
            centre = n - approach // 2 if closest is None else int(closest[b])
            lo = max(0, min(centre - approach // 2, n - approach))
            idx |= set(range(lo, min(n, lo + approach)))
        picks.append(np.array(sorted(idx), dtype=int))
    total = sum(len(p) for p in picks)
    if total > max_states:
        keep = rng.choice(total, size=max_states, replace=False)
        mask = np.zeros(total, dtype=bool)
        mask[keep] = True
        out, at = [], 0
        for p in picks:
            out.append(p[mask[at:at + len(p)]])
            at += len(p)
        picks = out
    return picks


def dagger_round(policy: XCSFPolicy, targets: np.ndarray, rng: np.random.Generator, executor,
                 max_states: int = 400, approach: int = 30, stride: int = 8, first_id: int = 1,
                 show: bool = True) -> tuple[list, dict]:
    """One round: roll out, select, relabel; returns (labelled Episodes, round statistics)."""
    p = policy.params
    res = rollout(p, policy, targets, record=True)
    tr = res.trajectories
    dist = np.linalg.norm(tr.hand - targets[:, None, :], axis=2)
    closest = np.nanargmin(np.where(np.isnan(dist), np.inf, dist), axis=1)
    picks = select_states(res.steps, res.reached, approach, stride, max_states, rng, closest=closest)
    items = []
    for b, idx in enumerate(picks):
        if idx.size:
            x = np.concatenate([tr.q[b, idx], tr.qd[b, idx]], axis=1)
            items.append(RelabelItem(b, x, np.repeat(targets[b][None], idx.size, axis=0), p.to_dict()))
    t0 = time.perf_counter()
    labels = dict(parallel.run_items(relabel_item, items, executor, f"NOPS relabelling "
                                     f"({sum(len(i.x) for i in items)} states)", show=show))
    elapsed = time.perf_counter() - t0
    episodes = []
    for b, idx in enumerate(picks):
        if not idx.size:
            continue
        q, qd = tr.q[b, idx], tr.qd[b, idx]
        # A labelled "episode" holds the visited states (not consecutive) with the planner's labels.
        eid = first_id + b
        episodes.append(bags.Episode(
            episode_id=eid, target=targets[b].copy(), controller="policy", policy_version=policy.version,
            t=idx * p.dt_control, q=q, qd=qd, a=tr.a[b, idx], hand=tr.hand[b, idx],
            hand_velocity=hand_velocity(p, q, qd), u=tr.u[b, idx],
            labels=labels[b], labeller="nops",
            info={"kind": "dagger_relabel", "steps": idx.tolist()}))
    stats = {"success_L": float(res.reached.mean()), "J_mean_L": float(res.J.mean()),
             "J_std_L": float(res.J.std()), "planner_calls": int(sum(len(i.x) for i in items)),
             "relabel_time_s": elapsed}
    return episodes, stats


def _labelled_round(p: ArmParams, policy, targets, rng, executor, r: int, first_id: int,
                    max_states: int, show: bool, aggregate: list, outcome: DaggerOutcome,
                    relabel_out: Optional[str]) -> dict:
    """Round r of a DAgger loop: dagger_round's labels join the aggregate and the outcome, and go
    to relabel_out/round_NN as bags when given; returns the round's statistics."""
    labelled, stats = dagger_round(policy, targets, rng, executor, max_states=max_states,
                                   first_id=first_id, show=show)
    aggregate.extend(labelled)
    outcome.labelled_episodes.extend(labelled)
    if relabel_out:
        out = Path(relabel_out) / f"round_{r:02d}"
        for e in labelled:
            bags.write_episode(out / bags.episode_dirname("relabel", e.episode_id, e.target), p, e)
    return stats


def run_dagger(p: ArmParams, demos, rounds: int, profile: str = "default", iterations: Optional[int] = None,
               seed: int = 0, jobs: int = 1, scheduler: Optional[str] = None,
               relabel_out: Optional[str] = None, targets: Optional[np.ndarray] = None,
               iterations_per_round: Optional[int] = None, max_states: int = 400,
               settings: Optional[PolicySettings] = None, show: bool = True,
               on_round: Optional[Callable[[dict, XCSFPolicy], None]] = None,
               xcsf_params=None) -> DaggerOutcome:
    """Plain cloning, then `rounds` DAgger rounds on the demos' targets (or `targets`)."""
    rng = np.random.default_rng(seed)
    targets = np.array([e.target for e in demos]) if targets is None else np.asarray(targets)
    t0 = time.perf_counter()
    policy = train_policy(p, demos, profile=profile, iterations=iterations, rng=rng, settings=settings,
                          xcsf_params=xcsf_params, provenance={"seed": seed, "dagger_rounds": rounds})
    train_time = time.perf_counter() - t0
    per_round = iterations_per_round or max(20_000, (iterations or 200_000) // 2)
    aggregate = list(demos)
    outcome = DaggerOutcome(policy)
    best, best_key, best_round = None, None, 0
    executor = parallel.make_executor(jobs, scheduler)
    try:
        for r in range(rounds + 1):
            stats = {"planner_calls": 0, "relabel_time_s": 0.0}
            if r > 0:
                stats = _labelled_round(p, policy, targets, rng, executor, r, 1000 * r + 1, max_states,
                                        show, aggregate, outcome, relabel_out)
                X, Y = samples_from_episodes(p, policy.settings, aggregate)
                t1 = time.perf_counter()
                policy.model.fit(X, Y, per_round, rng=rng)
                train_time += time.perf_counter() - t1
                policy.provenance["samples"] = int(X.shape[0])
            ev = rollout(p, policy, targets)
            row = {"round": r, "success_L": float(ev.reached.mean()), "J_mean_L": float(ev.J.mean()),
                   "J_std_L": float(ev.J.std()), "samples": int(policy.provenance["samples"]),
                   "planner_calls": stats["planner_calls"], "relabel_time_s": stats["relabel_time_s"]}
            outcome.rounds.append(row)
            # DAgger keeps the best policy of its rounds (Ross et al. pick it on validation): success
            # on the learning targets first, then mean J.
            key = (row["success_L"], -row["J_mean_L"])
            if best_key is None or key > best_key:
                best, best_key, best_round = policy.copy(), key, r
            if on_round is not None:
                on_round(row, policy)
    finally:
        executor.shutdown(wait=True)
    best.provenance.update({"train_time_s": train_time, "dagger": outcome.rounds, "dagger_best_round": best_round})
    outcome.policy = best
    return outcome


def validation_targets(p: ArmParams) -> np.ndarray:
    """The validation set V: 60 targets uniform over the reachable workspace (seed 7), disjoint from
    T in practice (a grid); it chooses DAgger rounds and training settings, T stays held out."""
    return random_workspace_targets(p, 60, np.random.default_rng(7))


def run_workspace_dagger(p: ArmParams, episodes, rounds: int, targets_per_round: int = 200,
                         seed: int = 0, jobs: int = 1, scheduler: Optional[str] = None,
                         relabel_out: Optional[str] = None, max_states: int = 1500,
                         profile: str = "workspace", show: bool = True,
                         on_round: Optional[Callable[[dict, XCSFPolicy], None]] = None,
                         initial: Optional[XCSFPolicy] = None, **train_options) -> DaggerOutcome:
    """DAgger over the reachable workspace, retraining from scratch on the aggregate each round.

    Round 0 trains the profile's recipe on `episodes` (demonstrations and earlier labels). Each
    later round draws `targets_per_round` fresh targets uniformly over the workspace, rolls the
    current policy out to them, has NOPS label up to `max_states` visited states (the final approach
    of every failure, a thinned sample of the rest), and trains a new policy on everything so far
    (the profile's members and condensation rebuild the population; continued training of a joined
    population would not). The round kept is the best on the validation set V (success, then mean
    J); T is never used. train_options go to train_policy (iterations, members, ...). initial:
    round 0's policy when it is already trained (this recipe on these episodes and seed).
    """
    rng = np.random.default_rng(seed)
    V = validation_targets(p)
    aggregate = list(episodes)
    outcome = DaggerOutcome(None)
    best_key = None
    policy = initial                    # round 0's: trained below when not given
    executor = parallel.make_executor(jobs, scheduler)
    try:
        for r in range(rounds + 1):
            stats = {"planner_calls": 0, "relabel_time_s": 0.0}
            if r > 0:
                targets = random_workspace_targets(p, targets_per_round, rng)
                stats = _labelled_round(p, policy, targets, rng, executor, r, 10_000 * r + 1, max_states,
                                        show, aggregate, outcome, relabel_out)
            t0 = time.perf_counter()
            if r == 0 and initial is not None:
                policy = initial
            else:
                policy = train_policy(p, aggregate, profile, rng=np.random.default_rng(seed),
                                      provenance={"seed": seed, "workspace_dagger_round": r},
                                      **train_options)
            train_time = time.perf_counter() - t0
            ev = rollout(p, policy, V)
            row = {"round": r, "success_V": float(ev.reached.mean()), "J_mean_V": float(ev.J.mean()),
                   "samples": int(policy.provenance["samples"]), "planner_calls": stats["planner_calls"],
                   "relabel_time_s": stats["relabel_time_s"], "train_time_s": train_time,
                   "success_rollout": stats.get("success_L")}
            outcome.rounds.append(row)
            key = (row["success_V"], -row["J_mean_V"])
            if best_key is None or key > best_key:
                outcome.policy, best_key = policy, key
            if on_round is not None:
                on_round(row, policy)
    finally:
        executor.shutdown(wait=True)
    outcome.policy.provenance.update({"workspace_dagger": outcome.rounds,
                                      "workspace_dagger_best_round": int(max(
                                          outcome.rounds, key=lambda w: (w["success_V"], -w["J_mean_V"]))["round"])})
    return outcome
