"""The world a calibration was fitted in: its fingerprint as data, and the comparison.

A fingerprint is a JSON mapping that the environment's package makes (lf_env's
``world_fingerprint``); nothing here knows its fields. Two fingerprints are the same world
when they have the same keys at every depth and equal values: strings, booleans, integers
and null exactly, lists element by element, and floats to a relative tolerance of
:data:`WORLD_RTOL` (docs/conventions.md §12).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

__all__ = ["WORLD_RTOL", "check_same_world", "check_world", "world_differences"]

#: Relative tolerance of a float in a world comparison. A fingerprint's floats are
#: configuration values, and a JSON file gives back exactly the float that was written,
#: so equal configurations compare exactly; the tolerance only forgives the last bits of
#: a value computed another way (1.52 / 2 against 0.76), far below any change of a
#: physical setting.
WORLD_RTOL = 1e-9


def check_world(world: Any, name: str = "world") -> dict[str, Any] | None:
    """A private copy of a fingerprint (a JSON-serialisable mapping), or None.

    Raises:
        ValueError: neither None nor a JSON-serialisable mapping of finite values.
    """
    if world is None:
        return None
    if not isinstance(world, Mapping):
        raise ValueError(
            f"{name} must be a world fingerprint (a mapping, e.g. "
            f"env.unwrapped.world_fingerprint) or None, got {type(world).__name__}"
        )
    try:
        return json.loads(json.dumps(dict(world), allow_nan=False))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be JSON-serialisable (finite numbers): {err}") from err


#: A field one fingerprint lacks.
_ABSENT = object()


def _text(value: Any) -> str:
    """A value for a message, as JSON (shortened when long)."""
    if value is _ABSENT:
        return "absent"
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _same(a: Any, b: Any) -> bool:
    numbers = (int, float)
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, numbers) and isinstance(b, numbers):
        if isinstance(a, int) and isinstance(b, int):
            return a == b
        return math.isclose(a, b, rel_tol=WORLD_RTOL, abs_tol=0.0)
    return type(a) is type(b) and a == b


def _walk(a: Any, b: Any, path: str, out: list[tuple[str, Any, Any]]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            sub = f"{path}.{key}" if path else str(key)
            _walk(a.get(key, _ABSENT), b.get(key, _ABSENT), sub, out)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _walk(x, y, f"{path}[{i}]", out)
    elif not _same(a, b):
        out.append((path, a, b))


def world_differences(calibration: Mapping[str, Any], env: Mapping[str, Any]) -> list[str]:
    """Where two fingerprints differ, one line per field.

    Args:
        calibration: The fingerprint a calibration records.
        env: The fingerprint of the env it would shield.

    Returns:
        Lines ``"sensor.range_bias_m: calibration 0.118, env -0.0062"`` (dotted paths,
        ``[i]`` for list items; ``absent`` for a field one side lacks), in the order of
        ``calibration``'s fields; empty for the same world.
    """
    found: list[tuple[str, Any, Any]] = []
    _walk(check_world(calibration, "calibration"), check_world(env, "env"), "", found)
    return [f"{path}: calibration {_text(a)}, env {_text(b)}" for path, a, b in found]


#: The most differing fields a mismatch lists.
_MAX_LISTED = 12


def check_same_world(
    calibration: Any, world: Mapping[str, Any], *, where: str, remedy: str
) -> None:
    """Refuse a calibration fitted in another world than ``world``.

    Args:
        calibration: A calibration; one without a world (``world_`` None) passes.
        world: The fingerprint of the world it would be used in.
        where: Whose world that is, for the message (``"the env's"``).
        remedy: What to do instead, for the message.

    Raises:
        ValueError: the fingerprints differ; the message lists the differing fields (at
            most 12, then how many more) and names the condition the calibration was made
            under when its ``source_`` says.
    """
    recorded = getattr(calibration, "world_", None)
    if recorded is None:
        return
    diffs = world_differences(recorded, world)
    if not diffs:
        return
    condition = (getattr(calibration, "source_", None) or {}).get("condition")
    made = "" if condition is None else f" (made under the condition {condition!r})"
    listed = diffs[:_MAX_LISTED]
    if len(diffs) > len(listed):
        listed.append(f"... and {len(diffs) - len(listed)} more")
    raise ValueError(
        f"the calibration{made} was fitted in another world than {where}; these fields of "
        "the world fingerprints differ:\n  " + "\n  ".join(listed) + "\nIts margins cover "
        f"the errors of its own world only: {remedy}"
    )
