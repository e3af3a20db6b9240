"""lf-bench's recipes: how each method's calibration is made from the calibration runs.

The vocabulary is :mod:`safety_filters.methods` (what the filter sees, which calibration it
needs); this module adds the numbers and the data of the protocol: which miscoverage, which
group, which score, which runs. A margin method is fitted per follower on that follower's
calibration trajectories, cut at their first true violation.

==========================  ======================================================
method                      calibration (per follower)
==========================  ======================================================
``global_low``              GlobalCP(delta = 0.45) on the lowest-risk group's steps
``global_high``             GlobalCP(delta = 0.01) on the highest-risk group's steps
``mondrian``                Mondrian CP, delta = 0.10 in every group
``risk_aware``              risk-aware Mondrian CP, delta = (0.01, 0.10, 0.45), norm score
``risk_aware_barrier``      the same with the barrier score max_l |h_l(x) - h_l(x_hat)| / L_l
``risk_aware_per_barrier``  one margin per barrier (PerBarrierMondrianCP, barrier scores)
``risk_aware_closed_loop``  ``risk_aware``, refitted on fresh runs under its own shield
                            pooled with the collector's runs (one refinement)
``risk_aware_certified``    ``risk_aware``'s fit, then found and certified in its own
                            loop (lf_bench.certification)
``risk_aware_barrier_       ``risk_aware_barrier``'s fit, then found and certified in
certified``                 its own loop
==========================  ======================================================
"""

from __future__ import annotations

from typing import Any

from lf_env.safe_set import barriers_and_min
from safety_filters import GlobalCP, RiskAwareMondrianCP
from safety_filters.conformal import MarginSource
from safety_filters.methods import METHODS as REGISTRY

__all__ = [
    "ALL_METHODS",
    "CERTIFIED",
    "CLOSED_LOOP",
    "MARGIN_METHODS",
    "PAPER_METHODS",
    "fit_margin",
]

#: Every method lf-bench runs, in table order: the registry's.
ALL_METHODS = tuple(REGISTRY)
#: The methods whose margin needs a calibration.
MARGIN_METHODS = tuple(m for m, spec in REGISTRY.items() if spec.calibration is not None)
#: The paper's four rows.
PAPER_METHODS = tuple(m for m, spec in REGISTRY.items() if spec.paper)
#: The methods refitted once under their own shield (after the offline fits) -> the method
#: whose recipe makes their first calibration.
CLOSED_LOOP = {
    m: spec.closed_loop_from
    for m, spec in REGISTRY.items()
    if spec.closed_loop_from and not spec.certified
}
#: The certified methods -> the method whose recipe makes their first calibration (then
#: found and certified in their own loop, :mod:`lf_bench.certification`).
CERTIFIED = {m: spec.closed_loop_from for m, spec in REGISTRY.items() if spec.certified}


def fit_margin(
    method: str, config: Any, trues: list, ests: list, model: Any, source: dict
) -> MarginSource:
    """Fit one margin method's calibration on one follower's cut trajectory pairs.

    Args:
        method: A name of :data:`MARGIN_METHODS`.
        config: The :class:`~lf_bench.config.ProtocolConfig` (its thresholds, deltas,
            buffer; its world).
        trues, ests: The follower's true and estimated trajectories ``[T_j, 3]``.
        model: The followers' :class:`lf_env.LeaderFollowerModel` (barriers, Lipschitz).
        source: Provenance recorded in the calibration, with the protocol's ``condition``.

    The calibration records the protocol's world (``world_``,
    :meth:`~lf_bench.config.ProtocolConfig.world_fingerprint`), so a safety-filter wrapper
    refuses it on an env of another world.
    """

    def risk_fn(x_hat):
        return barriers_and_min(x_hat, model.safe_set, check_values=False)[1]

    source = {**source, "condition": config.condition}
    world = config.world_fingerprint()

    tau, buffer = config.thresholds, config.buffer
    if method == "global_low":
        cp = GlobalCP(config.global_low_miscoverage)
        return cp.fit(
            trues, ests, risk_fn, group=len(tau), thresholds=tau, source=source, world=world
        )
    if method == "global_high":
        cp = GlobalCP(config.global_high_miscoverage)
        return cp.fit(trues, ests, risk_fn, group=0, thresholds=tau, source=source, world=world)
    if method == "mondrian":
        cp = RiskAwareMondrianCP(tau, config.mondrian_miscoverage, buffer)
        return cp.fit(trues, ests, risk_fn, source=source, world=world)
    if method in ("risk_aware", "risk_aware_closed_loop"):
        cp = RiskAwareMondrianCP(tau, config.miscoverage, buffer)
        return cp.fit(trues, ests, risk_fn, source=source, world=world)
    from safety_filters import BarrierScore, PerBarrierMondrianCP

    score = BarrierScore(model.barriers, model.lipschitz)
    if method == "risk_aware_barrier":
        cp = RiskAwareMondrianCP(tau, config.miscoverage, buffer)
        return cp.fit(trues, ests, risk_fn, score=score, source=source, world=world)
    if method == "risk_aware_per_barrier":
        cp = PerBarrierMondrianCP(tau, config.miscoverage, buffer)
        return cp.fit(trues, ests, risk_fn, score=score, source=source, world=world)
    raise ValueError(f"{method!r} is not a margin method; expected one of {MARGIN_METHODS}")
