"""The conformal CBF-QP shield, pure and batched: ``(x_hat, u_nom, u_lead) -> (u, report)``.

It tightens the barriers by a calibration's margin, solves the conformal CBF-QP
(:mod:`safety_filters.cbf`, :mod:`safety_filters.qp`) and answers what the QP cannot (an
infeasible QP, no certificate, bad or lost input) with a fallback the user chooses per
cause (:class:`ConformalCBFShield`), reported in a :class:`ShieldReport`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from safety_filters.cbf import (
    ControlAffineModel,
    cbf_constraints,
    intervention_row,
    solve_cbf_qp,
)
from safety_filters.conformal import MarginSource, ZeroMargin, check_compatible
from safety_filters.jit import jit
from safety_filters.qp import QPResult, available_backends, make_backend, solve_qp

__all__ = [
    "DEFAULT_FALLBACKS",
    "FALLBACKS",
    "FALLBACK_ACTIONS",
    "ConformalCBFShield",
    "RowMargins",
    "ShieldReport",
]

#: Why a fallback acted ("none": the conformal QP's solution was applied);
#: ``ShieldReport.fallback`` indexes this tuple.
FALLBACKS = (
    "none",
    "infeasible",
    "no_certificate",
    "bad_input",
    "estimate_lost",
    "broadcast_lost",
)
_NONE, _INFEASIBLE, _NO_CERT, _BAD_INPUT, _LOST, _BROADCAST = range(len(FALLBACKS))
_FALLBACK_ARRAY = np.array(FALLBACKS)

#: What a fallback does ("none": no fallback acted); ``ShieldReport.fallback_action``
#: indexes this tuple. See :class:`ConformalCBFShield` for each.
FALLBACK_ACTIONS = (
    "none",
    "relaxed",
    "stop",
    "hold",
    "nominal_cbf",
    "largest_margin",
    "callable",
)
_A_NONE, _A_RELAXED, _A_STOP, _A_HOLD, _A_NOMINAL, _A_LARGEST, _A_CALLABLE = range(
    len(FALLBACK_ACTIONS)
)
_ACTION_ARRAY = np.array(FALLBACK_ACTIONS)

#: The actions each cause may choose (bad input always stops: NaN has no QP).
_CHOICES = {
    "infeasible": ("relaxed", "stop", "hold", "nominal_cbf"),
    "no_certificate": ("stop", "hold", "nominal_cbf", "largest_margin"),
    "estimate_lost": ("stop", "hold", "nominal_cbf", "largest_margin"),
    "broadcast_lost": ("stop", "hold", "nominal_cbf", "largest_margin"),
}

#: The default fallback of each cause (docs/reliability.md measures them against the others).
DEFAULT_FALLBACKS: dict[str, str] = {
    "infeasible": "relaxed",
    "no_certificate": "largest_margin",
    "estimate_lost": "stop",
    "broadcast_lost": "largest_margin",
}

#: A fallback callable: ``(x_hat [k, n], u_nom [k, m], u_lead [k, m_lead]) -> u [k, m]``.
FallbackFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass
class ShieldReport:
    """What the shield did, batched ``[B]`` (fallbacks: see :class:`ConformalCBFShield`).

    Attributes:
        feasible: The conformal CBF-QP had a solution and it was applied.
        fallback: ``[B]`` int index into :data:`FALLBACKS`: why a fallback acted.
        fallback_action: ``[B]`` int index into :data:`FALLBACK_ACTIONS`: which acted.
        margin: q~(h(x_hat)) (``inf`` where no certificate exists; the largest barrier's
            margin for a source with one margin per barrier).
        barrier_margin: ``[B, n_b]`` each barrier's margin.
        risk: h(x_hat).
        risk_group: The margin source's group of h(x_hat) (0 where it has none).
        h_tilde: ``[B, n_b]`` tightened barriers at x_hat.
        active: ``[B, n_b]`` constraints active at the applied action.
        intervention: ``|u - u_nom|``.
        relaxation: Uniform relaxation s of the ``"relaxed"`` fallback (0 otherwise).
        estimate_held: The estimate was invalid this step and the held one was used.
        u_nom: ``[B, m]`` the nominal actions received.
        solve_time_s: Wall time of the whole batched call, seconds.
    """

    feasible: np.ndarray
    fallback: np.ndarray
    fallback_action: np.ndarray
    margin: np.ndarray
    barrier_margin: np.ndarray
    risk: np.ndarray
    risk_group: np.ndarray
    h_tilde: np.ndarray
    active: np.ndarray
    intervention: np.ndarray
    relaxation: np.ndarray
    estimate_held: np.ndarray
    u_nom: np.ndarray
    solve_time_s: float = 0.0

    def fallback_names(self) -> list[str]:
        """Why a fallback acted, per instance, by name."""
        return _FALLBACK_ARRAY[self.fallback].tolist()

    def fallback_action_names(self) -> list[str]:
        """Which fallback acted, per instance, by name."""
        return _ACTION_ARRAY[self.fallback_action].tolist()


class ConformalCBFShield:
    """Batched conformal CBF-QP safety filter (eq:ccbf-qp).

    From an estimate x_hat, a nominal action u_nom, the predecessor's broadcast control and
    a margin source, it solves ``min_u 1/2 |u - u_nom|^2`` subject to the tightened CBF
    conditions ``L_f h~_l + L_g h~_l u + gamma_l h~_l >= 0`` and ``u in U``, with
    ``h~_l = h_l(x_hat) - L_l q~(h(x_hat))`` (:func:`~safety_filters.cbf.cbf_constraints`).

    The shield never raises on the data of a step: a bad input, an infeasible QP or a
    missing certificate is reported and answered with a fallback, never a silent pass of
    u_nom. ``report.fallback`` says why a fallback acted (:data:`FALLBACKS`),
    ``report.fallback_action`` which one (:data:`FALLBACK_ACTIONS`); ``feasible`` is False
    wherever one acted. The causes:

    ==================  ==============================================================
    cause               when
    ==================  ==============================================================
    ``infeasible``      the conformal QP has no solution in U
    ``no_certificate``  the margin is infinite (a group had too few calibration data):
                        no finite certificate exists
    ``bad_input``       NaN/inf in x_hat, u_nom or u_lead: always ``stop``
    ``estimate_lost``   the estimate has been invalid (leader not detected) for more
                        than ``max_hold_steps``; until then the held estimate is
                        filtered as usual (``estimate_held`` True)
    ``broadcast_lost``  the predecessor's broadcast (its control, used in L_f h) has
                        not arrived for more than ``max_broadcast_age_steps``; until
                        then the last one received is used
    ==================  ==============================================================

    and the fallbacks a cause may choose (``fallback={cause: choice}``; defaults
    :data:`DEFAULT_FALLBACKS`, chosen by the measurements of docs/reliability.md):

    ==================  ==============================================================
    choice              what is applied
    ==================  ==============================================================
    ``"relaxed"``       (infeasible only) the minimally relaxed QP: all tightened
                        constraints relaxed by the same smallest amount s (in units of
                        the normalised constraint, reported as ``relaxation``) that
                        makes them feasible in U, then the action closest to u_nom
    ``"stop"``          ``u = clip(0, U)``
    ``"hold"``          the last action of a feasible conformal QP (``last_safe`` of
                        :meth:`filter`; the wrappers keep it per episode), else stop
    ``"nominal_cbf"``   the CBF-QP on the raw (or held) estimate with no margin,
                        relaxed if that is infeasible too
    ``"largest_margin"`` the CBF-QP with the calibration's largest finite group margin
                        as a constant margin (relaxed if infeasible); the nominal CBF
                        where the calibration has no finite margin at all
    a callable          ``fn(x_hat [k, n], u_nom [k, m], u_lead [k, m_lead]) -> [k, m]``
                        for the k instances of that cause, clipped to U (a non-finite
                        answer stops)
    ==================  ==============================================================

    Args:
        model: A :class:`~safety_filters.cbf.ControlAffineModel` (lf_env's
            ``LeaderFollowerModel`` is one).
        margin: A margin source (:class:`~safety_filters.conformal.MarginSource`: a
            ``RiskAwareMondrianCP``, ``PerBarrierMondrianCP`` or ``GlobalCP``), or
            ``None``/``ZeroMargin`` for the CBF on the raw estimate.
        cbf_gain: gamma > 0, scalar or one per barrier; None: the model's
            ``default_cbf_gain`` (lf_env's model gives the paper's), and a model without one
            needs an explicit gain.
        backend: QP backend, ``"exact"`` (default), ``"osqp"`` or ``"cvxpy"``. The shield
            builds its own OSQP or cvxpy solver object and reuses it for every step.
        max_hold_steps: Steps an invalid (held) estimate is still filtered before the
            ``"estimate_lost"`` fallback.
        max_broadcast_age_steps: Steps a held broadcast is still used before the
            ``"broadcast_lost"`` fallback.
        expected_thresholds: If given, the margin source's thresholds must match them.
        fallback: ``{cause: choice}`` for some of the causes above (the others keep their
            default), or one choice for every cause that may choose it.

    Raises:
        ValueError: on an invalid gain, backend, hold time, fallback or mismatched
            calibration.
    """

    def __init__(
        self,
        model: ControlAffineModel,
        margin: MarginSource | None = None,
        cbf_gain: float | np.ndarray | None = None,
        backend: str = "exact",
        max_hold_steps: int = 10,
        expected_thresholds: tuple[float, ...] | None = None,
        max_broadcast_age_steps: int = 10,
        fallback: str | FallbackFn | Mapping[str, str | FallbackFn] | None = None,
    ) -> None:
        for attr in ("f", "g", "barriers", "barrier_jacobian", "lipschitz", "u_min", "u_max"):
            if not hasattr(model, attr):
                raise ValueError(
                    f"model must provide f, g, barriers, barrier_jacobian, lipschitz, u_min, "
                    f"u_max (ControlAffineModel); {type(model).__name__} has no {attr!r}"
                )
        self.model = model
        self.margin = ZeroMargin() if margin is None else _check_margin(margin)
        if cbf_gain is None:
            cbf_gain = getattr(model, "default_cbf_gain", None)
            if cbf_gain is None:
                raise ValueError(
                    f"{type(model).__name__} recommends no CBF gain (no default_cbf_gain): "
                    "pass cbf_gain=gamma > 0"
                )
        gain = np.asarray(cbf_gain, dtype=float)
        if not np.all(np.isfinite(gain)) or np.any(gain <= 0):
            raise ValueError(f"cbf_gain must be finite and > 0, got {cbf_gain!r}")
        self.cbf_gain = gain
        if backend not in available_backends():
            raise ValueError(f"unknown backend {backend!r}; expected one of {available_backends()}")
        self.backend = backend
        # The shield's own solver object (its set-ups are reused from step to step).
        self._qp_backend = backend if backend == "exact" else make_backend(backend)
        self.max_hold_steps = _check_steps(max_hold_steps, "max_hold_steps")
        self.max_broadcast_age_steps = _check_steps(
            max_broadcast_age_steps, "max_broadcast_age_steps"
        )
        if expected_thresholds is not None:
            check_compatible(self.margin, expected_thresholds)
        self.fallback = _check_fallbacks(fallback)
        self.u_min = np.asarray(model.u_min, dtype=float)
        self.u_max = np.asarray(model.u_max, dtype=float)
        self._stop = np.clip(np.zeros_like(self.u_min), self.u_min, self.u_max)
        # filter() checks everything the QP checks except the box, so with a valid shared
        # box [2] the QP skips its validation; any other box keeps it (and its errors).
        self._validate_qp = not (
            self.u_min.shape == (2,)
            and self.u_max.shape == (2,)
            and np.all(np.isfinite(self.u_min))
            and np.all(np.isfinite(self.u_max))
            and np.all(self.u_min <= self.u_max)
        )

    def filter(
        self,
        x_hat: np.ndarray,
        u_nom: np.ndarray,
        u_lead: np.ndarray,
        *,
        estimate_valid: np.ndarray | None = None,
        steps_since_valid: np.ndarray | None = None,
        margin: MarginSource | None = None,
        broadcast_age: np.ndarray | None = None,
        last_safe: np.ndarray | None = None,
    ) -> tuple[np.ndarray, ShieldReport]:
        """Filter a batch of nominal actions.

        Args:
            x_hat: ``[B, n]`` state estimates.
            u_nom: ``[B, m]`` nominal actions.
            u_lead: ``[B, m_lead]`` predecessor controls as broadcast.
            estimate_valid: ``[B]`` bool, False where the estimate is a held one.
            steps_since_valid: ``[B]`` steps since the estimate was last valid.
            margin: The margin source of this call instead of the shield's own (e.g. one
                that gives each instance its own calibration, :class:`RowMargins`).
            broadcast_age: ``[B]`` steps since the predecessor's broadcast (``u_lead``)
                last arrived (default 0).
            last_safe: ``[B, m]`` each instance's last action of a feasible conformal QP
                (NaN rows: none yet), for the ``"hold"`` fallback; without it, hold stops.

        Returns:
            ``(u [B, m], report)``. Never raises for the values in the arrays; raises
            ValueError only for arrays of the wrong shape (a programming error).
        """
        t0 = time.perf_counter()
        x_hat = np.atleast_2d(np.asarray(x_hat, dtype=float))
        u_nom = np.atleast_2d(np.asarray(u_nom, dtype=float))
        u_lead = np.atleast_2d(np.asarray(u_lead, dtype=float))
        bsz = x_hat.shape[0]
        m = self.u_min.shape[0]
        if u_nom.shape != (bsz, m):
            raise ValueError(f"u_nom must have shape ({bsz}, {m}), got {u_nom.shape}")
        if u_lead.shape[0] != bsz:
            raise ValueError(f"u_lead must have {bsz} rows, got shape {u_lead.shape}")
        valid = np.ones(bsz, bool) if estimate_valid is None else np.asarray(estimate_valid, bool)
        since = np.zeros(bsz, int) if steps_since_valid is None else np.asarray(steps_since_valid)
        if valid.shape != (bsz,) or since.shape != (bsz,):
            raise ValueError(
                f"estimate_valid and steps_since_valid must have shape ({bsz},), got "
                f"{valid.shape} and {since.shape}"
            )

        # One pass over the inputs; only where one is not finite is the per-row test run.
        if _all_finite(x_hat, u_nom, u_lead):
            bad = np.zeros(bsz, bool)
            any_bad = False
        else:
            bad = ~(
                np.all(np.isfinite(x_hat), -1)
                & np.all(np.isfinite(u_nom), -1)
                & np.all(np.isfinite(u_lead), -1)
            )
            any_bad = bool(bad.any())
        lost = ~valid & (since > self.max_hold_steps)
        stale = np.zeros(bsz, bool)
        if broadcast_age is not None:
            age = np.asarray(broadcast_age)
            if age.shape != (bsz,):
                raise ValueError(f"broadcast_age must have shape ({bsz},), got {age.shape}")
            stale = age > self.max_broadcast_age_steps
            lost = lost | stale
        if any_bad:
            # Sanitised copies so that assembly never sees NaN; their rows are overridden.
            xs = np.where(bad[:, None], _safe_state(x_hat), x_hat)
            un = np.where(bad[:, None], self._stop, u_nom)
            ul = np.where(bad[:, None], 0.0, u_lead)
        else:
            xs, un, ul = x_hat, u_nom, u_lead
        source = self.margin if margin is None else _check_margin(margin)
        qp, intervention = None, None
        with np.errstate(all="ignore"):
            if self.backend == "exact" and not self._validate_qp:
                # Assembly and the exact QP in one pass over the instances.
                con, qp, intervention, finite = solve_cbf_qp(
                    self.model, xs, ul, source, self.cbf_gain, un, self.u_min, self.u_max
                )
            else:
                con = cbf_constraints(self.model, xs, ul, source, self.cbf_gain)
                finite = _all_finite(con.A, con.b)
        no_cert = ~np.isfinite(con.q_tilde) & ~bad
        # A finite margin with non-finite QP data (e.g. L_hat = 0 in a 1/L term) is bad input.
        if not finite:
            bad |= ~no_cert & ~(np.all(np.isfinite(con.A), (1, 2)) & np.all(np.isfinite(con.b), 1))
            any_bad = bool(bad.any())
        solvable = ~(bad | no_cert | lost)
        fb = _Fallbacks(self, xs, un, ul, con, source, last_safe)

        if solvable.all():
            # The common case: every instance goes to the QP and its arrays are the result.
            res = self._solve(un, con.A, con.b) if qp is None else qp
            u, feasible, active = res.u, res.feasible, res.active
            relaxation = np.zeros(bsz)
            fallback = np.zeros(bsz, dtype=int)  # all _NONE and _A_NONE (0)
            action = np.zeros(bsz, dtype=int)
            if not feasible.all():
                u, feasible, active = u.copy(), feasible.copy(), active.copy()
                intervention = None
                fallback[~res.feasible] = _INFEASIBLE
                fb.apply(np.flatnonzero(~res.feasible), "infeasible", u, active, relaxation,
                         action)  # fmt: skip
        else:
            u = np.broadcast_to(self._stop, (bsz, m)).copy()
            feasible = np.zeros(bsz, bool)
            active = np.zeros(con.b.shape, bool)
            relaxation = np.zeros(bsz)
            fallback = np.zeros(bsz, dtype=int)  # all _NONE and _A_NONE (0)
            action = np.zeros(bsz, dtype=int)
            intervention = None
            if solvable.any():
                idx = np.flatnonzero(solvable)
                if qp is None:
                    res = self._solve(un[idx], con.A[idx], con.b[idx])
                else:  # every row is solved already; a row's solution is its own
                    res = QPResult(qp.u[idx], qp.feasible[idx], qp.active[idx], qp.info)
                u[idx] = res.u
                feasible[idx] = res.feasible
                active[idx] = res.active
                fallback[idx[~res.feasible]] = _INFEASIBLE
            fallback[lost] = _LOST
            fallback[stale] = _BROADCAST
            fallback[no_cert] = _NO_CERT
            fallback[bad] = _BAD_INPUT
            action[bad] = _A_STOP
            for code in (_INFEASIBLE, _NO_CERT, _LOST, _BROADCAST):
                rows = np.flatnonzero(fallback == code)
                if rows.size:
                    fb.apply(rows, FALLBACKS[code], u, active, relaxation, action)
        group_fn = getattr(source, "group", None)
        if not callable(group_fn):
            groups = np.zeros(bsz, dtype=int)
        elif any_bad:
            groups = np.zeros(bsz, dtype=int)
            groups[~bad] = group_fn(con.risk[~bad])
        else:
            groups = np.asarray(group_fn(con.risk)).astype(int, copy=False)
        if intervention is None:
            intervention = np.empty(bsz)
            _interventions(u, un, intervention)
        q_row, q_barrier, risk, h_tilde = con.q_tilde, con.q_barrier, con.risk, con.h_tilde
        if any_bad:
            q_row = np.where(bad, np.nan, q_row)
            q_barrier = np.where(bad[:, None], np.nan, q_barrier)
            risk = np.where(bad, np.nan, risk)
            h_tilde = np.where(bad[:, None], np.nan, h_tilde)
            intervention = np.where(bad, np.nan, intervention)
        report = ShieldReport(
            feasible=feasible,
            fallback=fallback,
            fallback_action=action,
            margin=q_row,
            barrier_margin=q_barrier,
            risk=risk,
            risk_group=groups,
            h_tilde=h_tilde,
            active=active,
            intervention=intervention,
            relaxation=relaxation,
            estimate_held=~valid,
            u_nom=u_nom,
            solve_time_s=time.perf_counter() - t0,
        )
        return u, report

    def assess(
        self,
        x_hat: np.ndarray,
        u_lead: np.ndarray,
        *,
        estimate_valid: np.ndarray | None = None,
        steps_since_valid: np.ndarray | None = None,
        margin: MarginSource | None = None,
        broadcast_age: np.ndarray | None = None,
    ) -> ShieldReport:
        """The report of a step that filtered nothing yet (an episode's first observation):
        the margin, risk, group and tightened barriers at ``x_hat``, no fallback, zero
        nominal action and intervention, no active constraint. Arguments as :meth:`filter`.
        """
        x_hat = np.atleast_2d(np.asarray(x_hat, dtype=float))
        bsz, m = x_hat.shape[0], self.u_min.shape[0]
        _, rep = self.filter(
            x_hat, np.zeros((bsz, m)), u_lead, estimate_valid=estimate_valid,
            steps_since_valid=steps_since_valid, margin=margin, broadcast_age=broadcast_age,
        )  # fmt: skip
        return replace(
            rep, feasible=np.ones(bsz, bool), fallback=np.full(bsz, _NONE),
            fallback_action=np.full(bsz, _A_NONE), active=np.zeros(rep.active.shape, bool),
            intervention=np.zeros(bsz), relaxation=np.zeros(bsz), solve_time_s=0.0,
        )  # fmt: skip

    def _solve(self, u_nom: np.ndarray, A: np.ndarray, b: np.ndarray, backend=None) -> QPResult:
        """The QP on the shield's backend (or ``backend``), without the validation filter()
        already did."""
        backend = self._qp_backend if backend is None else backend
        return solve_qp(u_nom, A, b, self.u_min, self.u_max, backend, validate=self._validate_qp)

    def _relaxed(
        self, u_nom: np.ndarray, A: np.ndarray, b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The minimally relaxed QP: smallest uniform s with {A u >= b - s w} in U non-empty.

        w_l = max(|a_l|, 1e-6) normalises the rows; s is found by bisection on the exact
        feasibility test, starting from an s that is feasible by construction (every row
        satisfied by every point of the box).
        """
        w = np.maximum(np.linalg.norm(A, axis=-1), 1e-6)
        # min over the box of a_l . u, per row: the most any box point can violate row l.
        lo_part = np.minimum(A * self.u_min, A * self.u_max).sum(-1)
        hi = np.maximum(((b - lo_part) / w).max(-1), 0.0) * (1 + 1e-9) + 1e-12
        lo = np.zeros_like(hi)
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            res = self._solve(u_nom, A, b - mid[:, None] * w, "exact")
            hi = np.where(res.feasible, mid, hi)
            lo = np.where(res.feasible, lo, mid)
            if np.all(hi - lo <= 1e-9 * (1 + hi)):
                break
        res = self._solve(u_nom, A, b - hi[:, None] * w, "exact")
        return res.u, hi, res.active


class _Fallbacks:
    """The fallbacks of one :meth:`ConformalCBFShield.filter` call, applied by cause."""

    def __init__(self, shield, x_hat, u_nom, u_lead, con, source, last_safe) -> None:
        self.shield, self.x_hat, self.u_nom, self.u_lead = shield, x_hat, u_nom, u_lead
        self.con, self.source, self.last_safe = con, source, last_safe

    def apply(self, rows, cause, u, active, relaxation, action) -> None:
        """Apply ``cause``'s fallback to ``rows``, writing ``u``, ``active``, ``relaxation``
        and ``action`` in place."""
        sh = self.shield
        choice = sh.fallback[cause]
        active[rows] = False
        if callable(choice):
            out = np.asarray(choice(self.x_hat[rows], self.u_nom[rows], self.u_lead[rows]),
                             dtype=float)  # fmt: skip
            if out.shape != (rows.size, sh.u_min.shape[0]):
                raise ValueError(
                    f"the {cause} fallback must return shape {(rows.size, sh.u_min.shape[0])} "
                    f"for {rows.size} instances, got {out.shape}"
                )
            ok = np.all(np.isfinite(out), axis=-1)
            u[rows] = np.where(ok[:, None], np.clip(out, sh.u_min, sh.u_max), sh._stop)
            action[rows] = np.where(ok, _A_CALLABLE, _A_STOP)
        elif choice == "stop":
            u[rows] = sh._stop
            action[rows] = _A_STOP
        elif choice == "hold":
            held = np.full((rows.size, sh.u_min.shape[0]), np.nan)
            if self.last_safe is not None:
                held = np.asarray(self.last_safe, dtype=float)[rows]
            ok = np.all(np.isfinite(held), axis=-1)
            u[rows] = np.where(ok[:, None], held, sh._stop)
            action[rows] = np.where(ok, _A_HOLD, _A_STOP)
        elif choice == "relaxed":
            con = self.con
            u_r, s, act_r = sh._relaxed(self.u_nom[rows], con.A[rows], con.b[rows])
            u[rows], relaxation[rows], active[rows] = u_r, s, act_r
            action[rows] = _A_RELAXED
        else:  # "nominal_cbf" or "largest_margin": the QP under another margin
            n_b = self.con.h.shape[-1]
            q = np.zeros((rows.size, n_b))
            code = np.full(rows.size, _A_NOMINAL)
            if choice == "largest_margin":
                for k, value in enumerate(self._largest(rows)):
                    if value is not None:
                        q[k], code[k] = value, _A_LARGEST
            con = cbf_constraints(
                sh.model, self.x_hat[rows], self.u_lead[rows], _ConstantMargin(q), sh.cbf_gain
            )
            res = sh._solve(self.u_nom[rows], con.A, con.b)
            u_f, act_f = res.u.copy(), res.active.copy()
            bad = np.flatnonzero(~res.feasible)
            if bad.size:
                u_r, s, act_r = sh._relaxed(self.u_nom[rows][bad], con.A[bad], con.b[bad])
                u_f[bad], act_f[bad] = u_r, act_r
                relaxation[rows[bad]] = s
            u[rows], active[rows] = u_f, act_f
            action[rows] = code

    def _largest(self, rows: np.ndarray) -> list[np.ndarray | None]:
        """Each row's largest finite group margin (None: its source has none)."""
        src = self.source
        if isinstance(src, RowMargins):
            per_source = [_largest_finite_margin(s) for s in src.sources]
            return [per_source[i] for i in src.index[rows]]
        return [_largest_finite_margin(src)] * rows.size


class _ConstantMargin:
    """Margins that do not depend on h: ``q`` ``[B, n_b]`` per instance and barrier."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = q

    def margin(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.q, np.zeros_like(self.q)


def _largest_finite_margin(source: Any) -> np.ndarray | None:
    """The largest finite margin of a source's groups (a scalar, or ``[n_b]`` per barrier;
    None if no group has one), read from its margin at one risk inside each group, beyond
    the smoothing buffers."""
    tau = [float(t) for t in (getattr(source, "thresholds", None) or ())]
    buffer = float(getattr(source, "buffer", None) or 0.0)
    if tau:
        inner = [0.5 * (lo + buffer + hi) for lo, hi in zip(tau[:-1], tau[1:], strict=False)]
        points = [tau[0] - 1.0, *inner, tau[-1] + buffer + 1.0]
    else:
        points = [0.0]
    q = np.asarray(source.margin(np.array(points))[0], dtype=float)
    finite = np.isfinite(q) if q.ndim == 1 else np.all(np.isfinite(q), axis=-1)
    if not finite.any():
        return None
    return q[finite].max(axis=0)


def _check_fallbacks(fallback: Any) -> dict[str, str | FallbackFn]:
    """The fallback of every cause: the defaults updated by ``fallback``."""
    out: dict[str, str | FallbackFn] = dict(DEFAULT_FALLBACKS)
    if fallback is None:
        return out
    if isinstance(fallback, str) or callable(fallback):
        chosen = {c: fallback for c, allowed in _CHOICES.items() if callable(fallback)
                  or fallback in allowed}  # fmt: skip
        if not chosen:
            raise ValueError(
                f"fallback {fallback!r} is no choice of any cause; the choices are "
                f"{ {c: list(a) for c, a in _CHOICES.items()} } or a callable"
            )
        fallback = chosen
    if not isinstance(fallback, Mapping):
        raise ValueError(
            f"fallback must be a choice, a callable or a dict {{cause: choice}}, got {fallback!r}"
        )
    for cause, choice in fallback.items():
        if cause not in _CHOICES:
            raise ValueError(
                f"unknown fallback cause {cause!r}; the causes that choose are {list(_CHOICES)} "
                "(bad input always stops)"
            )
        if not callable(choice) and choice not in _CHOICES[cause]:
            raise ValueError(
                f"fallback for {cause!r} must be one of {list(_CHOICES[cause])} or a callable, "
                f"got {choice!r}"
            )
        out[cause] = choice
    return out


def _check_steps(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return int(value)


def _all_finite(*arrays: np.ndarray) -> bool:
    """Every entry of every array is finite."""
    return all(_finite(np.ravel(a)) for a in arrays)


@jit
def _finite(flat: np.ndarray) -> bool:
    # Branch-free (v - v is 0 for a finite v, NaN for inf and NaN), so the loop vectorises.
    ok = True
    for i in range(flat.shape[0]):
        ok &= flat[i] - flat[i] == 0.0
    return ok


@jit
def _interventions(u: np.ndarray, u_nom: np.ndarray, out: np.ndarray) -> None:
    """``out = |u - u_nom|`` per row."""
    for r in range(u.shape[0]):
        out[r] = intervention_row(u, u_nom, r)


def _safe_state(x: np.ndarray) -> np.ndarray:
    """A finite stand-in for rows with NaN (only so that assembly can run; never used)."""
    return np.ones_like(x)


def _as_slice(rows: np.ndarray) -> np.ndarray | slice:
    """Sorted distinct indices as the slice they span when they are consecutive."""
    if rows[-1] - rows[0] + 1 == rows.size:
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows


def _check_margin(margin: Any) -> MarginSource:
    if not callable(getattr(margin, "margin", None)):
        raise ValueError(f"margin must be a MarginSource with margin(h), got {margin!r}")
    return margin


class RowMargins:
    """A margin source that gives instance i the margin of ``sources[index[i]]``.

    For a batch whose instances use different calibrations (lf-bench tests every method and
    follower in one batched call): ``shield.filter(..., margin=RowMargins(sources, index))``.
    Sources may mix scalar margins and margins per barrier: when any source gives one per
    barrier, a scalar margin is applied to every barrier (the same tightening).

    Args:
        sources: The margin sources.
        index: ``[B]`` which source each instance uses.
    """

    def __init__(self, sources, index: np.ndarray) -> None:
        self.sources = [_check_margin(src) for src in sources]
        self.index = np.asarray(index, dtype=int)
        if self.index.ndim != 1 or (
            self.index.size and not 0 <= self.index.min() <= self.index.max() < len(self.sources)
        ):
            raise ValueError(
                f"index must be [B] ints in 0..{len(self.sources) - 1}, got {self.index!r}"
            )
        self.thresholds: tuple[float, ...] = ()
        # The instances of each source that has some, in order (found once, used per call):
        # a slice where they are consecutive (lf-bench's blocks of rows), else their indices.
        self._parts = [
            (src, _as_slice(rows))
            for k, src in enumerate(self.sources)
            if (rows := np.flatnonzero(self.index == k)).size
        ]
        # One source for every instance: its margins and groups are the batch's as they are.
        self._whole = self._parts[0][0] if len(self._parts) == 1 else None

    def subset(self, rows: np.ndarray) -> RowMargins:
        """The same assignment for the instances ``rows`` only."""
        return RowMargins(self.sources, self.index[rows])

    def margin(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.asarray(h, dtype=float)
        if h.shape != self.index.shape:
            raise ValueError(f"h must have shape {self.index.shape}, got {h.shape}")
        if self._whole is not None:
            q, dq = self._whole.margin(h)
            return np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        parts = []
        for src, rows in self._parts:
            qk, dqk = (np.asarray(v, dtype=float) for v in src.margin(h[rows]))
            parts.append((rows, qk, dqk))
        widths = {qk.shape[1] for _, qk, _ in parts if qk.ndim == 2}
        if len(widths) > 1:
            raise ValueError(f"the sources give margins for different barrier counts {widths}")
        shape = h.shape + tuple(widths)
        q, dq = np.zeros(shape), np.zeros(shape)
        for rows, qk, dqk in parts:
            if widths and qk.ndim == 1:  # a scalar margin applies to every barrier
                qk, dqk = qk[:, None], dqk[:, None]
            q[rows], dq[rows] = qk, dqk
        return q, dq

    def group(self, h: np.ndarray) -> np.ndarray:
        if self._whole is not None and np.shape(h) == self.index.shape:
            if callable(getattr(self._whole, "group", None)):
                return np.asarray(self._whole.group(h)).astype(int, copy=False)
            return np.zeros(self.index.shape, dtype=int)
        out = np.zeros(np.shape(h), dtype=int)
        for src, rows in self._parts:
            if callable(getattr(src, "group", None)):
                out[rows] = src.group(np.asarray(h)[rows])
        return out
