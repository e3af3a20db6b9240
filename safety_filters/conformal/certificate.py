"""The closed-loop certificate of a calibration: runs of its loop, the exact tests, the record.

A calibration's coverage holds only for runs of the closed loop its data came from. A
certificate checks it on fresh runs of the loop that USES the calibration's shield
(docs/conventions.md §11): :class:`Trajectory` records one run as the shield saw it (true
state, estimate, applied margin, risk group), :class:`TrajectoryBatch` N of them in padded
arrays; :func:`certify_trajectories` counts per risk
group the runs that visit the group and those whose score exceeds the applied margin there,
and applies an exact one-sided binomial test of coverage or rarity against the target
delta_r; :class:`Certificate` holds the counts, the verdicts, the union bound and the safety
rate the runs show, and is saved on its own or inside the calibration's file. The derived
values are computed from the counts, so a file whose verdicts its counts do not give is
rejected (:class:`CertificateFileError`). Running a loop to get the runs is the caller's
(:func:`safety_filters.closed_loop.certify` on a Gymnasium vector env, lf-bench on its
batched world).
"""

from __future__ import annotations

import json
import math
import numbers
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from safety_filters.conformal.io import write_json_atomic
from safety_filters.conformal.ranks import (
    clopper_pearson_lower,
    clopper_pearson_upper,
    exact_rate,
    max_certified_exceedances,
    min_certification_size,
)
from safety_filters.conformal.scores import BarrierScore, NormScore, Score

__all__ = [
    "FORMAT_TAG",
    "FORMAT_VERSION",
    "Certificate",
    "CertificateFileError",
    "GroupCertificate",
    "Trajectory",
    "TrajectoryBatch",
    "calibration_data",
    "certify_trajectories",
    "check_seed_blocks",
    "json_margins",
]


# ------------------------------------------------------------------------------ the runs


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One run of a shielded closed loop, as the shield saw it (T control steps).

    Attributes:
        x_true: ``[T + 1, n]`` true states at the control instants 0..T.
        x_hat: ``[T + 1, n]`` estimates at the same instants.
        safe: ``[T + 1]`` bool, the true state is in the safe set.
        margin: ``[T]`` (one margin for every barrier) or ``[T, n_b]`` (one per barrier): the
            margin the shield applied to the action it computed from ``x_hat[t]``; +inf
            where it had no certificate (and stopped), NaN where it applied none (bad input).
        group: ``[T]`` the calibration's risk group of ``x_hat[t]`` (the shield's report).
        seed: The run's seed, or None.
    """

    x_true: np.ndarray
    x_hat: np.ndarray
    safe: np.ndarray
    margin: np.ndarray
    group: np.ndarray
    seed: int | None = None

    def __post_init__(self) -> None:
        x, x_hat = (np.array(a, dtype=float) for a in (self.x_true, self.x_hat))
        if x.ndim != 2 or x.shape != x_hat.shape or x.shape[0] < 1:
            raise ValueError(
                f"x_true and x_hat must be [T + 1, n] arrays of one shape, got {x.shape} and "
                f"{x_hat.shape}"
            )
        if not np.isfinite(x).all():
            t = int(np.argwhere(~np.isfinite(x))[0, 0])
            raise ValueError(f"x_true is not finite at step {t}: the true state must be known")
        steps = x.shape[0] - 1
        safe = np.array(self.safe)
        if safe.shape != (steps + 1,) or safe.dtype != bool:
            raise ValueError(f"safe must be [T + 1] = [{steps + 1}] bools, got {safe.shape}")
        margin = np.array(self.margin, dtype=float)
        if margin.shape[:1] != (steps,) or margin.ndim not in (1, 2) or (margin < 0).any():
            raise ValueError(
                f"margin must be [T] or [T, n_b] with T = {steps} and values >= 0 (+inf, NaN "
                f"allowed), got shape {margin.shape}"
            )
        group = np.array(self.group)
        if group.shape != (steps,) or group.dtype.kind not in "iu" or (group < 0).any():
            raise ValueError(
                f"group must be [T] = [{steps}] non-negative ints, got {group.shape} "
                f"({group.dtype})"
            )
        seed = _seed(self.seed, "seed")
        arrays = {"x_true": x, "x_hat": x_hat, "safe": safe, "margin": margin, "group": group}
        for name, arr in arrays.items():
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "seed", seed)

    @property
    def steps(self) -> int:
        """T, the control steps of the run."""
        return self.margin.shape[0]

    @property
    def cut(self) -> int:
        """The first instant whose true state is unsafe (T + 1 if none): the data end there."""
        bad = np.flatnonzero(~self.safe)
        return int(bad[0]) if bad.size else self.steps + 1

    def calibration_pair(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x_true, x_hat)`` up to (excluding) the first unsafe state, as calibration data
        are cut (:func:`~safety_filters.collect_calibration_data`)."""
        return self.x_true[: self.cut], self.x_hat[: self.cut]


