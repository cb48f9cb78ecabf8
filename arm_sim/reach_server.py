"""Driving the simulator's episodes from a controller node: the Reach action and the /goal topic.

Shared ROS glue of the policy and planner nodes (both are "a controller that reaches a target over
topics"), so each node stays thin: it supplies `start(target)` and `command(state) -> u` and this class
does the rest.  An episode: validate the target -> /arm/reset with the target -> on every /arm/state of
that episode publish the controller's command for that step (works in lockstep and realtime) -> the
simulator's /arm/episode_result ends it.  A new goal (action or /goal) pre-empts the running one;
cancellation is honoured between steps.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.task import Future
from geometry_msgs.msg import PointStamped

from adaptive_reach.action import Reach
from adaptive_reach.msg import ArmState, EpisodeResult, MuscleCommand
from adaptive_reach.srv import ResetArm

from . import convert
from .simulator import validate_target


@dataclass
class _Active:
    episode_id: int
    target: np.ndarray
    done: Future
    command: Callable
    controller: str
    goal_handle: object = None
    started: float = 0.0
    last_step: int = -1
    cancelled: bool = False


class ReachServer:
    """Reach action server + /goal subscriber driving the simulator with a node's controller.

    node: the owning rclpy Node.  controller: its name in commands and bags.  start(target) is called
    when an episode begins (e.g. reset a planner); command(state_dict) -> u (6,) for each state, with
    state_dict from arm_sim.convert.state_arrays.  version() -> the policy version stamped on commands.
    on_result(EpisodeResult) is called for each finished episode of this controller.
    """

    def __init__(self, node, params, controller: str, start: Callable[[np.ndarray], None],
                 command: Callable[[dict], np.ndarray], version: Callable[[], int] = lambda: 0,
                 on_result: Optional[Callable[[EpisodeResult], None]] = None, goal_topic: bool = True,
                 action: bool = True, finalize: Optional[Callable[[EpisodeResult], None]] = None):
        self.node = node
        self.params = params
        self.controller = controller
        self._start = start
        self._command = command
        self._version = version
        self._on_result = on_result
        self._finalize = finalize
        self.active: Optional[_Active] = None
        self.last_state_episode = 0
        self.last_result_episode = -1
        self.command_pub = node.create_publisher(MuscleCommand, "arm/command", convert.RELIABLE)
        self.reset_cli = node.create_client(ResetArm, "arm/reset")
        node.create_subscription(ArmState, "arm/state", self.state_callback, convert.STATE_QOS)
        node.create_subscription(EpisodeResult, "arm/episode_result", self.result_callback, convert.RELIABLE)
        if goal_topic:
            node.create_subscription(PointStamped, "goal", self.goal_callback, convert.RELIABLE)
        self.action = None if not action else ActionServer(node, Reach, f"{node.get_name()}/reach",
                                   execute_callback=self.execute_callback,
                                   goal_callback=self.goal_request_callback,
                                   cancel_callback=lambda _: CancelResponse.ACCEPT,
                                   handle_accepted_callback=self.accepted_callback)

    # ---- goals ----
    def check_target(self, xy) -> tuple[Optional[np.ndarray], str]:
        return validate_target(self.params, xy)

    def goal_request_callback(self, goal):
        target, reason = self.check_target(convert.point_xy(goal.target))
        if target is None:
            self.node.get_logger().warning(f"Reach goal refused: {reason}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def accepted_callback(self, goal_handle):
        goal_handle.execute()

    def goal_callback(self, msg: PointStamped):
        target, reason = self.check_target((msg.point.x, msg.point.y))
        if target is None:
            self.node.get_logger().warning(f"/goal ({msg.point.x:.3f}, {msg.point.y:.3f}) refused: {reason}")
            return
        self.node.get_logger().info(f"/goal ({target[0]:.3f}, {target[1]:.3f}) -> new episode")
        self.node.executor.create_task(self._run_episode(target, None))

    async def execute_callback(self, goal_handle):
        target = convert.point_xy(goal_handle.request.target)
        result_msg, message = await self._run_episode(target, goal_handle)
        res = Reach.Result()
        res.message = message
        if result_msg is not None:
            if self._finalize is not None:
                self._finalize(result_msg)
            res.result = result_msg
        res.success = bool(result_msg is not None and result_msg.reached)
        if goal_handle.is_cancel_requested and result_msg is not None and result_msg.outcome == "cancelled":
            goal_handle.canceled()
        elif result_msg is not None and result_msg.outcome in ("reached", "timeout"):
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return res

    # ---- episodes ----
    def arm_idle(self) -> bool:
        """True when no episode runs on the simulator: its last state is an idle one (episode 0) or
        belongs to an episode whose result has been published."""
        return self.active is None and self.last_state_episode in (0, self.last_result_episode)

    async def run_episode(self, target: np.ndarray, command: Callable[[dict], np.ndarray], controller: str,
                          start: Optional[Callable] = None):
        """One episode with another command function (e.g. the tuner's check of a candidate)."""
        return await self._run_episode(target, None, command=command, controller=controller, start=start)

    async def _run_episode(self, target: np.ndarray, goal_handle, command=None, controller=None, start=None):
        if not self.reset_cli.service_is_ready() and not self.reset_cli.wait_for_service(timeout_sec=0.0):
            waited_from = time.monotonic()
            while not self.reset_cli.service_is_ready() and time.monotonic() - waited_from < 5.0:
                await sleep_async(self.node, 0.05)
            if not self.reset_cli.service_is_ready():
                return None, "the arm_sim node is not running (/arm/reset unavailable)"
        command = command or self._command
        controller = controller or self.controller
        (start or self._start)(target)
        req = ResetArm.Request()
        req.use_default_start = True
        req.target = convert.point(target)
        req.controller = controller
        req.policy_version = int(self._version())
        done = Future()
        # Claim the episode before the reset answers, so this node's previous episode is known pre-empted.
        previous = self.active
        pending = _Active(episode_id=-1, target=target, done=done, command=command, controller=controller,
                          goal_handle=goal_handle, started=time.monotonic())
        self.active = pending
        resp = await self.reset_cli.call_async(req)
        if previous is not None and not previous.done.done():
            previous.done.set_result((None, "preempted by a newer goal"))
        if resp is None or not resp.success:
            if self.active is pending:
                self.active = None
            return None, f"reset refused: {resp.message if resp else 'no answer'}"
        if self.active is not pending:
            return None, "preempted by a newer goal"
        pending.episode_id = int(resp.episode_id)
        self._send(resp.state)
        result_msg, message = await done
        if self.active is pending:
            self.active = None
        return result_msg, message

    def state_callback(self, msg: ArmState):
        self.last_state_episode = int(msg.episode_id)
        act = self.active
        if act is None or act.episode_id < 0 or msg.episode_id != act.episode_id:
            return
        if act.goal_handle is not None and act.goal_handle.is_cancel_requested and not act.cancelled:
            act.cancelled = True
            req = ResetArm.Request()
            req.use_default_start = True
            req.target = convert.point((math.nan, math.nan))
            self.reset_cli.call_async(req)   # ends the episode as "cancelled"; its result closes the goal
            return
        if act.cancelled:
            return
        self._send(msg)

    def _send(self, msg: ArmState):
        act = self.active
        if act is None or msg.step <= act.last_step:
            return
        act.last_step = msg.step
        state = convert.state_arrays(msg)
        u = np.clip(np.asarray(act.command(state), dtype=float), 0.0, 1.0)
        self.command_pub.publish(convert.command_msg(self.node.get_clock().now().to_msg(), u,
                                                     act.controller, self._version(), act.episode_id,
                                                     msg.step))
        if act.goal_handle is not None:
            fb = Reach.Feedback()
            fb.distance = float(np.linalg.norm(state["hand"] - act.target))
            fb.elapsed = float(msg.step * self.params.dt_control)
            fb.step = int(msg.step)
            fb.policy_version = int(self._version())
            act.goal_handle.publish_feedback(fb)

    def result_callback(self, msg: EpisodeResult):
        self.last_result_episode = int(msg.episode_id)
        act = self.active
        if msg.controller == self.controller and self._on_result is not None:
            self._on_result(msg)
        if act is None or msg.episode_id != act.episode_id or act.done.done():
            return
        act.done.set_result((msg, f"episode {msg.episode_id}: {msg.outcome}"))


async def sleep_async(node, seconds: float):
    """Await a one-shot timer (no blocking sleep inside callbacks)."""
    fut = Future()
    timer = None

    def fire():
        timer.cancel()
        if not fut.done():
            fut.set_result(None)

    timer = node.create_timer(seconds, fire)
    await fut
    node.destroy_timer(timer)
