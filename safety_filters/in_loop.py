"""A calibration made in the loop it runs: find a fixed point, then certify it along inflations.

The algorithm behind a certified method (docs/conventions.md §11), parameterised by two
callables so that any batched runner plugs in:

* ``run(calibration, seeds) -> runs``: the closed loop under the shield of that
  calibration, one :class:`~safety_filters.conformal.certificate.Trajectory` per seed (e.g.
  ``functools.partial(run_closed_loop, env, policy, method)``);
* ``fit(runs) -> calibration``: a calibration fitted on runs (e.g. a
  ``RiskAwareMondrianCP`` on :func:`~safety_filters.conformal.certificate.calibration_data`).

A chain of shielded followers is one closed loop with one calibration per follower: pass a
list of calibrations, and ``run`` returns one list of runs per follower, ``fit`` takes those
lists and returns one calibration per follower, and a step is certified when every
follower's certificate is.

:func:`find_calibration` iterates run-and-refit with a monotone update until the margins stop
moving; :func:`certify_inflations` certifies the result on fresh runs along a fixed sequence
of inflations with the error spent over the budget; :func:`certified_calibration` does both.
:func:`find_steps`, :func:`certify_steps` and :func:`certified_steps` are the same
procedures as generators of their runs (``(calibration, seeds)`` out, the runs back in), so
that a runner can batch the runs of several procedures; :func:`drive` runs one with ``run``.
:func:`with_margins`, :func:`inflate` and :func:`pac_calibration` rebuild a calibration with
other margins between the steps.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from safety_filters.conformal import (
    ConformalWarning,
    GlobalCP,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    Score,
)
from safety_filters.conformal.certificate import (
    Certificate,
    certify_trajectories,
    check_seed_blocks,
)
from safety_filters.conformal.mondrian import SCALE_FLOOR
from safety_filters.conformal.ranks import exact_rate, kth_smallest, pac_conformal_rank

__all__ = [
    "DEFAULT_INFLATIONS",
    "CertifiedCalibration",
    "FindResult",
    "InflationSearch",
    "Steps",
    "certified_calibration",
    "certified_steps",
    "certify_inflations",
    "certify_steps",
    "drive",
    "find_calibration",
    "find_steps",
    "inflate",
    "pac_calibration",
    "with_margins",
]

#: The inflation factors tried in order, stated in advance (the budget is their number).
DEFAULT_INFLATIONS = (1.0, 1.1, 1.25, 1.5, 2.0)

RunFn = Callable[[Any, list[int]], Sequence]
FitFn = Callable[[Sequence], Any]
#: A procedure as steps: yields ``(calibration, seeds)``, is sent the runs, returns its result.
Steps = Generator[tuple[Any, list[int]], Sequence, Any]

_KINDS = (RiskAwareMondrianCP, PerBarrierMondrianCP, GlobalCP)


# -------------------------------------------------------------------- calibration edits


def _check_kind(calibration: Any) -> None:
    if not isinstance(calibration, _KINDS):
        raise ValueError(
            "expected a RiskAwareMondrianCP, PerBarrierMondrianCP or GlobalCP calibration (one "
            f"with per-group targets delta_r), got {type(calibration).__name__}"
        )


def with_margins(calibration: Any, margins: Any, *, source: dict | None = None) -> Any:
    """A calibration of the same kind and settings that applies ``margins`` instead.

    Args:
        calibration: A fitted RiskAwareMondrianCP, PerBarrierMondrianCP or GlobalCP.
        margins: The new margins, shaped like its ``margins_``, >= 0, +inf allowed (for a
            PerBarrierMondrianCP a row is all finite or all +inf).
        source: The new calibration's provenance (default the old one's).

    Returns:
        A new calibration built from quantiles (thresholds, targets, buffer, score, counts,
        provenance and world kept; no scores, no certificate). Its warnings about infinite groups
        are not repeated.

    Raises:
        ValueError: another kind of calibration, or margins of the wrong shape or sign.
    """
    _check_kind(calibration)
    old = calibration.margins_
    m = np.array(margins, dtype=float)
    if m.shape != old.shape or np.isnan(m).any() or (m < 0).any():
        raise ValueError(f"margins must be {old.shape} values >= 0 (+inf allowed), got {m!r}")
    cp = calibration
    source = cp.source_ if source is None else source
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        if isinstance(cp, PerBarrierMondrianCP):
            inf_rows = np.isinf(m).any(axis=1)
            if (np.isinf(m).all(axis=1) != inf_rows).any():
                raise ValueError(f"a per-barrier row must be all finite or all +inf, got {m!r}")
            # Quantile 1 and the margins as scales reproduce them exactly (a zero margin is
            # floored at SCALE_FLOOR, never lowered).
            q = np.where(inf_rows, math.inf, 1.0)
            scales = np.where(inf_rows[:, None], 1.0, np.maximum(m, SCALE_FLOOR))
            return PerBarrierMondrianCP.from_quantiles(
                cp.thresholds, cp.miscoverage, q, scales, cp.buffer, cp.counts_,
                cp.scale_counts_, source=source, world=cp.world_,
            )  # fmt: skip
        if isinstance(cp, RiskAwareMondrianCP):
            return RiskAwareMondrianCP.from_quantiles(
                cp.thresholds, cp.miscoverage, m, cp.buffer, cp.counts_, score=cp.score_,
                source=source, world=cp.world_,
            )  # fmt: skip
        return GlobalCP.from_quantile(
            cp.miscoverage, float(m[0]), cp.count_, group=cp.calibration_group_,
            thresholds=cp.calibration_thresholds_, score=cp.score_, source=source,
            world=cp.world_,
        )  # fmt: skip


def inflate(calibration: Any, factor: float) -> Any:
    """The calibration with every margin multiplied by ``factor`` >= 1 (+inf stays +inf)."""
    if (
        isinstance(factor, bool)
        or not isinstance(factor, numbers.Real)
        or not (math.isfinite(factor) and factor >= 1)
    ):
        raise ValueError(f"an inflation factor must be a finite number >= 1, got {factor!r}")
    _check_kind(calibration)
    return with_margins(calibration, calibration.margins_ * float(factor))


def pac_calibration(calibration: Any, confidence: float) -> Any:
    """The calibration re-ranked with the PAC rank
    (:func:`~safety_filters.conformal.ranks.pac_conformal_rank`).

    Group r's quantile becomes the k-th smallest of its scores with
    ``k = pac_conformal_rank(n_r, delta_r, confidence)`` instead of the marginal rank: with
    probability >= ``confidence`` over the calibration runs, its coverage of a fresh run of
    the same loop is at least ``1 - delta_r`` (for a PerBarrierMondrianCP, of the normalised
    score, given its scale half).

    Args:
        calibration: A calibration fitted on scores (``scores_`` set).
        confidence: The probability over the calibration draw, in (0, 1).

    Returns:
        A new calibration of the same kind; its ``source_`` records the rank.
    """
    _check_kind(calibration)
    scores = calibration.scores_
    if scores is None:
        raise ValueError(
            "pac_calibration needs a calibration fitted on scores (scores_ is None: it was "
            "built from quantiles)"
        )
    cp = calibration
    source = {**(cp.source_ or {}), "rank": "pac", "pac_confidence": float(confidence)}
    if isinstance(cp, GlobalCP):
        s = np.asarray(scores)
        k = pac_conformal_rank(s.size, cp.miscoverage, confidence)
        return with_margins(cp, [kth_smallest(s, k)], source=source)
    q = np.array(
        [
            kth_smallest(s, pac_conformal_rank(s.size, d, confidence))
            for s, d in zip(scores, cp.miscoverage, strict=True)
        ]
    )
    if isinstance(cp, PerBarrierMondrianCP):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            return PerBarrierMondrianCP.from_quantiles(
                cp.thresholds, cp.miscoverage, q, cp.scales_, cp.buffer, cp.counts_,
                cp.scale_counts_, source=source, world=cp.world_,
            )  # fmt: skip
    return with_margins(cp, q, source=source)


# -------------------------------------------------------------- one or several followers


def _agents(calibration: Any, name: str) -> tuple[list, bool]:
    """The calibrations of the shielded followers, and whether a list was given."""
    if isinstance(calibration, list | tuple):
        if not calibration:
            raise ValueError(f"{name} must be a calibration or a non-empty list (one per follower)")
        for c in calibration:
            _check_kind(c)
        return list(calibration), True
    _check_kind(calibration)
    return [calibration], False


def _margins(calibrations: list) -> np.ndarray:
    """``[A, R]`` (or ``[A, R, n_b]``) margins of A followers' calibrations."""
    return np.stack([c.margins_ for c in calibrations])


