"""The reaching task: goal set, cost, target sets and batched episode rollouts.

Notation: k indexes control steps (period dt_c = params.dt_control), u_k (B, 6) the applied command
(clipped to [0, 1]), s_{k+1} the state after the control period.  Per-step cost
    c_k = alpha |u_k|^2 dt_c - beta 1[s_{k+1} in G],   J = sum_k gamma^k c_k,   gamma = exp(-dt_c / tau)
with the goal set G = {|p - p*| <= goal_radius and |dp/dt| <= goal_speed}.  The episode ends on the first
entry into G (the reward is paid once) or after params.max_steps control steps.  Lower J is better.
Effort is the undiscounted sum_k |u_k|^2 dt_c; duration is (steps taken) * dt_c.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .params import ArmParams
from .plant import (PlantState, control_step, hand_kinematics, hand_position, inverse_kinematics,
                    reachable, start_state)

DATA_DIR = Path(__file__).resolve().parent / "data"
TARGET_FILE = DATA_DIR / "target_sets.json"
LEARNING_SEED = 20110712   # the seed of the shipped learning set L
LEARNING_MEAN = (0.0, 0.44)
LEARNING_STD = 0.05
TARGET_A = (0.20, 0.50)
TARGET_B = (-0.30, 0.50)

#: A batched policy: (state, target (B, 2), rows (B,) episode indices, step k) -> commands (B, 6).
Policy = Callable[[PlantState, np.ndarray, np.ndarray, int], np.ndarray]


def in_goal(p: ArmParams, state: PlantState, target: np.ndarray) -> np.ndarray:
    """True (B,) where the hand is within goal_radius of target (B, 2) and slower than goal_speed."""
    return goal_excess(p, state, target)[0]


def goal_excess(p: ArmParams, state: PlantState, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(in goal (B,), gap (B,) in m): how far a state is from the goal set G.

    gap = max(0, distance - goal_radius) + (goal_radius / goal_speed) * max(0, speed - goal_speed):
    0 exactly in G; a speed excess of goal_speed weighs like a distance excess of goal_radius.
    """
    x, y, vx, vy = hand_kinematics(p, state.q, state.qd)
    target = np.asarray(target, dtype=float)
    dx, dy = x - target[..., 0], y - target[..., 1]
    dist2 = dx * dx + dy * dy              # = np.sum((pos - target) ** 2, axis=-1), bit for bit
    speed2 = vx * vx + vy * vy
    inside = (dist2 <= p.goal_radius ** 2) & (speed2 <= p.goal_speed ** 2)
    dist, speed = np.sqrt(dist2), np.sqrt(speed2)
    gap = (np.maximum(dist - p.goal_radius, 0.0)
           + (p.goal_radius / p.goal_speed) * np.maximum(speed - p.goal_speed, 0.0))
    return inside, np.where(inside, 0.0, gap)


def _squared_norms(u: np.ndarray) -> np.ndarray:
    """sum_j u[:, j]^2 (B,), summed column after column: the order of np.sum(u * u, axis=1) on a
    (B, 6) array, in a quarter of its time."""
    uu = u * u
    out = uu[:, 0] + uu[:, 1]
    for j in range(2, uu.shape[1]):
        out += uu[:, j]
    return out


def check_targets(p: ArmParams, targets: np.ndarray) -> np.ndarray:
    """Targets as a finite (B, 2) array inside the workspace; raises ValueError with the reason."""
    t = np.array(targets, dtype=float, ndmin=2)
    if t.ndim != 2 or t.shape[1] != 2:
        raise ValueError(f"targets must have shape (B, 2) or (2,), got {np.shape(targets)}")
    if not np.all(np.isfinite(t)):
        raise ValueError("targets must be finite numbers (got NaN or inf)")
    inverse_kinematics(p, t)   # raises with a clear message if any is unreachable
    return t


