"""A client-side node for the command line and the tests: talks to the nodes, spins in a thread."""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, Optional

import numpy as np


#: GoalStatus values of a finished goal (action_msgs/msg/GoalStatus: SUCCEEDED, CANCELED, ABORTED)
TERMINAL_STATUS = (4, 5, 6)
STATUS_UNKNOWN = 0
#: s after which a result request is sent again: once the goal's status says it is over, and at the latest
RESULT_RETRY_TERMINAL, RESULT_RETRY = 0.2, 5.0


def wait_for_result(handle, call: Callable, timeout: float, what: str = "action", period: float = 0.002):
    """The wrapped result (status, result) of an accepted goal (a rclpy ClientGoalHandle).

    A result request or its answer can be lost: rmw_fastrtps drops a reply whose reader it has not
    matched yet ("failed to send response"), e.g. to a client process that just started on a loaded
    machine, and the client would wait for ever. So the request is sent again RESULT_RETRY_TERMINAL s
    after the goal's status (its own topic) says the goal is over, and every RESULT_RETRY s regardless;
    the first answer wins (the server keeps a finished goal's result for a while: arm_sim.reach_server
    .RESULT_TIMEOUT). call(fn) runs fn under the caller's spin lock. TimeoutError after timeout s, or if
    the server no longer knows the goal (its result expired before a request got through)."""
    futures = [call(handle.get_result_async)]
    asked = time.monotonic()
    end = asked + timeout
    while True:
        done = next((f for f in futures if f.done()), None)
        if done is not None:
            break
        now = time.monotonic()
        if now >= end:
            raise TimeoutError(f"{what} result not received in {timeout:g} s")
        over = handle.status in TERMINAL_STATUS
        if now - asked >= (RESULT_RETRY_TERMINAL if over else RESULT_RETRY):
            futures.append(call(handle.get_result_async))
            asked = now
        time.sleep(period)
    wrapped = done.result()
    if wrapped.status == STATUS_UNKNOWN:
        raise TimeoutError(f"{what} result lost: the server no longer knows the goal")
    return wrapped


