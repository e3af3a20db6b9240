"""Closed-loop certificates of a calibrated shield (docs/conventions.md §11).

A calibration's coverage holds only for runs of the closed loop its data came from. A
:class:`Certificate` checks it on fresh runs of the loop that USES the shield: per risk
group, how many runs visit the group, how many of those have a score above the margin the
shield applied there, an exact one-sided binomial (Clopper–Pearson) test of the exceedance
rate against its target delta_r, the closed-loop union bound and the safety rate the runs
show (:class:`~safety_filters.certificate.Certificate`). :func:`certify` runs the loop;
:func:`certify_trajectories` is the statistics on recorded runs
(:class:`~safety_filters.closed_loop.Trajectory`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from safety_filters.certificate import Certificate, GroupCertificate
from safety_filters.closed_loop import Trajectory, run_closed_loop
from safety_filters.conformal import BarrierScore, GlobalCP, NormScore, Score
from safety_filters.recalibrate import calibration_margins

__all__ = ["certify", "certify_trajectories"]


def _targets(calibration: Any) -> tuple[float, ...]:
    """The per-group targets delta_r of a calibration (one for a GlobalCP)."""
    if isinstance(calibration, GlobalCP):
        return (calibration.miscoverage,)
    return tuple(calibration.miscoverage)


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
    trajectories: Sequence[Trajectory],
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
    (the shield applied no certified margin there). See :func:`certify` for what the
    certificate guarantees.

    Args:
        trajectories: N :class:`Trajectory` runs of ONE closed loop under this calibration.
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
    margins = calibration_margins(calibration)
    deltas = _targets(calibration)
    per_barrier = margins.ndim == 2
    score = _check_score(calibration, score)
    trajs = list(trajectories)
    for j, tr in enumerate(trajs):
        if not isinstance(tr, Trajectory):
            raise ValueError(f"trajectory {j} must be a Trajectory, got {type(tr).__name__}")
    if not trajs:
        raise ValueError("certify_trajectories needs at least one run")
    width = margins.shape[1] if per_barrier else None
    expected = f"[T, {width}] (one per barrier)" if per_barrier else "[T]"
    for j, tr in enumerate(trajs):
        got = tr.margin.shape[1] if tr.margin.ndim == 2 else None
        if got != width:
            raise ValueError(
                f"trajectory {j}: margins of shape {tr.margin.shape}, expected {expected} for "
                "this calibration"
            )
        if tr.group.size and tr.group.max() >= len(deltas):
            raise ValueError(
                f"trajectory {j}: group {int(tr.group.max())} out of range for "
                f"{len(deltas)} risk group(s)"
            )
    used = [min(tr.cut, tr.steps) for tr in trajs]
    run = np.repeat(np.arange(len(trajs)), used)
    x = np.concatenate([tr.x_true[:m] for tr, m in zip(trajs, used, strict=True)])
    x_hat = np.concatenate([tr.x_hat[:m] for tr, m in zip(trajs, used, strict=True)])
    q = np.concatenate([tr.margin[:m] for tr, m in zip(trajs, used, strict=True)])
    group = np.concatenate([tr.group[:m] for tr, m in zip(trajs, used, strict=True)])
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
    n_groups = len(deltas)
    visits = np.zeros((len(trajs), n_groups), dtype=bool)
    visits[run, group] = True
    exceeded = np.zeros_like(visits)
    exceeded[run[exceed], group[exceed]] = True
    groups = tuple(
        GroupCertificate(
            r, len(trajs), int(visits[:, r].sum()), int(exceeded[:, r].sum()), d, confidence
        )
        for r, d in enumerate(deltas)
    )
    return Certificate(
        method=method,
        kind=calibration.kind,
        score=calibration.score_,
        thresholds=tuple(float(t) for t in calibration.thresholds),
        margins=_nested(margins),
        confidence=float(confidence),
        seeds=tuple(tr.seed for tr in trajs),
        safe_runs=int(sum(bool(tr.safe.all()) for tr in trajs)),
        groups=groups,
        provenance=provenance,
    )


def _nested(margins: np.ndarray) -> tuple:
    return tuple(_nested(m) if m.ndim else float(m) for m in margins)


def certify(
    env: Any,
    policy: Callable[[np.ndarray], np.ndarray],
    method: str,
    calibration: Any,
    seeds: Sequence[int],
    *,
    confidence: float = 0.95,
    score: Score | None = None,
    model: Any = None,
    safe_key: str = "safe",
    provenance: dict[str, Any] | None = None,
    **shield_kwargs: Any,
) -> Certificate:
    """Certify a calibrated shield in the closed loop that uses it (docs/conventions.md §11).

    Runs ``len(seeds)`` fresh episodes of ``env`` under the shield of
    ``(method, calibration)`` with ``policy`` as the nominal controller
    (:func:`run_closed_loop`) and returns :func:`certify_trajectories` of them.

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
    needs the error spent over the candidates (:func:`safety_filters.certify_inflations`).

    Args:
        env: The unshielded Gymnasium vector env (see :func:`run_closed_loop`).
        policy: The nominal policy ``obs -> action``.
        method: The shield's method name.
        calibration: Its calibration (RiskAwareMondrianCP, PerBarrierMondrianCP, GlobalCP).
        seeds: Distinct fresh seeds, one per run.
        confidence: 1 - alpha.
        score: The calibration's score; None builds it (the norm score, or a
            :class:`~safety_filters.BarrierScore` of the model's barriers).
        model: The control-affine model (default the env's ``control_affine_model``).
        safe_key: The info key that says the true state is in the safe set.
        provenance: Free-form JSON-serialisable context, for the record.
        **shield_kwargs: Passed to the shield.

    Returns:
        The :class:`Certificate`.
    """
    if score is None and getattr(calibration, "score_", None) == "barrier":
        found = model or getattr(getattr(env, "unwrapped", env), "control_affine_model", None)
        if found is None:
            raise ValueError("a barrier-scored calibration needs score= or model=")
        score = BarrierScore(found.barriers, found.lipschitz)
    runs = run_closed_loop(
        env, policy, method, calibration, seeds, model=model, safe_key=safe_key, **shield_kwargs
    )
    return certify_trajectories(
        runs,
        calibration,
        score=score,
        confidence=confidence,
        method=method,
        provenance=provenance,
    )
