"""The calibration file: one JSON format, versioned, written atomically, read strictly.

A file is a JSON object: ``format`` (:data:`FORMAT_TAG`), ``version``
(:data:`FORMAT_VERSION`) and the keys of :data:`READERS`, each read by its reader (types,
lengths); a kind's required keys are :data:`REQUIRED`, any other key of :data:`READERS` is
optional and reads as None when absent, and a key no reader knows is ignored. So a new
optional key (``world``, the fingerprint of the world the calibration was fitted in;
``certificate``, its closed-loop certificate) is one entry of :data:`READERS`, and older
files stay readable. JSON has no infinity: an infinite quantile is spelled ``"inf"``. What
the values mean is checked where the calibration is built
(:func:`~safety_filters.conformal.load_calibration`).
"""

from __future__ import annotations

import json
import math
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "FORMAT_TAG",
    "FORMAT_VERSION",
    "KINDS",
    "READERS",
    "REQUIRED",
    "CalibrationFileError",
    "read_calibration_file",
    "write_calibration_file",
    "write_json_atomic",
]

FORMAT_TAG = "lf-env-conformal"
FORMAT_VERSION = 2
KINDS = ("risk_aware_mondrian", "global", "per_barrier_mondrian")


class CalibrationFileError(ValueError):
    """A calibration file that cannot be trusted (corrupted, foreign or inconsistent)."""


def _kind(value: Any, key: str) -> str:
    if value not in KINDS:
        raise ValueError(f"unknown kind {value!r} (expected one of {list(KINDS)})")
    return value


def _as_is(value: Any, key: str) -> Any:
    """A value the calibration checks when it is built (the score's name)."""
    return value


def _numbers(value: Any, key: str, allow_inf: bool = False) -> list[float]:
    if not isinstance(value, list):
        raise ValueError(f"{key!r} must be a list, got {type(value).__name__}")
    out = []
    for i, v in enumerate(value):
        if allow_inf and v == "inf":
            out.append(math.inf)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            hint = " or 'inf'" if allow_inf else ""
            raise ValueError(f"{key}[{i}] must be a number{hint}, got {v!r}")
        else:
            out.append(float(v))
    return out


def _numbers_or_null(value: Any, key: str) -> list[float] | None:
    return None if value is None else _numbers(value, key)


def _quantiles(value: Any, key: str) -> list[float]:
    return _numbers(value, key, allow_inf=True)


def _matrix(value: Any, key: str) -> list[list[float]]:
    """Equally long, non-empty lists of numbers."""
    if not isinstance(value, list) or not value:
        raise ValueError(f"{key!r} must be a non-empty list of lists of numbers, got {value!r}")
    rows = [_numbers(row, f"{key}[{r}]") for r, row in enumerate(value)]
    widths = sorted({len(row) for row in rows})
    if widths[0] == 0 or len(widths) > 1:
        raise ValueError(f"{key!r} rows must be non-empty and of one length, got lengths {widths}")
    return rows


def _counts(value: Any, key: str, nullable: bool = True) -> list[int] | None:
    if value is None and nullable:
        return None
    if not isinstance(value, list) or any(
        isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in value
    ):
        raise ValueError(f"{key!r} must be a list of non-negative integers, got {value!r}")
    return list(value)


def _min_sizes(value: Any, key: str) -> list[int]:
    return _counts(value, key, nullable=False)


def _number_or_null(value: Any, key: str) -> float | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
        raise ValueError(f"{key!r} must be a number or null, got {value!r}")
    return None if value is None else float(value)


def _int_or_null(value: Any, key: str) -> int | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"{key!r} must be an integer or null, got {value!r}")
    return value


def _object_or_null(value: Any, key: str) -> dict[str, Any] | None:
    if value is not None and not isinstance(value, dict):
        raise ValueError(f"{key!r} must be an object or null, got {type(value).__name__}")
    return value


