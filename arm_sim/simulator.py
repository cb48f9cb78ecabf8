"""The simulator core behind the arm_sim node: one arm, episodes, command checks, recording.

No ROS here: the node converts messages to the numpy values these methods take and back.  An episode
starts at reset(target); every accepted command advances one control period (params.dt_control); the
episode ends on the first entry into the goal set, at T_max, or when another reset pre-empts it.  Each
episode is recorded to its own bag folder (arm_sim.bags) when a bag directory is set, by an
arm_sim.recorder.BagRecorder: on a thread of its own by default, so serialising, flushing and closing
bags stay off the control loop, or (recorder_process, the node's default) by
arm_sim.recorder.RecorderProcess in a child process.  (BagRecorder stays importable from here.)
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import bags, cdr
from .params import ArmParams
from .perturbation import PlantChange
from .plant import PlantState, control_step, hand_kinematics_single, inverse_kinematics, reachable
from .recorder import BagRecorder, RecorderProcess


@dataclass
class StepReport:
    """What one step (or reset) produced: the new state and, if the episode ended, its summary.

    closed: when this call ended an episode (apply's `finished`, the episode a reset pre-empted), a
    Future resolved with that episode's summary once its bag is closed and complete (at once when not
    recording); None otherwise.
    stamp_ns, state_cdr: when the state was recorded, its stamp and, if the simulator encodes states
    (Simulator.encode_states), the ArmState CDR that went to the bag: the episode's id and target, so
    the very bytes to publish while the episode runs (arm_sim.convert.arm_state_cdr gives the same).
    """

    state: PlantState
    step: int
    in_goal: bool
    finished: Optional[bags.EpisodeSummary] = None
    closed: Optional[Future] = None
    stamp_ns: Optional[int] = None
    state_cdr: Optional[bytes] = None


def _done(summary) -> Future:
    fut = Future()
    fut.set_result(summary)
    return fut


def validate_command(u, n: int = 6) -> tuple[Optional[np.ndarray], str]:
    """(command as a (6,) array, "") if acceptable, else (None, reason)."""
    try:
        arr = np.asarray(u, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None, "command is not a list of numbers"
    if arr.size != n:
        return None, f"command has {arr.size} values, expected {n}"
    lo, hi = arr.min(), arr.max()
    if not (lo >= 0.0 and hi <= 1.0):          # NaN fails both (two reductions: the hot path's check)
        if not np.all(np.isfinite(arr)):
            return None, "command holds NaN or inf"
        return None, f"command outside [0, 1] (min {lo:.3g}, max {hi:.3g})"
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
    background: record on the BagRecorder's thread (the hot path only enqueues; call close() at the
    end); False writes inline, as offline tools and tests may prefer.  fsync: fsync every flushed
    chunk instead of once per bag at its close.  on_error(message): called (from the recorder's
    thread) when recording fails; the loop goes on, see recorder.error.
    encode_states: encode each recorded state's ArmState CDR here (StepReport.state_cdr) and hand the
    bytes to the recorder: for a caller that publishes them (the node), so a state is encoded once,
    not once to publish and again on the recorder's thread.
    recorder_process: with background, write the bags in a child process (arm_sim.recorder.
    RecorderProcess: the same bags, no GIL shared with the loop) instead of on a thread.
    change: a PlantChange of the arm (arm_sim.perturbation) from the start; change_plant() changes it
    later.  `params` is always the plant the arm runs on, `base_params` the nominal one; each episode's
    bag records the plant it ran on (its info's params) and the change (plant_change, plant_base).
    """

    def __init__(self, params: ArmParams, bag_dir: Optional[str | Path] = None,
                 clock: Optional[Callable[[], int]] = None, bag_prefix: str = "sim",
                 background: bool = True, fsync: bool = False,
                 on_error: Optional[Callable[[str], None]] = None, encode_states: bool = False,
                 recorder_process: bool = False, change: Optional[PlantChange] = None):
        self.base_params = params
        self.change = change or PlantChange()
        self.pending_change: Optional[PlantChange] = None
        params = self.change.apply(params)
        self.params = params
        self.encode_states = bool(encode_states)
        self.bag_dir = Path(bag_dir) if bag_dir else None
        self.bag_prefix = bag_prefix
        self.clock = clock or time.time_ns
        q0 = inverse_kinematics(params, np.asarray(params.start_xy, dtype=float)[None, :])
        self.default_q = q0[0]
        self._set_state(PlantState(q0.copy(), np.zeros((1, 2)), np.zeros((1, 6))))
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
        self.recorder = None
        if self.bag_dir is not None and background and recorder_process:
            self.recorder = RecorderProcess(params, fsync=fsync, on_error=on_error)
        elif self.bag_dir is not None:
            self.recorder = BagRecorder(params, background=background, fsync=fsync, on_error=on_error)
        self._recording = False       # the running episode has a bag
        self.bag_path = ""

    # ---- queries ----
    def hand(self) -> np.ndarray:
        """Hand position (2,) now (computed once per state: the node publishes it, the bag records it)."""
        return self._hand

    def hand_velocity(self) -> np.ndarray:
        return self._hand_velocity

    def _set_state(self, state: PlantState) -> None:
        self.state = state
        (q1, q2), (w1, w2) = state.q[0].tolist(), state.qd[0].tolist()
        x, y, vx, vy = hand_kinematics_single(self.params, q1, q2, w1, w2)
        self._hand = np.array([x, y])
        self._hand_velocity = np.array([vx, vy])

    def in_goal(self) -> bool:
        """arm_sim.task.in_goal for this arm, from the kinematics computed once per state (the same
        sums in the same order: test_simulator_in_goal_is_the_task_s checks it on random states)."""
        if not self.running:
            return False
        p, h, v = self.params, self._hand, self._hand_velocity
        dx, dy = float(h[0] - self.target[0]), float(h[1] - self.target[1])
        vx, vy = float(v[0]), float(v[1])
        return dx * dx + dy * dy <= p.goal_radius ** 2 and vx * vx + vy * vy <= p.goal_speed ** 2

    def distance(self) -> float:
        return float(np.linalg.norm(self.hand() - self.target)) if self.running else math.nan

    # ---- the plant ----
    def change_plant(self, change: PlantChange) -> bool:
        """Run the arm as base_params changed by change (PlantChange() restores the nominal arm).

        Idle, the change holds at once; while an episode runs it waits until that episode ends, so
        each episode (and its bag) runs on one plant.  Returns True if it holds now, False if pending.
        """
        if not isinstance(change, PlantChange):
            raise ValueError(f"a plant change must be a PlantChange, got {type(change).__name__}")
        change.apply(self.base_params)                 # a change the base cannot take fails here
        if self.running:
            self.pending_change = change
            return False
        self._set_change(change)
        return True

    def _set_change(self, change: PlantChange) -> None:
        self.pending_change = None
        self.change = change
        self.params = change.apply(self.base_params)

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
        pre, closed = self._end("preempted" if new_target is not None else "cancelled")
        p = self.params                                # a pending plant change holds from here
        self._set_state(PlantState(q_arr[None, :].copy(), qd_arr[None, :].copy(), np.zeros((1, 6))))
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
        goal = self.in_goal()
        stamp, data = self._record_state(goal)
        return StepReport(self.state, self.step, goal, closed=closed, stamp_ns=stamp, state_cdr=data), pre

    def apply(self, u, controller: str = "", policy_version: int = 0) -> StepReport:
        """Advance one control period under command u (6,), which must already be validated."""
        p = self.params
        u = np.asarray(u, dtype=float).reshape(1, 6)
        if self.running:
            if controller:
                self.controller = self.controller or controller
            self.policy_version = int(policy_version) or self.policy_version
            if self._recording:
                self.recorder.command(self.clock(), self.step, u[0].copy(), controller or self.controller,
                                      policy_version)
        self._set_state(control_step(p, self.state, u))
        finished = closed = None
        goal = False
        stamp = data = None
        if self.running:
            e = float(u[0] @ u[0]) * p.dt_control
            goal = self.in_goal()
            self.J += self.discount * (p.alpha * e - p.beta * goal)
            self.effort += e
            self.discount *= p.gamma
            self.step += 1
            stamp, data = self._record_state(goal)
            if goal:
                finished, closed = self._end("reached")
            elif self.step >= p.max_steps:
                finished, closed = self._end("timeout")
        return StepReport(self.state, self.step, goal, finished, closed, stamp, data)

    def end_episode(self, outcome: str) -> Optional[bags.EpisodeSummary]:
        """Finish the running episode (its result recorded and its bag closed, in the background if
        so recorded: recorder.drain() waits); None if none runs."""
        return self._end(outcome)[0]

    def _end(self, outcome: str) -> tuple[Optional[bags.EpisodeSummary], Optional[Future]]:
        """end_episode's (summary, Future resolved with it once the bag is closed); (None, None)."""
        if not self.running:
            return None, None
        p = self.params
        reached = outcome == "reached"
        summary = bags.EpisodeSummary(
            target=self.target.copy(), cost=self.J, effort=self.effort, duration=self.step * p.dt_control,
            reached=reached, steps=self.step, final_distance=self.distance(), controller=self.controller,
            policy_version=self.policy_version, episode_id=self.episode_id,
            missed_deadlines=self.missed_deadlines, bag_path=self.bag_path, outcome=outcome)
        closed = self.recorder.finish(self.clock(), summary) if self._recording else _done(summary)
        self._recording = False
        self.running = False
        if self.pending_change is not None:
            self._set_change(self.pending_change)
        return summary, closed

    def send_records(self) -> None:
        """With a RecorderProcess told to defer (recorder.defer): hand it a due batch of records now
        (the node calls this once a step's state is published)."""
        send = getattr(self.recorder, "send_batch", None)
        if send is not None:
            send()

    def flush_records(self) -> None:
        """Hand records the recorder holds in this process to its writer if they waited long enough
        (RecorderProcess batches a few steps per write; call this from a timer)."""
        flush = getattr(self.recorder, "flush_pending", None)
        if flush is not None:
            flush()

    def continue_ids_after(self, last_id: int) -> None:
        """Number the next episode last_id + 1 (a restarted simulator continues its predecessor's ids)."""
        self._next_id = max(self._next_id, int(last_id) + 1)

    def refuse(self, reason: str) -> None:
        self.refused += 1
        self.last_refusal = reason

    def close(self) -> Optional[bags.EpisodeSummary]:
        """End a running episode as aborted, write out what is queued, close the bag and stop the
        recorder's thread; returns the aborted episode's summary (None if none ran)."""
        summary = self.end_episode("aborted")
        if self.recorder is not None:
            self.recorder.close()
        return summary

    # ---- recording ----
    def _open_bag(self) -> None:
        self.bag_path = ""
        if self.bag_dir is None:
            return
        name = bags.episode_dirname(f"{self.bag_prefix}_{time.strftime('%Y%m%d_%H%M%S')}",
                                    self.episode_id, self.target)
        path = self.bag_dir / name
        info = {"controller": self.controller, "policy_version": self.policy_version,
                "episode_id": self.episode_id, "target": self.target.tolist(), "recorder": "arm_sim",
                "plant_change": self.change.to_dict()}
        if not self.change.is_identity:
            # The plant this episode runs on (the writer's own params are the nominal ones)
            info["params"] = self.params.to_dict()
            info["plant_base"] = self.base_params.to_dict()
        self.recorder.open(path, info, self.clock())
        self._recording = True
        self.bag_path = str(path)

    def _record_state(self, goal: bool) -> tuple[Optional[int], Optional[bytes]]:
        """Record the state (of a running episode); (its stamp, its ArmState CDR if encode_states), or
        (None, None) when not recording."""
        if not self._recording:
            return None, None
        s = self.state
        t_ns = self.clock()
        data = None
        if self.encode_states:
            data = cdr.encode_arm_state(t_ns, s.q[0], s.qd[0], s.a[0], self._hand, self._hand_velocity,
                                        self.target, self.episode_id, self.step, goal)
        self.recorder.state(t_ns, self.step, s.q[0].copy(), s.qd[0].copy(), s.a[0].copy(),
                            self._hand, self._hand_velocity, goal, data)
        return t_ns, data
