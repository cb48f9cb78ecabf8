"""The arm simulator node: steps the plant, publishes its state, records every episode.

Topics: publishes /arm/state (ArmState), /joint_states (sensor_msgs/JointState), /arm/episode_result
(EpisodeResult), /arm/refused (std_msgs/String: why a command was refused), /arm/markers
(visualization_msgs/MarkerArray, optional); takes /arm/command (MuscleCommand).
Services: /arm/reset (ResetArm), /arm/change (ChangeArm: a payload, muscle force scales, a damping
scale; the start parameters change.payload_kg, change.force_scale, change.damping_scale set one from
the start).  Nobody else is told: policy, planner and tuner see only the states that follow.
Modes: realtime (a timer steps the plant at control_rate holding the latest command) and lockstep (each
accepted command advances one control period and the new state is published: deterministic closed loops).
Recording: every episode to its own bag (arm_sim.recorder.RecorderProcess, a child process, unless
record_process is false: arm_sim.recorder.BagRecorder's thread, or record_background is false:
inline); an episode's EpisodeResult is published after its last ArmState and once
its bag is closed and complete, so a reader of result.bag_path sees the whole episode.
Plant parameters are declared read-only with the prefix ``plant.``.
Restart (parameter resume, set by bringup's supervisor on a restart): the episode ids continue past the
highest of bag_dir's bags, and the episode the previous process's death cut (the newest bag, without a
result) is repaired (bag repair, the original kept as .orig) and ended with an EpisodeResult of outcome
"aborted" (cost unknown: NaN), published once someone listens, so the controller waiting for it
ends its goal.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rclpy.time import Time
from rcl_interfaces.msg import ParameterDescriptor
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from adaptive_reach.msg import ArmState, EpisodeResult, MuscleCommand
from adaptive_reach.srv import ChangeArm, ResetArm
from reach_ros import convert

from . import cdr
from .params import ArmParams
from .perturbation import PlantChange, parse_change
from .plant import elbow_position
from .simulator import Simulator, validate_command


class ArmSimNode(Node):
    """Thin ROS wrapper of arm_sim.simulator.Simulator."""

    def __init__(self, **kwargs):
        super().__init__("arm_sim", **kwargs)
        d = self.declare_parameter
        d("mode", "realtime", ParameterDescriptor(description="realtime (wall clock) or lockstep "
                                                              "(one control period per command)"))
        d("control_rate", 100.0, ParameterDescriptor(description="realtime: control steps per second "
                                                                 "(the plant still integrates dt_control)"))
        d("record", True, ParameterDescriptor(description="record every episode to a bag"))
        d("bag_dir", "bags/sim", ParameterDescriptor(description="folder for episode bags"))
        d("record_background", True, ParameterDescriptor(
            description="write the bags on a thread of their own (serialising, flushing and closing off "
                        "the control loop; an EpisodeResult is published once its bag is closed); "
                        "false: on the control loop (for comparison and debugging)"))
        d("record_process", True, ParameterDescriptor(
            description="with record_background: write the bags in a recorder process of its own (no GIL "
                        "shared with the control loop); false: on a thread of this process"))
        d("markers", True, ParameterDescriptor(description="publish RViz markers of the arm and target"))
        d("marker_every", 5, ParameterDescriptor(description="publish markers every N steps"))
        d("idle_rate", 10.0, ParameterDescriptor(description="state publication rate when no episode runs "
                                                             "(Hz, 0 = none)"))
        d("resume", False, ParameterDescriptor(
            description="a restart: continue bag_dir's episode ids, end the episode the last process's "
                        "death cut as aborted"))
        convert.declare_dataclass_parameters(self, ArmParams, prefix="plant.", read_only=True)
        self.params = convert.dataclass_from_parameters(self, ArmParams, prefix="plant.")
        d("change.payload_kg", 0.0, ParameterDescriptor(
            description="a point payload at the hand from the start [kg] (the service arm/change changes it)"))
        d("change.force_scale", [1.0] * 6, ParameterDescriptor(
            description="a factor per muscle on its maximal force from the start (order of "
                        "arm_sim.MUSCLE_NAMES)"))
        d("change.damping_scale", 1.0, ParameterDescriptor(description="a factor on the joint damping "
                                                                      "matrix from the start"))
        change = PlantChange(payload_kg=self.get_parameter("change.payload_kg").value,
                             force_scale=tuple(self.get_parameter("change.force_scale").value),
                             damping_scale=self.get_parameter("change.damping_scale").value)
        self.mode = self.get_parameter("mode").value
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"mode must be realtime or lockstep, got {self.mode!r}")
        bag_dir = self.get_parameter("bag_dir").value if self.get_parameter("record").value else None
        self.now_ns = convert.now_ns_function(self)
        self.sim = Simulator(self.params, bag_dir=Path(bag_dir) if bag_dir else None,
                             clock=self.now_ns,
                             background=bool(self.get_parameter("record_background").value),
                             on_error=lambda message: self.get_logger().error(message),
                             encode_states=True,
                             recorder_process=bool(self.get_parameter("record_process").value),
                             change=change)
        self.markers = bool(self.get_parameter("markers").value)
        self.marker_every = max(1, int(self.get_parameter("marker_every").value))

        self.state_pub = self.create_publisher(ArmState, "arm/state", convert.STATE_QOS)
        self.joint_pub = self.create_publisher(convert.JointState, "joint_states", 10)
        self.result_pub = self.create_publisher(EpisodeResult, "arm/episode_result", convert.RELIABLE)
        self.refused_pub = self.create_publisher(String, "arm/refused", convert.RELIABLE)
        self.marker_pub = self.create_publisher(MarkerArray, "arm/markers", 1) if self.markers else None
        # The hot path takes and publishes raw CDR (arm_sim.cdr): ~0.15 ms less per control step
        self.create_subscription(MuscleCommand, "arm/command", self.command_callback, convert.RELIABLE,
                                 raw=True)
        self.create_service(ResetArm, "arm/reset", self.reset_callback)
        self.create_service(ChangeArm, "arm/change", self.change_callback)

        self.latest = None            # realtime: (u, controller, version, fresh)
        self.tick_timer = None
        if self.mode == "realtime":
            rate = float(self.get_parameter("control_rate").value)
            if not rate > 0:
                raise ValueError("control_rate must be positive")
            self.tick_timer = self.create_timer(1.0 / rate, self.tick_callback)
        if getattr(self.sim.recorder, "flush_pending", None) is not None:
            self.sim.recorder.defer = True        # batches go out after the state is published
            # The recorder process gets a few steps per write: a loop stalled mid-episode still hands
            # its last steps over within ~0.1 s (what a kill of this process may lose)
            self.create_timer(0.05, self.sim.flush_records)
        idle = float(self.get_parameter("idle_rate").value)
        if idle > 0:
            self.create_timer(1.0 / idle, self.idle_callback)
        self.cut = None           # resume: the cut episode's EpisodeResult, until published
        if self.get_parameter("resume").value and bag_dir:
            self._resume(Path(bag_dir))
        self.get_logger().info(f"arm_sim ready: mode {self.mode}, muscle law {self.params.muscle_law}, "
                               f"plant: {change.describe()}, recording to {bag_dir or 'nowhere'}")

    # ---- callbacks ----
    def reset_callback(self, request, response):
        target = convert.point_xy(request.target)
        if not np.isnan(target[0]) and not np.all(np.isfinite(target)):
            # a NaN x is the plain reset (no episode, ResetArm.srv); inf or a NaN y is a target gone wrong
            response.success = False
            response.message = (f"target ({target[0]}, {target[1]}) is not a point: two finite "
                                f"coordinates for an episode, or a NaN x for a reset without one")
            self.get_logger().warning(f"reset refused: {response.message}")
            return response
        start_q = None if request.use_default_start else np.asarray(request.q, dtype=float)
        start_qd = None if request.use_default_start else np.asarray(request.qd, dtype=float)
        try:
            report, pre = self.sim.reset(target if np.all(np.isfinite(target)) else None, start_q, start_qd,
                                         controller=request.controller,
                                         policy_version=request.policy_version)
        except ValueError as exc:
            response.success = False
            response.message = str(exc)
            self.get_logger().warning(f"reset refused: {exc}")
            return response
        if pre is not None:
            report.closed.add_done_callback(self._publish_result)
        self.latest = None
        if self.tick_timer is not None and self.sim.running:
            # The episode's clock starts now: the first tick comes one whole period after the step-0
            # state, so step 0 gets the same time to be answered as every other step (else a tick
            # falling just after the reset counts a missed deadline no controller could meet).
            self.tick_timer.reset()
        response.success = True
        response.message = (f"episode {self.sim.episode_id} towards ({target[0]:.3f}, {target[1]:.3f})"
                            if self.sim.running else "reset, no episode")
        response.episode_id = int(self.sim.episode_id)
        response.state = self._publish(report, typed=True)
        self.sim.send_records()
        return response

    def change_callback(self, request, response):
        text = request.change.strip()
        try:
            if text:
                now = self.sim.change_plant(parse_change(text))
                response.pending = not now
                change = self.sim.pending_change if not now else self.sim.change
                response.message = (f"arm changed: {change.describe()}" if now else
                                    f"arm change pending until episode {self.sim.episode_id} ends: "
                                    f"{change.describe()}")
                self.get_logger().warning(response.message)
            else:
                change = self.sim.pending_change or self.sim.change
                response.pending = self.sim.pending_change is not None
                response.message = f"arm: {change.describe()}"
        except ValueError as exc:
            response.success = False
            response.message = f"change refused: {exc}"
            self.get_logger().warning(response.message)
            change = self.sim.change
        else:
            response.success = True
        response.change_json = change.to_json()
        import json
        response.params_json = json.dumps(change.apply(self.sim.base_params).to_dict(), sort_keys=True)
        return response

    def command_callback(self, data: bytes):
        try:
            msg = cdr.decode_muscle_command(data)
        except cdr.CdrError as exc:
            return self._refuse(f"malformed MuscleCommand: {exc}")
        u, reason = validate_command(msg.excitation)
        if u is None:
            return self._refuse(reason)
        if msg.episode_id and msg.episode_id != self.sim.episode_id:
            return self._refuse(f"command for episode {msg.episode_id}, running {self.sim.episode_id}")
        if self.mode == "lockstep":
            if self.sim.running and msg.episode_id and msg.step != self.sim.step:
                return self._refuse(f"stale command for step {msg.step}, the arm is at step {self.sim.step}")
            self._advance(u, msg.controller, msg.policy_version)
        else:
            self.latest = (u, msg.controller, msg.policy_version, True)

    def tick_callback(self):
        if self.latest is None:
            if self.sim.running:
                self.sim.missed_deadlines += 1
            return
        u, controller, version, fresh = self.latest
        if self.sim.running and not fresh:
            self.sim.missed_deadlines += 1
        self.latest = (u, controller, version, False)
        self._advance(u, controller, version)

    def idle_callback(self):
        if not self.sim.running:
            self._publish(None)

    # ---- helpers ----
    def _advance(self, u, controller, version):
        report = self.sim.apply(u, controller, version)
        self._publish(report)
        self.sim.send_records()     # after the state is out: the recorder process's wake-up cannot delay it
        if report.finished is not None:
            # After the episode's last state, and once its bag is complete: at once when recording
            # inline or not at all, else from the recorder's thread (rclpy's publish is thread-safe).
            report.closed.add_done_callback(self._publish_result)
            self.latest = None

    def _publish_result(self, closed) -> None:
        """Publish the EpisodeResult of an episode whose bag is closed (closed: its done Future)."""
        try:
            self.result_pub.publish(convert.result_msg(closed.result()))
        except Exception as exc:  # noqa: BLE001 - e.g. the context already shut down (Ctrl-C)
            self.get_logger().warning(f"episode result not published: {type(exc).__name__}: {exc}")

    def _publish(self, report, typed: bool = False) -> Optional[ArmState]:
        """Publish the state now (and, to whoever listens, JointState and markers); typed: also return
        it as an ArmState message.  A state of a running episode is the one its bag recorded, stamp and
        bytes (report.state_cdr); the rest (idle, an episode's last state: episode 0) is encoded here."""
        if report is not None and report.state_cdr is not None and self.sim.running:
            stamp_ns, data = report.stamp_ns, report.state_cdr
        else:
            stamp_ns = self.now_ns()
            data = convert.arm_state_cdr(stamp_ns, self.sim, report)
        self.state_pub.publish(data)
        # JointState and markers are for viewers (RViz, Foxglove, a recorder); the episode bags record
        # JointState themselves.  Sent only when someone listens.
        if self.joint_pub.get_subscription_count():
            self.joint_pub.publish(convert.joint_state_cdr(stamp_ns, self.sim))
        if self.marker_pub is not None and (report is None or self.sim.step % self.marker_every == 0
                                            or report.finished is not None) \
                and self.marker_pub.get_subscription_count():
            self.marker_pub.publish(self._markers(Time(nanoseconds=stamp_ns).to_msg()))
        return deserialize_message(data, ArmState) if typed else None

    def _refuse(self, reason: str):
        self.sim.refuse(reason)
        self.get_logger().warning(f"command refused ({self.sim.refused} so far): {reason}",
                                  throttle_duration_sec=1.0)
        self.refused_pub.publish(String(data=reason))

    def _markers(self, stamp) -> MarkerArray:
        q = self.sim.state.q
        pts = [np.zeros(2), elbow_position(self.params, q)[0], self.sim.hand()]
        arm = Marker()
        arm.header.stamp = stamp
        arm.header.frame_id = "world"
        arm.ns, arm.id, arm.type, arm.action = "arm", 0, Marker.LINE_STRIP, Marker.ADD
        arm.scale.x = 0.02
        arm.color.r, arm.color.g, arm.color.b, arm.color.a = 0.2, 0.5, 0.9, 1.0
        arm.pose.orientation.w = 1.0
        arm.points = [convert.point(p) for p in pts]
        target = Marker()
        target.header = arm.header
        target.ns, target.id, target.type = "target", 1, Marker.SPHERE
        target.pose.orientation.w = 1.0
        if self.sim.running:
            target.action = Marker.ADD
            target.pose.position = convert.point(self.sim.target)
        else:
            target.action = Marker.DELETE
        target.scale.x = target.scale.y = target.scale.z = 2 * self.params.goal_radius
        target.color.r, target.color.g, target.color.a = 1.0, 0.3, 0.9
        return MarkerArray(markers=[arm, target])

    # ---- restart ----
    def _resume(self, bag_dir: Path) -> None:
        last, newest = resume_point(bag_dir, self.sim.bag_prefix)
        self.sim.continue_ids_after(last)
        self.get_logger().info(f"arm_sim resumed: episode ids continue after {last}")
        if newest is None:
            return
        msg, note = cut_episode_result(newest, self.params.dt_control)
        if note:
            self.get_logger().warning(note)
        if msg is None:
            return
        self.cut = msg
        t0 = self.get_clock().now()
        self._cut_timer = None

        def publish_when_heard():
            # A result published before any controller matched this new publisher is lost (volatile):
            # wait until a subscriber matched and the count held for a moment (or 10 s passed).
            waited = (self.get_clock().now() - t0).nanoseconds * 1e-9
            n = self.result_pub.get_subscription_count()
            if (n and waited >= 1.5) or waited >= 10.0:
                self._cut_timer.cancel()
                self.destroy_timer(self._cut_timer)
                self.result_pub.publish(self.cut)
                self.get_logger().warning(f"episode {self.cut.episode_id} ({self.cut.controller}) was cut by "
                                          f"the last process's end: result published as aborted")
                self.cut = None

        self._cut_timer = self.create_timer(0.25, publish_when_heard)

    def shutdown(self):
        """Close a running episode's bag (outcome 'aborted'), write out the recorder's queue, stop it."""
        summary = self.sim.close()
        if summary is not None:
            self.get_logger().info(f"episode {summary.episode_id} aborted at shutdown; bag closed")


def resume_point(bag_dir: Path, prefix: str = "sim") -> tuple[int, Optional[Path]]:
    """(the highest episode id of the bags <prefix>_<date>_<time>_<id>_x.._y.. in bag_dir, the newest
    such bag folder or None)."""
    import re
    pattern = re.compile(rf"{re.escape(prefix)}_\d{{8}}_\d{{6}}_(\d+)_x[-+]\d+_y[-+]\d+")
    best, newest = 0, None
    try:
        entries = list(bag_dir.iterdir())
    except OSError:
        return 0, None
    for e in entries:
        m = pattern.fullmatch(e.name)
        if m and e.is_dir():
            eid = int(m.group(1))
            if eid >= best:
                best, newest = eid, e
    return best, newest


def cut_episode_result(folder: Path, dt: float) -> tuple[Optional[EpisodeResult], str]:
    """(the "aborted" EpisodeResult of the episode recorded in folder if its recording was cut, or None;
    a note for the log).  A bag that does not read is repaired first (bags.repair_bag, in place: the
    original kept as .orig)."""
    import math
    import time

    from . import bags
    # the previous process's recorder child writes out what it held once its pipe ends: let it finish
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        try:
            age = time.time() - max(f.stat().st_mtime for f in folder.iterdir())
        except (OSError, ValueError):
            break
        if age >= 0.5:
            break
        time.sleep(0.1)
    note = ""
    try:
        episodes = bags.read_episodes(folder)
    except (bags.BagError, OSError) as exc:
        try:
            folder = bags.repair_bag(folder)
            episodes = bags.read_episodes(folder)
            note = f"{folder}: cut bag repaired ({exc})"
        except Exception as exc2:  # noqa: BLE001 - a bag beyond repair is reported, the node starts anyway
            return None, f"{folder}: cut bag not repaired: {type(exc2).__name__}: {exc2}"
    if not episodes or episodes[-1].complete:
        return None, note
    e = episodes[-1]
    msg = EpisodeResult()
    msg.target = convert.point(e.target)
    msg.cost = msg.effort = math.nan
    msg.steps = int(e.steps)
    msg.duration = float(e.steps * dt)
    msg.reached = False
    msg.final_distance = float(np.linalg.norm(e.hand[-1] - e.target)) if e.hand.size else math.nan
    msg.controller = e.controller
    msg.policy_version = int(e.policy_version)
    msg.episode_id = int(e.episode_id)
    msg.bag_path = str(folder)
    msg.outcome = "aborted"
    return msg, note


def main(args=None):
    convert.run_node(ArmSimNode, args=args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