def _seed(value: Any, what: str) -> int | None:
    """A run's seed as an int (or None), else a ValueError naming ``what``."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Integral)):
        raise ValueError(f"{what} must be an int or None, got {value!r}")
    return None if value is None else int(value)


@dataclass(frozen=True, eq=False)
class TrajectoryBatch(Sequence):
    """N runs of one shielded closed loop in padded arrays, as the shield saw them: run j is
    the :class:`Trajectory` ``batch[j]`` of its first ``steps[j]`` control steps, checked
    once for the whole batch (no N objects to build). The arrays are kept as given, as
    read-only views (not copies); what lies past a run's end is padding, never read.

    Attributes:
        x_true: ``[N, T + 1, n]`` true states; run j's are ``x_true[j, : steps[j] + 1]``.
        x_hat: ``[N, T + 1, n]`` estimates.
        safe: ``[N, T + 1]`` bool, the true state is in the safe set.
        margin: ``[N, T]`` or ``[N, T, n_b]`` the margins the shield applied (as
            :attr:`Trajectory.margin`).
        group: ``[N, T]`` ints, the calibration's risk groups of the estimates.
        steps: ``[N]`` ints in ``0..T``, each run's control steps T_j.
        seeds: The N runs' seeds (ints or None), or None for none.
    """

    x_true: np.ndarray
    x_hat: np.ndarray
    safe: np.ndarray
    margin: np.ndarray
    group: np.ndarray
    steps: np.ndarray
    seeds: Sequence[int | None] | None = None

    def __post_init__(self) -> None:
        x, x_hat = (np.asarray(a, dtype=float) for a in (self.x_true, self.x_hat))
        if x.ndim != 3 or x.shape != x_hat.shape or x.shape[1] < 1:
            raise ValueError(
                f"x_true and x_hat must be [N, T + 1, n] arrays of one shape, got {x.shape} "
                f"and {x_hat.shape}"
            )
        runs, horizon = x.shape[0], x.shape[1] - 1
        steps = np.asarray(self.steps)
        if steps.shape != (runs,) or steps.dtype.kind not in "iu":
            raise ValueError(
                f"steps must be [N] = [{runs}] ints, got {steps.shape} ({steps.dtype})"
            )
        if runs and not (0 <= steps.min() and steps.max() <= horizon):
            raise ValueError(f"steps must be in 0..T = 0..{horizon}, got {steps.tolist()}")
        instants = np.arange(horizon + 1)[None, :] <= steps[:, None]  # [N, T + 1] in a run
        bad = ~np.isfinite(x).all(axis=-1) & instants
        if bad.any():
            j, t = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(
                f"run {j}: x_true is not finite at step {t}: the true state must be known"
            )
        safe = np.asarray(self.safe)
        if safe.shape != (runs, horizon + 1) or safe.dtype != bool:
            raise ValueError(
                f"safe must be [N, T + 1] = [{runs}, {horizon + 1}] bools, got {safe.shape} "
                f"({safe.dtype})"
            )
        margin = np.asarray(self.margin, dtype=float)
        ran = instants[:, 1:]  # [N, T] the control steps of each run
        negative = (margin < 0) & (ran if margin.ndim == 2 else ran[..., None])
        if margin.shape[:2] != (runs, horizon) or margin.ndim not in (2, 3) or negative.any():
            raise ValueError(
                f"margin must be [N, T] or [N, T, n_b] with N = {runs}, T = {horizon} and "
                f"values >= 0 in each run (+inf, NaN allowed), got shape {margin.shape}"
            )
        group = np.asarray(self.group)
        if (
            group.shape != (runs, horizon)
            or group.dtype.kind not in "iu"
            or ((group < 0) & ran).any()
        ):
            raise ValueError(
                f"group must be [N, T] = [{runs}, {horizon}] non-negative ints, got "
                f"{group.shape} ({group.dtype})"
            )
        seeds = None if self.seeds is None else list(self.seeds)
        if seeds is not None:
            if len(seeds) != runs:
                raise ValueError(f"seeds must hold one seed per run ({runs}), got {len(seeds)}")
            seeds = tuple(_seed(s, "a seed") for s in seeds)
        arrays = {"x_true": x, "x_hat": x_hat, "safe": safe, "margin": margin, "group": group,
                  "steps": steps}  # fmt: skip
        for name, arr in arrays.items():
            view = arr.view()
            view.flags.writeable = False
            object.__setattr__(self, name, view)
        object.__setattr__(self, "seeds", seeds)

    def __len__(self) -> int:
        return self.x_true.shape[0]

    def __getitem__(self, j: int) -> Trajectory:
        """Run j as a :class:`Trajectory` (its own checked copies)."""
        if isinstance(j, bool) or not isinstance(j, numbers.Integral):
            raise TypeError(f"a run is indexed by an int, got {j!r}")
        if not -len(self) <= j < len(self):
            raise IndexError(f"run {j} of a batch of {len(self)}")
        j = int(j) % len(self)
        t = int(self.steps[j])
        seed = None if self.seeds is None else self.seeds[j]
        return Trajectory(
            self.x_true[j, : t + 1], self.x_hat[j, : t + 1], self.safe[j, : t + 1],
            self.margin[j, :t], self.group[j, :t], seed,
        )  # fmt: skip

    @property
    def cuts(self) -> np.ndarray:
        """``[N]`` each run's :attr:`Trajectory.cut`: its first unsafe instant (T_j + 1 if
        none)."""
        horizon = self.safe.shape[1] - 1
        unsafe = ~self.safe & (np.arange(horizon + 1)[None, :] <= self.steps[:, None])
        return np.where(unsafe.any(axis=1), unsafe.argmax(axis=1), self.steps + 1)


def calibration_data(trajectories: Sequence[Trajectory] | TrajectoryBatch) -> tuple[list, list]:
    """The cut ``(trues, ests)`` pairs of runs, ready for a calibration's ``fit``."""
    if isinstance(trajectories, TrajectoryBatch):
        batch = trajectories
        cuts = batch.cuts
        kept = np.arange(batch.x_true.shape[1])[None, :] < cuts[:, None]  # [N, T + 1]
        # One block of every run's steps, a run after another: each pair is a view of it.
        split = np.cumsum(cuts)[:-1]
        trues, ests = (list(np.split(a[kept], split)) if len(batch) else []
                       for a in (batch.x_true, batch.x_hat))  # fmt: skip
        return trues, ests
    trues, ests = [], []
    for j, tr in enumerate(trajectories):
        if not isinstance(tr, Trajectory):
            raise ValueError(f"trajectory {j} must be a Trajectory, got {type(tr).__name__}")
        x, x_hat = tr.calibration_pair()
        trues.append(x)
        ests.append(x_hat)
    return trues, ests


