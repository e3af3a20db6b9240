"""One batched run of the protocol's closed loop (a method and a seed per row) and the arrays
it records (:class:`Rollout`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from lf_bench.config import ProtocolConfig, camera_kwargs
from lf_bench.policy import nominal_controller
from lf_env.config import SafeSetConfig
from lf_env.core import World
from lf_env.model import LeaderFollowerModel
from lf_env.safe_set import barriers
from safety_filters import ConformalCBFShield
from safety_filters.conformal import MarginSource, ZeroMargin
from safety_filters.methods import METHODS as REGISTRY
from safety_filters.shield import RowMargins

__all__ = ["Rollout", "rollout"]

#: The recorded arrays with a time axis first and a row axis second, and those of one value
#: per row.
_STEP_ARRAYS = ("x_true", "x_hat", "valid", "setpoint", "regime", "margin", "risk", "fallback",
                "intervention", "alive")  # fmt: skip
_ROW_ARRAYS = ("fail_step", "violated", "infeasible")


@dataclass
class Rollout:
    """Recorded arrays of a batched run: T+1 time steps, B rows, N followers.

    Attributes:
        x_true: ``[T+1, B, N, 3]`` true relative states.
        x_hat: ``[T+1, B, N, 3]`` estimates.
        valid: ``[T+1, B, N]`` the estimate was fresh (not held).
        setpoint: ``[T+1, B, 2]``.
        regime: ``[T+1, B]`` intended regime.
        margin: ``[T+1, B, N]`` q~ applied at each step (0 without a margin; NaN unused).
        risk: ``[T+1, B, N]`` h(x_hat) seen by the filter.
        fallback: ``[T+1, B, N]`` shield fallback code (-1 where unfiltered).
        intervention: ``[T+1, B, N]`` |u - u_nom|.
        alive: ``[T+1, B]`` the row had not failed before this step.
        fail_step: ``[B]`` first failing step (T+1 if none).
        violated: ``[B]`` the failure was (or included) a true violation.
        infeasible: ``[B]`` the failure was (or included) an infeasible QP.
        dt_s: Control period.
        safe_set: The safe set the trials were judged on.
    """

    x_true: np.ndarray
    x_hat: np.ndarray
    valid: np.ndarray
    setpoint: np.ndarray
    regime: np.ndarray
    margin: np.ndarray
    risk: np.ndarray
    fallback: np.ndarray
    intervention: np.ndarray
    alive: np.ndarray
    fail_step: np.ndarray
    violated: np.ndarray
    infeasible: np.ndarray
    dt_s: float
    safe_set: SafeSetConfig

    @classmethod
    def concat(cls, parts: Sequence[Rollout]) -> Rollout:
        """The rollouts of several batches side by side (their rows in order)."""
        first = parts[0]
        if len(parts) == 1:
            return first
        fields = {}
        for name in _STEP_ARRAYS:
            fields[name] = np.concatenate([getattr(p, name) for p in parts], axis=1)
        for name in _ROW_ARRAYS:
            fields[name] = np.concatenate([getattr(p, name) for p in parts])
        return cls(**fields, dt_s=first.dt_s, safe_set=first.safe_set)

    def take(self, rows: Sequence[int]) -> Rollout:
        """The rollout of the rows ``rows`` only, in that order."""
        rows = np.asarray(rows, dtype=int)
        fields = {name: getattr(self, name)[:, rows] for name in _STEP_ARRAYS}
        fields.update({name: getattr(self, name)[rows] for name in _ROW_ARRAYS})
        return Rollout(**fields, dt_s=self.dt_s, safe_set=self.safe_set)

    def cut_pairs(self, row: int, follower: int) -> tuple[np.ndarray, np.ndarray]:
        """(x, x_hat) of one row and follower up to (excluding) its first true violation."""
        h = barriers(self.x_true[:, row, follower], self.safe_set).min(-1)
        bad = np.flatnonzero(h < 0)
        end = int(bad[0]) if bad.size else h.shape[0]
        return self.x_true[:end, row, follower], self.x_hat[:end, row, follower]


def rollout(
    config: ProtocolConfig,
    seeds: Sequence[int],
    row_methods: Sequence[str],
    margins: dict[str, list[MarginSource]] | None = None,
    progress: Callable[[int], None] | None = None,
) -> Rollout:
    """Run one batch: row b uses method ``row_methods[b]`` and seed ``seeds[b]``.

    Args:
        config: The protocol.
        seeds: ``[B]`` world seeds.
        row_methods: ``[B]`` method names (:data:`ALL_METHODS`).
        margins: Method -> one margin source per follower, for the margin methods.
        progress: Called with the number of steps done since the last call.

    The estimates come from the world's estimator, ``config.estimator``. Rows that
    are frozen and whose every follower's trajectory is already cut (h(x) < 0 once) are
    not needed: the camera estimator does not render them.

    Returns:
        The recorded arrays.
    """
    wcfg = config.world_config()
    model = LeaderFollowerModel.from_config(wcfg)
    margins = margins or {}
    kwargs = camera_kwargs(config) if config.estimator == "camera" else {}
    world = World(wcfg, len(seeds), estimator=config.estimator, estimator_kwargs=kwargs)
    try:
        return _rollout(config, wcfg, model, world, seeds, row_methods, margins, progress)
    finally:
        world.close()


def _rollout(config, wcfg, model, world, seeds, row_methods, margins, progress):
    bsz, n = len(seeds), wcfg.num_followers
    controller = nominal_controller(config.policy, wcfg)
    snap = world.reset(seeds=list(seeds))
    steps = world.horizon_steps

    # Instance i = (row, follower) flattened row-major; its margin source and input.
    row_methods = list(row_methods)
    sources: list[MarginSource] = [ZeroMargin()]
    index = np.zeros((bsz, n), dtype=int)
    for b, method in enumerate(row_methods):
        if REGISTRY[method].calibration is None:
            continue
        if method not in margins:
            raise ValueError(f"method {method!r} needs calibrations, none given")
        for i in range(n):
            src = margins[method][i]
            if src not in sources:
                sources.append(src)
            index[b, i] = sources.index(src)
    use_truth = np.array([REGISTRY[m].uses_truth for m in row_methods])
    filtered = np.array([REGISTRY[m].filter != "none" for m in row_methods])
    row_margins = RowMargins(sources, index.reshape(-1))
    shield = ConformalCBFShield(model, cbf_gain=config.cbf_gain, backend=config.qp_backend)

    shape = (steps + 1, bsz, n)
    x_true = np.empty(shape + (3,))
    x_hat = np.empty(shape + (3,))
    valid = np.empty(shape, dtype=bool)
    setpoint = np.empty((steps + 1, bsz, 2))
    regime = np.empty((steps + 1, bsz), dtype=np.int8)
    margin = np.full(shape, np.nan)
    risk = np.full(shape, np.nan)
    fallback = np.full(shape, -1, dtype=np.int8)
    intervention = np.zeros(shape)
    alive = np.ones((steps + 1, bsz), dtype=bool)
    violated = np.zeros(bsz, dtype=bool)
    infeasible = np.zeros(bsz, dtype=bool)
    fail_step = np.full(bsz, steps + 1)

    def record(t: int, s) -> None:
        x_true[t], x_hat[t], valid[t] = s.x_true, s.x_hat, s.detected
        setpoint[t], regime[t] = s.setpoint, s.regime

    record(0, snap)
    live = np.ones(bsz, dtype=bool)
    cut = model.barriers(snap.x_true).min(-1) < 0  # [B, N] trajectory already cut
    chunk = 0
    for t in range(steps):
        # A step that starts unsafe is a violation (checked on the state the filter faces).
        h_true = model.barriers(snap.x_true).min(-1)  # [B, N]
        viol_now = live & np.any(h_true < -config.safety_tol, axis=-1)
        est_x, est_valid, est_since = snap.x_hat, snap.detected, snap.steps_since_detection
        u_nom = controller(snap.obs)
        u = np.zeros_like(u_nom)  # frozen rows stand still
        infeas_now = np.zeros(bsz, dtype=bool)
        act = live & ~viol_now
        rows_f = np.flatnonzero(act & filtered)
        if rows_f.size:
            inst = (rows_f[:, None] * n + np.arange(n)[None, :]).reshape(-1)
            xin = np.where(use_truth[:, None, None], snap.x_true, est_x)
            uf, rep = shield.filter(
                xin.reshape(-1, 3)[inst],
                u_nom.reshape(-1, 2)[inst],
                snap.u_pred.reshape(-1, 2)[inst],
                estimate_valid=np.where(
                    np.repeat(use_truth[rows_f], n), True, est_valid[rows_f].reshape(-1)
                ),
                steps_since_valid=np.where(
                    np.repeat(use_truth[rows_f], n),
                    0,
                    est_since[rows_f].reshape(-1),
                ),
                margin=row_margins.subset(inst),
                broadcast_age=snap.broadcast_age_steps[rows_f].reshape(-1),
            )
            u[rows_f] = uf.reshape(-1, n, 2)
            margin[t, rows_f] = rep.margin.reshape(-1, n)
            risk[t, rows_f] = rep.risk.reshape(-1, n)
            fallback[t, rows_f] = rep.fallback.reshape(-1, n)
            intervention[t, rows_f] = rep.intervention.reshape(-1, n)
            infeas_now[rows_f] = ~np.all(rep.feasible.reshape(-1, n), axis=-1)
        rows_u = np.flatnonzero(act & ~filtered)
        u[rows_u] = u_nom[rows_u]
        failed = viol_now | infeas_now
        violated |= viol_now
        infeasible |= infeas_now & live
        fail_step = np.where(failed & live, t, fail_step)
        live = live & ~failed
        snap = world.step(u, need=live | ~np.all(cut, axis=-1))
        cut |= model.barriers(snap.x_true).min(-1) < 0
        record(t + 1, snap)
        alive[t + 1] = live
        chunk += 1
        if progress is not None and chunk == 50:
            progress(chunk)
            chunk = 0
    h_last = model.barriers(snap.x_true).min(-1)
    viol_last = live & np.any(h_last < -config.safety_tol, axis=-1)
    violated |= viol_last
    fail_step = np.where(viol_last, steps, fail_step)
    if progress is not None and chunk:
        progress(chunk)
    return Rollout(
        x_true, x_hat, valid, setpoint, regime, margin, risk, fallback, intervention, alive,
        fail_step, violated, infeasible, wcfg.dt_s, wcfg.safe_set,
    )  # fmt: skip
