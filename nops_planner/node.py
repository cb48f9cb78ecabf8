"""The NOPS planner node: a Reach action server driving the simulator with closed-loop NOPS.

`/nops_planner/reach` (Reach): the goal target is refused with a reason if unreachable or not finite;
each /arm/state of the episode is answered with the planner's command (re-planned from that state);
feedback every control step; cancellation between steps; the result is the simulator's EpisodeResult
(the episode is recorded by the simulator like every other).  With `mode` lockstep the loop is
deterministic and gives the in-process planner's J; with realtime a re-plan that misses the control
deadline is replaced by the last plan's next command and counted (result.missed_deadlines); the
fresh and stale command counts of each episode are logged (and kept in ``last_counts``).
Planner settings are declared as ROS parameters with the prefix `nops.`.
"""

from __future__ import annotations

import sys

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from arm_sim import ArmParams, PlantState, convert
from arm_sim.reach_server import ReachServer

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
                        "deadline, else the last plan's next command"))
        self.declare_parameter("deadline", 0.008, ParameterDescriptor(
            description="realtime: seconds a re-plan may take before the fallback command is sent"))
        self.declare_parameter("goal_topic", False, ParameterDescriptor(
            description="also take targets from /goal (off: in the live system /goal is the policy's; "
                        "the planner takes Reach goals on nops_planner/reach)"))
        convert.declare_dataclass_parameters(self, NOPSSettings, prefix="nops.")
        convert.declare_dataclass_parameters(self, ArmParams, prefix="plant.", read_only=True)
        self.params = convert.dataclass_from_parameters(self, ArmParams, prefix="plant.")
        settings = convert.dataclass_from_parameters(self, NOPSSettings, prefix="nops.")
        self.planner = NOPSPlanner(self.params, settings)
        self.mode = self.get_parameter("mode").value
        self.last_counts = (0, 0)        # realtime: (fresh, stale) commands of the last episode
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be lockstep or realtime, got {self.mode!r}")
        self.deadline_planner = (DeadlinePlanner(self.planner, float(self.get_parameter("deadline").value))
                                 if self.mode == "realtime" else None)
        self.reach = ReachServer(self, self.params, "nops", start=self.start, command=self.command,
                                 on_result=self.result_done, finalize=self.finalize,
                                 goal_topic=bool(self.get_parameter("goal_topic").value))
        self.get_logger().info(f"nops_planner ready ({self.mode})")

    def start(self, target: np.ndarray) -> None:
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


def main(args=None):
    convert.run_node(NOPSPlannerNode, args=args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
