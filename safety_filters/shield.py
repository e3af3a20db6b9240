"""The conformal CBF-QP shield, pure and batched: ``(x_hat, u_nom, u_lead) -> (u, report)``.

It tightens the barriers by a calibration's margin, solves the conformal CBF-QP
(:mod:`safety_filters.cbf`, :mod:`safety_filters.qp`) and answers what the QP cannot (an
infeasible QP, no certificate, bad or lost input) with a documented fallback
(:class:`ConformalCBFShield`), reported in a :class:`ShieldReport`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from safety_filters.cbf import ControlAffineModel, cbf_constraints
from safety_filters.conformal import MarginSource, ZeroMargin, check_compatible
from safety_filters.qp import QPResult, available_backends, make_backend, solve_qp

__all__ = ["FALLBACKS", "ConformalCBFShield", "RowMargins", "ShieldReport"]

#: The fallbacks by name; ``ShieldReport.fallback`` indexes this tuple.
FALLBACKS = (
    "none",
    "relaxed",
    "stop_no_certificate",
    "stop_bad_input",
    "stop_estimate_lost",
    "stop_broadcast_lost",
)
_NONE, _RELAXED, _NO_CERT, _BAD_INPUT, _LOST, _BROADCAST = range(len(FALLBACKS))
_FALLBACK_ARRAY = np.array(FALLBACKS)


@dataclass
class ShieldReport:
    """What the shield did, batched ``[B]`` (``fallback``: see :class:`ConformalCBFShield`).

    Attributes:
        feasible: The conformal CBF-QP had a solution and it was applied.
        fallback: ``[B]`` int index into :data:`FALLBACKS`.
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
        """The fallback of each instance by name."""
        return _FALLBACK_ARRAY[self.fallback].tolist()

    def as_dict(self, index: int | None = None) -> dict[str, Any]:
        """The report as a dict (of arrays, or of one instance's values with ``index``)."""
        out: dict[str, Any] = {}
        for name in (
            "feasible", "margin", "barrier_margin", "risk", "risk_group", "h_tilde", "active",
            "intervention", "relaxation", "estimate_held", "u_nom",
        ):  # fmt: skip
            value = getattr(self, name)
            out[name] = value if index is None else _item(value[index])
        if index is None:
            out["fallback"] = _FALLBACK_ARRAY[self.fallback]
        else:
            out["fallback"] = FALLBACKS[int(self.fallback[index])]
        out["solve_time_s"] = self.solve_time_s
        return out


def _item(value: Any) -> Any:
    """A Python scalar for a 0-d value, a copy for an array."""
    arr = np.asarray(value)
    return arr.item() if arr.ndim == 0 else arr.copy()


