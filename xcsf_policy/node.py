"""The XCSF policy controller node.

Loads a policy file and drives the simulator with it: a Reach action (`/xcsf_policy/reach`) and the
/goal topic (geometry_msgs/PointStamped, e.g. RViz's Publish Point) start episodes; each /arm/state of
the episode is answered with the policy's command.  /policy/parameters (PolicyParameters) replaces the
weights atomically between control steps and bumps the version every MuscleCommand carries; the service
`/xcsf_policy/save` (SavePolicy) saves the running policy.  The current version is published latched
on /policy/version (std_msgs/UInt32).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from std_msgs.msg import UInt32

from adaptive_reach.msg import PolicyParameters
from adaptive_reach.srv import SavePolicy
from arm_sim import convert
from arm_sim.reach_server import ReachServer

from .policy import PolicyFileError, XCSFPolicy
from .runtime import PolicyRuntime


def default_policy_path() -> str:
    root = os.environ.get("ADAPTIVE_REACH_ROOT", os.getcwd())
    return str(Path(root) / "policies" / "pi_dagger.npz")


class XCSFPolicyNode(Node):
    """Thin ROS wrapper of xcsf_policy.runtime.PolicyRuntime."""

    #: EventsExecutor (measured fastest, benchmarks/bench_ros_loop.py): the Reach action runs on
    #: callbacks, so no task awaits across an episode (the ros2/rclpy#1405 busy loop of rclpy 7.1)
    executor_kind = "events"

    def __init__(self, **kwargs):
        super().__init__("xcsf_policy", **kwargs)
        self.declare_parameter("policy_file", default_policy_path(),
                               ParameterDescriptor(description="policy file (.npz) to load at start"))
        self.declare_parameter("save_dir", "policies/versions",
                               ParameterDescriptor(description="where save requests without a path go"))
        path = self.get_parameter("policy_file").value
        try:
            policy = XCSFPolicy.load(path)
        except PolicyFileError as exc:
            raise SystemExit(f"xcsf_policy: cannot start: {exc}") from None
        self.runtime = PolicyRuntime(policy, source=path)
        self.version_pub = self.create_publisher(UInt32, "policy/version", convert.LATCHED)
        self.create_subscription(PolicyParameters, "policy/parameters", self.parameters_callback,
                                 convert.RELIABLE)
        self.create_service(SavePolicy, "xcsf_policy/save", self.save_callback)
        self.reach = ReachServer(self, policy.params, "policy", start=lambda target: None,
                                 command=self.command, version=lambda: self.runtime.version)
        self.version_pub.publish(UInt32(data=self.runtime.version))
        self.get_logger().info(f"xcsf_policy ready: {path} (version {self.runtime.version}, "
                               f"{policy.n_classifiers} classifiers)")

    def command(self, state: dict) -> np.ndarray:
        if self.runtime.apply_pending():      # parameter updates land between control steps
            self.version_pub.publish(UInt32(data=self.runtime.version))
        return self.runtime.command(state["q"], state["qd"], state["target"])

    def parameters_callback(self, msg: PolicyParameters):
        ok, reason = self.runtime.stage(msg.policy_version, msg.base_version, msg.sparse,
                                        np.asarray(msg.theta), np.asarray(msg.indices),
                                        np.asarray(msg.values))
        if not ok:
            self.get_logger().warning(f"PolicyParameters refused: {reason}")
            return
        self.get_logger().info(f"policy version {msg.policy_version} staged ({msg.source})")
        if self.reach.active is None and self.runtime.apply_pending():
            self.version_pub.publish(UInt32(data=self.runtime.version))

    def save_callback(self, request, response):
        path = request.path or str(Path(self.get_parameter("save_dir").value) /
                                   f"policy_v{self.runtime.version:04d}.npz")
        try:
            saved = self.runtime.save(path)
        except OSError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success, response.path = True, str(saved)
        response.policy_version = self.runtime.version
        response.message = f"saved version {self.runtime.version}"
        return response


def main(args=None):
    convert.run_node(XCSFPolicyNode, args=args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
