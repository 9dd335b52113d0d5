"""Helpers for frozen, validated config dataclasses."""

from __future__ import annotations

import math
from typing import Any

from .errors import ConfigError


def require(cond: bool, cls: str, field: str, value: Any, why: str) -> None:
    """Raise ConfigError naming the config class, field and value unless ``cond``."""
    if not cond:
        raise ConfigError(f"{cls}.{field} = {value!r}: {why}", pointer=field)


def is_int(v: Any) -> bool:
    """An ``int`` that is not a ``bool``."""
    return isinstance(v, int) and not isinstance(v, bool)


def require_int(obj: Any, *fields: str, lo: int = 1, optional: bool = False) -> None:
    """Each of ``fields`` of ``obj`` an integer (not a bool) ``>= lo``, or None when ``optional``."""
    why = f"must be {'None or ' if optional else ''}an integer >= {lo}"
    for f in fields:
        v = getattr(obj, f)
        require((optional and v is None) or (is_int(v) and v >= lo), type(obj).__name__, f, v, why)


def require_positive(obj: Any, *fields: str) -> None:
    for f in fields:
        v = getattr(obj, f)
        require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
                type(obj).__name__, f, v, "must be a finite number > 0")


def require_nonneg(obj: Any, *fields: str) -> None:
    for f in fields:
        v = getattr(obj, f)
        require(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0,
                type(obj).__name__, f, v, "must be a finite number >= 0")
