"""ros2 launch adaptive_reach adaptive_reach.launch.py [mode:=realtime|lockstep] [policy_file:=...]

The four nodes of the live system, as `adaptive-reach bringup` starts them on a pip install: the
simulator (realtime by default), the NOPS planner, the XCSF policy with the shipped policy, and the CEPS
tuner in online mode.  launch and launch_ros come with an apt Jazzy install (not from PyPI).
A node that dies is started again after RESPAWN_DELAY s (launch's respawn; `adaptive-reach bringup`'s
supervisor adds a backoff and resumes the policy node and the tuner from the latest saved version).  The
simulator starts with resume: its episode ids continue past the bags in bag_dir and an episode a death
cut ends as aborted.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


#: s before a dead node is started again
RESPAWN_DELAY = 2.0


def generate_launch_description():
    mode = LaunchConfiguration("mode")
    policy_file = LaunchConfiguration("policy_file")
    bag_dir = LaunchConfiguration("bag_dir")
    return LaunchDescription([
        DeclareLaunchArgument("mode", default_value="realtime", description="simulator mode"),
        # The shipped default policy from the package's share folder (xcsf_policy.DEFAULT_POLICY),
        # whatever folder the launch is started from.
        DeclareLaunchArgument("policy_file", description="policy file", default_value=PathJoinSubstitution(
            [FindPackageShare("adaptive_reach"), "policies", "pi_workspace.npz"])),
        DeclareLaunchArgument("bag_dir", default_value="bags/live", description="episode bag folder"),
        Node(package="adaptive_reach", executable="arm_sim", name="arm_sim", output="screen",
             parameters=[{"mode": mode, "bag_dir": bag_dir, "resume": True}],
             respawn=True, respawn_delay=RESPAWN_DELAY),
        Node(package="adaptive_reach", executable="nops_planner", name="nops_planner", output="screen",
             respawn=True, respawn_delay=RESPAWN_DELAY),
        Node(package="adaptive_reach", executable="xcsf_policy", name="xcsf_policy", output="screen",
             parameters=[{"policy_file": policy_file}], respawn=True, respawn_delay=RESPAWN_DELAY),
        Node(package="adaptive_reach", executable="ceps_tuner", name="ceps_tuner", output="screen",
             parameters=[{"policy_file": policy_file, "online": True}],
             respawn=True, respawn_delay=RESPAWN_DELAY),
    ])
