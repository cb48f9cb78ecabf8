"""Policy files on disk: the default policy's path and the versions saved in a folder.

No ROS here: the policy node, the tuner node, the tuner's online adapter and bringup share these.
Saved versions are named policy_vNNNN.npz (policy_vNNNN-2.npz, ... when a version is saved again).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from . import default_policy_file
from .policy import PolicyFileError, XCSFPolicy


def highest_saved_version(folder) -> int:
    """The highest N of the policy_vNNNN*.npz files in folder (0 if none)."""
    best = 0
    try:
        names = os.listdir(folder)
    except OSError:
        return 0
    for name in names:
        m = re.fullmatch(r"policy_v(\d+)(?:-\d+)?\.npz", name)
        if m:
            best = max(best, int(m.group(1)))
    return best


def latest_saved_policy(folder, min_version: int = 0, like: "XCSFPolicy | None" = None):
    """(the policy of the highest version >= min_version among folder's policy_vNNNN*.npz files
    that loads, and matches like's parameter count if given; its path), or (None, None).  A file
    that does not load is passed over for the next lower version (a restart then runs the newest
    intact one)."""
    found = []
    try:
        names = os.listdir(folder)
    except OSError:
        return None, None
    for name in names:
        m = re.fullmatch(r"policy_v(\d+)(?:-(\d+))?\.npz", name)
        if m and int(m.group(1)) >= min_version:
            found.append((int(m.group(1)), int(m.group(2) or 1), name))
    for _, _, name in sorted(found, reverse=True):
        path = Path(folder) / name
        try:
            policy = XCSFPolicy.load(path)
        except PolicyFileError:
            continue
        if like is None or policy.n_params == like.n_params:
            return policy, path
    return None, None


def default_policy_path() -> str:
    """The policy_file parameter's default: DEFAULT_POLICY from the repository or the working
    directory, else from the package's share folder (xcsf_policy.default_policy_file)."""
    return default_policy_file()
