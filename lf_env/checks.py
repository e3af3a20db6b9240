"""Argument checks whose messages name the field or argument, what was received and what
is allowed: scalar checks for the configuration dataclasses (of :mod:`lf_env.config`,
:mod:`lf_env.bullet.config` and ``perception.pipeline``) and the environments, and the array
checks of the pure math modules' argument policy (:mod:`lf_env.geometry` states it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = [
    "array",
    "batch",
    "choice",
    "control",
    "finite",
    "flag",
    "instance_of",
    "int_at_least",
    "interval",
    "non_negative",
    "pair",
    "positive",
    "positive_entries",
    "positive_or_none",
    "positive_real",
    "pose",
    "probability",
    "row_selection",
    "state",
    "tuple_of",
]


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


def positive_or_none(name: str, value: object) -> None:
    """``None`` or a finite number > 0 (the caller skips None)."""
    if (
        not isinstance(value, (int, float))
        or isinstance(value, bool)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ValueError(f"{name} must be None or a finite number > 0, got {value!r}")


def int_at_least(name: str, value: object, low: int) -> int:
    """An int (Python or numpy, not a bool) >= ``low``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return int(value)


def row_selection(name: str, value: Any, size: int) -> np.ndarray:
    """``[k]`` int64 indices of rows to keep among ``size``: non-empty, strictly increasing,
    each in ``0..size-1`` (ints, not bools)."""
    arr = np.asarray(value)
    if (
        arr.ndim != 1
        or arr.size == 0
        or not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == object)
    ):
        raise ValueError(
            f"{name} must be a non-empty 1-D sequence of row indices, got {_brief(value)}"
        )
    if arr.dtype == object:
        if any(
            isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) for v in arr
        ):
            raise ValueError(f"{name} must hold ints (row indices), got {_brief(value)}")
    arr = arr.astype(np.int64)
    if arr[0] < 0 or arr[-1] >= size or np.any(arr[:-1] >= arr[1:]):
        bad = arr[(arr < 0) | (arr >= size)]
        what = (
            f"index {int(bad[0])} out of range 0..{size - 1}"
            if bad.size
            else "indices not strictly increasing"
        )
        raise ValueError(
            f"{name} must be strictly increasing row indices in 0..{size - 1}: {what} in "
            f"{_brief(value)}"
        )
    return arr


def _brief(value: Any) -> str:
    """``repr(value)``, shortened."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def choice(name: str, value: object, options: tuple) -> None:
    """One of ``options``: the same value of the same type (the message lists them)."""
    if not any(
        value is option or (type(value) is type(option) and value == option) for option in options
    ):
        names = [repr(o) for o in options]
        listed = names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"
        raise ValueError(f"{name} must be {listed}, got {value!r}")


def tuple_of(name: str, value: object, size: int, check: Callable, layout: str) -> tuple:
    """A tuple of ``size`` entries, each passing ``check(name, entry)``.

    Args:
        name: The field's name, for the messages.
        value: The value.
        size: Required length.
        check: A scalar check of this module (:func:`positive`, :func:`probability`...).
        layout: What the entries are, e.g. ``"(length, width, height)"``.
    """
    if not isinstance(value, tuple) or len(value) != size:
        raise ValueError(f"{name} must be a tuple {layout} of {size} entries, got {value!r}")
    for entry in value:
        check(name, entry)
    return value


def pair(name: str, value: object) -> tuple[float, float]:
    """A tuple ``(low, high)`` of two finite numbers (their order is not checked)."""
    return tuple_of(name, value, 2, finite, "(low, high)")


def interval(name: str, value: object, lo: float = -math.inf, hi: float = math.inf) -> None:
    """A :func:`pair` with ``lo <= low <= high <= hi``."""
    low, high = pair(name, value)
    if low > high or low < lo or high > hi:
        raise ValueError(
            f"{name} must be (low, high) with {lo} <= low <= high <= {hi}, got {value!r}"
        )


def array(name: str, value: Any, size: int, layout: str, values: bool = True) -> np.ndarray:
    """``value`` as a float64 array of shape ``[..., size]``, with finite entries if ``values``.

    Args:
        name: The argument's name, for the message.
        value: An array, a (nested) list, of ints or floats of any precision.
        size: Required size of the last axis.
        layout: What the last axis holds, e.g. ``"[L, alpha, phi]"``.
        values: False: check the dtype and the shape only (O(1)).

    Raises:
        ValueError: not real numbers (strings, complex, bool, objects, ragged lists), a
            last axis of another size (or none), or (with ``values``) a NaN or inf entry.
    """
    expected = f"shape [..., {size}] {layout}"
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ValueError(f"{name} must be a real array of {expected}, got {value!r}") from exc
    if arr.dtype.kind not in "iuf":
        raise ValueError(
            f"{name} must hold real numbers (int or float) in {expected}, got dtype {arr.dtype}"
        )
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise ValueError(f"{name} must have {expected}, got shape {arr.shape}")
    arr = arr.astype(float, copy=False)
    if values:
        # A finite sum proves every entry finite (one reduction, no temporary); only a
        # non-finite sum (a NaN, an inf, or an overflow of huge entries) needs the exact test.
        with np.errstate(over="ignore", invalid="ignore"):
            total = arr.sum()
        if not np.isfinite(total) and not np.isfinite(arr).all():
            where = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise ValueError(
                f"{name} must be finite, got {arr[where]} at index {where} (of shape "
                f"{arr.shape}); NaN and inf have no meaning here"
            )
    return arr


def positive_entries(name: str, arr: np.ndarray, index: int, what: str) -> None:
    """Every ``arr[..., index]`` is > 0 (a NaN is reported as not > 0).

    Raises:
        ValueError: naming the first offending entry, its index and value.
    """
    column = arr[..., index]
    if column.size and not column.min() > 0.0:
        where = tuple(int(i) for i in np.argwhere(~(column > 0.0))[0])
        raise ValueError(
            f"{name}[..., {index}] ({what}) must be > 0, got {column[where]} at index {where}"
        )


def positive_real(name: str, value: Any) -> float:
    """A finite real number > 0 (Python or numpy scalar, or 0-d array; not a bool)."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        arr = np.asarray(None)
    if arr.ndim != 0 or arr.dtype.kind not in "iuf" or not np.isfinite(arr) or not arr > 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(arr)


