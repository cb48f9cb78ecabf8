"""The NOPS planner node: a Reach action server driving the simulator with closed-loop NOPS.

`/nops_planner/reach` (Reach): the goal target is refused with a reason if unreachable or not finite;
each /arm/state of the episode is answered with the planner's command (re-planned from that state);
feedback every control step; cancellation between steps; the result is the simulator's EpisodeResult
(the episode is recorded by the simulator like every other).  With `mode` lockstep the loop is
deterministic and gives the in-process planner's J; with realtime a re-plan that misses the control
deadline is replaced by the last plan's next command and counted (result.missed_deadlines); the
fresh and stale command counts of each episode are logged (and kept in ``last_counts``).
Planner settings are declared as ROS parameters with the prefix `nops.`; `ros2 param set` on them
(and on `deadline`) is validated by an on-set callback (NOPSSettings' checks, refused with the reason)
and takes effect from the next episode (an episode runs on the settings it started with).  `mode`,
`goal_topic` and `plant.*` are read-only: they shape the node when it starts.
Parameter file: config/nops_planner.yaml (`--ros-args --params-file`).
"""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from arm_sim import ArmParams, PlantState
from arm_sim.reach_server import ReachServer
from reach_ros import convert

from .nops import NOPSPlanner
from .realtime import DeadlinePlanner
from .settings import NOPSSettings


class NOPSPlannerNode(Node):
    """Thin ROS wrapper of nops_planner.NOPSPlanner."""

    #: EventsExecutor (measured fastest, benchmarks/bench_ros_loop.py): the Reach action runs on
    #: callbacks, so no task awaits across an episode (the ros2/rclpy#1405 busy loop of rclpy 7.1)
    executor_kind = "events"

    def __init__(self, **kwargs):
        super().__init__("nops_planner", **kwargs)
        self.declare_parameter("mode", "lockstep", ParameterDescriptor(
            description="lockstep: plan every state before answering; realtime: answer within "
                        "deadline, else the last plan's next command", read_only=True))
        self.declare_parameter("deadline", 0.008, ParameterDescriptor(
            description="realtime: seconds a re-plan may take before the fallback command is sent "
                        "(settable: from the next episode)"))
        self.declare_parameter("goal_topic", False, ParameterDescriptor(
            description="also take targets from /goal (off: in the live system /goal is the policy's; "
                        "the planner takes Reach goals on nops_planner/reach)", read_only=True))
        convert.declare_dataclass_parameters(self, NOPSSettings, prefix="nops.")
        convert.declare_dataclass_parameters(self, ArmParams, prefix="plant.", read_only=True)
        self.params = convert.dataclass_from_parameters(self, ArmParams, prefix="plant.")
        settings = convert.dataclass_from_parameters(self, NOPSSettings, prefix="nops.")
        self.planner = NOPSPlanner(self.params, settings)
        self.mode = self.get_parameter("mode").value
        self.last_counts = (0, 0)        # realtime: (fresh, stale) commands of the last episode
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be lockstep or realtime, got {self.mode!r}")
        deadline = float(self.get_parameter("deadline").value)
        problem = _deadline_problem(deadline)
        if problem:
            raise ValueError(f"deadline: {problem}")
        self.deadline_planner = (DeadlinePlanner(self.planner, deadline) if self.mode == "realtime" else None)
        #: settings and deadline accepted by `ros2 param set`, applied when the next episode starts
        self.pending_settings: NOPSSettings | None = None
        self.pending_deadline: float | None = None
        self.add_on_set_parameters_callback(self.parameters_callback)
        self.reach = ReachServer(self, self.params, "nops", start=self.start, command=self.command,
                                 on_result=self.result_done, finalize=self.finalize,
                                 goal_topic=bool(self.get_parameter("goal_topic").value))
        self.get_logger().info(f"nops_planner ready ({self.mode})")

    def parameters_callback(self, params) -> SetParametersResult:
        """Validate `ros2 param set` on nops.* and deadline (the whole NOPSSettings is built with the
        new values, so its cross-field checks run too); a refusal names the parameter and the reason.
        Accepted values take effect at the next episode's start."""
        changes = {p.name: p.value for p in params}
        fields = {f.name: f for f in dataclasses.fields(NOPSSettings)}
        settings_changes = {}
        for name, value in changes.items():
            if name == "deadline":
                problem = _deadline_problem(value)
                if problem:
                    return SetParametersResult(successful=False, reason=f"deadline: {problem}")
            elif name.startswith("nops."):
                key = name[len("nops."):]
                if key not in fields:
                    return SetParametersResult(successful=False, reason=f"{name}: no such planner setting")
                settings_changes[key] = _field_value(fields[key], value)
        if settings_changes:
            current = self.pending_settings or self.planner.settings
            try:
                candidate = dataclasses.replace(current, **settings_changes)
            except (ValueError, TypeError) as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            self.pending_settings = candidate
        if "deadline" in changes:
            self.pending_deadline = float(changes["deadline"])
        return SetParametersResult(successful=True)

    def _apply_pending(self) -> None:
        """The settings `ros2 param set` accepted since the last episode, now that one starts."""
        if self.pending_settings is not None:
            self.planner.settings, self.pending_settings = self.pending_settings, None
            self.get_logger().info("planner settings changed: in effect from this episode")
        if self.pending_deadline is not None:
            if self.deadline_planner is not None:
                self.deadline_planner.deadline = self.pending_deadline
            self.pending_deadline = None

    def start(self, target: np.ndarray) -> None:
        self._apply_pending()
        if self.deadline_planner is not None:
            self.deadline_planner.reset(target)
        else:
            self.planner.reset(target)

    def command(self, state: dict) -> np.ndarray:
        s = PlantState(state["q"][None, :], state["qd"][None, :], state["a"][None, :])
        if self.deadline_planner is not None:
            return self.deadline_planner.command(s, state["step"])
        return self.planner.command(s)

    def result_done(self, msg) -> None:
        dp = self.deadline_planner
        if dp is not None:
            self.last_counts = (dp.fresh, dp.stale)
            self.get_logger().info(f"episode {msg.episode_id}: {dp.fresh} commands from a fresh plan, "
                                   f"{dp.stale} stale (the {dp.deadline * 1e3:.0f} ms deadline missed)")

    def finalize(self, msg) -> None:
        """Count the re-plans that missed their deadline in the Reach result."""
        if self.deadline_planner is not None:
            msg.missed_deadlines += int(self.deadline_planner.misses)

    def shutdown(self):
        if self.deadline_planner is not None:
            self.deadline_planner.close()


def _deadline_problem(value) -> str:
    """Why value is not a deadline ("" if it is one): a finite number of seconds > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        return f"must be a finite number of seconds > 0, got {value!r}"
    return ""


def _field_value(field, value):
    """A parameter's value as the NOPSSettings field holds it (arrays as tuples, as declared)."""
    if isinstance(field.default, tuple):
        return tuple(float(v) for v in value)
    return value


def main(args=None):
    convert.run_node(NOPSPlannerNode, args=args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
