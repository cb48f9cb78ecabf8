"""NOPS against a wall clock: re-plans in a worker thread, falls back to the last plan on a miss.

No ROS here.  In lockstep the planner node simply calls NOPSPlanner.command for every state.  In
realtime a re-plan can take longer than a control period, so DeadlinePlanner.command(state, step) waits
for the re-plan at most `deadline` seconds; if it is not ready, the last finished plan's next command
(its feed-forward plus feedback term at the state reached) is returned and a miss is counted, while the
re-plan goes on and its plan is used from the next step on.  ``fresh`` counts the commands answered
by a re-plan made from that very state within the deadline, ``misses`` (also ``stale``) the others.
The compiled planner's kernels release the GIL, so the waiting thread wakes at its deadline even
while a re-plan is computing.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
from typing import Optional

import numpy as np

from arm_sim import PlantState, start_state

from . import arm_model
from .nops import NOPSPlanner


class DeadlinePlanner:
    """A NOPSPlanner with a control deadline (seconds)."""

    def __init__(self, planner: NOPSPlanner, deadline: float):
        self.planner = planner
        self.deadline = float(deadline)
        self.misses = 0
        self.fresh = 0
        self._pool = cf.ThreadPoolExecutor(max_workers=1)
        self._future: Optional[cf.Future] = None
        self._lock = threading.Lock()
        self._plan = None          # (plan, step the plan's index 0 corresponds to)
        self._last_step = -1

    def reset(self, target: np.ndarray, start: Optional[PlantState] = None) -> None:
        """Start an episode; the first plan (a full duration search, ~1 s) is made now, before the clock
        runs, from start (default: the task's start state)."""
        if self._future is not None:
            self._future.result()          # let a running re-plan finish before the planner is reset
        self._future = None
        p = self.planner.params
        self.planner.reset(target, start=start if start is not None else start_state(p, 1))
        self.misses = 0
        self.fresh = 0
        self._plan = None
        self._last_step = -1

    @property
    def stale(self) -> int:
        """Commands of this episode not answered by a fresh plan in time (= misses)."""
        return self.misses

    def _compute(self, state: PlantState, step: int) -> np.ndarray:
        skipped = step - self._last_step - 1
        if self._last_step >= 0 and skipped > 0:
            self.planner.advance(skipped)       # steps that passed on fallback commands
        u = self.planner.command(state)
        with self._lock:
            plan = self.planner.plan
            if plan is not None:
                self._plan = (plan, step - (self.planner.plan_index - 1))
            self._last_step = step
        return u

    def first_plan(self):
        """The plan made by reset (None before): its index 0 is step 0."""
        return self.planner.plan

    def command(self, state: PlantState, step: int) -> np.ndarray:
        # The plan a miss falls back on is the last one finished when the state arrived (a re-plan
        # finishing between the deadline and the fallback must not change which plan that is).
        snapshot = self._last_plan()
        own = self._future is None
        if own:
            self._future = self._pool.submit(self._compute, state.copy(), int(step))
        try:
            u = self._future.result(timeout=self.deadline)
            self._future = None
            if not own:
                # A late re-plan from an earlier state: its command is stale for this one; the
                # plan it made is the freshest there is.
                self.misses += 1
                return self.fallback(state, step)
            self.fresh += 1
            return u
        except cf.TimeoutError:
            self.misses += 1
            return self.fallback(state, step, snapshot)

    def _last_plan(self):
        """(plan, step of its index 0) of the last finished plan, or None."""
        with self._lock:
            if self._plan is None and self.planner.plan is not None:
                self._plan = (self.planner.plan, 0)
            return self._plan

    def fallback(self, state: PlantState, step: int, plan_at=None) -> np.ndarray:
        """The last plan's command for this step with its feedback gain (zeros if none or past its
        end); plan_at: the (plan, step of its index 0) to use instead of the last finished one."""
        plan_at = plan_at if plan_at is not None else self._last_plan()
        if plan_at is None:
            return np.zeros(6)
        plan, step0 = plan_at
        i = step - step0
        if i < 0 or i >= plan.n_steps:
            return np.zeros(6)
        x = arm_model.pack_state(self.planner.params, state)[0]
        return np.clip(plan.commands[i] + plan.gains[i] @ (x - plan.states[i]), 0.0, 1.0)

    def close(self) -> None:
        self._pool.shutdown(wait=True)
