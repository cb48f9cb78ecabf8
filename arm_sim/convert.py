"""ROS <-> numpy conversions for arm_sim, and the helpers every node shares.

This module and node.py are the only arm_sim modules that import rclpy or message types.
- declare_dataclass_parameters / dataclass_from_parameters: a frozen settings dataclass declared once as
  ROS parameters (descriptions, ranges, read-only flag) and read back, arrays flattened.
- qos profiles: RELIABLE depth 10 for states, commands and goals (a lockstep loop must lose no state),
  LATCHED (transient local, depth 1) for the policy version.
- run_node: the entry-point pattern (EventsExecutor driven by spin_once, clean shutdown).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Optional

import numpy as np
import rclpy
from geometry_msgs.msg import Point, Vector3
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from adaptive_reach.msg import ArmState, EpisodeResult, MuscleCommand

from .bags import EpisodeSummary
from .params import JOINT_NAMES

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
                                 skip: tuple = ()) -> None:
    """Declare one ROS parameter per field of a frozen dataclass with its description and bounds.

    Nested tuples (matrices) become flat double arrays in row-major order.
    """
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        meta = f.metadata
        desc = ParameterDescriptor(description=str(meta.get("description", "")) +
                                   (f" [{meta['unit']}]" if meta.get("unit") else ""),
                                   read_only=read_only)
        default = _flat(f.default)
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


def arm_state_msg(stamp, sim, report=None) -> ArmState:
    """ArmState of a Simulator (arm_sim.simulator) now."""
    s = sim.state
    msg = ArmState()
    msg.header.stamp = stamp
    msg.header.frame_id = "world"
    msg.q = s.q[0].astype(float)
    msg.qd = s.qd[0].astype(float)
    msg.activation = s.a[0].astype(float)
    msg.hand = point(sim.hand())
    hv = sim.hand_velocity()
    msg.hand_velocity = Vector3(x=float(hv[0]), y=float(hv[1]), z=0.0)
    tgt = sim.target if sim.running else (math.nan, math.nan)
    msg.target = point(tgt)
    msg.episode_id = int(sim.episode_id if sim.running else 0)
    msg.step = int(sim.step)
    msg.in_goal = bool(report.in_goal if report is not None else sim.in_goal())
    return msg


def joint_state_msg(stamp, sim) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(JOINT_NAMES)
    msg.position = [float(v) for v in sim.state.q[0]]
    msg.velocity = [float(v) for v in sim.state.qd[0]]
    return msg


def state_arrays(msg: ArmState) -> dict:
    """numpy views of an ArmState: q (2,), qd (2,), a (6,), hand (2,), hand_velocity (2,), target (2,)."""
    return {"q": np.asarray(msg.q, dtype=float), "qd": np.asarray(msg.qd, dtype=float),
            "a": np.asarray(msg.activation, dtype=float), "hand": point_xy(msg.hand),
            "hand_velocity": np.array([msg.hand_velocity.x, msg.hand_velocity.y]),
            "target": point_xy(msg.target), "step": int(msg.step), "episode_id": int(msg.episode_id),
            "in_goal": bool(msg.in_goal)}


def command_msg(stamp, u, controller: str, policy_version: int = 0, episode_id: int = 0,
                step: int = 0) -> MuscleCommand:
    msg = MuscleCommand()
    msg.header.stamp = stamp
    msg.excitation = [float(v) for v in np.asarray(u, dtype=float).reshape(-1)]
    msg.controller = controller
    msg.policy_version = int(policy_version)
    msg.episode_id = int(episode_id)
    msg.step = int(step)
    return msg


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


EXECUTOR_ENV = "ADAPTIVE_REACH_EXECUTOR"
EXECUTORS = ("events", "single", "multi")


def run_node(node_factory, args: Optional[list] = None, executor: Optional[str] = None) -> None:
    """init; spin (EventsExecutor via spin_once: its spin() is broken in the 7.1 wheel); clean shutdown.

    The executor: `executor` if given, else the environment variable ADAPTIVE_REACH_EXECUTOR
    (events | single | multi, for benchmarks/bench_ros_loop.py's comparison), else the node class's
    `executor_kind` (measured per node: the controllers' is "single"), else events.
    """
    kind = executor or os.environ.get(EXECUTOR_ENV, "").strip() or None
    if kind is not None and kind not in EXECUTORS:
        raise ValueError(f"{EXECUTOR_ENV}={kind!r}: unknown executor (one of {', '.join(EXECUTORS)})")
    rclpy.init(args=args)
    node = None
    try:
        node = node_factory()
        ex = make_executor(kind or getattr(node, "executor_kind", "events"))
        ex.add_node(node)
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if hasattr(node, "shutdown"):
                node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
