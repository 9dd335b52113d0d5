"""Helpers for frozen, validated config dataclasses."""

from __future__ import annotations

import math
from typing import Any

from .errors import ConfigError


def require(cond: bool, cls: str, field: str, value: Any, why: str) -> None:
    """Raise ConfigError naming the config class, field and value unless ``cond``."""
    if not cond:
        raise ConfigError(f"{cls}.{field} = {value!r}: {why}", pointer=field)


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