# ---------------------------------------------------------------------------------------------------
# Target sets
# ---------------------------------------------------------------------------------------------------
def generate_learning_targets(p: ArmParams, rng: np.random.Generator, n: int = 50) -> np.ndarray:
    """n targets ~ N(LEARNING_MEAN, LEARNING_STD^2 I), unreachable draws rejected; (n, 2) in m."""
    out = []
    while len(out) < n:
        xy = rng.normal(LEARNING_MEAN, LEARNING_STD, size=2)
        if reachable(p, xy):
            out.append(xy)
    return np.array(out)


def random_workspace_targets(p: ArmParams, n: int, rng: np.random.Generator) -> np.ndarray:
    """n targets drawn uniformly over the area of the reachable workspace; (n, 2) in m.

    Rejection sampling in the square of side 2 (l1 + l2) around the shoulder: a draw is kept
    when it lies in the image of the joint ranges (plant.reachable)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    reach = p.l1 + p.l2
    out = np.empty((0, 2))
    while out.shape[0] < n:
        xy = rng.uniform(-reach, reach, size=(2 * (n - out.shape[0]) + 8, 2))
        out = np.concatenate([out, xy[reachable(p, xy)]])
    return out[:n]


def grid_test_targets(p: ArmParams) -> np.ndarray:
    """The test set T: joint-space grid, q1 10 x q2 12 over the ranges, kept where q2 > 10 deg, y > 0."""
    q1 = np.linspace(p.q_min[0], p.q_max[0], 10)
    q2 = np.linspace(p.q_min[1], p.q_max[1], 12)
    qq = np.stack(np.meshgrid(q1, q2, indexing="ij"), axis=-1).reshape(-1, 2)
    xy = hand_position(p, qq)
    keep = (qq[:, 1] > math.radians(10.0)) & (xy[:, 1] > 0.0)
    return xy[keep]


def interleaved_test_targets(p: ArmParams) -> np.ndarray:
    """The set W (80 targets): T's joint grid shifted by half a cell in both joints, with T's rule
    (q2 > 10 deg, y > 0).  Every W target lies between T targets (>= 3.4 cm from each), so W gives
    learning data over the whole workspace that is disjoint from T (issue 7)."""
    q1 = np.linspace(p.q_min[0], p.q_max[0], 10)
    q2 = np.linspace(p.q_min[1], p.q_max[1], 12)
    q1, q2 = (q1[:-1] + q1[1:]) / 2, (q2[:-1] + q2[1:]) / 2
    qq = np.stack(np.meshgrid(q1, q2, indexing="ij"), axis=-1).reshape(-1, 2)
    xy = hand_position(p, qq)
    keep = (qq[:, 1] > math.radians(10.0)) & (xy[:, 1] > 0.0)
    return xy[keep]


def make_target_sets(p: Optional[ArmParams] = None) -> dict[str, np.ndarray]:
    """The target sets in m: {'L': (50, 2), 'T': (94, 2), 'W': (80, 2), 'A': (2,), 'B': (2,)}.

    L is read from the shipped data file (the draw of generate_learning_targets with LEARNING_SEED);
    T is computed from the joint grid; W from the same grid shifted half a cell (ours: learning
    targets over the whole workspace, disjoint from T); A and B are the paper's adaptation targets.
    """
    p = p or ArmParams()
    with open(TARGET_FILE, encoding="utf-8") as fh:
        data = json.load(fh)
    learning = np.asarray(data["L"], dtype=float)
    if learning.shape != (50, 2):
        raise ValueError(f"{TARGET_FILE}: L must hold 50 targets, found shape {learning.shape}")
    return {"L": learning, "T": grid_test_targets(p), "W": interleaved_test_targets(p),
            "A": np.array(TARGET_A), "B": np.array(TARGET_B)}


def write_target_file(p: ArmParams, path: Path = TARGET_FILE) -> None:
    """Regenerate the shipped target file (L from LEARNING_SEED)."""
    learning = generate_learning_targets(p, np.random.default_rng(LEARNING_SEED))
    data = {"description": "Learning set L: 50 reachable targets ~ N((0, 0.44), 0.05^2 I) in m, "
                           f"numpy default_rng({LEARNING_SEED})",
            "seed": LEARNING_SEED, "L": learning.tolist()}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")


def parse_targets(p: ArmParams, spec: str) -> tuple[str, np.ndarray]:
    """A target spec 'L', 'T', 'W', 'A', 'B' or 'X,Y' (m) -> (name, (M, 2) array); ValueError if bad."""
    sets = make_target_sets(p)
    if spec in sets:
        return spec, np.array(sets[spec], ndmin=2)
    try:
        xy = np.array([float(v) for v in spec.split(",")])
    except ValueError:
        raise ValueError(f"target spec {spec!r} is neither L, T, W, A, B nor 'X,Y'") from None
    if xy.shape != (2,):
        raise ValueError(f"target spec {spec!r}: expected two numbers 'X,Y'")
    return spec, check_targets(p, xy)


# ---------------------------------------------------------------------------------------------------
# Rollouts
# ---------------------------------------------------------------------------------------------------
@dataclass
class Trajectories:
    """Recorded episodes, padded to the longest: steps[b] commands, steps[b] + 1 states per episode.

    q, qd (B, K+1, 2); a (B, K+1, 6); hand (B, K+1, 2); u (B, K, 6); rows past an episode's end are NaN.
    """

    q: np.ndarray
    qd: np.ndarray
    a: np.ndarray
    hand: np.ndarray
    u: np.ndarray

    def episode(self, b: int, steps: int) -> dict[str, np.ndarray]:
        """Episode b's arrays cut to its length."""
        return {"q": self.q[b, :steps + 1], "qd": self.qd[b, :steps + 1], "a": self.a[b, :steps + 1],
                "hand": self.hand[b, :steps + 1], "u": self.u[b, :steps]}


