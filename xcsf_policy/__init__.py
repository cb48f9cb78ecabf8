"""xcsf_policy package: the XCSF learner, the reaching policy and its node."""

#: The policy the live system runs when none is given (relative to the repository or share folder):
#: the workspace policy, trained by `adaptive-reach train --profile workspace`
#: (docs/workspace_policy.md).
DEFAULT_POLICY = "policies/pi_workspace.npz"

#: The ROS package whose share folder holds the shipped policies (share/adaptive_reach/policies).
PACKAGE = "adaptive_reach"


def default_policy_file() -> str:
    """Where DEFAULT_POLICY is: under ADAPTIVE_REACH_ROOT (scripts/env.sh sets it) or, without it,
    the working directory; else in the package's share folder (colcon's install, found through
    ament_index_python, or pip's data files under sys.prefix); else in the checkout holding this
    package.  None of them has it: the first path, so an error names where it was looked for."""
    import os
    import sys
    from pathlib import Path

    first = Path(os.environ.get("ADAPTIVE_REACH_ROOT") or os.getcwd()) / DEFAULT_POLICY
    candidates = [first]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory(PACKAGE)) / DEFAULT_POLICY)
    except (ImportError, LookupError, ValueError):   # no ROS 2 here, or the package is absent
        pass
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / DEFAULT_POLICY)
    candidates.append(Path(__file__).resolve().parent.parent / DEFAULT_POLICY)
    for path in candidates:
        if path.is_file():
            return str(path)
    return str(first)