def instance_of(name: str, value: Any, cls: type) -> None:
    """``value`` is a ``cls``."""
    if not isinstance(value, cls):
        raise ValueError(f"{name} must be a {cls.__name__}, got {value!r}")


def flag(name: str, value: Any) -> bool:
    """A bool (Python or numpy), not a truthy stand-in."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool (True or False), got {value!r}")
    return bool(value)


def state(name: str, value: Any, values: bool = True) -> np.ndarray:
    """A relative state ``[..., 3]`` = [L, alpha, phi]: float64, finite and L > 0 if
    ``values``."""
    x = array(name, value, 3, "[L, alpha, phi] (m, rad, rad)", values)
    if values:
        positive_entries(name, x, 0, "L, m")
    return x


def pose(name: str, value: Any, values: bool = True) -> np.ndarray:
    """A world pose ``[..., 3]`` = [x, y, theta]: float64, finite if ``values``."""
    return array(name, value, 3, "[x, y, theta] (m, m, rad)", values)


def control(name: str, value: Any, values: bool = True) -> np.ndarray:
    """A unicycle control ``[..., 2]`` = [v, omega]: float64, finite if ``values``."""
    return array(name, value, 2, "[v, omega] (m/s, rad/s)", values)


Checker = Callable[[str, Any, bool], np.ndarray]


def batch(*named: tuple[str, Any, Checker], values: bool = True) -> tuple[np.ndarray, ...]:
    """Several array arguments, each checked, whose leading (batch) axes broadcast.

    Args:
        named: ``(name, value, checker)`` per argument, with ``checker(name, value, values)``
            one of :func:`state`, :func:`pose`, :func:`control` (or alike: one axis of its own).
        values: Passed to the checkers: False checks dtypes and shapes only.

    Returns:
        The checked arrays, in order.

    Raises:
        ValueError: from a checker, or leading axes that do not broadcast (naming every
            argument's shape).
    """
    arrays = tuple(checker(name, value, values) for name, value, checker in named)
    lead = arrays[0].shape[:-1]
    if all(arr.shape[:-1] == lead for arr in arrays[1:]):
        return arrays  # the common case, without broadcast_shapes' cost
    try:
        np.broadcast_shapes(*(arr.shape[:-1] for arr in arrays))
    except ValueError:
        got = ", ".join(f"{item[0]} {arr.shape}" for item, arr in zip(named, arrays, strict=True))
        raise ValueError(
            f"the leading (batch) axes of the arguments must broadcast against each other, "
            f"got shapes {got}"
        ) from None
    return arrays