def _as_given(items: list, multi: bool) -> Any:
    """A list of per-follower items as the caller gave the calibrations (one, or a list)."""
    return list(items) if multi else items[0]


def drive(steps: Steps, run: RunFn) -> Any:
    """Run a procedure's steps (:func:`find_steps`, :func:`certify_steps`,
    :func:`certified_steps`) with ``run(calibration, seeds) -> runs``; its result."""
    try:
        request = next(steps)
        while True:
            request = steps.send(run(*request))
    except StopIteration as stop:
        return stop.value


# --------------------------------------------------------------------------- find stage


@dataclass(frozen=True)
class FindResult:
    """The outcome of :func:`find_calibration`.

    Attributes:
        calibration: The last calibration (a list, one per follower, if a list was given).
        converged: The margins stopped moving before the iterations ran out.
        iterations: Run-and-refit iterations done.
        margins: The margins in force: the initial ones, then after each iteration (with a
            leading follower axis if a list was given).
        fitted: The margins each iteration's fit gave (before the update).
        update: ``"monotone"`` or ``"naive"``.
    """

    calibration: Any
    converged: bool
    iterations: int
    margins: tuple[np.ndarray, ...]
    fitted: tuple[np.ndarray, ...]
    update: str


def _monotone(current: np.ndarray, fitted: np.ndarray, floor: bool) -> np.ndarray:
    """An infinite fit (too few visits) keeps the current margin; with ``floor`` a finite
    fit never lowers a finite current margin."""
    raised = np.maximum(current, fitted) if floor else fitted
    return np.where(np.isinf(fitted), current, np.where(np.isinf(current), fitted, raised))


