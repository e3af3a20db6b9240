"""The paper's protocol (docs/conventions.md §8) on the batched core and the batched shield.

1. **Calibration**: ``calibration_runs`` runs of the closed loop under an explicit
   collector (default ``"nominal"``, the CBF on the raw estimate), each follower's
   (x, x_hat) cut where its true state first leaves the safe set, then every margin
   method's calibration per follower.
2. **Test**: ``trials`` fresh seeds per method, all methods in one batched world (a row
   per trial and method); a row freezes at its first failure (a true violation beyond
   ``safety_tol``, or an infeasible QP).
3. **Validity**: every calibrated method is certified on its own fresh certification
   runs in the batch of the trials; a certified method (``risk_aware_certified``) makes
   its calibration in its own loop and carries that certificate
   (:mod:`lf_bench.certification`).
"""

from __future__ import annotations

import copy
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lf_bench.certification import certified_steps
from lf_bench.config import ProtocolConfig
from lf_bench.methods import CERTIFIED, CLOSED_LOOP, MARGIN_METHODS, fit_margin
from lf_bench.rollout import Rollout, rollout
from lf_env.model import LeaderFollowerModel
from safety_filters import ConformalWarning
from safety_filters.conformal import MarginSource

__all__ = ["Calibrations", "collect", "fit_calibrations", "in_loop_methods", "run_together"]


@dataclass
class Calibrations:
    """Per-follower calibrations of every margin method, and the data they came from.

    Attributes:
        by_method: Method name -> one margin source per follower.
        data: The calibration rollout.
        pairs: Per follower, the cut (x, x_hat) trajectory pairs.
        certified: Certified method -> the record of its find-and-certify procedure
            (:func:`lf_bench.certification.certified_steps`).
        timings_s: Wall time of the offline fits and of the in-loop calibration (the
            refinements and the certified methods, in shared batches).
    """

    by_method: dict[str, list[MarginSource]]
    data: Rollout
    pairs: list[tuple[list[np.ndarray], list[np.ndarray]]]
    certified: dict[str, dict] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)


def collect(config: ProtocolConfig, progress: Callable[[int], None] | None = None) -> Rollout:
    """Run the calibration runs under ``config.collector``."""
    seeds = config.calibration_seeds()
    return rollout(config, seeds, [config.collector] * len(seeds), progress=progress)


def in_loop_methods(config: ProtocolConfig) -> list[str]:
    """The methods of ``config.methods`` whose calibrations :func:`fit_calibrations` makes in
    their own closed loop (the refined and the certified ones); every other method's is
    final after the offline fits."""
    refined = _refined(config)
    return [m for m in config.methods if m in refined or m in CERTIFIED]


def _refined(config: ProtocolConfig) -> list[str]:
    """The margin methods the closed-loop refinement refits: with
    ``config.calibration_iterations`` > 0 every one but the certified ones, else the
    closed-loop ones."""
    margin = [m for m in config.methods if m in MARGIN_METHODS]
    if config.calibration_iterations:
        return [m for m in margin if m not in CERTIFIED]
    return [m for m in margin if m in CLOSED_LOOP]


def fit_calibrations(
    config: ProtocolConfig,
    data: Rollout,
    progress: Callable[[int], None] | None = None,
    offline_done: Callable[[dict[str, list[MarginSource]]], None] | None = None,
) -> Calibrations:
    """Fit every margin method of ``config.methods`` per follower (:mod:`lf_bench.methods`;
    the methods whose first calibration comes from the same recipe get copies of one fit).

    The offline methods are fitted on the collector's cut calibration trajectories. A
    closed-loop method (``risk_aware_closed_loop``) then collects fresh runs under its own
    shield with its offline calibration and is refitted on those pooled with the
    collector's. With ``config.calibration_iterations`` > 0 every margin method but the
    certified ones is refined that many times the same way (see :class:`ProtocolConfig`);
    ``data`` and ``pairs`` stay those of the collector's runs. A certified method starts
    from its base method's offline fit and is found and certified in its own loop
    (:func:`~lf_bench.certification.certified_steps`). The refinement rounds and every
    certified method's iterations run together (:func:`run_together`): the k-th batch holds
    the k-th round's rows and every certified method's k-th step. Warnings of the fits are
    re-emitted once each, naming the method and the follower. ``offline_done`` is called
    with the calibrations by method once the offline fits are done (those of the methods
    not in :func:`in_loop_methods` are final then).
    """
    t0 = time.perf_counter()
    model = LeaderFollowerModel.from_config(config.world_config())
    methods = [m for m in config.methods if m in MARGIN_METHODS]
    source = {"collector": config.collector, "runs": config.calibration_runs, "seed": config.seed}
    pairs = [data.cut_pairs(range(data.num_rows), i) for i in range(config.followers)]
    notes: dict[tuple[str, int], list[str]] = {}

    def fit(method: str, recipe: str, trues, ests, follower: int, src: dict) -> MarginSource:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConformalWarning)
            cal = fit_margin(recipe, config, trues, ests, model, {**src, "follower": follower})
        notes[(method, follower)] = [str(w.message) for w in caught]
        return cal

    by_method: dict[str, list[MarginSource]] = {}
    first: dict[str, str] = {}  # recipe -> the first method fitted with it
    for m in methods:
        recipe = CLOSED_LOOP.get(m, CERTIFIED.get(m, m))
        if recipe in first:  # the same recipe on the same data: a copy of that fit
            by_method[m] = [copy.deepcopy(c) for c in by_method[first[recipe]]]
            for i in range(config.followers):
                notes[(m, i + 1)] = list(notes[(first[recipe], i + 1)])
            continue
        first[recipe] = m
        by_method[m] = [
            fit(m, recipe, t, e, i + 1, {**source, "iteration": 0})
            for i, (t, e) in enumerate(pairs)
        ]
    t1 = time.perf_counter()
    if offline_done is not None:
        offline_done(dict(by_method))
    certified_methods = [m for m in methods if m in CERTIFIED]
    procedures = [_refinement_steps(config, by_method, pairs, fit)]
    procedures += [certified_steps(config, m, by_method[m]) for m in certified_methods]
    _, *outcomes = run_together(config, procedures, progress)
    certified = {}
    for m, (calibrations, record) in zip(certified_methods, outcomes, strict=True):
        by_method[m], certified[m] = calibrations, record
        for i in range(config.followers):  # its start's warnings are its base method's
            notes.pop((m, i + 1), None)
    for (method, follower), messages in notes.items():
        for message in dict.fromkeys(messages):
            warnings.warn(f"{method}, follower {follower}: {message}", ConformalWarning, 2)
    timings = {"offline fits": t1 - t0, "in-loop calibration": time.perf_counter() - t1}
    return Calibrations(by_method, data, pairs, certified, timings)


