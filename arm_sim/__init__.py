"""arm_sim: the planar 2-joint, 6-muscle arm, the reaching task and episode bags (no ROS needed).

Public API::

    from arm_sim import ArmParams, forward_dynamics, hand_position, inverse_kinematics, make_target_sets
"""

from .params import JOINT_NAMES, MUSCLE_NAMES, ArmParams
from .plant import (PlantState, accelerations, control_step, coriolis, elbow_position,
                    forward_dynamics, hand_position, hand_velocity, inverse_kinematics, jacobian,
                    kinetic_energy, mass_matrix, plant_step, reach_radii, reachable, rest_state,
                    start_state)
from .task import (RolloutResult, Trajectories, check_targets, in_goal, make_target_sets,
                   open_loop_policy, parse_targets, rollout)

__all__ = [
    "ArmParams", "JOINT_NAMES", "MUSCLE_NAMES", "PlantState", "RolloutResult", "Trajectories",
    "accelerations", "check_targets", "control_step", "coriolis", "elbow_position",
    "forward_dynamics", "hand_position", "hand_velocity", "in_goal", "inverse_kinematics", "jacobian",
    "kinetic_energy", "make_target_sets", "mass_matrix", "open_loop_policy", "parse_targets",
    "plant_step", "reach_radii", "reachable", "rest_state", "rollout", "start_state",
]