def _moved(old: np.ndarray, new: np.ndarray, rtol: float) -> bool:
    """Some margin became (in)finite or changed by more than ``rtol`` of its old value."""
    if (np.isinf(old) != np.isinf(new)).any():
        return True
    finite = np.isfinite(old)
    return bool((np.abs(new[finite] - old[finite]) > rtol * np.abs(old[finite])).any())


def find_calibration(
    run: RunFn, fit: FitFn, initial: Any, seed_blocks: Sequence[Sequence[int]], **options: Any
) -> FindResult:
    """:func:`find_steps` run to its end by ``run(calibration, seeds) -> runs``.

    Args:
        run: Runs the loop under a calibration on a block of seeds.
        fit, initial, seed_blocks, options: As for :func:`find_steps` (``update``, ``rtol``).

    Returns:
        A :class:`FindResult`.
    """
    return drive(find_steps(fit, initial, seed_blocks, **options), run)


def find_steps(
    fit: FitFn,
    initial: Any,
    seed_blocks: Sequence[Sequence[int]],
    *,
    update: str = "monotone",
    rtol: float = 0.02,
) -> Steps:
    """Iterate "run the loop under the current calibration on fresh seeds, refit".

    Iteration k runs the loop under the current calibration on ``seed_blocks[k]`` and fits
    a calibration on those runs. The ``"monotone"`` update never lowers a finite margin of
    a fit (from the second iteration on, the elementwise max with the current one), and a
    group the fit leaves infinite (the loop no longer visits it, or too rarely for a finite
    quantile) keeps its last finite margin, the initial one included; the initial margins
    themselves come from another loop and are no floor. The
    ``"naive"`` update takes the fit as is, and can oscillate (a large margin keeps the loop
    out of a group, so the next fit has no data there; the stop that follows drives the loop
    into the group with small errors). It stops when no margin moves by more than ``rtol``
    of its value (and none turns finite or infinite), or after ``len(seed_blocks)``
    iterations.

    A generator: it yields each run it needs as ``(calibration, seeds)``, is sent the runs,
    and returns the :class:`FindResult`; :func:`drive` runs it with one ``run`` function
    (:func:`find_calibration`), a runner may batch the steps of several procedures. The
    arguments are checked when it is called.

    Args:
        fit: ``fit(runs) -> calibration`` of the same kind as ``initial``.
        initial: The starting calibration (e.g. fitted on another loop's runs), or a list
            of them, one per follower.
        seed_blocks: K blocks of fresh seeds, one per iteration, no seed twice.
        update: ``"monotone"`` or ``"naive"``.
        rtol: The relative tolerance of "stopped moving", >= 0.

    Returns:
        The steps (a generator) of the procedure.
    """
    if update not in ("monotone", "naive"):
        raise ValueError(f"update must be 'monotone' or 'naive', got {update!r}")
    if isinstance(rtol, bool) or not isinstance(rtol, numbers.Real) or not rtol >= 0:
        raise ValueError(f"rtol must be a number >= 0, got {rtol!r}")
    blocks = check_seed_blocks(seed_blocks, "seed_blocks")
    current, multi = _agents(initial, "initial")
    return _find_steps(fit, current, multi, blocks, update, rtol)


