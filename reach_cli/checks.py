"""Range checks of the sub-commands' numeric options: one clear error naming the option.

argparse converts a value with the option's type, but not every value goes through it (``--rate=--``
leaves an empty list), so each command checks what it got before it uses it.
"""

from __future__ import annotations

import math
from typing import Optional


def number(option: str, value, low: Optional[float] = None, high: Optional[float] = None,
           low_open: bool = False, integer: bool = False, meaning: str = ""):
    """value if it is a (finite) number within [low, high] ((low, high] with low_open), else
    ValueError("--option must be ..., got value").  None passes (an option left at its default)."""
    if value is None:
        return None
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (not integer or isinstance(value, int))
    if ok and isinstance(value, float):
        ok = math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if ok:
        return value
    kind = "an integer" if integer else "a number"
    lo = "" if low is None else (f" > {low:g}" if low_open else f" >= {low:g}")
    hi = "" if high is None else f"{' and' if lo else ''} <= {high:g}"
    raise ValueError(f"{option} must be{lo}{hi} ({kind}{'; ' + meaning if meaning else ''}), got {value!r}")
