"""The closed-loop certificate of a calibrated shield: its record and its file.

:class:`Certificate` holds what :func:`~safety_filters.certify.certify` found on fresh runs
of the loop using a shield: per risk group (:class:`GroupCertificate`) the visits, the
exceedances, the exact one-sided binomial verdict against the target delta_r and its
Clopper–Pearson bound; the union bound and the safety rate the runs show. The derived
values are computed from the counts, so a file whose verdicts its counts do not give is
rejected (:class:`CertificateFileError`).
"""

from __future__ import annotations

import json
import math
import numbers
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from safety_filters.binomial import (
    clopper_pearson_lower,
    clopper_pearson_upper,
    max_certified_exceedances,
    min_certification_size,
)
from safety_filters.conformal.io import write_json_atomic
from safety_filters.conformal.mondrian import _exact_miscoverage
from safety_filters.recalibrate import calibration_margins

__all__ = [
    "FORMAT_TAG",
    "FORMAT_VERSION",
    "Certificate",
    "CertificateFileError",
    "GroupCertificate",
]


FORMAT_TAG = "lf-env-certificate"
FORMAT_VERSION = 1


class CertificateFileError(ValueError):
    """A certificate file that cannot be trusted (corrupted, foreign or inconsistent)."""


@dataclass(frozen=True)
class GroupCertificate:
    """The certificate of one risk group: covered among the runs visiting it, or rarely visited.

    Two exact one-sided binomial tests, each at level alpha / 2 (alpha = 1 - confidence):

    * coverage: ``H0: p_r > delta_r`` with ``p_r = P(exceed in r | visit r)``, from the
      exceedances among the visiting runs (Binomial(n_r, p_r) given n_r);
    * rarity: ``H0: pi_r > delta_r`` with ``pi_r = P(visit r)``, from the visits among all
      runs (Binomial(N, pi_r)).

    The group is certified when either rejects: then, at confidence 1 - alpha, its runs are
    covered with probability >= 1 - delta_r or it is visited by at most a delta_r fraction
    of runs; either way ``P(visit r and exceed in r) <= delta_r``. A group the loop never
    visits needs only enough runs to show that it is rare.

    Attributes:
        group: The risk group r (0 = highest risk).
        runs: N, the runs of the certificate.
        visits: n_r, runs that visit the group before their first true violation.
        exceedances: e_r, of those, runs whose score exceeds the applied margin at some
            step in the group.
        miscoverage: The target delta_r.
        confidence: 1 - alpha of the group's verdict.
        upper_bound: delta_bar_r, the Clopper–Pearson upper bound on p_r at 1 - alpha / 2
            (1 when unvisited).
        visit_upper_bound: pi_bar_r, the same bound on pi_r.
        max_exceedances: The most exceedances n_r visits certify coverage with (-1: none).
        max_visits: The most visits among N runs that certify rarity (-1: none).
        covered: ``exceedances <= max_exceedances`` (equivalently delta_bar_r <= delta_r).
        rare: ``visits <= max_visits`` (equivalently pi_bar_r <= delta_r).
        certified: covered or rare.
        reason: Why not, when not certified ("" when certified).
    """

    group: int
    runs: int
    visits: int
    exceedances: int
    miscoverage: float
    confidence: float
    upper_bound: float = field(init=False)
    visit_upper_bound: float = field(init=False)
    max_exceedances: int = field(init=False)
    max_visits: int = field(init=False)
    covered: bool = field(init=False)
    rare: bool = field(init=False)
    certified: bool = field(init=False)
    reason: str = field(init=False)

    def __post_init__(self) -> None:
        for name in ("group", "runs", "visits", "exceedances"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        if not self.exceedances <= self.visits <= self.runs:
            raise ValueError(
                f"group {self.group}: need exceedances <= visits <= runs, got "
                f"{self.exceedances}, {self.visits}, {self.runs}"
            )
        n, e, delta = self.visits, self.exceedances, self.miscoverage
        level = _half_level(self.confidence)
        derived = {
            "upper_bound": float(clopper_pearson_upper(e, n, level)),
            "visit_upper_bound": float(clopper_pearson_upper(n, self.runs, level)),
            "max_exceedances": max_certified_exceedances(n, delta, level),
            "max_visits": max_certified_exceedances(self.runs, delta, level),
        }
        derived["covered"] = e <= derived["max_exceedances"]
        derived["rare"] = n <= derived["max_visits"]
        derived["certified"] = derived["covered"] or derived["rare"]
        derived["reason"] = "" if derived["certified"] else self._reason(derived, level)
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    def _reason(self, derived: dict[str, Any], level: Fraction) -> str:
        n, e, delta, conf = self.visits, self.exceedances, self.miscoverage, float(level)
        if derived["max_exceedances"] < 0:
            need = min_certification_size(delta, level)
            coverage = (
                f"too few visits to certify its coverage ({n}; delta={delta:g} at confidence "
                f"{conf:g} needs at least {need} even with zero exceedances)"
            )
        else:
            coverage = (
                f"too many exceedances ({e} of {n} visits, at most {derived['max_exceedances']} "
                f"certify delta={delta:g}; upper bound {derived['upper_bound']:.4g})"
            )
        if derived["max_visits"] < 0:
            need = min_certification_size(delta, level)
            rarity = f"and too few runs ({self.runs} < {need}) to show it is rarely visited"
        else:
            rarity = (
                f"and visited too often to be rare ({n} of {self.runs} runs, at most "
                f"{derived['max_visits']} show a visit rate <= {delta:g})"
            )
        return f"{coverage} {rarity}"


def _half_level(confidence: float) -> Fraction:
    """``1 - alpha / 2``, exactly: the level of each of a group's two tests."""
    return 1 - (1 - _exact_miscoverage(confidence, name="confidence")) / 2


@dataclass(frozen=True)
class Certificate:
    """A closed-loop certificate of one calibrated shield (see :func:`certify`).

    Attributes:
        method: The shield's method name (None if not given).
        kind: The calibration's kind (``"risk_aware_mondrian"``, ``"per_barrier_mondrian"``,
            ``"global"``).
        score: The score certified, ``"norm"`` or ``"barrier"``.
        thresholds: The calibration's risk thresholds.
        margins: The calibration's margins per group (:func:`calibration_margins`).
        confidence: 1 - alpha of every group's test.
        seeds: The seeds of the runs, in order.
        safe_runs: Runs whose true state stayed in the safe set to their end.
        groups: One :class:`GroupCertificate` per risk group.
        provenance: Free-form JSON-serialisable context (e.g. how the shield was chosen).
        runs: Number of runs.
        certified: Every group is certified. Under the null that some group is neither
            covered nor rare this happens with probability at most alpha (an
            intersection-union test), so ``certified`` holds at ``confidence``.
        union_bound: ``1 - sum_r min(delta_bar_r, pi_bar_r)``: a lower bound on the
            probability that a fresh run's margins cover its errors at every step
            (``P(visit r and exceed in r) <= min(p_r, pi_r)``). For groups every run visits
            it is ``1 - sum delta_bar_r``; an unvisited group adds its visit bound.
        union_bound_confidence: ``1 - R alpha``: a union over the 2R bounds at alpha / 2.
        safety_lower_bound: Clopper–Pearson lower bound on the safety rate at ``confidence``.
    """

    method: str | None
    kind: str
    score: str
    thresholds: tuple[float, ...]
    margins: tuple
    confidence: float
    seeds: tuple[int | None, ...]
    safe_runs: int
    groups: tuple[GroupCertificate, ...]
    provenance: dict[str, Any] | None = None
    runs: int = field(init=False)
    certified: bool = field(init=False)
    union_bound: float = field(init=False)
    union_bound_confidence: float = field(init=False)
    safety_lower_bound: float = field(init=False)

    def __post_init__(self) -> None:
        runs = len(self.seeds)
        if runs < 1 or not 0 <= self.safe_runs <= runs:
            raise ValueError(
                f"need runs >= 1 and 0 <= safe_runs <= runs, got {runs}, {self.safe_runs}"
            )
        if not self.groups or any(g.runs != runs for g in self.groups):
            raise ValueError(f"every group needs runs = {runs} (the number of seeds)")
        if self.provenance is not None:
            try:
                json.dumps(self.provenance, allow_nan=False)
            except (TypeError, ValueError) as err:
                raise ValueError(f"provenance must be JSON-serialisable: {err}") from err
        alpha = 1 - _exact_miscoverage(self.confidence, name="confidence")
        loss = sum(min(g.upper_bound, g.visit_upper_bound) for g in self.groups)
        derived = {
            "runs": runs,
            "certified": all(g.certified for g in self.groups),
            "union_bound": 1.0 - loss,
            "union_bound_confidence": float(max(Fraction(0), 1 - len(self.groups) * alpha)),
            "safety_lower_bound": float(
                clopper_pearson_lower(self.safe_runs, runs, self.confidence)
            ),
        }
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    def matches(self, calibration: Any) -> bool:
        """Whether ``calibration`` has exactly the kind, score, thresholds and margins
        certified here (a certificate belongs to one calibration)."""
        margins = calibration_margins(calibration)
        return (
            getattr(calibration, "kind", None) == self.kind
            and getattr(calibration, "score_", None) == self.score
            and tuple(calibration.thresholds) == self.thresholds
            and np.array_equal(margins, np.array(self.margins, dtype=float))
        )

    def summary(self) -> str:
        """One line per group and the verdict, for a log or a report."""
        lines = [
            f"{'certified' if self.certified else 'NOT certified'} at confidence "
            f"{self.confidence:g} over {self.runs} runs ({self.method or 'shield'}); union "
            f"bound {self.union_bound:.3f} (confidence {self.union_bound_confidence:g}); "
            f"safe {self.safe_runs}/{self.runs} (lower bound {self.safety_lower_bound:.3f})"
        ]
        for g in self.groups:
            verdict = "certified" if g.certified else g.reason
            lines.append(
                f"  group {g.group}: visited {g.visits}/{g.runs} (pi_bar "
                f"{g.visit_upper_bound:.4f}), exceeded {g.exceedances}/{g.visits} (delta_bar "
                f"{g.upper_bound:.4f}) vs delta {g.miscoverage:g}: {verdict}"
            )
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready contents (+inf margins spelled ``"inf"``; derived values included)."""
        return {
            "format": FORMAT_TAG,
            "version": FORMAT_VERSION,
            "method": self.method,
            "kind": self.kind,
            "score": self.score,
            "thresholds": list(self.thresholds),
            "margins": _json_margins(self.margins),
            "confidence": self.confidence,
            "seeds": list(self.seeds),
            "safe_runs": self.safe_runs,
            "groups": [
                {name: getattr(g, name) for name in GroupCertificate.__dataclass_fields__}
                for g in self.groups
            ],
            "provenance": self.provenance,
            **{name: getattr(self, name) for name in _DERIVED},
        }

    @classmethod
    def from_dict(cls, raw: Any) -> Certificate:
        """The certificate of :meth:`to_dict`'s contents, its derived values checked.

        Raises:
            CertificateFileError: a foreign or malformed payload, or derived values (the
                verdicts, bounds) that its counts do not give.
        """
        try:
            return _from_dict(raw)
        except CertificateFileError:
            raise
        except (KeyError, TypeError, ValueError) as err:
            raise CertificateFileError(f"malformed certificate: {err}") from err

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the certificate atomically to a versioned JSON file."""
        write_json_atomic(Path(path), self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Certificate:
        """Read a certificate written by :meth:`save`.

        Raises:
            FileNotFoundError: no such file.
            CertificateFileError: not JSON, not a certificate, or inconsistent; the message
                names the path.
        """
        path = Path(path)
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, ValueError) as err:
            raise CertificateFileError(f"{path}: invalid JSON ({err})") from err
        try:
            return cls.from_dict(raw)
        except CertificateFileError as err:
            raise CertificateFileError(f"{path}: {err}") from err


_DERIVED = ("runs", "certified", "union_bound", "union_bound_confidence", "safety_lower_bound")


def _json_margins(margins: Any) -> Any:
    if isinstance(margins, tuple | list):
        return [_json_margins(m) for m in margins]
    return "inf" if math.isinf(margins) else float(margins)


def _read_margins(raw: Any) -> Any:
    if isinstance(raw, list):
        return tuple(_read_margins(m) for m in raw)
    if raw == "inf":
        return math.inf
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise ValueError(f"margins must be numbers or 'inf', got {raw!r}")
    return float(raw)


def _from_dict(raw: Any) -> Certificate:
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_TAG:
        got = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
        raise CertificateFileError(f"not an {FORMAT_TAG} file (format {got!r})")
    if raw.get("version") != FORMAT_VERSION:
        raise CertificateFileError(
            f"unsupported version {raw.get('version')!r} (this reader understands {FORMAT_VERSION})"
        )
    groups = tuple(
        GroupCertificate(
            g["group"],
            g["runs"],
            g["visits"],
            g["exceedances"],
            g["miscoverage"],
            g["confidence"],
        )
        for g in raw["groups"]
    )
    cert = Certificate(
        raw["method"],
        raw["kind"],
        raw["score"],
        tuple(float(t) for t in raw["thresholds"]),
        _read_margins(raw["margins"]),
        raw["confidence"],
        tuple(None if s is None else int(s) for s in raw["seeds"]),
        raw["safe_runs"],
        groups,
        raw["provenance"],
    )
    stored = [
        (f"groups[{r}].{k}", g[k], getattr(groups[r], k))
        for r, g in enumerate(raw["groups"])
        for k in g
    ]
    stored += [(k, raw[k], getattr(cert, k)) for k in _DERIVED]
    for key, value, expected in stored:
        same = (
            math.isclose(value, expected, rel_tol=1e-9, abs_tol=1e-12)
            if isinstance(expected, float) and not isinstance(value, bool | str)
            else value == expected
        )
        if not same:
            raise CertificateFileError(
                f"inconsistent certificate: {key} is {value!r}, its counts give {expected!r}"
            )
    return cert