def _find_steps(fit, current, multi, blocks, update, rtol) -> Steps:
    kinds = [type(c) for c in current]
    history = [_margins(current)]
    fitted_history = []
    converged = False
    for seeds in blocks:
        fitted = fit((yield _as_given(current, multi), seeds))
        fitted = list(fitted) if multi else [fitted]
        if [type(f) for f in fitted] != kinds:
            got = ", ".join(type(f).__name__ for f in fitted)
            want = ", ".join(k.__name__ for k in kinds)
            raise ValueError(f"fit returned a {got}, expected a {want}")
        new = _margins(fitted)
        fitted_history.append(new)
        if update == "monotone":
            # The initial calibration comes from another loop: it only fills a group the
            # first fit leaves infinite, it is not a floor.
            merged = _monotone(history[-1], new, floor=len(fitted_history) > 1)
            fitted = [with_margins(f, m) for f, m in zip(fitted, merged, strict=True)]
        current = fitted
        history.append(_margins(current))
        if not _moved(history[-2], history[-1], rtol):
            converged = True
            break
    if not multi:
        history = [h[0] for h in history]
        fitted_history = [f[0] for f in fitted_history]
    return FindResult(
        _as_given(current, multi),
        converged,
        len(fitted_history),
        tuple(history),
        tuple(fitted_history),
        update,
    )


# ------------------------------------------------------------------------ certify stage