def _refinement_steps(config: ProtocolConfig, by_method, pairs, fit):
    """The closed-loop refinements of :func:`fit_calibrations` as steps of
    :func:`run_together`; refits ``by_method`` in place."""
    # Refinements pool their runs with the collector's: a shield that keeps its closed loop
    # out of the high-risk group collects no data there, and dropping the collector's runs
    # would leave that group without a certificate.
    source = {"runs": config.calibration_runs, "seed": config.seed}
    refine = _refined(config)
    pooled = {m: [(list(t), list(e)) for t, e in pairs] for m in refine}
    for k in range(max(config.calibration_iterations, 1) if refine else 0):
        seeds = config.refinement_seeds(k + 1)
        answers = yield [(m, by_method[m], seeds) for m in refine]
        for m, (again, rows) in zip(refine, answers, strict=True):
            src = {**source, "collector": f"{config.collector} + {m}", "iteration": k + 1}
            refitted = []
            for i in range(config.followers):
                trues, ests = again.cut_pairs(rows, i)
                pooled[m][i][0].extend(trues)
                pooled[m][i][1].extend(ests)
                refitted.append(fit(m, CLOSED_LOOP.get(m, m), *pooled[m][i], i + 1, src))
            by_method[m] = refitted


def run_together(
    config: ProtocolConfig, procedures: list, progress: Callable[[int], None] | None = None
) -> list:
    """Run procedures that need closed-loop runs step by step, each step of all of them in
    one batched world.

    A procedure is a generator that yields the rows its next step needs as a list of
    ``(method, calibrations, seeds)`` blocks (``calibrations``: one margin source per
    follower, or None for a method without one), is sent one ``(rollout, rows)`` per block
    (the batch's rollout, which ends once every row is frozen and cut, and the block's rows
    in it: their cut pairs and shield runs are complete) and finally returns its result. Batch k
    holds the k-th step of every procedure still running, their blocks in order; rows are
    independent, so the numbers are those of a batch per step.

    Returns:
        Every procedure's result, in order.

    Raises:
        ValueError: two blocks of one batch give one method different calibrations.
    """
    results: list = [None] * len(procedures)
    pending: dict[int, list] = {}
    for j, procedure in enumerate(procedures):
        try:
            pending[j] = next(procedure)
        except StopIteration as stop:
            results[j] = stop.value
    while pending:
        seeds: list[int] = []
        row_methods: list[str] = []
        margins: dict[str, list[MarginSource]] = {}
        spans: dict[int, list[range]] = {}
        for j, blocks in pending.items():
            spans[j] = []
            for method, calibrations, block_seeds in blocks:
                if calibrations is not None:
                    given = margins.setdefault(method, list(calibrations))
                    if any(a is not b for a, b in zip(given, calibrations, strict=True)):
                        raise ValueError(
                            f"one batch gives method {method!r} two different calibrations"
                        )
                start = len(seeds)
                seeds += list(block_seeds)
                row_methods += [method] * len(block_seeds)
                spans[j].append(range(start, len(seeds)))
        roll = rollout(config, seeds, row_methods, margins, progress, until_cut=True)
        running = {}
        for j in pending:
            try:
                running[j] = procedures[j].send([(roll, rows) for rows in spans[j]])
            except StopIteration as stop:
                results[j] = stop.value
        pending = running
    return results
