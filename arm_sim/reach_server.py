"""Driving the simulator's episodes from a controller node: the Reach action and the /goal topic.

Shared ROS glue of the policy and planner nodes (both are "a controller that reaches a target over
topics"), so each node stays thin: it supplies `start(target)` and `command(state) -> u` and this class
does the rest.  An episode: validate the target -> /arm/reset with the target -> on every /arm/state of
that episode publish the controller's command for that step (works in lockstep and realtime) -> the
simulator's /arm/episode_result ends it.  A new goal (action or /goal) pre-empts the running one;
cancellation is honoured between steps.  An episode the simulator no longer runs (it died, or was
restarted: its states are of other episodes for SIM_LOST_TIMEOUT s) or that gets no state at all for
SIM_SILENT_TIMEOUT s ends as "aborted" with the reason (lost_result), instead of waiting for a result
that cannot come.  A /goal has no answer channel of its own, only the simulator's EpisodeResult
of its episode: one whose episode never started (no /arm/reset reply, the reset refused, no
simulator, or pre-empted before it started) gets an EpisodeResult published by this node
instead (goal_not_started).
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

from . import cdr, convert
from .simulator import validate_target


#: Reach feedback at most this often (s), the first one period after the episode's first command: a
#: feedback message per control step would double the traffic of a 1 kHz lockstep loop for a client
#: that draws a progress bar, and each one wakes every action client's process (~15 % of a composed
#: lockstep loop's time went to a feedback at step 0 and every 20 ms, benchmarks/bench_ros_loop.py);
#: 20 a second is smooth enough for a person watching
FEEDBACK_PERIOD = 0.05

#: How long (s) the Reach action server keeps a finished goal (its status and result) for clients that
#: ask for the result late.  rclpy's default, 900 s, kept every goal of the last 15 minutes in the
#: status array the server publishes at each change of any goal (accepted, executing, succeeded): at
#: 25 episodes/s that array grew by 25 entries a second and every client parses all of it (~20 us an
#: entry in rclpy), so the time between two back-to-back goals grew by ~0.5 ms per second of running
#: (benchmarks/bench_ros_loop.py; a tuning session sends goals for hours).  Clients ask for the result
#: right after the goal is accepted (reach_cli, the tuner, the benchmark's probe), long before it ends.
#: Measured between back-to-back lockstep episodes (EpisodeResult -> Reach result at the client,
#: median): 900 s 3.5-5.5 ms, 2 s 2.0-2.4 ms, 0.5 s 1.2-1.4 ms; 1 s keeps a margin for a slow client.
RESULT_TIMEOUT = 1.0

#: How long (s) an episode's /arm/reset request waits for its reply before it is sent again, and how
#: many times it is sent.  A reply normally takes ~2 ms, but rmw_fastrtps drops a service reply to a
#: client whose reply reader the server has not matched yet ("failed to send response (timeout)" in
#: the simulator's log), which happens to a controller started moments before its first goal: that
#: episode then waited for ever (a suite run here: a NOPS goal right after bringup timed out after
#: 120 s).  A resent reset pre-empts the episode the lost reply belonged to, as any new goal does.
RESET_REPLY_TIMEOUT = 1.0
RESET_ATTEMPTS = 3
#: How long (s) a new episode waits for the /arm/reset service before it ends unstarted.
SIM_WAIT_TIMEOUT = 5.0

#: A running episode whose simulator publishes only states of other episodes (idle ones, episode 0, from
#: a restarted simulator) for this long (s) is over for the simulator: it ends as "aborted".  The normal
#: end (an episode-0 state, then the result once its bag is closed) takes milliseconds; a pre-emption
#: by another controller's goal brings its own "preempted" result.
SIM_LOST_TIMEOUT = 3.0
#: A running episode without any /arm/state for this long (s) ends as "aborted": the simulator died or
#: is stopped (nothing publishes at all, not even idle states).  Long enough to sit out a stall of a
#: few seconds, after which a resumed simulator carries on.
SIM_SILENT_TIMEOUT = 10.0
#: How often (s) the running episode is checked against those two limits.
WATCH_PERIOD = 0.5


@dataclass
class _Active:
    episode_id: int
    target: np.ndarray
    done: Future
    command: Callable
    controller: str
    goal_handle: object = None
    last_step: int = -1
    cancelled: bool = False
    start: Optional[Callable] = None
    last_feedback: float = -math.inf
    timed_out: bool = False      #: ended by the goal's time_limit
    reset_attempt: int = 0       #: /arm/reset requests sent for this episode
    reset_future: object = None  #: the last one's Future: only its reply counts
    seen_at: float = 0.0         #: time.monotonic() of its last state (or of its start)
    other_since: Optional[float] = None  #: since when only states of other episodes came


class ReachServer:
    """Reach action server + /goal subscriber driving the simulator with a node's controller.

    node: the owning rclpy Node.  controller: its name in commands and bags.  start(target) is called
    when an episode begins (e.g. reset a planner); command(state_dict) -> u (6,) for each state, with
    state_dict from arm_sim.convert.state_arrays.  version() -> the policy version stamped on commands.
    on_result(EpisodeResult) is called for each finished episode of this controller.
    result_timeout: s the action server keeps a finished goal for late result requests
    (RESULT_TIMEOUT).
    """

    def __init__(self, node, params, controller: str, start: Callable[[np.ndarray], None],
                 command: Callable[[dict], np.ndarray], version: Callable[[], int] = lambda: 0,
                 on_result: Optional[Callable[[EpisodeResult], None]] = None, goal_topic: bool = True,
                 action: bool = True, finalize: Optional[Callable[[EpisodeResult], None]] = None,
                 result_timeout: float = RESULT_TIMEOUT):
        self.node = node
        self.params = params
        self.controller = controller
        self._start = start
        self._command = command
        self._version = version
        self._on_result = on_result
        self._finalize = finalize
        self.active: Optional[_Active] = None
        self._now_ns = convert.now_ns_function(node)
        self._goal_outcomes: dict = {}
        self.last_state_episode = 0
        self.last_result_episode = -1
        self._resets_in_flight: set = set()     # Futures of /arm/reset requests still waiting for a reply
        self._state_seen_at = time.monotonic()  # of the last /arm/state of any episode
        self.sim_lost_timeout, self.sim_silent_timeout = SIM_LOST_TIMEOUT, SIM_SILENT_TIMEOUT
        node.create_timer(WATCH_PERIOD, self._watch)
        self.command_pub = node.create_publisher(MuscleCommand, "arm/command", convert.RELIABLE)
        self.reset_cli = node.create_client(ResetArm, "arm/reset")
        # states in and commands out as raw CDR (arm_sim.cdr): the control loop's hot path
        node.create_subscription(ArmState, "arm/state", self.state_callback, convert.STATE_QOS, raw=True)
        node.create_subscription(EpisodeResult, "arm/episode_result", self.result_callback, convert.RELIABLE)
        self.goal_relay = self.result_pub = None
        if goal_topic:
            node.create_subscription(PointStamped, "goal", self.goal_callback, convert.RELIABLE)
            # Every /goal this node drives, re-published as received (same stamp) on <node>/goal_accepted:
            # a long-lived publisher that listeners such as the tuner matched long ago, whereas a
            # short-lived /goal publisher (a `goal --topic` command) may reach some of them only.
            self.goal_relay = node.create_publisher(PointStamped, f"{node.get_name()}/goal_accepted",
                                                    convert.RELIABLE)
            # A /goal's end is its episode's EpisodeResult on /arm/episode_result, where its
            # senders (`goal --topic`, a monitor) look: the simulator publishes it for an episode
            # it ran; this node one for an episode that never started (goal_not_started).
            self.result_pub = node.create_publisher(EpisodeResult, "arm/episode_result",
                                                    convert.RELIABLE)
        self.action = None if not action else ActionServer(node, Reach, f"{node.get_name()}/reach",
                                   execute_callback=self.execute_callback,
                                   goal_callback=self.goal_request_callback,
                                   cancel_callback=lambda _: CancelResponse.ACCEPT,
                                   handle_accepted_callback=self.accepted_callback,
                                   result_timeout=result_timeout)

    # ---- goals ----
    def check_target(self, xy) -> tuple[Optional[np.ndarray], str]:
        return validate_target(self.params, xy)

    def goal_request_callback(self, goal):
        target, reason = self.check_target(convert.point_xy(goal.target))
        limit = goal.time_limit
        if target is not None and not (math.isfinite(limit) and limit >= 0.0):
            target, reason = None, (f"time_limit {limit} s: a finite number of seconds >= 0 "
                                    f"(0: the task's T_max)")
        if target is None:
            self.node.get_logger().warning(f"Reach goal refused: {reason}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    # The episode runs on callbacks, with no coroutine awaiting across it: rclpy 7.1's EventsExecutor
    # re-runs a task that awaits an unfinished future in a tight loop (ros2/rclpy#1405), so the
    # controllers could only use the slower SingleThreadedExecutor while the Reach action awaited its
    # episode.  Now the accepted goal starts the episode, and only its end calls goal_handle.execute():
    # the execute callback then returns the finished result at once.
    def accepted_callback(self, goal_handle):
        target = convert.point_xy(goal_handle.request.target)
        done = self.start_episode(target, goal_handle=goal_handle)
        self._goal_outcomes[bytes(goal_handle.goal_id.uuid)] = (done, self.active)
        done.add_done_callback(lambda _f: goal_handle.execute())

    def goal_callback(self, msg: PointStamped):
        target, reason = self.check_target((msg.point.x, msg.point.y))
        if target is None:
            self.node.get_logger().warning(f"/goal ({msg.point.x:.3f}, {msg.point.y:.3f}) refused: {reason}")
            return
        self.node.get_logger().info(f"/goal ({target[0]:.3f}, {target[1]:.3f}) -> new episode")
        if self.goal_relay is not None:
            self.goal_relay.publish(msg)
        self.start_episode(target, topic_goal=True)

    def execute_callback(self, goal_handle):
        """Called once the episode is over (accepted_callback): build the action's result."""
        done, act = self._goal_outcomes.pop(bytes(goal_handle.goal_id.uuid), (None, None))
        result_msg, message = done.result() if done is not None and done.done() else (None, "no episode")
        if act is not None and act.timed_out and result_msg is not None:
            message = f"episode {result_msg.episode_id}: time limit {goal_handle.request.time_limit:g} s reached"
            result_msg.outcome = "time_limit"
        res = Reach.Result()
        res.message = message
        if result_msg is not None:
            if self._finalize is not None:
                self._finalize(result_msg)
            res.result = result_msg
        res.success = bool(result_msg is not None and result_msg.reached)
        if goal_handle.is_cancel_requested and result_msg is not None and result_msg.outcome == "cancelled":
            goal_handle.canceled()
        elif goal_handle.is_cancel_requested:
            goal_handle.canceled() if result_msg is None else goal_handle.abort()
        elif result_msg is not None and result_msg.outcome in ("reached", "timeout", "time_limit"):
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return res

    # ---- episodes ----
    def arm_idle(self) -> bool:
        """True when no episode runs on the simulator: its last state is an idle one (episode 0) or
        belongs to an episode whose result has been published."""
        return self.active is None and self.last_state_episode in (0, self.last_result_episode)

    def run_episode(self, target: np.ndarray, command: Callable[[dict], np.ndarray], controller: str,
                    start: Optional[Callable] = None) -> Future:
        """One episode with another command function (e.g. the tuner's check of a candidate).

        Returns a Future of (EpisodeResult or None, message); a coroutine may await it.
        """
        return self.start_episode(target, command=command, controller=controller, start=start)

    def start_episode(self, target: np.ndarray, goal_handle=None, command=None, controller=None,
                      start=None, topic_goal: bool = False) -> Future:
        """Start an episode towards target; returns a Future of (EpisodeResult or None, message).

        The episode pre-empts this node's running one.  Nothing here blocks or awaits: the reset's
        answer, the states and the result arrive as callbacks.  topic_goal: for a /goal, whose
        senders see only /arm/episode_result: if the episode never starts, its end is published
        there (goal_not_started).
        """
        done = Future()
        pending = _Active(episode_id=-1, target=target, done=done, command=command or self._command,
                          controller=controller or self.controller, goal_handle=goal_handle,
                          start=start or self._start)
        if topic_goal and self.result_pub is not None:
            done.add_done_callback(lambda f: self._topic_goal_ended(pending, f))
        # Claim the episode before the reset answers, so this node's previous episode is known pre-empted.
        previous, self.active = self.active, pending
        if previous is not None and not previous.done.done():
            previous.done.set_result((None, "preempted by a newer goal"))
        self._when_simulator_ready(pending, time.monotonic() + SIM_WAIT_TIMEOUT)
        return done

    def _when_simulator_ready(self, pending: _Active, deadline: float) -> None:
        if self.active is not pending:
            return _finish(pending, None, "preempted by a newer goal")
        if self.reset_cli.service_is_ready():
            return self._reset(pending)
        if time.monotonic() >= deadline:
            self.active = None
            return _finish(pending, None, "the arm_sim node is not running (/arm/reset unavailable)")
        _after(self.node, 0.05, lambda: self._when_simulator_ready(pending, deadline))

    def _reset(self, pending: _Active) -> None:
        if pending.reset_attempt == 0:
            pending.start(pending.target)
        pending.reset_attempt += 1
        req = ResetArm.Request()
        req.use_default_start = True
        req.target = convert.point(pending.target)
        req.controller = pending.controller
        req.policy_version = int(self._version())
        fut = pending.reset_future = self.reset_cli.call_async(req)
        self._resets_in_flight.add(fut)
        fut.add_done_callback(lambda f: self._on_reset(pending, f))
        _after(self.node, RESET_REPLY_TIMEOUT, lambda: self._no_reset_reply(pending, fut))

    def _no_reset_reply(self, pending: _Active, fut) -> None:
        """RESET_REPLY_TIMEOUT after a reset request: if no reply came, drop the request and, for the
        running goal's episode not yet started, send it again (RESET_ATTEMPTS in all)."""
        if fut.done():
            return
        self.reset_cli.remove_pending_request(fut)      # a reply still to come is dropped
        self._resets_in_flight.discard(fut)
        if fut is not pending.reset_future or self.active is not pending or pending.episode_id >= 0:
            return          # sent again already, pre-empted, or running (started from its first state)
        if pending.reset_attempt < RESET_ATTEMPTS:
            self.node.get_logger().warning(f"no /arm/reset reply in {RESET_REPLY_TIMEOUT:g} s: sending it "
                                           f"again ({pending.reset_attempt + 1} of {RESET_ATTEMPTS})")
            return self._reset(pending)
        self.active = None
        _finish(pending, None, f"no /arm/reset reply to {RESET_ATTEMPTS} requests")

    def _on_reset(self, pending: _Active, fut) -> None:
        self._resets_in_flight.discard(fut)
        if fut is not pending.reset_future:
            return          # the reply to a request sent again since: the newer one's reply counts
        try:
            resp = fut.result()
        except Exception as exc:  # noqa: BLE001 - reported as the episode's outcome
            resp, why = None, f"{type(exc).__name__}: {exc}"
        else:
            why = resp.message if resp is not None else "no answer"
        if resp is None or not resp.success:
            if self.active is pending:
                self.active = None
            return _finish(pending, None, f"reset refused: {why}")
        if self.active is not pending:
            return _finish(pending, None, "preempted by a newer goal")
        if pending.episode_id >= 0 and pending.episode_id != int(resp.episode_id):
            self.node.get_logger().warning(f"episode {pending.episode_id} was taken for this goal's, the "
                                           f"reset's reply says {resp.episode_id}: following the reply")
            pending.last_step = -1
        pending.episode_id = int(resp.episode_id)
        pending.seen_at, pending.other_since = time.monotonic(), None
        self._send(convert.state_arrays(resp.state))     # nothing new if its first state was answered

    def state_callback(self, data: bytes):
        try:
            state = cdr.decode_arm_state(data)
        except cdr.CdrError as exc:
            self.node.get_logger().error(f"malformed /arm/state ignored: {exc}", throttle_duration_sec=1.0)
            return
        previous, self.last_state_episode = self.last_state_episode, state["episode_id"]
        act = self.active
        now = self._state_seen_at = time.monotonic()
        if act is not None and act.episode_id < 0 and state["step"] == 0 \
                and self._resets_in_flight == {act.reset_future} and state["episode_id"] not in (0, previous) \
                and np.array_equal(state["target"], act.target):
            # The first state of the episode our one reset in flight started (the simulator publishes
            # it before its reply, which then takes another round trip through this node's executor):
            # answer it now.  The reply confirms the episode id (_on_reset).
            act.episode_id = int(state["episode_id"])
        if act is None or act.episode_id < 0:
            return
        if state["episode_id"] != act.episode_id:
            if act.other_since is None:
                act.other_since = now
            return
        act.seen_at, act.other_since = now, None
        step = state["step"]
        limit = float(act.goal_handle.request.time_limit) if act.goal_handle is not None else 0.0
        over_time = limit > 0.0 and step * self.params.dt_control >= limit - 1e-12
        if act.goal_handle is not None and (act.goal_handle.is_cancel_requested or over_time) \
                and not act.cancelled:
            act.cancelled = True
            act.timed_out = over_time and not act.goal_handle.is_cancel_requested
            req = ResetArm.Request()
            req.use_default_start = True
            req.target = convert.point((math.nan, math.nan))
            self.reset_cli.call_async(req)   # ends the episode as "cancelled"; its result closes the goal
            return
        if act.cancelled:
            return
        self._send(state)

    def _send(self, state: dict):
        """Answer one state (the dict of convert.state_arrays / cdr.decode_arm_state)."""
        act = self.active
        step = state["step"]
        if act is None or step <= act.last_step:
            return
        act.last_step = step
        u = np.asarray(act.command(state), dtype=float)
        u = np.minimum(np.maximum(u, 0.0), 1.0)     # np.clip's result, a few us cheaper on 6 values
        self.command_pub.publish(convert.command_cdr(self._now_ns(), u,
                                                     act.controller, self._version(), act.episode_id, step))
        now = time.monotonic()
        if act.last_feedback == -math.inf:
            act.last_feedback = now                 # the first feedback one period into the episode
        elif act.goal_handle is not None and now - act.last_feedback >= FEEDBACK_PERIOD:
            act.last_feedback = now
            fb = Reach.Feedback()
            fb.distance = float(np.linalg.norm(state["hand"] - act.target))
            fb.elapsed = float(step * self.params.dt_control)
            fb.step = int(step)
            fb.policy_version = int(self._version())
            act.goal_handle.publish_feedback(fb)

    def _topic_goal_ended(self, pending: _Active, fut: Future, waited: bool = False) -> None:
        """A /goal's episode is over: if it never started (no reset reply gave it an episode id,
        no state of it came), publish its end (goal_not_started), as nothing else will."""
        result_msg, message = fut.result()
        if result_msg is not None or pending.episode_id >= 0:
            return      # the simulator ran it: its EpisodeResult (or the restarted one's) ends it
        reset = pending.reset_future
        if message.startswith("preempted") and reset is not None and not reset.done() \
                and not waited:
            # pre-empted with its reset in flight: a reply may still come, and then the simulator
            # started the episode and ends it itself ("preempted", by the newer goal's reset)
            return _after(self.node, RESET_REPLY_TIMEOUT,
                          lambda: self._topic_goal_ended(pending, fut, True))
        if reset is not None and reset.done() and reset.exception() is None \
                and reset.result() is not None and reset.result().success:
            return
        msg = goal_not_started(pending, int(self._version()), message)
        self.node.get_logger().warning(
            f"/goal ({pending.target[0]:.3f}, {pending.target[1]:.3f}) ended without an episode: "
            f"{message}; published on /arm/episode_result as outcome {msg.outcome}, episode 0")
        self.result_pub.publish(msg)

    def result_callback(self, msg: EpisodeResult):
        if msg.episode_id == 0:
            return      # a /goal that never started (goal_not_started): no episode ran on the arm
        self.last_result_episode = int(msg.episode_id)
        act = self.active
        if msg.controller == self.controller and self._on_result is not None:
            self._on_result(msg)
        if act is None or msg.episode_id != act.episode_id or act.done.done():
            return
        self.active = None
        act.done.set_result((msg, f"episode {msg.episode_id}: {msg.outcome}"))


    def _watch(self) -> None:
        """End the running episode as aborted if its simulator is gone (SIM_LOST_TIMEOUT,
        SIM_SILENT_TIMEOUT)."""
        act = self.active
        if act is None or act.episode_id < 0 or act.done.done():
            return
        now = time.monotonic()
        reason = ""
        if now - max(self._state_seen_at, act.seen_at) >= self.sim_silent_timeout:
            reason = f"no /arm/state for {self.sim_silent_timeout:g} s: the simulator stopped"
        elif act.other_since is not None and now - act.other_since >= self.sim_lost_timeout:
            reason = (f"the simulator has run other episodes (now {self.last_state_episode}) for "
                      f"{now - act.other_since:.1f} s without its result: it was restarted or lost it")
        if reason:
            self.node.get_logger().warning(f"episode {act.episode_id} aborted: {reason}")
            self.active = None
            msg = lost_result(act, int(self._version()), self.params.dt_control)
            act.done.set_result((msg, f"episode {act.episode_id}: aborted: {reason}"))


