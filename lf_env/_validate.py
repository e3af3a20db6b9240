"""Validation helpers shared by the configuration dataclasses (messages name the field,
say what was received and what is allowed)."""

from __future__ import annotations

import math

__all__ = ["finite", "non_negative", "positive", "probability"]


def finite(name: str, value: float) -> None:
    """A finite real number (not a bool)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def positive(name: str, value: float) -> None:
    """A finite number > 0."""
    finite(name, value)
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def non_negative(name: str, value: float) -> None:
    """A finite number >= 0."""
    finite(name, value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


def probability(name: str, value: float) -> None:
    """A finite number in [0, 1]."""
    finite(name, value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
