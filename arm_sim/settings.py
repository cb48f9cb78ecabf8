"""Helpers for frozen settings dataclasses (shared by the planner, the tuner and anyone else): fields with metadata, validation and JSON round trips.

A settings class declares each field with :func:`setting` (default, description, unit, bounds or allowed
choices in the field metadata) and inherits :class:`SettingsMixin`, which validates in
``__post_init__`` and provides ``to_dict()`` / ``from_dict()`` (with a class and version key;
unknown keys raise) and ``describe()`` for nodes that declare one ROS parameter per field.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Mapping

import numpy as np


def setting(default: Any, description: str, unit: str = "", low: float | None = None,
            high: float | None = None, choices: tuple | None = None):
    """A dataclass field carrying its description, unit, bounds and allowed choices as metadata."""
    return dataclasses.field(default=default, metadata={"description": description, "unit": unit,
                                                        "low": low, "high": high,
                                                        "choices": choices})


class SettingsMixin:
    """Validation and serialisation shared by the frozen settings dataclasses."""

    VERSION: ClassVar[int] = 1

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            low, high = f.metadata.get("low"), f.metadata.get("high")
            choices = f.metadata.get("choices")
            if isinstance(f.default, bool):
                if not isinstance(value, bool):
                    raise ValueError(f"{type(self).__name__}.{f.name} must be a bool, got {value!r}")
                continue
            if isinstance(f.default, (int, float)) and (
                    isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))):
                raise ValueError(f"{type(self).__name__}.{f.name} must be a number, got {value!r}")
            if isinstance(f.default, int) and not isinstance(f.default, bool):
                if not math.isfinite(float(value)) or not float(value).is_integer():
                    raise ValueError(f"{type(self).__name__}.{f.name} must be an integer, got {value!r}")
                object.__setattr__(self, f.name, int(value))
                value = int(value)
            if isinstance(f.default, float):
                value = float(value)
                object.__setattr__(self, f.name, value)
            if isinstance(f.default, tuple):
                value = tuple(float(v) for v in value)
                object.__setattr__(self, f.name, value)
            for v in (value if isinstance(value, tuple) else (value,)):
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    if not math.isfinite(v):
                        raise ValueError(f"{type(self).__name__}.{f.name} must be finite, got {v!r}")
                    if (low is not None and v < low) or (high is not None and v > high):
                        raise ValueError(
                            f"{type(self).__name__}.{f.name}={v!r} outside [{low}, {high}]")
            if choices is not None and value not in choices:
                raise ValueError(f"{type(self).__name__}.{f.name} must be one of {choices}, "
                                 f"got {value!r}")

    def to_dict(self) -> dict:
        """A JSON-able dict with 'class' and 'version' keys."""
        d = {"class": type(self).__name__, "version": self.VERSION}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            d[f.name] = list(value) if isinstance(value, tuple) else value
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        """Inverse of to_dict; a foreign class, a newer version or an unknown key raises ValueError."""
        d = dict(d)
        klass = d.pop("class", cls.__name__)
        version = d.pop("version", cls.VERSION)
        if klass != cls.__name__:
            raise ValueError(f"not {cls.__name__} data (class {klass!r})")
        if not isinstance(version, int) or version > cls.VERSION:
            raise ValueError(f"{cls.__name__} version {version!r} is newer than this software "
                             f"({cls.VERSION})")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    @classmethod
    def describe(cls) -> list[dict]:
        """One dict per field (name, default, description, unit, bounds, choices)."""
        out = []
        for f in dataclasses.fields(cls):
            default = list(f.default) if isinstance(f.default, tuple) else f.default
            out.append({"name": f.name, "default": default, **f.metadata})
        return out