def lost_result(act: _Active, policy_version: int, dt: float) -> EpisodeResult:
    """The EpisodeResult of an episode whose simulator is gone: outcome "aborted", what the controller
    knows (its steps); cost and final distance unknown (NaN)."""
    msg = EpisodeResult()
    msg.target = convert.point(act.target)
    msg.cost = msg.effort = msg.final_distance = math.nan
    msg.steps = max(0, act.last_step)
    msg.duration = msg.steps * dt
    msg.reached = False
    msg.controller = act.controller
    msg.policy_version = int(policy_version)
    msg.episode_id = int(act.episode_id)
    msg.outcome = "aborted"
    return msg


def goal_not_started(act: _Active, policy_version: int, reason: str) -> EpisodeResult:
    """The EpisodeResult a controller publishes for a /goal whose episode never started: episode 0
    (no episode ran), outcome "preempted" if a newer goal took its place first, else "aborted" (the
    simulator did not answer, refused the reset or is not running; the reason is in the node's
    log); nothing measured (cost, effort and final distance NaN, 0 steps), no bag."""
    msg = EpisodeResult()
    msg.target = convert.point(act.target)
    msg.cost = msg.effort = msg.final_distance = math.nan
    msg.steps, msg.duration = 0, 0.0
    msg.reached = False
    msg.controller = act.controller
    msg.policy_version = int(policy_version)
    msg.episode_id = 0
    msg.bag_path = ""
    msg.outcome = "preempted" if reason.startswith("preempted") else "aborted"
    return msg


def _finish(pending: _Active, result_msg, message: str) -> None:
    if not pending.done.done():
        pending.done.set_result((result_msg, message))


def _after(node, seconds: float, fn: Callable[[], None]) -> None:
    """Call fn once, seconds from now, from node's executor (a one-shot timer, destroyed when it fires)."""
    timer = None

    def fire():
        timer.cancel()
        node.destroy_timer(timer)
        fn()

    timer = node.create_timer(seconds, fire)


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
