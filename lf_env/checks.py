"""Validation helpers shared by the configuration dataclasses and the pure math API
(messages name the field or argument, say what was received and what is allowed).

The scalar checks (:func:`finite`, :func:`positive`, ..., :func:`choice`, :func:`int_at_least`,
:func:`pair`, :func:`interval`, :func:`tuple_of`) are the configuration dataclasses' (of
:mod:`lf_env.config`, :mod:`lf_env.bullet.config` and ``perception.pipeline``) and the
environments' arguments'. The
array checks implement the argument policy of :mod:`lf_env.geometry`, :mod:`lf_env.dynamics`,
:mod:`lf_env.safe_set` and :func:`lf_env.controllers.formation_control`: :func:`state`,
:func:`pose` and :func:`control` (made of :func:`real_array` and :func:`positive_entries`),
:func:`batch` (several of them, plus :func:`leading_shape`), :func:`through_result`,
:func:`positive_real`, :func:`flag` and :func:`instance_of`. With ``values=False`` they check
dtypes and shapes only (:func:`shaped_array`: the model's hot path). They cost O(1) plus at
most two reductions over an array.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = [
    "batch",
    "choice",
    "control",
    "finite",
    "flag",
    "instance_of",
    "int_at_least",
    "interval",
    "leading_shape",
    "non_negative",
    "pair",
    "positive",
    "positive_entries",
    "positive_or_none",
    "positive_real",
    "pose",
    "probability",
    "real_array",
    "shaped_array",
    "state",
    "through_result",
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


def shaped_array(name: str, value: Any, size: int, layout: str) -> np.ndarray:
    """``value`` as a float64 array of shape ``[..., size]`` (its values are not checked).

    Args:
        name: The argument's name, for the message.
        value: An array, a (nested) list, of ints or floats of any precision.
        size: Required size of the last axis.
        layout: What the last axis holds, e.g. ``"[L, alpha, phi]"``.

    Raises:
        ValueError: not real numbers (strings, complex, bool, objects, ragged lists) or a
            last axis of another size (or none).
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
    return arr.astype(float, copy=False)


def real_array(name: str, value: Any, size: int, layout: str) -> np.ndarray:
    """:func:`shaped_array` with finite entries.

    Raises:
        ValueError: as :func:`shaped_array`, and for a NaN or infinite entry.
    """
    arr = shaped_array(name, value, size, layout)
    # A finite sum proves every entry finite (one reduction, no temporary); only a
    # non-finite sum (a NaN, an inf, or an overflow of huge entries) needs the exact test.
    with np.errstate(over="ignore", invalid="ignore"):
        total = arr.sum()
    if not np.isfinite(total):
        bad = ~np.isfinite(arr)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{name} must be finite, got {arr[where]} at index {where} (of shape "
                f"{arr.shape}); NaN and inf have no meaning here"
            )
    return arr


def leading_shape(*named: tuple[str, np.ndarray, int]) -> tuple[int, ...]:
    """The broadcast shape of the arguments' leading (batch) axes.

    Args:
        named: ``(name, array, core_ndim)`` per argument; the last ``core_ndim`` axes of each
            array are its own (e.g. 1 for a state ``[..., 3]``), the others are batch axes.

    Raises:
        ValueError: the batch axes do not broadcast, naming the arguments and their shapes.
    """
    shapes = [arr.shape[: arr.ndim - core] for _, arr, core in named]
    try:
        return np.broadcast_shapes(*shapes)
    except ValueError:
        got = ", ".join(f"{name} {arr.shape}" for name, arr, _ in named)
        raise ValueError(
            f"the leading (batch) axes of the arguments must broadcast against each other, "
            f"got shapes {got}"
        ) from None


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


_STATE = "[L, alpha, phi] (m, rad, rad)"
_POSE = "[x, y, theta] (m, m, rad)"
_CONTROL = "[v, omega] (m/s, rad/s)"


def state(name: str, value: Any, values: bool = True) -> np.ndarray:
    """A relative state ``[..., 3]`` = [L, alpha, phi]: float64, finite, L > 0.

    With ``values=False`` only its dtype and shape are checked (:func:`shaped_array`).
    """
    if not values:
        return shaped_array(name, value, 3, _STATE)
    x = real_array(name, value, 3, _STATE)
    positive_entries(name, x, 0, "L, m")
    return x


def pose(name: str, value: Any, values: bool = True) -> np.ndarray:
    """A world pose ``[..., 3]`` = [x, y, theta]: float64, finite (if ``values``)."""
    return (real_array if values else shaped_array)(name, value, 3, _POSE)


def control(name: str, value: Any, values: bool = True, layout: str = _CONTROL) -> np.ndarray:
    """A unicycle control ``[..., 2]`` = [v, omega] (or another pair ``layout``): float64,
    finite (if ``values``)."""
    return (real_array if values else shaped_array)(name, value, 2, layout)


def flag(name: str, value: Any) -> bool:
    """A bool (Python or numpy), not a truthy stand-in."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool (True or False), got {value!r}")
    return bool(value)


Checker = Callable[..., np.ndarray]


def batch(*named: tuple[str, Any, Checker], values: bool = True) -> tuple[np.ndarray, ...]:
    """Several array arguments, each checked, whose leading (batch) axes broadcast.

    Args:
        named: ``(name, value, checker)`` per argument, with ``checker(name, value, values)``
            one of :func:`state`, :func:`pose`, :func:`control` (or alike: one axis of its own).
        values: Passed to the checkers: ``False`` checks dtypes and shapes only.

    Returns:
        The checked arrays, in order.

    Raises:
        ValueError: from a checker, or from :func:`leading_shape`.
    """
    arrays = tuple(checker(name, value, values) for name, value, checker in named)
    leading_shape(*((item[0], arr, 1) for item, arr in zip(named, arrays, strict=True)))
    return arrays


def through_result(
    fn: Callable[..., np.ndarray], named: list[tuple[str, Any, Checker]], *rest: Any
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """``fn(*arrays, *rest)`` on the named arguments, NaN and inf found through its result.

    For functions in which every entry of every array argument reaches the (contiguous)
    result, so that a NaN or inf anywhere makes the result non-finite: the arguments get
    their dtype, shape and broadcasting checked (:func:`batch` with ``values=False``), and
    one reduction over the result replaces one per argument; the arguments are often
    strided views (the world's pose slices), whose reductions are several times slower.
    Only a non-finite result has the arguments checked one by one, which raises the usual
    message; finite arguments with a non-finite result (an overflow of huge values) pass.

    Args:
        fn: The unchecked function.
        named: ``(name, value, checker)`` of its array arguments, as for :func:`batch`.
        rest: Its other (already checked) arguments.

    Returns:
        ``(result, arrays)``: the result and the arguments as float arrays.
    """
    arrays = batch(*named, values=False)
    with np.errstate(invalid="ignore"):  # inf - inf and the like: reported below
        result = fn(*arrays, *rest)
    with np.errstate(over="ignore", invalid="ignore"):
        total = result.sum()
    if not np.isfinite(total):
        for (name, _, checker), arr in zip(named, arrays, strict=True):
            checker(name, arr)
    return result, arrays
