"""The safety-filter methods: one table, :data:`METHODS`, read by the wrappers and lf-bench.

A method is a filter (what the CBF-QP sees) plus the class of calibration its margin needs;
its ``summary`` and ``guarantee`` say what it is and why its margin covers the error. The
README lists them; lf-bench's recipes (``lf_bench.methods``) say how each calibration is made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from safety_filters.conformal import (
    GlobalCP,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    ZeroMargin,
)

__all__ = ["METHODS", "Method", "check_calibration", "get_method"]


@dataclass(frozen=True)
class Method:
    """A safety-filter method.

    Attributes:
        name: Its name.
        filter: ``"none"`` (no filter), ``"cbf"`` (the CBF-QP on the estimate) or
            ``"cbf_truth"`` (the CBF-QP on the true state: a reference only).
        calibration: The class of margin source it needs, or ``None`` (no margin).
        summary: One line for tables.
        guarantee: Why (and when) its margin covers the error.
        group: For a ``GlobalCP``: ``"low"`` or ``"high"``, the group it is calibrated on.
        score: The nonconformity score the calibration must use (``"norm"``,
            ``"barrier"``), or None for any.
        equal_miscoverage: The calibration must have one delta for every group.
        paper: One of the paper's four methods.
        closed_loop_from: The method whose calibration it starts from and makes again on
            runs under its own shield (None: calibrated offline only).
        certified: Its calibration must carry a closed-loop certificate of itself that
            certifies it (``calibration.certificate_``, docs/conventions.md §11).
    """

    name: str
    filter: str
    calibration: type | None
    summary: str
    guarantee: str
    group: str | None = None
    score: str | None = None
    equal_miscoverage: bool = False
    paper: bool = False
    closed_loop_from: str | None = None
    certified: bool = False

    @property
    def uses_truth(self) -> bool:
        """Whether the filter reads the true state (the oracle)."""
        return self.filter == "cbf_truth"


_ONE_GROUP = (
    "Split CP over the trajectories visiting one group (Theorem 1 with one group): it covers "
    "that group's steps at 1 - delta, and promises nothing elsewhere."
)
_CERTIFIED = (
    "Certified in the closed loop that uses it (docs/conventions.md §11): its calibration is "
    "found on runs under its own shield (a monotone fixed point, PAC rank) and its shield "
    "certified on fresh runs of that loop along a fixed sequence of inflations, alpha spent "
    "over the steps. At the certificate's confidence every risk group is covered at "
    "1 - delta_r among the runs visiting it or visited by at most a delta_r fraction of "
    "runs, so the margins cover the error at every step of a fresh run of that loop with "
    "probability >= 1 - sum of delta_r (an exact binomial test, not exchangeability with "
    "another loop's runs)."
)
_MONDRIAN = (
    "Theorem 1: under trajectory exchangeability, P(x(t) in C for all t | visited groups V) "
    ">= 1 - sum over V of delta_r; the smooth margin is clipped below by the active group's "
    "quantile, so it never under-covers."
)

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("no_filter", "none", None, "the nominal action, unfiltered", "none"),
        Method(
            "nominal",
            "cbf",
            None,
            "CBF-QP on the raw estimate, no margin (the paper's nominal baseline)",
            "none: safe only if the estimate is exact",
            paper=True,
        ),
        Method(
            "global_low",
            "cbf",
            GlobalCP,
            "one margin, calibrated on the low-risk group only (delta = 0.45)",
            _ONE_GROUP,
            group="low",
            paper=True,
        ),
        Method(
            "global_high",
            "cbf",
            GlobalCP,
            "one margin, calibrated on the high-risk group only (delta = 0.01)",
            _ONE_GROUP,
            group="high",
            paper=True,
        ),
        Method(
            "mondrian",
            "cbf",
            RiskAwareMondrianCP,
            "Mondrian CP, one delta for every group",
            _MONDRIAN,
            equal_miscoverage=True,
        ),
        Method(
            "risk_aware",
            "cbf",
            RiskAwareMondrianCP,
            "risk-aware Mondrian CP, norm score (the paper's method)",
            _MONDRIAN,
            score="norm",
            paper=True,
        ),
        Method(
            "risk_aware_barrier",
            "cbf",
            RiskAwareMondrianCP,
            "risk-aware Mondrian CP on barrier-coordinate scores",
            "Theorem 1 with the score E = max_l |h_l(x) - h_l(x_hat)| / L_l: E <= q~ gives "
            "h_l(x) >= h_l(x_hat) - L_l q~ directly; E never exceeds the norm score, so its "
            "quantiles never exceed the paper's on the same data.",
            score="barrier",
        ),
        Method(
            "risk_aware_per_barrier",
            "cbf",
            PerBarrierMondrianCP,
            "risk-aware Mondrian CP with one margin per barrier (range, bearing)",
            "Split conformal on a normalised max score: per-group per-barrier scales are "
            "fitted on half the calibration runs, the quantile on the other half, so the "
            "quantile half and a new trajectory stay exchangeable and every barrier's error "
            "is within its margin with probability >= 1 - delta_r.",
        ),
        Method(
            "risk_aware_closed_loop",
            "cbf",
            RiskAwareMondrianCP,
            "risk-aware Mondrian CP calibrated on runs under its own shield",
            _MONDRIAN + " The calibration runs come from the closed loop it is tested in, "
            "so exchangeability holds for that closed loop rather than the collector's.",
            score="norm",
            closed_loop_from="risk_aware",
        ),
        Method(
            "risk_aware_certified",
            "cbf",
            RiskAwareMondrianCP,
            "risk-aware Mondrian CP found and certified in its own closed loop",
            _CERTIFIED,
            score="norm",
            closed_loop_from="risk_aware",
            certified=True,
        ),
        Method(
            "risk_aware_barrier_certified",
            "cbf",
            RiskAwareMondrianCP,
            "risk_aware_barrier found and certified in its own closed loop",
            _CERTIFIED + " Score: max_l |h_l(x) - h_l(x_hat)| / L_l, as risk_aware_barrier.",
            score="barrier",
            closed_loop_from="risk_aware_barrier",
            certified=True,
        ),
        Method(
            "oracle",
            "cbf_truth",
            None,
            "CBF-QP on the TRUE state (a reference: it cheats)",
            "exact state: safe up to the QP's feasibility and the sampling",
        ),
    )
}


def get_method(name: str) -> Method:
    """The method of a name.

    Raises:
        ValueError: an unknown name; the message lists the valid ones.
    """
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {list(METHODS)}")
    return METHODS[name]


def check_calibration(method: Method, calibration: Any) -> None:
    """Check that ``calibration`` is what ``method`` needs.

    Raises:
        ValueError: a calibration for a method without margin, a missing one, one of the
            wrong class, group, score or miscoverage, or, for a certified method, one that
            carries no certificate of itself or one that does not certify it; the message
            says what was expected.
    """
    expected = method.calibration
    if expected is None:
        if calibration is not None and not isinstance(calibration, ZeroMargin):
            raise ValueError(f"method {method.name!r} uses no margin; do not pass a calibration")
        return
    if not isinstance(calibration, expected):
        raise ValueError(
            f"method {method.name!r} needs a fitted {expected.__name__} calibration, got "
            f"{type(calibration).__name__}"
        )
    if method.group is not None:
        groups = len(calibration.calibration_thresholds_ or ())
        want = 0 if method.group == "high" else groups
        got = calibration.calibration_group_
        if got is None or groups == 0 or got != want:
            raise ValueError(
                f"method {method.name!r} needs a GlobalCP calibrated on the "
                f"{method.group}-risk group only (group={want} of its thresholds), got one "
                f"calibrated on {'all steps' if got is None else f'group {got}'}"
            )
    if method.score is not None and calibration.score_ != method.score:
        raise ValueError(
            f"method {method.name!r} needs a calibration with the {method.score!r} score, got "
            f"one with the {calibration.score_!r} score"
        )
    if method.equal_miscoverage and len(set(calibration.miscoverage)) != 1:
        raise ValueError(
            f"method {method.name!r} (plain Mondrian CP) needs one delta for every group, got "
            f"{calibration.miscoverage}"
        )
    if method.certified:
        _check_certificate(method, calibration)


def _check_certificate(method: Method, calibration: Any) -> None:
    """A certified method's calibration carries a certificate of itself that certifies it."""
    cert = calibration.certificate_
    if cert is None:
        raise ValueError(
            f"method {method.name!r} needs a calibration that carries its closed-loop "
            "certificate (calibration.set_certificate(certificate), or a calibration file "
            "with one, e.g. from lf-bench); this one has none. Certify it first "
            "(safety_filters.certify, lf-bench certify), or use method "
            f"{method.closed_loop_from!r} to run it uncertified"
        )
    if not cert.matches(calibration):
        raise ValueError(
            f"method {method.name!r}: the calibration's certificate is of other margins "
            f"({cert.margins}, the calibration's {calibration.margins_.tolist()}); certify "
            "this calibration again"
        )
    if not cert.certified:
        failed = [f"group {g.group}: {g.reason}" for g in cert.groups if not g.certified]
        raise ValueError(
            f"method {method.name!r} needs a certified calibration; its certificate "
            f"({cert.runs} runs at confidence {cert.confidence:g}) does not certify it: "
            + "; ".join(failed)
            + f". Use method {method.closed_loop_from!r} to run it uncertified"
        )
