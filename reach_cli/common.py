"""Helpers shared by the sub-commands: the --help formatter, the default data folder, JSON
writing."""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help with every option's default: "(default: X)" after the help text unless the
    text already says its default, for options that take a value and have a default; an option
    without a help text gets the default alone."""

    @staticmethod
    def _shows_default(action) -> bool:
        d = action.default
        if d is None or d is argparse.SUPPRESS or d == [] or d == "" or action.nargs == 0:
            return False                  # nothing to show, or a switch (--help, store_true, ...)
        optional = action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE)
        return bool(action.option_strings) or optional

    def _get_help_string(self, action):
        text = action.help or ""
        if not self._shows_default(action) or "default" in text.lower():
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"

    def _format_action(self, action):
        if action.help is None and self._shows_default(action):
            action = copy.copy(action)
            action.help = "(default: %(default)s)"
        return super()._format_action(action)


def data_root() -> Path:
    """The folder the live system's bags, logs and policy versions go under by default: the
    repository in a checkout (ADAPTIVE_REACH_ROOT, which scripts/env.sh sets, or the checkout
    holding this package), else $XDG_DATA_HOME/adaptive_reach (~/.local/share/adaptive_reach):
    never the folder a command happens to be started from."""
    root = os.environ.get("ADAPTIVE_REACH_ROOT", "")
    if root and Path(root).is_dir():
        return Path(root).resolve()
    checkout = Path(__file__).resolve().parent.parent
    if (checkout / "package.xml").is_file() and (checkout / "reach_cli").is_dir():
        return checkout
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "adaptive_reach"


def to_jsonable(v):
    if isinstance(v, dict):
        return {str(k): to_jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return to_jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def write_json(path, data) -> Path:
    """Write JSON atomically (non-finite numbers become null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(to_jsonable(data), fh, indent=1)
        fh.write("\n")
    os.replace(tmp, path)
    return path