def check_seed_blocks(blocks: Sequence[Sequence[int]], name: str = "seeds") -> list[list[int]]:
    """Blocks of seeds checked to be fresh runs: ints >= 0, no seed twice in any block.

    Args:
        blocks: One or more non-empty sequences of seeds.
        name: What the blocks are, for the message.

    Returns:
        The blocks as lists of ints.

    Raises:
        ValueError: an empty block or none at all, a seed that is not an int >= 0, or a
            seed that appears twice (a repeated seed repeats a run: it is not a fresh one).
    """
    out = []
    for k, block in enumerate(blocks):
        block = list(block)
        if not block or any(
            isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 0 for s in block
        ):
            raise ValueError(f"{name}[{k}] must be a non-empty list of ints >= 0, got {block!r}")
        out.append([int(s) for s in block])
    if not out:
        raise ValueError(f"{name} must hold at least one block of seeds")
    flat = [s for block in out for s in block]
    if len(set(flat)) != len(flat):
        twice = sorted({s for s in flat if flat.count(s) > 1})[:5]
        raise ValueError(
            f"{name}: seeds {twice} appear twice; a repeated seed repeats a run, which is "
            "not a fresh one"
        )
    return out


# ------------------------------------------------------------------------ the record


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
    return 1 - (1 - exact_rate(confidence, name="confidence")) / 2


