"""The project's message definitions for rosbags (no ROS needed): locate them and build a typestore.

The .msg files live once, in the package's msg/ folder; they are found in the source tree, in an ament
prefix (share/adaptive_reach/msg, where colcon and pip both install them) or where
ADAPTIVE_REACH_INTERFACES points.
"""

from __future__ import annotations

import os
import sys
from functools import lru_cache
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

PACKAGE = "adaptive_reach"
MESSAGES = ("ArmState", "MuscleCommand", "EpisodeResult", "PolicyParameters")


def interface_dir() -> Path:
    """The folder holding msg/ (raises FileNotFoundError listing where it looked)."""
    candidates = []
    if os.environ.get("ADAPTIVE_REACH_INTERFACES"):
        candidates.append(Path(os.environ["ADAPTIVE_REACH_INTERFACES"]))
    candidates.append(Path(__file__).resolve().parent.parent)
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / "share" / PACKAGE)
    candidates.append(Path(sys.prefix) / "share" / PACKAGE)
    for c in candidates:
        if (c / "msg" / "ArmState.msg").is_file():
            return c
    raise FileNotFoundError("adaptive_reach message definitions not found in: "
                            + ", ".join(str(c) for c in candidates))


def message_definition(name: str) -> str:
    """The text of msg/<name>.msg."""
    return (interface_dir() / "msg" / f"{name}.msg").read_text(encoding="utf-8")


@lru_cache(maxsize=1)
def typestore():
    """A rosbags Jazzy typestore with the adaptive_reach messages registered."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in MESSAGES:
        types.update(get_types_from_msg(message_definition(name), f"{PACKAGE}/msg/{name}"))
    store.register(types)
    return store
