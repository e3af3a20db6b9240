"""Checksummed weights files: a ``.pt`` and the JSON sidecar (its sha256) that proves it intact.

Both networks (:mod:`perception.bearing_net`, :mod:`perception.detector_net`) save and load
through here, so they load and fail the same way (:class:`WeightsError`).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "WeightsError",
    "WeightsKind",
    "build_error",
    "load_checked",
    "load_network",
    "save_checked",
    "sidecar_path",
]


class WeightsError(RuntimeError):
    """A network's weights file is missing, unreadable or does not fit."""


@dataclass(frozen=True)
class WeightsKind:
    """What a weights file holds, for the messages and the format check.

    Attributes:
        noun: What the messages call the weights (``"bearing-network"``).
        fmt: The payload's ``format`` string (``"lf_env.bearing_net/1"``).
        hint: How to get intact weights back (commands to retrain, or reinstall).
        reserved: Sidecar keys that :func:`save_checked` writes from the caller's
            ``written`` argument, which ``meta`` must not set.
    """

    noun: str
    fmt: str
    hint: str
    reserved: tuple[str, ...] = ("config", "weights_sha256")

    @property
    def opt_out(self) -> str:
        return (
            "for weights of your own that have no valid sidecar, load them with "
            "load_model(path, verify=False) or PipelineConfig(verify_weights=False)"
        )


def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar beside a weights file (``bearing_net.pt`` -> ``bearing_net.json``)."""
    return Path(path).with_suffix(".json")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_checked(
    path: str | Path,
    payload: dict[str, Any],
    written: dict[str, Any],
    meta: dict[str, Any],
    kind: WeightsKind,
) -> Path:
    """Write ``payload`` with torch and its sidecar (``written``, the sha256, then ``meta``).

    Raises:
        ValueError: ``meta`` sets one of ``kind.reserved``.

    Returns:
        The sidecar's path.
    """
    import torch

    clash = sorted(set(meta) & set(kind.reserved))
    if clash:
        raise ValueError(
            f"meta must not set {clash}: save_model writes {list(kind.reserved)} itself (a "
            "weights_sha256 from meta would no longer describe the file)"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": kind.fmt, **payload}, path)
    info = {**written, "weights_sha256": _sha256(path), **meta}
    json_path = sidecar_path(path)
    json_path.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    return json_path


def _short(exc: BaseException) -> str:
    """``Type: first line`` of an exception, at most 100 characters of message (the full
    error stays chained as the cause)."""
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {first[:100]}"


def _read_sidecar(path: Path, kind: WeightsKind) -> dict[str, Any]:
    """The sidecar of the weights at ``path`` as a dict (raises WeightsError otherwise)."""
    json_path = sidecar_path(path)
    tail = f"{kind.hint}; {kind.opt_out}."
    if not json_path.is_file():
        raise WeightsError(
            f"the {kind.noun} weights at {path} have no sidecar {json_path.name} beside "
            "them: expected the JSON that save_model writes, whose weights_sha256 proves the "
            f"weights intact, found none; {tail}"
        )
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(
            f"the sidecar {json_path} of the {kind.noun} weights is corrupted: expected "
            f"a JSON object with weights_sha256, found unparseable text ({_short(exc)}); {tail}"
        ) from exc
    if not isinstance(meta, dict):
        raise WeightsError(
            f"the sidecar {json_path} of the {kind.noun} weights is corrupted: expected "
            f"a JSON object with weights_sha256, found a JSON {type(meta).__name__}; {tail}"
        )
    return meta


def _verify(path: Path, meta: dict[str, Any], kind: WeightsKind) -> None:
    """The weights file's sha256 equals the one its sidecar records (else WeightsError)."""
    json_path = sidecar_path(path)
    tail = f"{kind.hint}; {kind.opt_out}."
    expected = meta.get("weights_sha256")
    if expected is None:
        raise WeightsError(
            f"the sidecar {json_path} has no weights_sha256: expected the sha256 of "
            f"{path.name} as save_model writes it, found only the keys {sorted(meta)[:8]}; "
            f"{tail}"
        )
    hex_digits = set("0123456789abcdef")
    if not (isinstance(expected, str) and len(expected) == 64 and set(expected) <= hex_digits):
        raise WeightsError(
            f"the sidecar {json_path} is corrupted: expected weights_sha256 as 64 lowercase "
            f"hex digits, found {expected!r}; {tail}"
        )
    found = _sha256(path)
    if found != expected:
        raise WeightsError(
            f"the {kind.noun} weights at {path} are not the ones their sidecar describes "
            f"(changed or replaced after they were saved): expected sha256 {expected} "
            f"(recorded in {json_path.name}), found {found}; {tail}"
        )


def load_checked(
    path: Path, kind: WeightsKind, verify: bool = True
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Read a weights file written by :func:`save_checked`.

    Args:
        path: The ``.pt`` file.
        kind: What it should hold.
        verify: Check the sidecar and the sha256 before reading the weights.

    Returns:
        ``(payload, sidecar or None)``; without ``verify`` the sidecar is read if it
        parses (else a warning, and None).

    Raises:
        WeightsError: see the module docstring.
        ValueError: ``verify`` is not a bool.
    """
    import torch

    if not isinstance(verify, bool):
        raise ValueError(f"verify must be True or False, got {verify!r}")
    if not path.is_file():
        raise WeightsError(f"{kind.noun} weights not found at {path}; {kind.hint}.")
    sidecar: dict[str, Any] | None = None
    if verify:
        sidecar = _read_sidecar(path, kind)
        _verify(path, sidecar, kind)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on a damaged file
        raise WeightsError(
            f"{kind.noun} weights at {path} are corrupted or unreadable "
            f"({_short(exc)}); {kind.hint}."
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != kind.fmt:
        raise WeightsError(
            f"{path} is not a {kind.noun} weights file (expected format {kind.fmt!r}); {kind.hint}."
        )
    if sidecar is None and sidecar_path(path).is_file():
        try:
            sidecar = _read_sidecar(path, kind)
        except WeightsError as exc:
            warnings.warn(f"{exc} Loaded without metadata (verify=False).", stacklevel=3)
    return payload, sidecar


def build_error(path: Path, kind: WeightsKind, exc: BaseException) -> WeightsError:
    """The error for a payload that does not fit the network it claims to be."""
    return WeightsError(
        f"{kind.noun} weights at {path} do not fit the network ({_short(exc)}); {kind.hint}."
    )


def load_network(
    path: Path, kind: WeightsKind, verify: bool, config_cls: type, net_cls: type
) -> tuple[Any, dict[str, Any]]:
    """``(network in eval mode, sidecar)`` of a checked weights file: ``config_cls`` from the
    payload's ``"config"``, ``net_cls(config)`` with its ``"state_dict"`` (a payload that does
    not fit raises :func:`build_error`'s WeightsError); without a sidecar (``verify=False``)
    the metadata is just the config."""
    payload, sidecar = load_checked(path, kind, verify)
    try:
        config = config_cls.from_dict(payload["config"])
        model = net_cls(config)
        model.load_state_dict(payload["state_dict"])
    except Exception as exc:
        raise build_error(path, kind, exc) from exc
    model.eval()
    return model, sidecar if sidecar is not None else {"config": config.to_dict()}
