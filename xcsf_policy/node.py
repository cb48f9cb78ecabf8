"""The XCSF policy controller node.

Loads a policy file and drives the simulator with it: a Reach action (`/xcsf_policy/reach`) and the
/goal topic (geometry_msgs/PointStamped, e.g. RViz's Publish Point) start episodes; each /arm/state of
the episode is answered with the policy's command.  /policy/parameters (PolicyParameters) replaces the
weights atomically between control steps and bumps the version every MuscleCommand carries; the service
`/xcsf_policy/save` (SavePolicy) saves the running policy.  The current version is published latched
on /policy/version (std_msgs/UInt32).

This node is the one authority on the running version.  An update is refused (with the reason, in
the log) unless its version is newer than the running one by at most MAX_VERSION_JUMP (a version
near 2^32 would otherwise end every later update) and every weight is finite with |w| <=
MAX_ABS_WEIGHT (trained policies stay below ~25; a weight of 1e300 made every episode run to its time
limit).  Saves go to save_dir: a relative path is taken there (folders are created inside it only);
outside it only a new .npz file in an existing folder is written; a name not ending in .npz, or an
existing file that is not a policy, is refused; the default name policy_vNNNN.npz gets a -2, -3, ...
suffix rather than replacing another policy of that version.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from std_msgs.msg import UInt32

from adaptive_reach.msg import PolicyParameters
from adaptive_reach.srv import SavePolicy
from arm_sim.reach_server import ReachServer
from reach_ros import convert

# The update bounds (runtime) and the policy files' helpers (files) are the core's; their names
# stay importable from here.
from .files import default_policy_path, highest_saved_version, latest_saved_policy  # noqa: F401
from .policy import PolicyFileError, XCSFPolicy
from .runtime import (MAX_ABS_WEIGHT, MAX_VERSION_JUMP, PolicyRuntime,  # noqa: F401
                      check_update_bounds)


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
        self.declare_parameter("resume", False, ParameterDescriptor(
            description="a restart: run the latest version saved in save_dir (>= resume_min_version and "
                        "newer than policy_file's) instead of policy_file's"))
        self.declare_parameter("resume_min_version", 0, ParameterDescriptor(
            description="resume: the lowest saved version to consider (bringup: past those of earlier runs)"))
        path = self.get_parameter("policy_file").value
        try:
            policy = XCSFPolicy.load(path)
        except PolicyFileError as exc:
            raise SystemExit(f"xcsf_policy: cannot start: parameter policy_file: {exc}") from None
        if self.get_parameter("resume").value:
            floor = max(int(self.get_parameter("resume_min_version").value), policy.version + 1)
            saved, saved_path = latest_saved_policy(self.get_parameter("save_dir").value, floor, like=policy)
            if saved is not None:
                self.get_logger().info(f"resumed: version {saved.version} from {saved_path} "
                                       f"(policy_file {path} holds version {policy.version})")
                policy, path = saved, str(saved_path)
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
        reason = check_update_bounds(int(msg.policy_version), self.runtime.version,
                                     theta=None if msg.sparse else msg.theta,
                                     values=msg.values if msg.sparse else None)
        if reason:
            self.get_logger().warning(f"PolicyParameters refused: {reason}")
            return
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
        path, reason = self.save_path(request.path)
        if path is None:
            response.success, response.message = False, f"refused: {reason}"
            self.get_logger().warning(f"save refused: {reason}")
            return response
        try:
            path.parent.mkdir(parents=True, exist_ok=True)    # inside save_dir (save_path checked)
            saved = self.runtime.save(path)
        except OSError as exc:
            response.success, response.message = False, f"{type(exc).__name__}: {exc}"
            return response
        response.success, response.path = True, str(saved)
        response.policy_version = self.runtime.version
        response.message = f"saved version {self.runtime.version}"
        return response

    def save_path(self, requested: str):
        """(where a save request writes, "") or (None, why it is refused)."""
        root = Path(self.get_parameter("save_dir").value or ".").expanduser().resolve()
        if not requested:
            base = f"policy_v{self.runtime.version:04d}"
            path, n = root / f"{base}.npz", 2
            while path.exists():
                path, n = root / f"{base}-{n}.npz", n + 1
            return path, ""
        if "\x00" in requested or len(requested) > 4096:
            return None, "not a usable path"
        req = Path(requested).expanduser()
        path = (req if req.is_absolute() else root / req).resolve()
        if path.suffix != ".npz":
            return None, f"{requested!r}: a policy file's name ends in .npz"
        if path.is_dir():
            return None, f"{requested!r} is a folder"
        if path != root and root not in path.parents:
            if not req.is_absolute():
                return None, f"{requested!r} is outside save_dir ({root})"
            # outside save_dir: only a new file, given by its absolute path, in a folder that exists
            if path.exists() or path.is_symlink():
                return None, f"{requested!r} exists and is outside save_dir ({root}): never replaced"
            if not path.parent.is_dir():
                return None, f"{path.parent} does not exist (folders are created inside save_dir only)"
            return path, ""
        if path.exists():
            try:
                XCSFPolicy.load(path)
            except PolicyFileError:
                return None, f"{requested!r} exists and is not a policy file: it is never replaced"
        return path, ""


def main(args=None):
    convert.run_node(XCSFPolicyNode, args=args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
