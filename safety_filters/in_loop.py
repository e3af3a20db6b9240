"""A calibration made in the loop it runs: find a fixed point, then certify it along inflations.

The generic algorithm behind a certified method (docs/conventions.md §11), parameterised by
two callables so that any batched runner plugs in:

* ``run(calibration, seeds) -> list[Trajectory]``: the closed loop under the shield of that
  calibration, one run per seed (e.g. ``functools.partial(run_closed_loop, env, policy,
  method)``);
* ``fit(trajectories) -> calibration``: a calibration fitted on runs (e.g. a
  ``RiskAwareMondrianCP`` on :func:`~safety_filters.closed_loop.calibration_data`).

:func:`find_calibration` iterates run-and-refit with a monotone update until the margins stop
moving; :func:`certify_inflations` certifies the result on fresh runs along a fixed sequence
of inflations with the error spent over the budget; :func:`certified_calibration` does both.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from safety_filters.certify import Certificate, certify_trajectories
from safety_filters.closed_loop import Trajectory, check_seed_blocks
from safety_filters.conformal import Score
from safety_filters.conformal.mondrian import _exact_miscoverage
from safety_filters.recalibrate import calibration_margins, inflate, pac_calibration, with_margins

__all__ = [
    "DEFAULT_INFLATIONS",
    "CertifiedCalibration",
    "FindResult",
    "InflationSearch",
    "certified_calibration",
    "certify_inflations",
    "find_calibration",
]

#: The inflation factors tried in order, stated in advance (the budget is their number).
DEFAULT_INFLATIONS = (1.0, 1.1, 1.25, 1.5, 2.0)

RunFn = Callable[[Any, list[int]], Sequence[Trajectory]]
FitFn = Callable[[Sequence[Trajectory]], Any]


@dataclass(frozen=True)
class FindResult:
    """The outcome of :func:`find_calibration`.

    Attributes:
        calibration: The last calibration.
        converged: The margins stopped moving before the iterations ran out.
        iterations: Run-and-refit iterations done.
        margins: The margins in force: the initial ones, then after each iteration.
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
    run: RunFn,
    fit: FitFn,
    initial: Any,
    seed_blocks: Sequence[Sequence[int]],
    *,
    update: str = "monotone",
    rtol: float = 0.02,
) -> FindResult:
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

    Args:
        run: ``run(calibration, seeds) -> runs``.
        fit: ``fit(runs) -> calibration`` of the same kind as ``initial``.
        initial: The starting calibration (e.g. fitted on another loop's runs).
        seed_blocks: K blocks of fresh seeds, one per iteration, no seed twice.
        update: ``"monotone"`` or ``"naive"``.
        rtol: The relative tolerance of "stopped moving", >= 0.

    Returns:
        A :class:`FindResult`.
    """
    if update not in ("monotone", "naive"):
        raise ValueError(f"update must be 'monotone' or 'naive', got {update!r}")
    if isinstance(rtol, bool) or not isinstance(rtol, numbers.Real) or not rtol >= 0:
        raise ValueError(f"rtol must be a number >= 0, got {rtol!r}")
    blocks = check_seed_blocks(seed_blocks, "seed_blocks")
    current = initial
    history = [calibration_margins(initial)]
    fitted_history = []
    converged = False
    for seeds in blocks:
        fitted = fit(run(current, seeds))
        if type(fitted) is not type(initial):
            raise ValueError(
                f"fit returned a {type(fitted).__name__}, expected a {type(initial).__name__}"
            )
        new = calibration_margins(fitted)
        fitted_history.append(new)
        if update == "monotone":
            # The initial calibration comes from another loop: it only fills a group the
            # first fit leaves infinite, it is not a floor.
            merged = _monotone(history[-1], new, floor=len(fitted_history) > 1)
            fitted = with_margins(fitted, merged)
        current = fitted
        history.append(calibration_margins(current))
        if not _moved(history[-2], history[-1], rtol):
            converged = True
            break
    return FindResult(
        current, converged, len(fitted_history), tuple(history), tuple(fitted_history), update
    )


@dataclass(frozen=True)
class InflationSearch:
    """The outcome of :func:`certify_inflations`.

    Attributes:
        calibration: The first certified inflated calibration, or None.
        certificate: Its certificate, or None.
        step: Its 1-based step in the sequence, or None (not certified within the budget).
        factor: Its inflation factor, or None.
        certificates: The certificate of every step tried, in order.
        inflations: The sequence (its length is the budget).
        confidence: 1 - alpha of the selected certificate (the whole procedure's).
        step_confidences: The confidence each step was tested at (alpha spent per step).
    """

    calibration: Any
    certificate: Certificate | None
    step: int | None
    factor: float | None
    certificates: tuple[Certificate, ...]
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
    alpha = 1 - _exact_miscoverage(confidence, name="confidence")
    if weights is None:
        shares = [Fraction(1, steps)] * steps
    else:
        shares = [
            Fraction(1) if w == 1 else _exact_miscoverage(w, name=f"spending[{j}]")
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
        while _exact_miscoverage(value) < target:
            value = math.nextafter(value, 1.0)
        out.append(value)
    return out


def certify_inflations(
    run: RunFn,
    calibration: Any,
    seed_blocks: Sequence[Sequence[int]],
    *,
    inflations: Sequence[float] = DEFAULT_INFLATIONS,
    confidence: float = 0.95,
    spending: Sequence[float] | None = None,
    score: Score | None = None,
    method: str | None = None,
) -> InflationSearch:
    """Certify ``calibration`` on fresh runs, inflating it along a fixed sequence until certified.

    Step j (1-based) runs the loop under ``inflate(calibration, inflations[j - 1])`` on
    ``seed_blocks[j - 1]`` and certifies it (:func:`~safety_filters.certify.certify_trajectories`)
    at confidence ``1 - alpha_j``, ``alpha_j = alpha w_j`` (uniform ``w_j = 1/J`` by
    default, J the budget); it stops at the first certified step.

    Why the selected certificate keeps confidence 1 - alpha. Let H_j be "the shield of step
    j has some group with exceedance rate above its target" and ĵ the step selected. A
    wrong selection is the event ``E = {ĵ = j for some j with H_j true}``, contained in
    ``union over j with H_j of {step j certifies}``. The calibration and the sequence are
    fixed before any certification run, and step j's runs are fresh, so given everything
    before it step j is a level-alpha_j test of H_j: ``P(step j certifies | H_j) <=
    alpha_j``. Hence ``P(E) <= sum_{j: H_j} alpha_j <= sum_j alpha_j <= alpha``. Stopping at
    the first success without spending would test J times at alpha each, and an invalid
    shield would pass with probability up to ``1 - (1 - alpha)^J``.

    Args:
        run: ``run(calibration, seeds) -> runs``.
        calibration: The calibration to certify (fixed before these runs).
        seed_blocks: One block of fresh seeds per inflation step (exactly J blocks).
        inflations: J increasing factors >= 1, stated in advance.
        confidence: 1 - alpha of the selected certificate.
        spending: J weights w_j of alpha (summing to at most 1); None: uniform.
        score: The calibration's score (see :func:`certify_trajectories`).
        method: The shield's method name, for the record.

    Returns:
        An :class:`InflationSearch`; ``summary()`` says which step, or "not certified
        within the budget".
    """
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
    levels = _spent(confidence, spending, len(factors))
    certificates = []
    for j, (factor, seeds, level) in enumerate(zip(factors, blocks, levels, strict=True)):
        candidate = inflate(calibration, factor)
        provenance = {
            "inflation": factor,
            "step": j + 1,
            "budget": len(factors),
            "step_confidence": level,
            "procedure_confidence": float(confidence),
        }
        cert = certify_trajectories(
            run(candidate, seeds),
            candidate,
            score=score,
            confidence=level,
            method=method,
            provenance=provenance,
        )
        certificates.append(cert)
        if cert.certified:
            return InflationSearch(
                candidate,
                cert,
                j + 1,
                factor,
                tuple(certificates),
                tuple(factors),
                float(confidence),
                tuple(levels),
            )
    return InflationSearch(
        None,
        None,
        None,
        None,
        tuple(certificates),
        tuple(factors),
        float(confidence),
        tuple(levels),
    )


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
        """The certified calibration, or None."""
        return self.search.calibration


def certified_calibration(
    run: RunFn,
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
) -> CertifiedCalibration:
    """Find a fixed-point calibration in its own loop, then certify it along inflations.

    :func:`find_calibration` on ``find_seeds`` (its fits through :func:`pac_calibration` at
    ``pac_confidence`` when ``rank="pac"``), then :func:`certify_inflations` on
    ``certify_seeds``. The certificate's validity needs only that ``certify_seeds`` are
    fresh (checked: no seed in both); the find stage may use any data.

    Args:
        run, fit, initial, update, rtol: As for :func:`find_calibration`.
        find_seeds: One block of seeds per find iteration (K, the most iterations).
        certify_seeds: One block per inflation step.
        rank: ``"pac"`` (the default) or ``"marginal"`` (the fits' own rank). At a fixed
            point the marginal rank leaves the exceedance rate at delta_r, so its
            certificate almost always fails until inflated; the PAC rank reached it in
            fewer inflation steps at no larger certified margins (docs/conventions.md §11).
        pac_confidence: The PAC rank's confidence 1 - alpha'.
        inflations, confidence, spending, score, method: As for :func:`certify_inflations`.

    Returns:
        A :class:`CertifiedCalibration`.
    """
    if rank not in ("marginal", "pac"):
        raise ValueError(f"rank must be 'marginal' or 'pac', got {rank!r}")
    check_seed_blocks([*find_seeds, *certify_seeds], "find_seeds + certify_seeds")
    refit = fit if rank == "marginal" else (lambda runs: pac_calibration(fit(runs), pac_confidence))
    found = find_calibration(run, refit, initial, find_seeds, update=update, rtol=rtol)
    search = certify_inflations(
        run,
        found.calibration,
        certify_seeds,
        inflations=inflations,
        confidence=confidence,
        spending=spending,
        score=score,
        method=method,
    )
    return CertifiedCalibration(found, search, rank)
