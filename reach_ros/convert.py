"""ROS <-> numpy conversions, and the helpers every node shares.

- declare_dataclass_parameters / dataclass_from_parameters: a frozen settings dataclass declared once as
  ROS parameters (descriptions, ranges, read-only flag) and read back, arrays flattened.
- qos profiles: RELIABLE depth 10 for states, commands and goals (a lockstep loop must lose no state),
  LATCHED (transient local, depth 1) for the policy version.
- run_node: the entry-point pattern (EventsExecutor driven by spin_once, clean shutdown).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import time
from typing import Any, Optional

import numpy as np
import rclpy
import rclpy.clock
from geometry_msgs.msg import Point
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState  # noqa: F401 - the nodes' joint-state type

from adaptive_reach.msg import ArmState, EpisodeResult

from arm_sim import cdr
from arm_sim.bags import EpisodeSummary
from arm_sim.params import JOINT_NAMES

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


# ---------------------------------------------------------------------------------------------------
# Parameters from a frozen dataclass
# ---------------------------------------------------------------------------------------------------
def _flat(value):
    if isinstance(value, (tuple, list)):
        return [float(v) for v in np.asarray(value, dtype=float).reshape(-1)]
    return value


def declare_dataclass_parameters(node, cls, prefix: str = "", read_only: bool = False,
                                 skip: tuple = (), defaults=None) -> None:
    """Declare one ROS parameter per field of a frozen dataclass with its description and bounds.

    Nested tuples (matrices) become flat double arrays in row-major order. defaults: an instance
    of cls whose values are the parameters' defaults (None: the fields' own).
    """
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        meta = f.metadata
        desc = ParameterDescriptor(description=str(meta.get("description", "")) +
                                   (f" [{meta['unit']}]" if meta.get("unit") else ""),
                                   read_only=read_only)
        default = _flat(f.default if defaults is None else getattr(defaults, f.name))
        low, high = meta.get("low"), meta.get("high")
        if isinstance(default, bool):
            pass
        elif isinstance(default, int) and low is not None and high is not None:
            desc.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
        elif isinstance(default, float) and low is not None and high is not None:
            desc.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
        node.declare_parameter(prefix + f.name, default, desc)


def dataclass_from_parameters(node, cls, prefix: str = "", skip: tuple = (), **fixed):
    """Build the dataclass from the node's parameters (arrays reshaped like the field defaults)."""
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        value = node.get_parameter(prefix + f.name).value
        if isinstance(f.default, (tuple, list)):
            shape = np.asarray(f.default, dtype=float).shape
            arr = np.asarray(value, dtype=float)
            if arr.size != int(np.prod(shape)):
                raise ValueError(f"parameter {prefix + f.name}: expected {int(np.prod(shape))} values")
            value = arr.reshape(shape).tolist()
        kwargs[f.name] = value
    kwargs.update(fixed)
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------------
def point(xy, z: float = 0.0) -> Point:
    return Point(x=float(xy[0]), y=float(xy[1]), z=float(z))


def point_xy(p: Point) -> np.ndarray:
    return np.array([p.x, p.y], dtype=float)


def arm_state_cdr(stamp_ns: int, sim, report=None) -> bytes:
    """The CDR of the ArmState of a Simulator (arm_sim.simulator) now: what the node publishes."""
    s = sim.state
    running = sim.running
    return cdr.encode_arm_state(stamp_ns, s.q[0], s.qd[0], s.a[0], sim.hand(), sim.hand_velocity(),
                                sim.target if running else (math.nan, math.nan),
                                sim.episode_id if running else 0, sim.step,
                                report.in_goal if report is not None else sim.in_goal())


def joint_state_cdr(stamp_ns: int, sim) -> bytes:
    return cdr.encode_joint_state(stamp_ns, JOINT_NAMES, sim.state.q[0], sim.state.qd[0])


def state_arrays(msg: ArmState) -> dict:
    """numpy views of a typed ArmState: q (2,), qd (2,), a (6,), hand (2,), hand_velocity (2,), target (2,)
    (the hot path decodes the CDR instead: arm_sim.cdr.decode_arm_state gives the same dict)."""
    return {"q": np.asarray(msg.q, dtype=float), "qd": np.asarray(msg.qd, dtype=float),
            "a": np.asarray(msg.activation, dtype=float), "hand": point_xy(msg.hand),
            "hand_velocity": np.array([msg.hand_velocity.x, msg.hand_velocity.y]),
            "target": point_xy(msg.target), "step": int(msg.step), "episode_id": int(msg.episode_id),
            "in_goal": bool(msg.in_goal)}


def command_cdr(stamp_ns: int, u, controller: str, policy_version: int = 0, episode_id: int = 0,
                step: int = 0) -> bytes:
    """The CDR of a MuscleCommand (what the controllers publish at every step)."""
    return cdr.encode_muscle_command(stamp_ns, u, controller, policy_version, episode_id, step)