class RosClient:
    """Reset/command/observe the simulator, send Reach and Adapt goals, publish /goal points.

    Create after rclpy.init(); call close() when done.
    """

    def __init__(self, name: str = "adaptive_reach_cli"):
        import rclpy
        from rclpy.action import ActionClient
        from std_msgs.msg import String
        from geometry_msgs.msg import PointStamped

        from adaptive_reach.action import Adapt, Reach
        from adaptive_reach.msg import ArmState, EpisodeResult, MuscleCommand, PolicyParameters
        from adaptive_reach.srv import ResetArm
        from reach_ros import convert

        self.convert = convert
        self.node = rclpy.create_node(name)
        self.states: list = []
        self.results: list = []
        self.refusals: list = []
        self.parameters: list = []
        self._lock = threading.Lock()
        # rclpy's action and service clients register a request after sending it: a response handled by
        # the spinning thread in between is dropped ("Ignoring unexpected goal response").  Requests and
        # spinning therefore take turns on this lock.
        self._call_lock = threading.Lock()
        self._state_event = threading.Event()
        self.cancelled_goal = False
        self.node.create_subscription(ArmState, "arm/state", self._on_state, convert.STATE_QOS)
        self.node.create_subscription(EpisodeResult, "arm/episode_result", self._on_result, convert.RELIABLE)
        self.node.create_subscription(String, "arm/refused", lambda m: self.refusals.append(m.data),
                                      convert.RELIABLE)
        self.node.create_subscription(PolicyParameters, "policy/parameters", self.parameters.append,
                                      convert.RELIABLE)
        self.command_pub = self.node.create_publisher(MuscleCommand, "arm/command", convert.RELIABLE)
        self.goal_pub = self.node.create_publisher(PointStamped, "goal", convert.RELIABLE)
        self.reset_cli = self.node.create_client(ResetArm, "arm/reset")
        self.reach_policy = ActionClient(self.node, Reach, "xcsf_policy/reach")
        self.reach_nops = ActionClient(self.node, Reach, "nops_planner/reach")
        self.adapt_cli = ActionClient(self.node, Adapt, "ceps_tuner/adapt")
        self.types = {"ResetArm": ResetArm, "Reach": Reach, "Adapt": Adapt, "PointStamped": PointStamped}
        self.executor = rclpy.executors.SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.spin_error = ""
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    # ---- plumbing ----
    def _spin(self):
        """Spin until close(); a context shut down under it (a signal handled by rclpy, Ctrl-C) ends
        the thread quietly: `spinning` turns false and `spin_error` says why."""
        try:
            while not self._stop.is_set():
                with self._call_lock:
                    self.executor.spin_once(timeout_sec=0.005)
                time.sleep(0.0002)
        except Exception as exc:  # noqa: BLE001 - ExternalShutdownException, RCLError of a dead context
            self.spin_error = f"{type(exc).__name__}: {exc}"

    @property
    def spinning(self) -> bool:
        return self._thread.is_alive()

    def _call(self, fn, *args, **kwargs):
        with self._call_lock:
            return fn(*args, **kwargs)

    def _on_state(self, msg):
        with self._lock:
            self.states.append(msg)
        self._state_event.set()

    def _on_result(self, msg):
        with self._lock:
            self.results.append(msg)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self.executor.shutdown(timeout_sec=5.0)
            self.node.destroy_node()
        except Exception:  # noqa: BLE001 - the context may be shut down already (a signal)
            pass

    @staticmethod
    def wait(predicate: Callable[[], object], timeout: float, period: float = 0.002):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            v = predicate()
            if v:
                return v
            time.sleep(period)
        return predicate()

    def wait_for_simulator(self, timeout: float = 20.0) -> bool:
        ok = self.reset_cli.wait_for_service(timeout_sec=timeout)
        return bool(ok and self.wait(lambda: self.command_pub.get_subscription_count() > 0, timeout))

    # ---- simulator ----
    def reset(self, target=(math.nan, math.nan), controller: str = "cli", policy_version: int = 0,
              timeout: float = 10.0):
        req = self.types["ResetArm"].Request()
        req.use_default_start = True
        req.target = self.convert.point(target)
        req.controller = controller
        req.policy_version = int(policy_version)
        fut = self._call(self.reset_cli.call_async, req)
        if not self.wait(fut.done, timeout):
            raise TimeoutError("no answer from /arm/reset (is the arm_sim node running?)")
        return fut.result()

    def command(self, u, controller: str = "cli", policy_version: int = 0, episode_id: int = 0,
                step: int = 0):
        self.command_pub.publish(self.convert.command_cdr(self.node.get_clock().now().nanoseconds, u,
                                                          controller, policy_version, episode_id, step))

    def lockstep_episode(self, target, commands: np.ndarray, controller: str = "open_loop",
                         timeout_per_step: float = 2.0):
        """Drive one lockstep episode with a command sequence (K, 6); returns the EpisodeResult."""
        res = self.reset(target, controller=controller)
        if not res.success:
            raise ValueError(res.message)
        eid = res.episode_id
        n_results = len(self.results)
        for k in range(commands.shape[0]):
            self.command(commands[k], controller, 0, eid, k)
            got = self.wait(lambda: len(self.results) > n_results or
                            (self.states and self.states[-1].episode_id == eid and self.states[-1].step == k + 1),
                            timeout_per_step)
            if not got:
                raise TimeoutError(f"no state for step {k + 1} from the simulator")
            if len(self.results) > n_results:
                break
        if not self.wait(lambda: len(self.results) > n_results, 0.2):
            # The sequence ended before the episode did: end it by a plain reset.
            self.reset()
            self.wait(lambda: len(self.results) > n_results, 5.0)
        return self.results[-1]

    # ---- actions and goals ----
    def _send_goal(self, client, goal, feedback, timeout: float, what: str):
        """Send an action goal and wait for its result; (accepted, result or message).

        Whatever interrupts the wait (its timeout, Ctrl-C, SIGTERM) cancels the goal first, so no
        episode or tuning is left running for a client that gave up on it."""
        fut = self._call(client.send_goal_async, goal, feedback_callback=feedback)
        try:
            if not self.wait(fut.done, 20.0):
                raise TimeoutError(f"{what} goal not answered")
            handle = fut.result()
            if not handle.accepted:
                return False, "goal rejected"
            return True, wait_for_result(handle, self._call, timeout, what).result
        except BaseException:
            self.cancelled_goal = self._cancel(fut)
            raise

    def _cancel(self, fut, timeout: float = 3.0) -> bool:
        """Cancel the goal of a send_goal_async Future if it was accepted and is not over; True if
        the server accepted the cancellation."""
        try:
            if not self.wait(fut.done, 1.0) or not self.spinning:
                return False
            handle = fut.result()
            if handle is None or not handle.accepted or handle.status in TERMINAL_STATUS:
                return False
            cf = self._call(handle.cancel_goal_async)
            if not self.wait(cf.done, timeout):
                return False
            return bool(cf.result().goals_canceling)
        except BaseException:  # noqa: BLE001 - best effort while giving up (a second Ctrl-C ends it)
            return False

    def reach(self, target, controller: str = "policy", time_limit: float = 0.0,
              feedback: Optional[Callable] = None, timeout: float = 120.0):
        """Send a Reach goal to the policy or the planner node; returns (accepted, result or message)."""
        client = self.reach_policy if controller == "policy" else self.reach_nops
        if not (math.isfinite(time_limit) and time_limit >= 0):
            raise ValueError(f"time_limit {time_limit} s: a finite number of seconds >= 0 (0: T_max)")
        if not client.wait_for_server(timeout_sec=20.0):
            raise TimeoutError(f"no {controller} Reach action server")
        goal = self.types["Reach"].Goal()
        goal.target = self.convert.point(target)
        goal.time_limit = float(time_limit)
        return self._send_goal(client, goal, feedback, timeout, "Reach")

    def adapt(self, target, iterations: int = 0, time_limit: float = 0.0, method: str = "lceps",
              feedback: Optional[Callable] = None, timeout: float = 600.0):
        if not self.adapt_cli.wait_for_server(timeout_sec=20.0):
            raise TimeoutError("no ceps_tuner Adapt action server")
        goal = self.types["Adapt"].Goal()
        goal.target = self.convert.point(target)
        goal.iterations = int(iterations)
        goal.time_limit = float(time_limit)
        goal.method = method
        return self._send_goal(self.adapt_cli, goal, feedback, timeout, "Adapt")

    def publish_goal(self, target, frame: str = "world"):
        """Publish one PointStamped on /goal now (no waiting: see publish_goal_to_all)."""
        msg = self.types["PointStamped"]()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id = frame
        msg.point = self.convert.point(target)
        self.goal_pub.publish(msg)

    def goal_subscribers_matched(self, settle: float = 0.5, timeout: float = 20.0) -> tuple[int, int]:
        """Wait until this node's /goal publisher has matched every /goal subscriber the graph knows,
        and the two counts have held for `settle` seconds; returns (matched, known).

        A fresh publisher is discovered by each subscriber separately: publishing as soon as the first
        one matched (the policy node) loses the message for the others (the tuner), since a volatile
        reader that matches a writer later never gets what was sent before.  The settle time covers
        the other half of the discovery (the reader matching the writer), which the writer cannot see.
        """
        topic = self.goal_pub.topic_name
        end = time.monotonic() + timeout
        stable_since, last = None, None
        while time.monotonic() < end:
            counts = (self.goal_pub.get_subscription_count(), self._call(self.node.count_subscribers, topic))
            ok = counts[0] >= 1 and counts[0] >= counts[1]
            if counts != last or not ok:
                stable_since, last = (time.monotonic() if ok else None), counts
            elif stable_since is not None and time.monotonic() - stable_since >= settle:
                return counts
            time.sleep(0.01)
        return last or (0, 0)

    def publish_goal_to_all(self, target, frame: str = "world", settle: float = 0.5,
                            timeout: float = 20.0) -> tuple[int, int, bool]:
        """Publish a /goal once every known subscriber has matched, then wait for their acks.

        Returns (matched, known, acked).  Raises RuntimeError if no subscriber matched within timeout.
        """
        from rclpy.duration import Duration
        matched, known = self.goal_subscribers_matched(settle, timeout)
        if matched < 1:
            raise RuntimeError("nobody subscribes to /goal (is bringup running?)")
        self.publish_goal(target, frame)
        acked = bool(self.goal_pub.wait_for_all_acked(Duration(seconds=5.0)))
        return matched, known, acked


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C's KeyboardInterrupt is (the same clean exit)."""


def init_for_command():
    """rclpy.init for a command-line client: the signals stay Python's (rclpy's own handlers shut the
    context down under the spinning thread, which then printed a traceback and left the command
    running), and SIGTERM raises Terminated in the main thread, as Ctrl-C raises KeyboardInterrupt."""
    import signal

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    def on_term(signum, frame):
        raise Terminated()

    signal.signal(signal.SIGTERM, on_term)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