def _time(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{key!r} must be an ISO time string, got {value!r}")
    return value


#: Every key of the format and its reader ``(value, key) -> value``.
READERS: dict[str, Callable[[Any, str], Any]] = {
    "kind": _kind,
    "score": _as_is,
    "thresholds": _numbers,
    "miscoverage": _numbers,
    "buffer": _number_or_null,
    "quantiles": _quantiles,
    "counts": _counts,
    "min_n_for_finite": _min_sizes,
    "source": _object_or_null,
    "created": _time,
    "calibration_group": _int_or_null,
    "calibration_thresholds": _numbers_or_null,
    "scales": _matrix,
    "scale_counts": _counts,
    "certificate": _object_or_null,
    "world": _object_or_null,
}
_COMMON = (
    "kind", "score", "thresholds", "miscoverage", "buffer", "quantiles", "counts",
    "min_n_for_finite", "source", "created",
)  # fmt: skip
#: The keys each kind must have.
REQUIRED = {
    "risk_aware_mondrian": _COMMON,
    "global": _COMMON,
    "per_barrier_mondrian": (*_COMMON, "scales", "scale_counts"),
}
#: The keys with one entry per risk group.
_PER_GROUP = ("miscoverage", "quantiles", "counts", "min_n_for_finite")


def write_calibration_file(path: str | os.PathLike[str], fields: dict[str, Any]) -> None:
    """Write ``fields`` (keys of :data:`READERS`) as a calibration file, atomically."""
    payload = {"format": FORMAT_TAG, "version": FORMAT_VERSION, **fields}
    payload["quantiles"] = ["inf" if math.isinf(q) else float(q) for q in fields["quantiles"]]
    write_json_atomic(path, payload)


def write_json_atomic(path: str | os.PathLike[str], payload: Any) -> None:
    """Write ``payload`` as strict JSON (no NaN or infinity) to ``path``, atomically.

    The JSON goes to a temporary file next to ``path``, which then replaces ``path``: a
    failure at any point (an unserialisable value, a full disk) leaves the previous file,
    if any, untouched and removes the temporary file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(payload, fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_calibration_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The fields of a calibration file, every present key read by its reader.

    Returns:
        A dict with every key of :data:`READERS` (None where an optional key is absent).

    Raises:
        FileNotFoundError: no such file.
        CalibrationFileError: not UTF-8 JSON, another format or version, a missing key, a
            value of the wrong type or length; the message names the path and the problem.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise CalibrationFileError(f"{path}: not UTF-8 text ({err})") from err
    try:
        raw = json.loads(text, parse_constant=_reject_constant)
    except ValueError as err:
        raise CalibrationFileError(f"{path}: invalid JSON ({err})") from err
    try:
        return _fields(raw)
    except ValueError as err:
        raise CalibrationFileError(f"{path}: {err}") from err


def _reject_constant(name: str) -> None:
    raise ValueError(f"non-standard JSON constant {name} (infinite quantiles are spelled 'inf')")


def _fields(raw: Any) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise ValueError(f"top level must be a JSON object, got {type(raw).__name__}")
    if raw.get("format") != FORMAT_TAG:
        raise ValueError(
            f"not an {FORMAT_TAG} file (format tag {raw.get('format')!r}, expected {FORMAT_TAG!r})"
        )
    version = raw.get("version")
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise ValueError(
            f"unsupported version {version!r} (this reader understands version {FORMAT_VERSION})"
        )
    kind = _kind(raw["kind"], "kind") if "kind" in raw else None
    missing = [k for k in REQUIRED.get(kind, _COMMON) if k not in raw]
    if missing:
        raise ValueError(f"missing keys {missing}")
    fields = {key: None if key not in raw else read(raw[key], key) for key, read in READERS.items()}
    if kind == "global" and fields["thresholds"]:
        raise ValueError(f"a global calibration has no thresholds, got {fields['thresholds']}")
    n_groups = len(fields["thresholds"]) + 1
    for key in _PER_GROUP:
        if fields[key] is not None and len(fields[key]) != n_groups:
            raise ValueError(
                f"length mismatch: {key!r} has {len(fields[key])} entries, expected {n_groups} "
                f"(len(thresholds) + 1)"
            )
    return fields
