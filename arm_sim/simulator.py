"""The simulator core behind the arm_sim node: one arm, episodes, command checks, recording.

No ROS here: the node converts messages to the numpy values these methods take and back.  An episode
starts at reset(target); every accepted command advances one control period (params.dt_control); the
episode ends on the first entry into the goal set, at T_max, or when another reset pre-empts it.  Each
episode is recorded to its own bag folder (arm_sim.bags) when a bag directory is set.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import bags
from .params import ArmParams
from .plant import PlantState, control_step, hand_position, hand_velocity, inverse_kinematics, reachable
from .task import in_goal


@dataclass
class StepReport:
    """What one step (or reset) produced: the new state and, if the episode ended, its summary."""

    state: PlantState
    step: int
    in_goal: bool
    finished: Optional[bags.EpisodeSummary] = None


def validate_command(u, n: int = 6) -> tuple[Optional[np.ndarray], str]:
    """(command as a (6,) array, "") if acceptable, else (None, reason)."""
    try:
        arr = np.asarray(u, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None, "command is not a list of numbers"
    if arr.size != n:
        return None, f"command has {arr.size} values, expected {n}"
    if not np.all(np.isfinite(arr)):
        return None, "command holds NaN or inf"
    if np.any(arr < 0.0) or np.any(arr > 1.0):
        return None, f"command outside [0, 1] (min {arr.min():.3g}, max {arr.max():.3g})"
    return arr, ""


def validate_target(p: ArmParams, xy) -> tuple[Optional[np.ndarray], str]:
    """(target as a (2,) array, "") if finite and reachable, else (None, reason)."""
    try:
        arr = np.asarray(xy, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None, "target is not a pair of numbers"
    if arr.size != 2:
        return None, f"target has {arr.size} coordinates, expected 2 (x, y)"
    if not np.all(np.isfinite(arr)):
        return None, "target holds NaN or inf"
    if not reachable(p, arr):
        try:
            inverse_kinematics(p, arr[None, :])
        except ValueError as exc:
            return None, str(exc)
    return arr, ""


class Simulator:
    """One simulated arm with episode bookkeeping and recording.

    clock: a function returning the time in ns for recorded stamps (default: wall clock).
    bag_dir: where episode bags go (None: no recording).
    """

    def __init__(self, params: ArmParams, bag_dir: Optional[str | Path] = None,
                 clock: Optional[Callable[[], int]] = None, bag_prefix: str = "sim"):
        self.params = params
        self.bag_dir = Path(bag_dir) if bag_dir else None
        self.bag_prefix = bag_prefix
        self.clock = clock or time.time_ns
        q0 = inverse_kinematics(params, np.asarray(params.start_xy, dtype=float)[None, :])
        self.default_q = q0[0]
        self.state = PlantState(q0.copy(), np.zeros((1, 2)), np.zeros((1, 6)))
        self.episode_id = 0
        self._next_id = 1
        self.target = np.full(2, math.nan)
        self.running = False
        self.step = 0
        self.J = 0.0
        self.effort = 0.0
        self.discount = 1.0
        self.controller = ""
        self.policy_version = 0
        self.missed_deadlines = 0
        self.refused = 0
        self.last_refusal = ""
        self._writer: Optional[bags.EpisodeBagWriter] = None
        self.bag_path = ""

    # ---- queries ----
    def hand(self) -> np.ndarray:
        return hand_position(self.params, self.state.q)[0]

    def hand_velocity(self) -> np.ndarray:
        return hand_velocity(self.params, self.state.q, self.state.qd)[0]

    def in_goal(self) -> bool:
        if not self.running:
            return False
        return bool(in_goal(self.params, self.state, self.target[None, :])[0])

    def distance(self) -> float:
        return float(np.linalg.norm(self.hand() - self.target)) if self.running else math.nan

    # ---- episode control ----
    def reset(self, target=None, q=None, qd=None, controller: str = "", policy_version: int = 0
              ) -> tuple[StepReport, Optional[bags.EpisodeSummary]]:
        """Put the arm at rest at the default start (or q, qd) and start an episode if target is given.

        Returns (report of the new state, summary of a pre-empted running episode or None).
        Raises ValueError for an unreachable or non-finite target or start state.
        """
        p = self.params
        new_target = None
        if target is not None and np.all(np.isfinite(np.asarray(target, dtype=float))):
            new_target, reason = validate_target(p, target)
            if new_target is None:
                raise ValueError(reason)
        if q is None:
            q_arr = self.default_q.copy()
            qd_arr = np.zeros(2)
        else:
            q_arr = np.asarray(q, dtype=float).reshape(-1)
            qd_arr = np.zeros(2) if qd is None else np.asarray(qd, dtype=float).reshape(-1)
            if q_arr.size != 2 or qd_arr.size != 2 or not np.all(np.isfinite(np.r_[q_arr, qd_arr])):
                raise ValueError("start state must be two finite angles and two finite velocities")
            if np.any(q_arr < p.q_min_array) or np.any(q_arr > p.q_max_array):
                raise ValueError("start angles outside the joint ranges")
        pre = self.end_episode("preempted" if new_target is not None else "cancelled") if self.running else None
        self.state = PlantState(q_arr[None, :].copy(), qd_arr[None, :].copy(), np.zeros((1, 6)))
        self.step = 0
        self.J = self.effort = 0.0
        self.discount = 1.0
        self.missed_deadlines = 0
        if new_target is not None:
            self.target = new_target
            self.running = True
            self.episode_id = self._next_id
            self._next_id += 1
            self.controller = controller
            self.policy_version = int(policy_version)
            self._open_bag()
        else:
            self.target = np.full(2, math.nan)
            self.running = False
            self.episode_id = 0
        self._record_state()
        return StepReport(self.state, self.step, self.in_goal()), pre

    def apply(self, u, controller: str = "", policy_version: int = 0) -> StepReport:
        """Advance one control period under command u (6,), which must already be validated."""
        p = self.params
        u = np.asarray(u, dtype=float).reshape(1, 6)
        if self.running:
            if controller:
                self.controller = self.controller or controller
            self.policy_version = int(policy_version) or self.policy_version
            if self._writer is not None:
                self._writer.command(self.clock(), self.step, u[0], controller or self.controller,
                                     policy_version)
        self.state = control_step(p, self.state, u)
        finished = None
        goal = False
        if self.running:
            e = float(u[0] @ u[0]) * p.dt_control
            goal = self.in_goal()
            self.J += self.discount * (p.alpha * e - p.beta * goal)
            self.effort += e
            self.discount *= p.gamma
            self.step += 1
            self._record_state()
            if goal:
                finished = self.end_episode("reached")
            elif self.step >= p.max_steps:
                finished = self.end_episode("timeout")
        return StepReport(self.state, self.step, goal, finished)

    def end_episode(self, outcome: str) -> Optional[bags.EpisodeSummary]:
        """Finish the running episode (result recorded, bag closed); None if none runs."""
        if not self.running:
            return None
        p = self.params
        reached = outcome == "reached"
        summary = bags.EpisodeSummary(
            target=self.target.copy(), cost=self.J, effort=self.effort, duration=self.step * p.dt_control,
            reached=reached, steps=self.step, final_distance=self.distance(), controller=self.controller,
            policy_version=self.policy_version, episode_id=self.episode_id,
            missed_deadlines=self.missed_deadlines, bag_path=self.bag_path, outcome=outcome)
        if self._writer is not None:
            self._writer.result(self.clock(), summary)
            self._writer.close()
            self._writer = None
        self.running = False
        return summary

    def refuse(self, reason: str) -> None:
        self.refused += 1
        self.last_refusal = reason

    def close(self) -> None:
        """End a running episode as aborted and close its bag."""
        if self.running:
            self.end_episode("aborted")

    # ---- recording ----
    def _open_bag(self) -> None:
        self.bag_path = ""
        if self.bag_dir is None:
            return
        name = bags.episode_dirname(f"{self.bag_prefix}_{time.strftime('%Y%m%d_%H%M%S')}",
                                    self.episode_id, self.target)
        path = self.bag_dir / name
        self._writer = bags.EpisodeBagWriter(
            path, self.params, {"controller": self.controller, "policy_version": self.policy_version,
                                "episode_id": self.episode_id, "target": self.target.tolist(),
                                "recorder": "arm_sim"}, flush_every=20)
        self._writer.info(self.clock())
        self.bag_path = str(path)

    def _record_state(self) -> None:
        if self._writer is None:
            return
        self._writer.state(self.clock(), self.step, self.state.q[0], self.state.qd[0], self.state.a[0],
                           self.hand(), self.hand_velocity(), self.in_goal())