@dataclass
class RolloutResult:
    """Per-episode outcome of a batched rollout (all arrays of shape (B,))."""

    J: np.ndarray
    reached: np.ndarray
    steps: np.ndarray
    duration: np.ndarray
    effort: np.ndarray
    final_distance: np.ndarray
    targets: np.ndarray
    trajectories: Optional[Trajectories] = None
    #: closest approach to the goal set over the episode (m, see goal_excess); 0 where reached
    goal_gap: Optional[np.ndarray] = None

    def summary(self) -> dict:
        """Mean/std of J, success rate and mean duration over the batch."""
        return {"J_mean": float(np.mean(self.J)), "J_std": float(np.std(self.J)),
                "success": float(np.mean(self.reached)),
                "duration_mean": float(np.mean(self.duration)), "n": int(self.J.size)}


def rollout(p: ArmParams, policy: Policy, targets: np.ndarray, start: Optional[PlantState] = None,
            record: bool = False, max_steps: Optional[int] = None) -> RolloutResult:
    """Run one episode per target with a batched policy until each reaches the goal or times out.

    targets (B, 2) in m (checked: finite and reachable).  start: a PlantState of batch B or 1 (default:
    the task's start).  The policy is called with the sub-batch of still-running episodes only, as
    ``policy(state, target, rows, k)`` where rows are those episodes' indices in the batch.
    Returns a RolloutResult; with record=True it holds the padded Trajectories.
    """
    targets = check_targets(p, targets)
    n = targets.shape[0]
    if start is None:
        start = start_state(p, 1)
    if start.batch == 1 and n > 1:
        start = PlantState(*(np.repeat(x, n, axis=0) for x in start))
    if start.batch != n:
        raise ValueError(f"start state batch {start.batch} does not match {n} targets")
    k_max = p.max_steps if max_steps is None else int(max_steps)
    dt_c, gamma = p.dt_control, p.gamma
    sub = start.copy()
    q_end = sub.q.copy()
    J = np.zeros(n)
    effort = np.zeros(n)
    steps = np.full(n, k_max, dtype=int)
    reached = np.zeros(n, dtype=bool)
    gap = np.full(n, np.inf)
    if record:
        q_tr = np.full((n, k_max + 1, 2), np.nan)
        qd_tr = np.full((n, k_max + 1, 2), np.nan)
        a_tr = np.full((n, k_max + 1, 6), np.nan)
        u_tr = np.full((n, k_max, 6), np.nan)
        q_tr[:, 0], qd_tr[:, 0], a_tr[:, 0] = sub.q, sub.qd, sub.a
    # The running episodes' rows, targets and sums, kept compact (written back when episodes end).
    rows = np.arange(n)
    t_run, J_run, effort_run, gap_run = targets, J.copy(), effort.copy(), gap.copy()
    disc = 1.0
    for k in range(k_max):
        if rows.size == 0:
            break
        u = np.asarray(policy(sub, t_run, rows, k), dtype=float)
        if u.shape != (rows.size, 6):
            raise ValueError(f"policy returned shape {u.shape}, expected ({rows.size}, 6)")
        if np.isnan(u).any():
            u = np.nan_to_num(u, nan=0.0)
        u = np.clip(u, 0.0, 1.0)
        sub = control_step(p, sub, u)
        e = _squared_norms(u)
        e *= dt_c
        done, g = goal_excess(p, sub, t_run)
        np.minimum(gap_run, g, out=gap_run)
        J_run += disc * (p.alpha * e - p.beta * done)
        effort_run += e
        if record:
            u_tr[rows, k] = u
            q_tr[rows, k + 1], qd_tr[rows, k + 1], a_tr[rows, k + 1] = sub.q, sub.qd, sub.a
        if done.any():
            ended = np.flatnonzero(done)
            finished = rows[ended]
            reached[finished] = True
            steps[finished] = k + 1
            J[finished], effort[finished], gap[finished] = J_run[ended], effort_run[ended], gap_run[ended]
            q_end[finished] = np.take(sub.q, ended, axis=0)
            keep = np.flatnonzero(~done)
            rows = rows[keep]
            sub = sub.take(keep)
            t_run = np.take(t_run, keep, axis=0)
            J_run, effort_run, gap_run = J_run[keep], effort_run[keep], gap_run[keep]
        disc *= gamma
    J[rows], effort[rows], gap[rows] = J_run, effort_run, gap_run
    q_end[rows] = sub.q
    final = np.linalg.norm(hand_position(p, q_end) - targets, axis=1)
    traj = None
    if record:
        hand = hand_position(p, q_tr)
        traj = Trajectories(q_tr, qd_tr, a_tr, hand, u_tr)
    return RolloutResult(J=J, reached=reached, steps=steps, duration=steps * dt_c, effort=effort,
                         final_distance=final, targets=targets, trajectories=traj, goal_gap=gap)


def episode_cost(p: ArmParams, u: np.ndarray, reached_step: Optional[int]) -> float:
    """J of one command sequence u (K, 6) whose state first enters G after step reached_step (1-based)."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    disc = p.gamma ** np.arange(u.shape[0])
    J = float(np.sum(disc * p.alpha * np.sum(u * u, axis=1) * p.dt_control))
    if reached_step is not None:
        J -= p.beta * p.gamma ** (reached_step - 1)
    return J


def open_loop_policy(commands: np.ndarray) -> Policy:
    """A policy replaying one command sequence (K, 6) for every episode (zeros after its end)."""
    commands = np.asarray(commands, dtype=float)

    def policy(state: PlantState, target: np.ndarray, rows: np.ndarray, k: int) -> np.ndarray:
        u = commands[k] if k < commands.shape[0] else np.zeros(6)
        return np.repeat(u[None, :], state.batch, axis=0)

    return policy