@dataclass(frozen=True)
class InflationSearch:
    """The outcome of :func:`certify_inflations`.

    Attributes:
        calibration: The first certified inflated calibration (a list, one per follower, if
            a list was given), carrying its certificate; None if none was certified.
        certificate: Its certificate (a tuple, one per follower), or None.
        step: Its 1-based step in the sequence, or None (not certified within the budget).
        factor: Its inflation factor, or None.
        candidates: The calibration of every step tried, in order, each carrying its
            certificate (the last one is the largest inflation tried).
        certificates: The certificate of every step tried, in order.
        inflations: The sequence (its length is the budget).
        confidence: 1 - alpha of the selected certificate (the whole procedure's).
        step_confidences: The confidence each step was tested at (alpha spent per step).
    """

    calibration: Any
    certificate: Certificate | tuple[Certificate, ...] | None
    step: int | None
    factor: float | None
    candidates: tuple
    certificates: tuple
    inflations: tuple[float, ...]
    confidence: float
    step_confidences: tuple[float, ...]

    @property
    def certified(self) -> bool:
        """Some step was certified."""
        return self.step is not None

    def summary(self) -> str:
        """ "certified at step j of J (inflation x c)" or "not certified within the budget"."""
        budget = len(self.inflations)
        if self.step is None:
            return f"not certified within the budget of {budget} inflation steps"
        return (
            f"certified at step {self.step} of {budget} (inflation x{self.factor:g}) at "
            f"confidence {self.confidence:g}"
        )


def _spent(confidence: float, weights: Sequence[float] | None, steps: int) -> list[float]:
    """Per-step confidences ``1 - alpha w_j`` with ``sum w_j <= 1``, rounded up to a decimal
    (so each step spends at most its share, exactly)."""
    alpha = 1 - exact_rate(confidence, name="confidence")
    if weights is None:
        shares = [Fraction(1, steps)] * steps
    else:
        shares = [
            Fraction(1) if w == 1 else exact_rate(w, name=f"spending[{j}]")
            for j, w in enumerate(weights)
        ]
        if len(shares) != steps or sum(shares) > 1:
            raise ValueError(
                f"spending needs {steps} weights in (0, 1] summing to at most 1, got {weights!r}"
            )
    out = []
    for share in shares:
        target = 1 - alpha * share
        value = float(target)
        while exact_rate(value) < target:
            value = math.nextafter(value, 1.0)
        out.append(value)
    return out


def certify_inflations(
    run: RunFn, calibration: Any, seed_blocks: Sequence[Sequence[int]], **options: Any
) -> InflationSearch:
    """:func:`certify_steps` run to its end by ``run(calibration, seeds) -> runs``.

    Args:
        run: Runs the loop under a calibration on a block of seeds.
        calibration, seed_blocks, options: As for :func:`certify_steps` (``inflations``,
            ``confidence``, ``spending``, ``score``, ``method``).

    Returns:
        An :class:`InflationSearch`.
    """
    return drive(certify_steps(calibration, seed_blocks, **options), run)


def certify_steps(
    calibration: Any,
    seed_blocks: Sequence[Sequence[int]],
    *,
    inflations: Sequence[float] = DEFAULT_INFLATIONS,
    confidence: float = 0.95,
    spending: Sequence[float] | None = None,
    score: Score | None = None,
    method: str | None = None,
) -> Steps:
    """Certify ``calibration`` on fresh runs, inflating it along a fixed sequence until certified.

    Step j (1-based) runs the loop under ``inflate(calibration, inflations[j - 1])`` on
    ``seed_blocks[j - 1]`` and certifies it
    (:func:`~safety_filters.conformal.certificate.certify_trajectories`) at confidence
    ``1 - alpha_j``, ``alpha_j = alpha w_j`` (uniform ``w_j = 1/J`` by default, J the
    budget); it stops at the first certified step. With one calibration per follower, a
    step is certified when every follower's certificate is.

    Why the selected certificate keeps confidence 1 - alpha. Let H_j be "the shield of step
    j has some group with exceedance rate above its target" and ĵ the step selected. A
    wrong selection is the event ``E = {ĵ = j for some j with H_j true}``, contained in
    ``union over j with H_j of {step j certifies}``. The calibration and the sequence are
    fixed before any certification run, and step j's runs are fresh, so given everything
    before it step j is a level-alpha_j test of H_j: ``P(step j certifies | H_j) <=
    alpha_j``. Hence ``P(E) <= sum_{j: H_j} alpha_j <= sum_j alpha_j <= alpha``. Stopping at
    the first success without spending would test J times at alpha each, and an invalid
    shield would pass with probability up to ``1 - (1 - alpha)^J``.

    Steps as for :func:`find_steps`; :func:`certify_inflations` drives them.

    Args:
        calibration: The calibration to certify (fixed before these runs), or a list of
            them, one per follower.
        seed_blocks: One block of fresh seeds per inflation step (exactly J blocks).
        inflations: J increasing factors >= 1, stated in advance.
        confidence: 1 - alpha of the selected certificate.
        spending: J weights w_j of alpha (summing to at most 1); None: uniform.
        score: The calibration's score (see
            :func:`~safety_filters.conformal.certificate.certify_trajectories`).
        method: The shield's method name, for the record.

    Returns:
        The steps; they return an :class:`InflationSearch` (``summary()`` says which step,
        or "not certified within the budget").
    """
    plan = _certify_plan(inflations, seed_blocks, confidence, spending)
    found, multi = _agents(calibration, "calibration")
    return _certify_steps(found, multi, *plan, confidence, score, method)