def now_ns_function(node):
    """A function returning node.get_clock().now().nanoseconds, cheaper on the hot path: while the
    node's ROS clock runs on system time (no /clock override: ROSClock.ros_time_is_active false) that
    time is CLOCK_REALTIME, which time.time_ns reads without building an rclpy Time (~2 vs ~8 us)."""
    clock = node.get_clock()
    active = getattr(clock, "ros_time_is_active", None)
    if clock.clock_type != rclpy.clock.ClockType.ROS_TIME or active is None:
        return lambda: clock.now().nanoseconds
    # The node's TimeSource is what switches its clock to /clock time (use_sim_time), and it keeps the
    # switch in a plain attribute: ~0.1 us to read against ~5 us for the clock's own property, which
    # locks the clock's handle (three reads per control step).
    source = getattr(node, "_time_source", None)
    if source is not None and isinstance(getattr(source, "ros_time_is_active", None), bool) \
            and clock in getattr(source, "_associated_clocks", ()):
        def now_ns() -> int:
            return clock.now().nanoseconds if source.ros_time_is_active else time.time_ns()
        return now_ns

    def now_ns() -> int:
        return clock.now().nanoseconds if clock.ros_time_is_active else time.time_ns()
    return now_ns


def result_msg(s: EpisodeSummary) -> EpisodeResult:
    msg = EpisodeResult()
    msg.target = point(s.target)
    msg.cost = float(s.cost)
    msg.effort = float(s.effort)
    msg.duration = float(s.duration)
    msg.reached = bool(s.reached)
    msg.steps = int(s.steps)
    msg.final_distance = float(s.final_distance) if math.isfinite(s.final_distance) else math.nan
    msg.controller = str(s.controller)
    msg.policy_version = int(s.policy_version)
    msg.episode_id = int(s.episode_id)
    msg.missed_deadlines = int(s.missed_deadlines)
    msg.bag_path = str(s.bag_path)
    msg.outcome = str(s.outcome)
    return msg


# ---------------------------------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------------------------------
def make_executor(kind: str = "events"):
    """'events' (rclpy.experimental.EventsExecutor, fastest here) or 'single'."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == "single":
        return rclpy.executors.SingleThreadedExecutor()
    if kind == "multi":
        return rclpy.executors.MultiThreadedExecutor()
    raise ValueError(f"unknown executor {kind!r} (events, single, multi)")


#: rmw_fastrtps publishes from a writer thread of its own unless told otherwise: every message of the
#: lockstep loop then waits for that thread to be scheduled.  SYNCHRONOUS sends it from publish() itself
#: (lockstep +25 % steps/s, answer p99 halved: benchmarks/bench_ros_loop.py).  A value the user set wins.
PUBLICATION_MODE_ENV = "RMW_FASTRTPS_PUBLICATION_MODE"


def prefer_synchronous_publication() -> None:
    """Make this process's Fast DDS publishers synchronous unless the environment says otherwise
    (call before rclpy.init)."""
    os.environ.setdefault(PUBLICATION_MODE_ENV, "SYNCHRONOUS")


EXECUTOR_ENV = "ADAPTIVE_REACH_EXECUTOR"
EXECUTORS = ("events", "single", "multi")


def freeze_startup_objects() -> int:
    """Collect once, then move every object alive now (modules, rclpy, numpy, rosbags' typestore: ~40k
    or more) out of the garbage collector's reach (gc.freeze); returns how many were frozen.

    A full collection walks every tracked object: ~10-20 ms in a node process, a missed deadline
    whenever the collector runs one in the middle of a 100 Hz control loop. Frozen startup objects
    are never traversed again, so the collections that remain walk what the loop itself keeps.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def run_node(node_factory, args: Optional[list] = None, executor: Optional[str] = None) -> None:
    """init; spin (EventsExecutor via spin_once: its spin() is broken in the 7.1 wheel); clean shutdown.

    The executor: `executor` if given, else the environment variable ADAPTIVE_REACH_EXECUTOR
    (events | single | multi, for benchmarks/bench_ros_loop.py's comparison), else the node class's
    `executor_kind` (measured per node: the simulator and the controllers run on "events", the
    tuner on "single": its Adapt action awaits futures, see ceps_tuner.node), else events.
    """
    run_nodes([node_factory], args=args, executor=executor)


def run_nodes(node_factories, args: Optional[list] = None, executor: Optional[str] = None) -> None:
    """run_node for several nodes in one process on one executor (reach_ros.compose): the nodes' common
    `executor_kind`, "single" when they disagree. Each node is shut down and destroyed at the end."""
    kind = executor or os.environ.get(EXECUTOR_ENV, "").strip() or None
    if kind is not None and kind not in EXECUTORS:
        raise ValueError(f"{EXECUTOR_ENV}={kind!r}: unknown executor (one of {', '.join(EXECUTORS)})")
    prefer_synchronous_publication()
    rclpy.init(args=args)
    nodes = []
    try:
        for factory in node_factories:
            nodes.append(factory())
        kinds = {getattr(n, "executor_kind", "events") for n in nodes}
        ex = make_executor(kind or (kinds.pop() if len(kinds) == 1 else "single"))
        for node in nodes:
            ex.add_node(node)
        freeze_startup_objects()
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            if hasattr(node, "shutdown"):
                node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
