"""Plant and task parameters: one frozen dataclass holds every number.

Sources are marked in each field's description: (S) the authors' group's own simulators of the period
(pyarm, ArmModelPython) or Li & Todorov 2004, (P) a value this project chose.  Units are SI (m, kg, s,
rad, N).  Array-valued parameters are tuples so the object stays hashable; the ``*_array`` properties
give them as numpy arrays.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Mapping

import numpy as np

PARAMS_VERSION = 1
MUSCLE_NAMES = (
    "shoulder_flexor",
    "shoulder_extensor",
    "elbow_flexor",
    "elbow_extensor",
    "biarticular_flexor",
    "biarticular_extensor",
)
JOINT_NAMES = ("shoulder", "elbow")
MUSCLE_LAWS = ("linear", "hill")


def _p(default: Any, description: str, unit: str = "", low: float | None = None,
       high: float | None = None):
    """A dataclass field with its description, unit and bounds in the metadata."""
    return field(default=default,
                 metadata={"description": description, "unit": unit, "low": low, "high": high})


@dataclass(frozen=True)
class ArmParams:
    """Every number of the planar 2-joint, 6-muscle arm and of the reaching task."""

    # Rigid body (S)
    l1: float = _p(0.30, "upper arm length (S)", "m", 0.01, 2.0)
    l2: float = _p(0.33, "forearm length (S)", "m", 0.01, 2.0)
    m2: float = _p(1.1, "forearm mass (S)", "kg", 0.01, 100.0)
    s2: float = _p(0.16, "forearm centre of mass distance from the elbow (S)", "m", 0.0, 2.0)
    i1: float = _p(0.025, "upper arm inertia about the shoulder (S)", "kg m^2", 1e-6, 10.0)
    i2: float = _p(0.045, "forearm inertia about the elbow (S)", "kg m^2", 1e-6, 10.0)
    damping: tuple = _p(((0.05, 0.025), (0.025, 0.05)), "joint viscosity matrix B (S)", "N m s/rad")
    q_min: tuple = _p((math.radians(-30.0), 0.0), "lower joint stops (S)", "rad")
    q_max: tuple = _p((math.radians(140.0), math.radians(160.0)), "upper joint stops (S)", "rad")
    # Muscles (S)
    moment_arms: tuple = _p(((0.04, -0.04, 0.0, 0.0, 0.028, -0.035),
                             (0.0, 0.0, 0.025, -0.025, 0.028, -0.035)),
                            "moment arm matrix A, rows = joints (S)", "m")
    f_max: tuple = _p((700.0, 382.0, 572.0, 445.0, 159.0, 318.0), "maximal muscle forces (S)", "N")
    muscle_law: str = _p("linear", "muscle law: 'linear' (tau = A diag(F) u) or 'hill' (S)")
    t_act: float = _p(0.050, "hill activation time constant (S)", "s", 1e-3, 1.0)
    t_deact: float = _p(0.066, "hill deactivation time constant (S)", "s", 1e-3, 1.0)
    length_range: tuple = _p(((1.2, 0.7), (0.7, 1.1), (1.1, 0.6), (0.8, 1.24), (1.1, 0.6), (0.85, 1.2)),
                             "hill normalised muscle length at the lower and upper joint limits (P)")
    # Integration (S for the scheme and 2 ms, P for the control period)
    dt: float = _p(0.002, "plant integration step (semi-implicit Euler) (S)", "s", 1e-5, 0.1)
    substeps: int = _p(5, "plant steps per control period (10 ms control) (P)", "", 1, 1000)
    # Task and cost (structure S, constants P)
    start_xy: tuple = _p((0.30, 0.50), "hand start position, at rest (P)", "m")
    goal_radius: float = _p(0.01, "goal set: distance to the target at most this (P)", "m", 1e-4, 1.0)
    goal_speed: float = _p(0.05, "goal set: hand speed at most this (P)", "m/s", 1e-4, 10.0)
    t_max: float = _p(2.0, "episode time limit (P)", "s", 0.01, 100.0)
    alpha: float = _p(1.0, "effort weight in the cost (P)", "", 0.0, 1e6)
    beta: float = _p(0.015, "reward paid on first entry into the goal set (P)", "", 0.0, 1e6)
    tau_gamma: float = _p(1.0, "discount time constant, gamma = exp(-dt_control/tau) (P)", "s", 1e-3, 1e6)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            low, high = f.metadata.get("low"), f.metadata.get("high")
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                if not math.isfinite(value):
                    raise ValueError(f"ArmParams.{f.name} must be finite, got {value!r}")
                if low is not None and value < low or high is not None and value > high:
                    raise ValueError(f"ArmParams.{f.name}={value!r} outside [{low}, {high}]")
        if self.muscle_law not in MUSCLE_LAWS:
            raise ValueError(f"ArmParams.muscle_law must be one of {MUSCLE_LAWS}, got {self.muscle_law!r}")
        if not float(self.substeps).is_integer():
            raise ValueError("ArmParams.substeps must be an integer")
        shapes = {"damping": (2, 2), "q_min": (2,), "q_max": (2,), "moment_arms": (2, 6),
                  "f_max": (6,), "length_range": (6, 2), "start_xy": (2,)}
        for name, shape in shapes.items():
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ValueError(f"ArmParams.{name} must be a finite array of shape {shape}")
            # Normalise lists from JSON into nested tuples so the object stays hashable.
            object.__setattr__(self, name, _to_tuple(arr))
        if np.any(np.asarray(self.q_min) >= np.asarray(self.q_max)):
            raise ValueError("ArmParams.q_min must be below q_max")
        object.__setattr__(self, "substeps", int(self.substeps))

    # ---- derived values ----
    @property
    def dt_control(self) -> float:
        """Control period (s): each command is held for ``substeps`` plant steps."""
        return self.dt * self.substeps

    @property
    def gamma(self) -> float:
        """Per-control-step discount factor."""
        return math.exp(-self.dt_control / self.tau_gamma)

    @property
    def max_steps(self) -> int:
        """Control steps in an episode that never reaches the goal."""
        return int(round(self.t_max / self.dt_control))

    @cached_property
    def inertia_constants(self) -> tuple[float, float, float]:
        """(k1, k2, k3) of M(q) = [[k1 + 2 k2 cos q2, k3 + k2 cos q2], [k3 + k2 cos q2, k3]]."""
        k1 = self.i1 + self.i2 + self.m2 * self.l1 ** 2
        k2 = self.m2 * self.l1 * self.s2
        k3 = self.i2
        return k1, k2, k3

    @cached_property
    def damping_array(self) -> np.ndarray:
        return np.asarray(self.damping, dtype=float)

    @cached_property
    def moment_arm_array(self) -> np.ndarray:
        return np.asarray(self.moment_arms, dtype=float)

    @cached_property
    def f_max_array(self) -> np.ndarray:
        return np.asarray(self.f_max, dtype=float)

    @cached_property
    def torque_map(self) -> np.ndarray:
        """(6, 2) matrix G with tau = u @ G for the linear law, G = (A diag(F_max))^T."""
        return (self.moment_arm_array * self.f_max_array[None, :]).T.copy()

    @cached_property
    def q_min_array(self) -> np.ndarray:
        return np.asarray(self.q_min, dtype=float)

    @cached_property
    def q_max_array(self) -> np.ndarray:
        return np.asarray(self.q_max, dtype=float)

    # ---- serialisation ----
    def to_dict(self) -> dict:
        """Plain JSON-able dict with a class and version key."""
        d = {"class": "ArmParams", "version": PARAMS_VERSION}
        for f in dataclasses.fields(self):
            d[f.name] = _to_list(getattr(self, f.name))
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ArmParams":
        """Inverse of to_dict; unknown keys and a foreign class or newer version raise ValueError."""
        d = dict(d)
        klass = d.pop("class", "ArmParams")
        version = d.pop("version", PARAMS_VERSION)
        if klass != "ArmParams":
            raise ValueError(f"not ArmParams data (class {klass!r})")
        if not isinstance(version, int) or version > PARAMS_VERSION:
            raise ValueError(f"ArmParams version {version!r} is newer than this software ({PARAMS_VERSION})")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown ArmParams keys: {unknown}")
        return cls(**d)

    @classmethod
    def describe(cls) -> list[dict]:
        """One dict per field (name, default, unit, description, bounds) for nodes and docs."""
        out = []
        for f in dataclasses.fields(cls):
            out.append({"name": f.name, "default": _to_list(f.default), **f.metadata})
        return out


def _to_tuple(arr: np.ndarray):
    if arr.ndim == 0:
        return float(arr)
    return tuple(_to_tuple(a) for a in arr)


def _to_list(value):
    if isinstance(value, tuple):
        return [_to_list(v) for v in value]
    return value
