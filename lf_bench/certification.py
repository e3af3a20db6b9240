"""Certificates in the protocol's own batched loop: of every calibrated method, and the
certified methods' calibrations (docs/conventions.md §11).

The runs of a certificate are rows of lf-bench's batched world (:func:`lf_bench.rollout.rollout`),
never Gymnasium wrappers: every calibrated method's certification rows run in the batch of the
trials (:func:`lf_bench.report.run_trials`), and a certified method's find iterations and
inflation steps each run as one batch. :func:`trajectories` reads a row as the shield saw it,
:func:`row_certificates` certifies a method on its rows, :func:`certify_calibration` a saved
calibration (``lf-bench certify``), :func:`certified_steps` makes a certified method's
calibrations (:func:`safety_filters.in_loop.certified_steps` over the protocol's batches, on
its find and inflation seed blocks).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from lf_bench.config import ProtocolConfig
from lf_bench.methods import fit_margin
from lf_bench.rollout import Rollout, rollout
from lf_env.model import LeaderFollowerModel
from lf_env.safe_set import barriers_and_min
from safety_filters import BarrierScore, Certificate, ConformalWarning, in_loop
from safety_filters.conformal import MarginSource
from safety_filters.conformal.certificate import (
    TrajectoryBatch,
    calibration_data,
    certify_trajectories,
    json_margins,
)
from safety_filters.methods import METHODS as REGISTRY

__all__ = [
    "PAC_CONFIDENCE",
    "certified_steps",
    "certify_calibration",
    "check_certifiable",
    "row_certificates",
    "trajectories",
]

#: The PAC rank's confidence in a certified method's find stage (docs/conventions.md §11).
PAC_CONFIDENCE = 0.95


def trajectories(
    roll: Rollout, rows: Sequence[int], follower: int, calibration: MarginSource, seeds
) -> TrajectoryBatch:
    """One follower's runs on some rows of a rollout, as its shield saw them.

    A row's run is its filtered steps (the shield ran until the row failed or the horizon
    ended); at each the applied margin and the calibration's risk group are those of the
    risk h(x_hat) the shield saw (NaN margin and group 0 where the estimate was bad, as
    the shield reports them). The true state is safe where h(x) >= 0, so a run is cut
    where its calibration data would be.

    Args:
        roll: The rollout.
        rows: The rows, all under one method whose follower ``follower`` (0-based) used
            ``calibration``.
        follower: The follower's index.
        calibration: Its calibration.
        seeds: The rows' world seeds, in order.

    Returns:
        The runs, run j of row ``rows[j]``
        (:class:`~safety_filters.conformal.certificate.TrajectoryBatch`; ``runs[j]`` is its
        :class:`~safety_filters.conformal.certificate.Trajectory`).
    """
    ran = roll.take(rows).fallback[:, :, follower] >= 0  # [T+1, k]; a prefix of each row
    ends = ran.sum(axis=0)
    steps = int(ends.max(initial=0))
    part = roll.take(rows, stop=steps + 1)  # the steps some run reaches
    h = part.risk[:steps, :, follower]  # [t_max, k]
    bad = np.isnan(h)
    margin, _ = calibration.margin(np.where(bad, 0.0, h))  # [t_max, k] or [t_max, k, n_b]
    margin = np.where(bad[..., None] if margin.ndim == 3 else bad, np.nan, margin)
    group = np.where(bad, 0, calibration.group(np.where(bad, 0.0, h)))
    x = part.x_true[:, :, follower]  # [t_max + 1, k, 3]
    x_hat = part.x_hat[:, :, follower]
    safe = barriers_and_min(x, roll.safe_set, check_values=False)[1] >= 0  # [t_max + 1, k]
    return TrajectoryBatch(
        *(np.moveaxis(a, 0, 1) for a in (x, x_hat, safe, margin, group)), ends, list(seeds)
    )


def _score(calibration: MarginSource, model: LeaderFollowerModel) -> BarrierScore | None:
    """The certificate's score for a calibration: its own (None for the norm score)."""
    if getattr(calibration, "score_", "norm") == "barrier":
        return BarrierScore(model.barriers, model.lipschitz)
    return None


def row_certificates(
    config: ProtocolConfig,
    roll: Rollout,
    rows: Sequence[int],
    seeds: Sequence[int],
    method: str,
    calibrations: Sequence[MarginSource],
    provenance: dict[str, Any] | None = None,
) -> list[Certificate]:
    """One certificate per follower of a method from its certification rows of a rollout.

    Args:
        config: The protocol (its confidence, its world).
        roll: The rollout holding the rows.
        rows: The method's certification rows.
        seeds: Their world seeds, in order (fresh: the protocol's certification block).
        method: The method.
        calibrations: Its calibration per follower.
        provenance: Recorded in every certificate (with the follower and the condition).

    Returns:
        The certificates, follower 1 first.
    """
    model = LeaderFollowerModel.from_config(config.world_config())
    out = []
    for i, cal in enumerate(calibrations):
        runs = trajectories(roll, rows, i, cal, seeds)
        out.append(
            certify_trajectories(
                runs,
                cal,
                score=_score(cal, model),
                confidence=config.certification_confidence,
                method=method,
                provenance={
                    **(provenance or {}),
                    "follower": i + 1,
                    "condition": config.condition,
                    "protocol_seed": config.seed,
                },
            )
        )
    return out


