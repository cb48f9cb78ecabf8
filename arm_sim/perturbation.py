"""A change of the arm: a point payload at the hand, a scale per muscle on its maximal force, a scale on
the joint damping.  `PlantChange.apply(base)` gives the changed `ArmParams`; no ROS here.

The payload is a point mass m_p held at the hand, a distance l2 from the elbow, so the forearm with its
load has (params.py's convention: s2 from the elbow, i2 about the elbow)
    m2' = m2 + m_p,   s2' = (m2 s2 + m_p l2) / (m2 + m_p),   i2' = i2 + m_p l2^2,
and the inertia constants of M(q) move linearly with m_p:
    k1' = k1 + m_p (l1^2 + l2^2),   k2' = k2 + m_p l1 l2,   k3' = k3 + m_p l2^2
(`payload_inertia_terms`).  Force scales multiply f_max muscle by muscle (a weakened or fatigued muscle:
0.5 = half its force); the damping scale multiplies the whole matrix B.  So the dynamics are linear in
(m_p, damping scale, force scales), which is what arm_sim.identify fits.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .params import MUSCLE_NAMES, ArmParams

CHANGE_VERSION = 1
#: Bounds of a change: a payload up to 20 kg; a muscle may lose all its force (0) or gain up to 5x; the
#: damping may vanish or grow 100x.  Outside these the plant model's assumptions (a rigid point load,
#: positive definite inertia) are not what the user meant.
MAX_PAYLOAD_KG = 20.0
MAX_FORCE_SCALE = 5.0
MAX_DAMPING_SCALE = 100.0


@dataclass(frozen=True)
class PlantChange:
    """How the arm differs from its nominal parameters.

    payload_kg: point mass at the hand (kg, >= 0); force_scale: per muscle (order MUSCLE_NAMES) a factor on
    its maximal force, in [0, MAX_FORCE_SCALE]; damping_scale: a factor on the joint damping matrix.
    The identity change is PlantChange().
    """

    payload_kg: float = 0.0
    force_scale: tuple = (1.0,) * 6
    damping_scale: float = 1.0

    def __post_init__(self):
        try:
            payload = float(self.payload_kg)
            damping = float(self.damping_scale)
        except (TypeError, ValueError):
            raise ValueError("PlantChange.payload_kg and damping_scale must be numbers") from None
        if not math.isfinite(payload) or not 0.0 <= payload <= MAX_PAYLOAD_KG:
            raise ValueError(f"PlantChange.payload_kg must be in [0, {MAX_PAYLOAD_KG}] kg, got {self.payload_kg!r}")
        if not math.isfinite(damping) or not 0.0 <= damping <= MAX_DAMPING_SCALE:
            raise ValueError(f"PlantChange.damping_scale must be in [0, {MAX_DAMPING_SCALE}], "
                             f"got {self.damping_scale!r}")
        try:
            scale = np.asarray(self.force_scale, dtype=float)
        except (TypeError, ValueError):
            raise ValueError("PlantChange.force_scale must be 6 numbers") from None
        if scale.ndim == 0:
            scale = np.full(6, float(scale))
        if scale.shape != (6,):
            raise ValueError(f"PlantChange.force_scale must have 6 values (one per muscle: "
                             f"{', '.join(MUSCLE_NAMES)}), got shape {scale.shape}")
        bad = ~np.isfinite(scale) | (scale < 0.0) | (scale > MAX_FORCE_SCALE)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"PlantChange.force_scale[{i}] ({MUSCLE_NAMES[i]}) must be in "
                             f"[0, {MAX_FORCE_SCALE}], got {scale[i]!r}")
        object.__setattr__(self, "payload_kg", payload)
        object.__setattr__(self, "damping_scale", damping)
        object.__setattr__(self, "force_scale", tuple(float(v) for v in scale))

    # ---- queries ----
    @property
    def is_identity(self) -> bool:
        return self == PlantChange()

    @property
    def force_scale_array(self) -> np.ndarray:
        return np.asarray(self.force_scale, dtype=float)

    def vector(self) -> np.ndarray:
        """(payload_kg, damping_scale, force_scale x 6): the 8 numbers identification estimates."""
        return np.r_[self.payload_kg, self.damping_scale, self.force_scale_array]

    @classmethod
    def from_vector(cls, v) -> "PlantChange":
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.size != 8:
            raise ValueError(f"a PlantChange vector has 8 values (payload, damping, 6 force scales), got {v.size}")
        return cls(payload_kg=float(v[0]), damping_scale=float(v[1]), force_scale=tuple(v[2:]))

    def describe(self) -> str:
        """A short human-readable text, e.g. 'payload 0.5 kg, elbow_flexor force x0.5'."""
        parts = []
        # (an estimate a rounding error away from nominal says nothing: 1e-9 is far below any change)
        if self.payload_kg > 1e-9:
            parts.append(f"payload {self.payload_kg:.4g} kg")
        for name, s in zip(MUSCLE_NAMES, self.force_scale):
            if abs(s - 1.0) > 1e-9:
                parts.append(f"{name} force x{s:.4g}")
        if abs(self.damping_scale - 1.0) > 1e-9:
            parts.append(f"damping x{self.damping_scale:.4g}")
        return ", ".join(parts) or "no change"

    # ---- the changed plant ----
    def apply(self, base: ArmParams) -> ArmParams:
        """The changed arm's parameters (base unchanged); the identity change returns base itself."""
        if self.is_identity:
            return base
        mp = self.payload_kg
        m2 = base.m2 + mp
        s2 = (base.m2 * base.s2 + mp * base.l2) / m2
        i2 = base.i2 + mp * base.l2 ** 2
        damping = base.damping_array * self.damping_scale
        f_max = base.f_max_array * self.force_scale_array
        return dataclasses.replace(base, m2=m2, s2=s2, i2=i2, damping=damping, f_max=f_max)

    # ---- serialisation ----
    def to_dict(self) -> dict:
        return {"class": "PlantChange", "version": CHANGE_VERSION, "payload_kg": self.payload_kg,
                "force_scale": list(self.force_scale), "damping_scale": self.damping_scale}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PlantChange":
        """Inverse of to_dict; unknown keys, a foreign class or a newer version raise ValueError."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a PlantChange is a JSON object, got {type(d).__name__}")
        d = dict(d)
        klass = d.pop("class", "PlantChange")
        version = d.pop("version", CHANGE_VERSION)
        if klass != "PlantChange":
            raise ValueError(f"not PlantChange data (class {klass!r})")
        if not isinstance(version, int) or version > CHANGE_VERSION:
            raise ValueError(f"PlantChange version {version!r} is newer than this software ({CHANGE_VERSION})")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown PlantChange keys: {unknown} (known: {sorted(names)})")
        return cls(**d)

    @classmethod
    def from_json(cls, text: str) -> "PlantChange":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"a PlantChange must be JSON: {exc}") from None
        return cls.from_dict(d)


def payload_inertia_terms(base: ArmParams) -> np.ndarray:
    """(dk1, dk2, dk3) per kg of payload at the hand: how the inertia constants move with m_p."""
    return np.array([base.l1 ** 2 + base.l2 ** 2, base.l1 * base.l2, base.l2 ** 2])


def parse_change(spec: str) -> PlantChange:
    """A PlantChange from a command-line text: JSON (an object as PlantChange.to_dict), or comma-separated
    items 'payload=0.5', 'damping=2', 'force=0.9' (every muscle), '<muscle>=0.5' (a muscle by its name or
    its index 0-5, e.g. 'elbow_flexor=0.5' or 'muscle2=0.5'); '' or 'none' is no change."""
    spec = (spec or "").strip()
    if spec in ("", "none"):
        return PlantChange()
    if spec.startswith("{"):
        return PlantChange.from_json(spec)
    payload, damping = 0.0, 1.0
    scale = [1.0] * 6
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, value = item.partition("=")
        key = key.strip().lower()
        if not sep:
            raise ValueError(f"change item {item!r}: expected key=value (payload=, damping=, force=, "
                             f"<muscle>=)")
        try:
            x = float(value)
        except ValueError:
            raise ValueError(f"change item {item!r}: {value!r} is not a number") from None
        if key in ("payload", "payload_kg", "mass"):
            payload = x
        elif key in ("damping", "damping_scale"):
            damping = x
        elif key in ("force", "force_scale"):
            scale = [x] * 6
        elif key in MUSCLE_NAMES:
            scale[MUSCLE_NAMES.index(key)] = x
        elif key.startswith("muscle") and key[6:].isdigit() and int(key[6:]) < 6:
            scale[int(key[6:])] = x
        else:
            raise ValueError(f"change item {item!r}: unknown key {key!r} (payload, damping, force, "
                             f"muscle0..muscle5 or one of {', '.join(MUSCLE_NAMES)})")
    return PlantChange(payload_kg=payload, force_scale=tuple(scale), damping_scale=damping)