@dataclass(frozen=True)
class Certificate:
    """A closed-loop certificate of one calibrated shield (see :func:`certify`).

    Attributes:
        method: The shield's method name (None if not given).
        kind: The calibration's kind (``"risk_aware_mondrian"``, ``"per_barrier_mondrian"``,
            ``"global"``).
        score: The score certified, ``"norm"`` or ``"barrier"``.
        thresholds: The calibration's risk thresholds.
        margins: The calibration's margins per group (its ``margins_``).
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
        alpha = 1 - exact_rate(self.confidence, name="confidence")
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
        margins = _margins(calibration)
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
            "margins": json_margins(self.margins),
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


def json_margins(margins: Any) -> Any:
    """Nested margins (floats, lists, tuples) as strict JSON: lists, +inf spelled ``"inf"``."""
    if isinstance(margins, tuple | list):
        return [json_margins(m) for m in margins]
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


# -------------------------------------------------------------------------- the tests


def _margins(calibration: Any) -> np.ndarray:
    """The margins a calibration applies, one row per risk group (its ``margins_``)."""
    if not hasattr(type(calibration), "margins_"):
        raise ValueError(
            "expected a RiskAwareMondrianCP, PerBarrierMondrianCP or GlobalCP calibration (one "
            f"with per-group targets delta_r), got {type(calibration).__name__}"
        )
    return calibration.margins_


def _targets(calibration: Any) -> tuple[float, ...]:
    """The per-group targets delta_r of a calibration (one for a GlobalCP)."""
    deltas = calibration.miscoverage
    return tuple(deltas) if isinstance(deltas, tuple) else (float(deltas),)


def _check_score(calibration: Any, score: Score | None) -> Score:
    name = calibration.score_
    if score is None:
        if name != "norm":
            raise ValueError(
                f"this calibration certifies the {name!r} score: pass score=BarrierScore("
                "barriers, lipschitz) (the shield's model's barriers)"
            )
        return NormScore()
    if not isinstance(score, NormScore | BarrierScore) or score.name != name:
        raise ValueError(f"this calibration certifies the {name!r} score, got score={score!r}")
    return score


def certify_trajectories(
    trajectories: Sequence[Trajectory] | TrajectoryBatch,
    calibration: Any,
    *,
    score: Score | None = None,
    confidence: float = 0.95,
    method: str | None = None,
    provenance: dict[str, Any] | None = None,
) -> Certificate:
    """The closed-loop certificate of a calibration from fresh runs of the loop using it.

    Each run is cut at its first true violation (as calibration data are). A run visits
    group r when one of its remaining control steps has its estimate in r; it exceeds there
    when at one of those steps the score exceeds the margin the shield applied:
    ``s(x, x_hat) > q`` for a margin for every barrier, or, for one margin per barrier
    (a :class:`PerBarrierMondrianCP`), ``|h_l(x) - h_l(x_hat)| / L_l > q_l`` for some
    barrier l. An infinite margin covers; a NaN margin or a non-finite estimate does not
    (the shield applied no certified margin there).

    What is guaranteed, and under which assumption: the runs are i.i.d. draws of ONE closed
    loop, the same shield, calibration, controller, estimator and scenario distribution as
    the runs the guarantee is about (the caller keeps the seeds disjoint from the ones the
    calibration was fitted on and from the test trials). For group r let
    ``pi_r = P(a run visits r)`` and ``p_r = P(it exceeds in r | it visits r)``. The
    visits among N runs are Binomial(N, pi_r); given which runs visit r (conditioning on
    their number n_r) the exceedances among them are Binomial(n_r, p_r). So, with
    alpha = 1 - confidence:

    * a group is certified when an exact one-sided binomial test at level alpha / 2 shows
      ``p_r <= delta_r`` (coverage) or ``pi_r <= delta_r`` (rarity), so a wrong verdict
      for a group with ``p_r > delta_r`` and ``pi_r > delta_r`` has probability
      <= alpha / 2 + alpha / 2;
    * the certificate is ``certified`` when every group is: an intersection-union test,
      wrong with probability <= alpha (a group whose claim is false passes on its own with
      at most that). At confidence 1 - alpha every group is then covered at 1 - delta_r
      among the runs visiting it, or visited by at most a delta_r fraction of runs; either
      way ``P(visit r and exceed in r) <= delta_r``, so the margins cover the errors at
      every step of a fresh run with probability >= ``1 - sum_r delta_r`` (Theorem 1's
      union bound, now for the loop that uses the shield);
    * ``union_bound = 1 - sum_r min(delta_bar_r, pi_bar_r)`` is that probability's bound
      from the data (the Clopper–Pearson bounds at 1 - alpha / 2), at confidence
      ``1 - R alpha`` (a union over its 2R bounds);
    * ``safety_lower_bound`` is the direct Monte-Carlo bound on the safety rate at
      ``confidence``.

    Why a data-dependent accept/reject keeps validity: the verdict is a binomial test on
    runs that played no part in choosing the calibration, a PAC statement about the shield
    (its exceedance rate is below delta_r, at confidence 1 - alpha), not a conformal
    quantile read after the fact. Choosing among several shields by their certificates
    needs the error spent over the candidates (:func:`safety_filters.in_loop.certify_inflations`).

    Args:
        trajectories: N runs of ONE closed loop under this calibration: :class:`Trajectory`
            objects, or one :class:`TrajectoryBatch` (the same certificate, without N
            objects).
        calibration: The calibration the shield applied (its targets delta_r, its groups,
            its score).
        score: The calibration's score: None for the norm score, a
            :class:`~safety_filters.BarrierScore` for a barrier-scored or per-barrier one.
        confidence: 1 - alpha of each group's test.
        method: The shield's method name, for the record.
        provenance: Free-form JSON-serialisable context, for the record.

    Returns:
        The :class:`Certificate`.

    Raises:
        ValueError: no runs, a calibration without targets, the wrong score, margins of the
            wrong shape for the calibration, or groups out of range.
    """
    margins = _margins(calibration)
    deltas = _targets(calibration)
    per_barrier = margins.ndim == 2
    score = _check_score(calibration, score)
    width = margins.shape[1] if per_barrier else None
    read = _batch_steps if isinstance(trajectories, TrajectoryBatch) else _list_steps
    run, x, x_hat, q, group, seeds, safe_runs = read(trajectories, width, len(deltas))
    known = np.isfinite(x_hat).all(axis=-1)  # [M]
    x_est = np.where(known[:, None], x_hat, x)  # a finite stand-in; those steps exceed anyway
    if per_barrier:
        if score.n_barriers != width:
            raise ValueError(f"score has {score.n_barriers} barriers, the margins {width}")
        s = score.per_barrier(x, x_est)  # [M, n_b]
        exceed = ((s > q) | np.isnan(q)).any(axis=-1)
    else:
        s = score(x, x_est)  # [M]
        exceed = (s > q) | np.isnan(q)
    exceed |= ~known
    n_groups, runs = len(deltas), len(seeds)
    visits = np.zeros((runs, n_groups), dtype=bool)
    visits[run, group] = True
    exceeded = np.zeros_like(visits)
    exceeded[run[exceed], group[exceed]] = True
    groups = tuple(
        GroupCertificate(r, runs, int(visits[:, r].sum()), int(exceeded[:, r].sum()), d, confidence)
        for r, d in enumerate(deltas)
    )
    return Certificate(
        method=method,
        kind=calibration.kind,
        score=calibration.score_,
        thresholds=tuple(float(t) for t in calibration.thresholds),
        margins=_nested(margins),
        confidence=float(confidence),
        seeds=seeds,
        safe_runs=safe_runs,
        groups=groups,
        provenance=provenance,
    )


class _Steps(NamedTuple):
    """The control steps a certificate counts, of every run (up to its cut, as calibration
    data are cut): ``run`` ``[M]`` the run of each, ``x``, ``x_hat`` ``[M, n]``, ``q`` ``[M]``
    or ``[M, n_b]`` the applied margins, ``group`` ``[M]``; the runs' seeds and how many of
    them stayed safe to their end."""

    run: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    q: np.ndarray
    group: np.ndarray
    seeds: tuple[int | None, ...]
    safe_runs: int


def _list_steps(trajectories: Sequence[Trajectory], width: int | None, n_groups: int) -> _Steps:
    trajs = list(trajectories)
    for j, tr in enumerate(trajs):
        if not isinstance(tr, Trajectory):
            raise ValueError(f"trajectory {j} must be a Trajectory, got {type(tr).__name__}")
    if not trajs:
        raise ValueError("certify_trajectories needs at least one run")
    expected = f"[T, {width}] (one per barrier)" if width is not None else "[T]"
    for j, tr in enumerate(trajs):
        got = tr.margin.shape[1] if tr.margin.ndim == 2 else None
        if got != width:
            raise ValueError(
                f"trajectory {j}: margins of shape {tr.margin.shape}, expected {expected} for "
                "this calibration"
            )
        if tr.group.size and tr.group.max() >= n_groups:
            raise ValueError(
                f"trajectory {j}: group {int(tr.group.max())} out of range for "
                f"{n_groups} risk group(s)"
            )
    used = [min(tr.cut, tr.steps) for tr in trajs]
    return _Steps(
        np.repeat(np.arange(len(trajs)), used),
        *(
            np.concatenate([getattr(tr, name)[:m] for tr, m in zip(trajs, used, strict=True)])
            for name in ("x_true", "x_hat", "margin", "group")
        ),
        tuple(tr.seed for tr in trajs),
        int(sum(bool(tr.safe.all()) for tr in trajs)),
    )


def _batch_steps(batch: TrajectoryBatch, width: int | None, n_groups: int) -> _Steps:
    if not len(batch):
        raise ValueError("certify_trajectories needs at least one run")
    got = batch.margin.shape[2] if batch.margin.ndim == 3 else None
    if got != width:
        expected = f"[N, T, {width}] (one per barrier)" if width is not None else "[N, T]"
        raise ValueError(
            f"the runs' margins have shape {batch.margin.shape}, expected {expected} for this "
            "calibration"
        )
    horizon = batch.group.shape[1]
    ran = np.arange(horizon)[None, :] < batch.steps[:, None]  # [N, T]
    out_of_range = ran & (batch.group >= n_groups)
    if out_of_range.any():
        j = int(np.flatnonzero(out_of_range.any(axis=1))[0])
        raise ValueError(
            f"trajectory {j}: group {int(batch.group[j][ran[j]].max())} out of range for "
            f"{n_groups} risk group(s)"
        )
    cuts = batch.cuts
    counted = np.arange(horizon)[None, :] < np.minimum(cuts, batch.steps)[:, None]  # [N, T]
    arrays = (batch.x_true[:, :horizon], batch.x_hat[:, :horizon], batch.margin, batch.group)
    time_major = batch.x_true.strides[0] < batch.x_true.strides[1]
    if time_major:
        # Time-major memory (a step of every run, then the next): gathered in that order,
        # which reads memory in sequence; the counts do not depend on the order of steps.
        counted = counted.T
        arrays = tuple(np.moveaxis(a, 0, 1) for a in arrays)
    run = np.nonzero(counted)[1 if time_major else 0]
    seeds = batch.seeds if batch.seeds is not None else (None,) * len(batch)
    return _Steps(
        run, *(a[counted] for a in arrays), tuple(seeds), int((cuts == batch.steps + 1).sum())
    )


def _nested(margins: np.ndarray) -> tuple:
    return tuple(_nested(m) if m.ndim else float(m) for m in margins)
