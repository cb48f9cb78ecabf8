"""nops_planner: the near-optimal planner (NOPS) core, no ROS needed.

Control-limited iLQR (ilqr), the arm's discrete dynamics and Jacobians (arm_model), the fixed-duration
inner problem (inner), and the emergent-duration search, closed-loop planner and DAgger relabelling
(nops).  node.py, the ROS action server, is the only module that imports rclpy and is not imported here.

Public API::

    from nops_planner import NOPSPlanner, NOPSSettings, optimal_duration, relabel, solve_fixed_duration
"""

from .ilqr import (ALResult, BoxQPResult, CostDerivatives, ILQRResult, ILQRSettings, Linearization,
                   TerminalConstrainedProblem, TrajectoryProblem, box_qp, ilqr, simulate,
                   solve_augmented_lagrangian)
from .inner import InnerResult, ReachProblem, WarmStart, solve_fixed_duration
from .nops import DurationResult, NOPSPlanner, NOPSResult, optimal_duration, relabel
from .settings import NOPSSettings

__all__ = [
    "ALResult", "BoxQPResult", "CostDerivatives", "DurationResult", "ILQRResult", "ILQRSettings",
    "InnerResult", "Linearization", "NOPSPlanner", "NOPSResult", "NOPSSettings", "ReachProblem",
    "TerminalConstrainedProblem", "TrajectoryProblem", "WarmStart", "box_qp", "ilqr",
    "optimal_duration", "relabel", "simulate", "solve_augmented_lagrangian", "solve_fixed_duration",
]
