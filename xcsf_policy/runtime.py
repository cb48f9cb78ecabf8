"""The running policy of the policy node: parameter updates staged, then applied between steps,
and the bounds an update must keep (check_update_bounds: the policy node and the tuner apply them).

No ROS here.  stage() validates an update (full theta, or a sparse (indices, values) update against the
version it was computed from); apply_pending() swaps it in at once (one set_param_vector call between two
control steps), so no command is ever computed from half-updated weights.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from .policy import XCSFPolicy

#: Largest |weight| an update may carry (the shipped policies' largest is ~21).
MAX_ABS_WEIGHT = 1e4
#: Largest step from the running version an update may take.
MAX_VERSION_JUMP = 1_000_000


def check_update_bounds(version: int, running: int, theta=None, values=None) -> str:
    """Why an update of this version and these weights is refused against the running version ("" if
    it is not): the bounds every node applies (the tuner checks them before publishing)."""
    if version <= running:
        return f"version {version} is not newer than the running {running}"
    if version - running > MAX_VERSION_JUMP:
        return (f"version {version} jumps {version - running} past the running {running} "
                f"(at most {MAX_VERSION_JUMP})")
    for name, w in (("theta", theta), ("values", values)):
        if w is None or np.size(w) == 0:
            continue
        w = np.asarray(w, dtype=float)
        if not np.all(np.isfinite(w)):
            return f"{name} holds NaN or inf"
        big = float(np.max(np.abs(w)))
        if big > MAX_ABS_WEIGHT:
            return f"{name} holds a weight of magnitude {big:.3g} (at most {MAX_ABS_WEIGHT:g})"
    return ""


class PolicyRuntime:
    def __init__(self, policy: XCSFPolicy, source: str = ""):
        self.policy = policy
        self.source = source
        self._pending: Optional[tuple[int, np.ndarray]] = None

    @property
    def version(self) -> int:
        return self.policy.version

    def command(self, q, qd, target) -> np.ndarray:
        return self.policy.command(q, qd, target)

    def stage(self, version: int, base_version: int, sparse: bool, theta: np.ndarray,
              indices: np.ndarray, values: np.ndarray) -> tuple[bool, str]:
        """Validate and stage an update; (accepted, reason if not)."""
        n = self.policy.n_params
        if version <= self.version:
            return False, f"version {version} is not newer than the running {self.version}"
        if sparse:
            if base_version != self.version:
                return False, f"sparse update computed from version {base_version}, running {self.version}"
            indices = np.asarray(indices)
            values = np.asarray(values, dtype=float)
            if indices.shape != values.shape or indices.ndim != 1:
                return False, f"{indices.size} indices for {values.size} values"
            if indices.size and (indices.min() < 0 or indices.max() >= n):
                return False, f"indices outside [0, {n})"
            if not np.all(np.isfinite(values)):
                return False, "values hold NaN or inf"
            new = self.policy.get_param_vector().copy()
            new[indices.astype(np.int64)] = values
        else:
            theta = np.asarray(theta, dtype=float)
            if theta.shape != (n,):
                return False, f"theta has {theta.size} values, the policy has {n}"
            if not np.all(np.isfinite(theta)):
                return False, "theta holds NaN or inf"
            new = theta.copy()
        self._pending = (int(version), new)
        return True, ""

    def apply_pending(self) -> bool:
        """Apply a staged update; True if one was applied."""
        if self._pending is None:
            return False
        version, theta = self._pending
        self._pending = None
        self.policy.set_param_vector(theta)
        self.policy.version = version
        return True

    def save(self, path) -> Path:
        return self.policy.save(Path(path))
