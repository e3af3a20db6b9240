"""The package's one check of an action and its messages, which name the agent and the world."""

from __future__ import annotations

import numpy as np

from lf_env.jit import jit

__all__ = ["check_action", "follower_name"]


def follower_name(idx: tuple[int, ...]) -> str:
    """The agent at index ``(world, follower)`` of ``[B, N, 2]`` actions, with its world."""
    return f"follower_{idx[1] + 1} in world {idx[0]}"


def check_action(action, shape, what, name_of, ignore=None, values=True) -> np.ndarray:
    """``action`` as a float array of ``shape``, or a ValueError naming the agent and world.

    The one action check of the package: :meth:`World.step` runs it, and the envs' views
    call it to check their callers' actions (so every message comes from here).

    Args:
        action: Real numbers (an array or nested sequences) of ``shape``.
        shape: The leading axes index the agents (e.g. ``(B, N)`` worlds and followers, or
            none for one agent), the last one is the control [v, omega].
        what: The argument's name, for a message about the whole array.
        name_of: ``name_of(index) -> str``: the agent at a leading index, with its world
            (``"follower_2 in world 0"``).
        ignore: ``[B]`` bool, worlds whose actions may be non-finite (they are not used).
        values: False: check the type and shape only (a safety filter answers NaN itself).

    Raises:
        ValueError: not real numbers (strings, complex, bool, objects, ragged sequences), a
            wrong shape, or (with ``values``) a NaN or inf entry.
    """
    try:
        arr = np.asarray(action)
    except (TypeError, ValueError):  # ragged nested sequences
        arr = None
    if arr is None or arr.shape != shape or arr.dtype.kind not in "iuf":
        raise ValueError(_action_error(action, arr, shape, what, name_of))
    arr = arr.astype(float, copy=False)
    if not values or _all_finite(arr.reshape(-1)):  # (else find the first bad entry below)
        return arr
    bad = ~np.isfinite(arr)
    if ignore is not None:
        bad &= ~np.asarray(ignore, bool).reshape((-1,) + (1,) * (arr.ndim - 1))
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])[:-1]
        raise ValueError(
            f"non-finite action for {name_of(idx)}: {arr[idx].tolist()} "
            "(expected finite [v, omega])"
        )
    return arr


@jit
def _all_finite(values: np.ndarray) -> bool:
    """Whether every entry of ``values [k]`` is finite (stops at the first that is not)."""
    for value in values:
        if not np.isfinite(value):
            return False
    return True


def _action_error(action, arr, shape, what, name_of) -> str:
    """The message for an action that is not real numbers of ``shape`` (the error path)."""
    size = shape[-1]
    leading = shape[:-1]

    def leaf(node, idx) -> str | None:
        who = f"action of {name_of(idx)}"
        try:
            value = np.asarray(node)
        except (TypeError, ValueError):
            return f"{who} must be [v, omega], real numbers of shape ({size},), got {node!r}"
        if value.dtype.kind not in "iuf":
            return (
                f"{who} must hold real numbers (int or float) [v, omega], got {node!r} "
                f"(dtype {value.dtype})"
            )
        if value.shape != (size,):
            return f"{who} must have shape ({size},) [v, omega], got shape {value.shape}"
        return None

    def walk(node, idx) -> str | None:
        """The first bad leaf's message; raises LookupError where the nesting is not
        ``leading``."""
        if len(idx) == len(leading):
            return leaf(node, idx)
        if isinstance(node, (str, bytes)) or not hasattr(node, "__len__"):
            raise LookupError
        if len(node) != leading[len(idx)]:
            raise LookupError
        for k, child in enumerate(node):
            found = walk(child, (*idx, k))
            if found:
                return found
        return None

    found = None
    if not leading or arr is None or arr.dtype.kind not in "iuf" or arr.ndim >= len(shape):
        try:  # a regular array with too few axes gets the message about the whole
            found = walk(action, ())
        except LookupError:
            pass
    if found:
        return found
    if arr is None:
        got = f"a ragged {type(action).__name__}"
    elif arr.dtype.kind not in "iuf":
        got = f"{action!r} (dtype {arr.dtype})"
    else:
        got = f"shape {arr.shape}"
    return f"{what} must have shape {shape} and hold real numbers, got {got}"