class ConformalCBFShield:
    """Batched conformal CBF-QP safety filter (eq:ccbf-qp).

    From an estimate x_hat, a nominal action u_nom, the predecessor's broadcast control and
    a margin source, it solves ``min_u 1/2 |u - u_nom|^2`` subject to the tightened CBF
    conditions ``L_f h~_l + L_g h~_l u + gamma_l h~_l >= 0`` and ``u in U``, with
    ``h~_l = h_l(x_hat) - L_l q~(h(x_hat))`` (:func:`~safety_filters.cbf.cbf_constraints`).

    The shield never raises on the data of a step: a bad input, an infeasible QP or a
    missing certificate is reported and answered with a documented fallback, never a silent
    pass of u_nom:

    ==========================  ========================================================
    ``fallback``                what is applied
    ==========================  ========================================================
    ``"none"``                  the QP solution (feasible)
    ``"relaxed"``               QP infeasible: the minimally relaxed QP. All tightened
                                constraints are relaxed by the same smallest amount s
                                (in units of the normalised constraint, reported as
                                ``relaxation``) that makes them feasible in U, then the
                                closest action to u_nom is taken. It does the least harm
                                to the constraints; it is NOT certified (``feasible``
                                False).
    ``"stop_no_certificate"``   the margin is infinite (a group had too few calibration
                                data): no finite certificate exists; the robot stops
                                (``u = clip(0, U)``).
    ``"stop_bad_input"``        NaN/inf in x_hat, u_nom or u_lead: stop.
    ``"stop_estimate_lost"``    the estimate has been invalid (leader not detected) for
                                more than ``max_hold_steps``: stop. Until then the held
                                estimate is filtered as usual (``estimate_held`` True).
    ``"stop_broadcast_lost"``   the predecessor's broadcast (its control, used in L_f h)
                                has not arrived for more than ``max_broadcast_age_steps``:
                                stop. Until then the last one received is used.
    ==========================  ========================================================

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
            ``"stop_estimate_lost"`` fallback.
        max_broadcast_age_steps: Steps a held broadcast is still used before the
            ``"stop_broadcast_lost"`` fallback.
        expected_thresholds: If given, the margin source's thresholds must match them.

    Raises:
        ValueError: on an invalid gain, backend, hold time or mismatched calibration.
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

        # A finite sum proves every entry finite; only otherwise is the per-row test run.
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
        with np.errstate(all="ignore"):
            con = cbf_constraints(self.model, xs, ul, source, self.cbf_gain)
        no_cert = ~np.isfinite(con.q_tilde) & ~bad
        # A finite margin with non-finite QP data (e.g. L_hat = 0 in a 1/L term) is bad input.
        if not _all_finite(con.A, con.b):
            bad |= ~no_cert & ~(np.all(np.isfinite(con.A), (1, 2)) & np.all(np.isfinite(con.b), 1))
            any_bad = bool(bad.any())
        solvable = ~(bad | no_cert | lost)

        if solvable.all():
            # The common case: every instance goes to the QP and its arrays are the result.
            res = self._solve(un, con.A, con.b)
            u, feasible, active = res.u, res.feasible, res.active
            relaxation = np.zeros(bsz)
            fallback = np.full(bsz, _NONE)
            if not feasible.all():
                u, feasible, active = u.copy(), feasible.copy(), active.copy()
                infeasible = np.flatnonzero(~res.feasible)
                self._apply_relaxed(infeasible, un, con, u, active, relaxation, fallback)
        else:
            u = np.broadcast_to(self._stop, (bsz, m)).copy()
            feasible = np.zeros(bsz, bool)
            active = np.zeros(con.b.shape, bool)
            relaxation = np.zeros(bsz)
            fallback = np.full(bsz, _NONE)
            if solvable.any():
                idx = np.flatnonzero(solvable)
                res = self._solve(un[idx], con.A[idx], con.b[idx])
                u[idx] = res.u
                feasible[idx] = res.feasible
                active[idx] = res.active
                infeasible = idx[~res.feasible]
                if infeasible.size:
                    self._apply_relaxed(infeasible, un, con, u, active, relaxation, fallback)
            fallback[lost] = _LOST
            fallback[stale] = _BROADCAST
            fallback[no_cert] = _NO_CERT
            fallback[bad] = _BAD_INPUT
        group_fn = getattr(source, "group", None)
        if not callable(group_fn):
            groups = np.zeros(bsz, dtype=int)
        elif any_bad:
            groups = np.zeros(bsz, dtype=int)
            groups[~bad] = group_fn(con.risk[~bad])
        else:
            groups = np.asarray(group_fn(con.risk)).astype(int, copy=False)
        du = u - un
        intervention = (
            np.sqrt(du[:, 0] * du[:, 0] + du[:, 1] * du[:, 1])
            if m == 2
            else (np.linalg.norm(du, axis=-1))
        )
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

    def _solve(self, u_nom: np.ndarray, A: np.ndarray, b: np.ndarray, backend=None) -> QPResult:
        """The QP on the shield's backend (or ``backend``), without the validation filter()
        already did."""
        backend = self._qp_backend if backend is None else backend
        return solve_qp(u_nom, A, b, self.u_min, self.u_max, backend, validate=self._validate_qp)

    def _apply_relaxed(self, infeasible, un, con, u, active, relaxation, fallback) -> None:
        """The relaxed fallback for the rows ``infeasible``, written in place."""
        u_r, s, act_r = self._relaxed(un[infeasible], con.A[infeasible], con.b[infeasible])
        u[infeasible] = u_r
        relaxation[infeasible] = s
        active[infeasible] = act_r
        fallback[infeasible] = _RELAXED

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


def _check_steps(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return int(value)


def _all_finite(*arrays: np.ndarray) -> bool:
    """Every entry of every array is finite (a finite sum proves it; cheaper than isfinite).

    A sum can also be non-finite by overflow; callers then run the exact per-row test.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.isfinite(sum(float(a.sum()) for a in arrays)))


def _safe_state(x: np.ndarray) -> np.ndarray:
    """A finite stand-in for rows with NaN (only so that assembly can run; never used)."""
    return np.ones_like(x)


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

    def subset(self, rows: np.ndarray) -> RowMargins:
        """The same assignment for the instances ``rows`` only."""
        return RowMargins(self.sources, self.index[rows])

    def margin(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.asarray(h, dtype=float)
        if h.shape != self.index.shape:
            raise ValueError(f"h must have shape {self.index.shape}, got {h.shape}")
        parts = []
        for k, src in enumerate(self.sources):
            sel = self.index == k
            if sel.any():
                qk, dqk = (np.asarray(v, dtype=float) for v in src.margin(h[sel]))
                parts.append((sel, qk, dqk))
        widths = {qk.shape[1] for _, qk, _ in parts if qk.ndim == 2}
        if len(widths) > 1:
            raise ValueError(f"the sources give margins for different barrier counts {widths}")
        shape = h.shape + tuple(widths)
        q, dq = np.zeros(shape), np.zeros(shape)
        for sel, qk, dqk in parts:
            if widths and qk.ndim == 1:  # a scalar margin applies to every barrier
                qk, dqk = qk[:, None], dqk[:, None]
            q[sel], dq[sel] = qk, dqk
        return q, dq

    def group(self, h: np.ndarray) -> np.ndarray:
        out = np.zeros(np.shape(h), dtype=int)
        for k, src in enumerate(self.sources):
            sel = self.index == k
            if sel.any() and callable(getattr(src, "group", None)):
                out[sel] = src.group(np.asarray(h)[sel])
        return out