def _certify_plan(inflations, seed_blocks, confidence, spending) -> tuple[list, list, list]:
    """The checked inflation factors, seed blocks and per-step confidences."""
    factors = [float(c) for c in inflations]
    if (
        not factors
        or any(not (math.isfinite(c) and c >= 1) for c in factors)
        or any(b <= a for a, b in zip(factors, factors[1:], strict=False))
    ):
        raise ValueError(f"inflations must be increasing finite factors >= 1, got {inflations!r}")
    blocks = check_seed_blocks(seed_blocks, "seed_blocks")
    if len(blocks) != len(factors):
        raise ValueError(
            f"one block of seeds per inflation step: {len(factors)} inflations, "
            f"{len(blocks)} blocks"
        )
    return factors, blocks, _spent(confidence, spending, len(factors))


def _certify_steps(found, multi, factors, blocks, levels, confidence, score, method) -> Steps:
    candidates, certificates = [], []
    for j, (factor, seeds, level) in enumerate(zip(factors, blocks, levels, strict=True)):
        step = [inflate(c, factor) for c in found]
        runs = yield _as_given(step, multi), seeds
        provenance = {
            "inflation": factor,
            "step": j + 1,
            "budget": len(factors),
            "step_confidence": level,
            "procedure_confidence": float(confidence),
        }
        certs = [
            certify_trajectories(
                agent_runs,
                candidate,
                score=score,
                confidence=level,
                method=method,
                provenance={**provenance, "follower": a + 1} if multi else provenance,
            )
            for a, (agent_runs, candidate) in enumerate(
                zip(runs if multi else [runs], step, strict=True)
            )
        ]
        for candidate, cert in zip(step, certs, strict=True):
            candidate.set_certificate(cert)
        candidates.append(_as_given(step, multi))
        certificates.append(tuple(certs) if multi else certs[0])
        if all(c.certified for c in certs):
            return InflationSearch(
                candidates[-1], certificates[-1], j + 1, factor, tuple(candidates),
                tuple(certificates), tuple(factors), float(confidence), tuple(levels),
            )  # fmt: skip
    return InflationSearch(
        None, None, None, None, tuple(candidates), tuple(certificates), tuple(factors),
        float(confidence), tuple(levels),
    )  # fmt: skip


# -------------------------------------------------------------------- the whole procedure


@dataclass(frozen=True)
class CertifiedCalibration:
    """The outcome of :func:`certified_calibration`: the find stage and the certify stage.

    Attributes:
        found: The :class:`FindResult`.
        search: The :class:`InflationSearch` of the found calibration.
        rank: ``"marginal"`` or ``"pac"``: the conformal rank of the fits.
    """

    found: FindResult
    search: InflationSearch
    rank: str

    @property
    def certified(self) -> bool:
        """The search certified some inflation of the found calibration."""
        return self.search.certified

    @property
    def calibration(self) -> Any:
        """The certified calibration (carrying its certificate), or None."""
        return self.search.calibration