def check_certifiable(config: ProtocolConfig, method: str, calibration: MarginSource) -> None:
    """The checks of :func:`certify_calibration`, before any run.

    Raises:
        ValueError: a method without a calibration, a calibration the method cannot use
            (checked as the wrappers check it; a certified method's as its base method's:
            certifying it is how it gets its certificate), a calibration of another world
            than ``config``'s (the fields named), a chain (``config.followers`` > 1), or
            ``config.certify_runs`` = 0.
    """
    from safety_filters.conformal.world import check_same_world
    from safety_filters.methods import check_calibration

    spec = REGISTRY[method]
    if spec.calibration is None:
        raise ValueError(f"method {method!r} uses no calibration: there is nothing to certify")
    check_calibration(REGISTRY[spec.closed_loop_from] if spec.certified else spec, calibration)
    where = (
        "this protocol's" if config.condition is None else f"that of condition {config.condition!r}"
    )
    check_same_world(
        calibration, config.world_fingerprint(), where=where,
        remedy="certify it in the world it was made in (the condition, --set and camera "
        "options of its run), or calibrate in this one",
    )  # fmt: skip
    if config.followers != 1:
        raise ValueError(f"certify one follower's calibration, got followers={config.followers}")
    if config.certify_runs < 1:
        raise ValueError("certify needs at least one run (certify_runs >= 1)")


def certify_calibration(
    config: ProtocolConfig,
    method: str,
    calibration: MarginSource,
    progress: Callable[[int], None] | None = None,
    provenance: dict[str, Any] | None = None,
) -> Certificate:
    """Certify one calibration for ``method`` on ``config.certify_runs`` fresh runs.

    The runs are one batch of the protocol's world (one follower, ``config``'s condition,
    estimator and nominal controller) on its certification seeds, the shield of
    ``(method, calibration)`` on every row, after :func:`check_certifiable`.

    Returns:
        The :class:`~safety_filters.Certificate` at ``config.certification_confidence``.

    Raises:
        ValueError: see :func:`check_certifiable`.
    """
    check_certifiable(config, method, calibration)
    seeds = config.certification_seeds()
    roll = rollout(config, seeds, [method] * len(seeds), {method: [calibration]}, progress)
    (cert,) = row_certificates(
        config, roll, range(len(seeds)), seeds, method, [calibration],
        {"block": "certification", **(provenance or {})},
    )  # fmt: skip
    return cert


def certified_steps(config: ProtocolConfig, method: str, initial: Sequence[MarginSource]):
    """A certified method's calibrations, found and certified in its own closed loop, as
    steps of the protocol's batches.

    Find: from ``initial`` (its base method's offline fits, one per follower), iterate "run
    ``calibration_runs`` rows under the current shield on the next find block, refit every
    follower with the base method's recipe and the PAC rank at :data:`PAC_CONFIDENCE`",
    with the monotone update, until no margin moves by more than 2 % or after
    ``certified_find_iterations``. Certify: the found calibrations along
    :data:`~safety_filters.in_loop.DEFAULT_INFLATIONS`, each step on
    ``certified_step_runs`` fresh rows at ``1 - alpha / 5``, stopping at the first step at
    which every follower is certified (:func:`safety_filters.in_loop.certified_steps`).

    A generator: it yields the rows each step needs as ``[(method, calibrations, seeds)]``,
    is sent ``[(rollout, rows)]``, the rollout holding those rows (a batch shared with other
    procedures: :func:`lf_bench.protocol.run_together`), and returns
    ``(calibrations, record)``: one calibration per follower carrying its certificate (the
    certified step's; when no step is certified, the largest inflation tried with its
    failing certificate), and a JSON-ready record of the procedure (``certified``,
    ``summary``, ``step``, ``factor``, the find's iterations and margins, the runs it took);
    a function of the protocol alone (its wall time is the caller's to measure).

    Raises:
        ValueError: ``method`` is not a certified method (when called).
    """
    spec = REGISTRY[method]
    if not spec.certified:
        raise ValueError(f"{method!r} is not a certified method")
    model = LeaderFollowerModel.from_config(config.world_config())
    source = {"collector": f"{method} (its own loop)", "seed": config.seed}

    def fit(runs: list[TrajectoryBatch]) -> list[MarginSource]:
        # A group the shielded loop visits too rarely has no finite quantile: expected, and
        # the monotone update keeps its last finite margin.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            return [
                fit_margin(spec.closed_loop_from, config, *calibration_data(r), model,
                           {**source, "follower": i + 1})
                for i, r in enumerate(runs)
            ]  # fmt: skip

    steps = in_loop.certified_steps(
        fit,
        list(initial),
        config.find_seeds(),
        config.inflation_seeds(),
        rank="pac",
        pac_confidence=PAC_CONFIDENCE,
        confidence=config.certification_confidence,
        score=_score(initial[0], model),
        method=method,
    )
    return _certified_steps(method, steps, config.certification_confidence)


def _certified_steps(method: str, steps, confidence: float):
    runs_done = 0
    try:
        calibrations, seeds = next(steps)
        while True:
            runs_done += len(seeds)
            ((roll, rows),) = yield [(method, list(calibrations), seeds)]
            runs = [trajectories(roll, rows, i, c, seeds) for i, c in enumerate(calibrations)]
            calibrations, seeds = steps.send(runs)
    except StopIteration as stop:
        out = stop.value
    search = out.search
    chosen = search.calibration if search.certified else search.candidates[-1]
    record = {
        "certified": search.certified,
        "summary": search.summary(),
        "step": search.step,
        "factor": search.factor,
        "budget": len(in_loop.DEFAULT_INFLATIONS),
        "steps_tried": len(search.candidates),
        "find_iterations": out.found.iterations,
        "find_converged": out.found.converged,
        "find_margins": [json_margins(np.asarray(m).tolist()) for m in out.found.margins],
        "rank": out.rank,
        "pac_confidence": PAC_CONFIDENCE,
        "confidence": confidence,
        "runs": runs_done,
    }
    return list(chosen), record