def certified_calibration(
    run: RunFn,
    fit: FitFn,
    initial: Any,
    find_seeds: Sequence[Sequence[int]],
    certify_seeds: Sequence[Sequence[int]],
    **options: Any,
) -> CertifiedCalibration:
    """:func:`certified_steps` run to its end by ``run(calibration, seeds) -> runs``.

    Args:
        run: Runs the loop under a calibration on a block of seeds.
        fit, initial, find_seeds, certify_seeds, options: As for :func:`certified_steps`.

    Returns:
        A :class:`CertifiedCalibration`.
    """
    return drive(certified_steps(fit, initial, find_seeds, certify_seeds, **options), run)


def certified_steps(
    fit: FitFn,
    initial: Any,
    find_seeds: Sequence[Sequence[int]],
    certify_seeds: Sequence[Sequence[int]],
    *,
    rank: str = "pac",
    pac_confidence: float = 0.95,
    update: str = "monotone",
    rtol: float = 0.02,
    inflations: Sequence[float] = DEFAULT_INFLATIONS,
    confidence: float = 0.95,
    spending: Sequence[float] | None = None,
    score: Score | None = None,
    method: str | None = None,
) -> Steps:
    """Find a fixed-point calibration in its own loop, then certify it along inflations.

    :func:`find_calibration` on ``find_seeds`` (its fits through :func:`pac_calibration` at
    ``pac_confidence`` when ``rank="pac"``), then :func:`certify_inflations` on
    ``certify_seeds``. The certificate's validity needs only that ``certify_seeds`` are
    fresh (checked: no seed in both); the find stage may use any data.

    Steps as for :func:`find_steps` (the find stage's runs, then the certify stage's);
    :func:`certified_calibration` drives them. The arguments of both stages are checked when
    it is called, before any run.

    Args:
        fit, initial, update, rtol: As for :func:`find_steps`.
        find_seeds: One block of seeds per find iteration (K, the most iterations).
        certify_seeds: One block per inflation step.
        rank: ``"pac"`` (the default) or ``"marginal"`` (the fits' own rank). At a fixed
            point the marginal rank leaves the exceedance rate at delta_r, so its
            certificate almost always fails until inflated; the PAC rank reached it in
            fewer inflation steps at no larger certified margins (docs/conventions.md §11).
        pac_confidence: The PAC rank's confidence 1 - alpha'.
        inflations, confidence, spending, score, method: As for :func:`certify_steps`.

    Returns:
        The steps; they return a :class:`CertifiedCalibration`.
    """
    if rank not in ("marginal", "pac"):
        raise ValueError(f"rank must be 'marginal' or 'pac', got {rank!r}")
    check_seed_blocks([*find_seeds, *certify_seeds], "find_seeds + certify_seeds")
    multi = isinstance(initial, list | tuple)

    def refit(runs: Sequence) -> Any:
        fitted = fit(runs)
        if rank == "marginal":
            return fitted
        if multi:
            return [pac_calibration(f, pac_confidence) for f in fitted]
        return pac_calibration(fitted, pac_confidence)

    plan = _certify_plan(inflations, certify_seeds, confidence, spending)
    find = find_steps(refit, initial, find_seeds, update=update, rtol=rtol)
    return _certified_steps(find, plan, rank, confidence, score, method)


def _certified_steps(find: Steps, plan, rank: str, confidence, score, method) -> Steps:
    found = yield from find
    agents, multi = _agents(found.calibration, "calibration")
    search = yield from _certify_steps(agents, multi, *plan, confidence, score, method)
    return CertifiedCalibration(found, search, rank)
