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
from lf_env.safe_set import barriers_and_min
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

#: Steps of the recorded arrays filled at once before they are recorded (see _rollout).
_BLOCK = 64


@dataclass
class Rollout:
    """Recorded arrays of a batched run: T+1 time steps, B rows, N followers.

    Attributes:
        x_true: ``[T+1, B, N, 3]`` true relative states (NaN after a done row was dropped
            from the world, see :func:`rollout`).
        x_hat: ``[T+1, B, N, 3]`` estimates (NaN there too).
        valid: ``[T+1, B, N]`` the estimate was fresh (not held; False there).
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
        """The rollout of the rows ``rows`` only, in that order (views of these arrays when
        the rows are consecutive: treat the result as read-only)."""
        rows = np.asarray(rows, dtype=int)
        inside = rows.size and 0 <= rows[0] and rows[-1] < self.fail_step.shape[0]
        if inside and np.all(np.diff(rows) == 1):
            rows = slice(int(rows[0]), int(rows[-1]) + 1)
        fields = {name: getattr(self, name)[:, rows] for name in _STEP_ARRAYS}
        fields.update({name: getattr(self, name)[rows] for name in _ROW_ARRAYS})
        return Rollout(**fields, dt_s=self.dt_s, safe_set=self.safe_set)

    def cut_ends(self, rows: Sequence[int], follower: int) -> np.ndarray:
        """``[k]`` the length of each row's trajectory of one follower up to (excluding) its
        first true violation (h(x) < 0)."""
        rows = np.asarray(rows, dtype=int)
        _, h = barriers_and_min(self.x_true[:, rows, follower], self.safe_set, check_values=False)
        bad = h < 0  # [T+1, k]
        return np.where(bad.any(axis=0), bad.argmax(axis=0), h.shape[0])

    def cut_pairs(self, rows: Sequence[int], follower: int) -> tuple[list, list]:
        """Per row, one follower's (x ``[T_j, 3]``, x_hat ``[T_j, 3]``) up to (excluding) its
        first true violation (:meth:`cut_ends`); two lists in the order of ``rows``."""
        rows = np.asarray(rows, dtype=int)
        ends = self.cut_ends(rows, follower)
        trues = [self.x_true[:end, b, follower] for b, end in zip(rows, ends.tolist(), strict=True)]
        ests = [self.x_hat[:end, b, follower] for b, end in zip(rows, ends.tolist(), strict=True)]
        return trues, ests


def rollout(
    config: ProtocolConfig,
    seeds: Sequence[int],
    row_methods: Sequence[str],
    margins: dict[str, list[MarginSource]] | None = None,
    progress: Callable[[int], None] | None = None,
    *,
    until_cut: bool = False,
    compact: bool = True,
) -> Rollout:
    """Run one batch: row b uses method ``row_methods[b]`` and seed ``seeds[b]``.

    Args:
        config: The protocol.
        seeds: ``[B]`` world seeds.
        row_methods: ``[B]`` method names (:data:`ALL_METHODS`).
        margins: Method -> one margin source per follower, for the margin methods.
        progress: Called with the number of steps done since the last call.
        until_cut: Stop at the first step at which every row is frozen and every
            follower's trajectory cut: the arrays end there (a shorter time axis), and
            hold everything that cut pairs (:meth:`Rollout.cut_pairs`) and the shield's
            runs (:func:`lf_bench.certification.trajectories`) read. False: the whole
            horizon.
        compact: Drop the rows that are done from the world once they are a quarter of
            its batch (:meth:`lf_env.core.World.keep`), so that they cost no more world
            steps. False: every row is stepped to the end. Everything read from the
            arrays is the same either way (tests/test_compaction.py).

    The estimates come from the world's estimator, ``config.estimator``. A row is done
    once it is frozen and every follower's trajectory is cut (h(x) < 0 once): nothing
    later of it is read. The camera estimator does not render a done row; a dropped one
    (``compact``) is not stepped at all: after the step it is dropped at, its ``x_true``
    and ``x_hat`` are NaN and ``valid`` is False (its setpoint and regime follow the
    script). Every other recorded value is that of the rollout without compaction.

    Returns:
        The recorded arrays.
    """
    wcfg = config.world_config()
    model = LeaderFollowerModel.from_config(wcfg)
    margins = margins or {}
    kwargs = camera_kwargs(config) if config.estimator == "camera" else {}
    world = World(wcfg, len(seeds), estimator=config.estimator, estimator_kwargs=kwargs)
    try:
        return _rollout(
            config, wcfg, model, world, seeds, row_methods, margins, progress, until_cut,
            compact,
        )  # fmt: skip
    finally:
        world.close()


def _rollout(config, wcfg, model, world, seeds, row_methods, margins, progress, until_cut,
             compact):  # fmt: skip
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

    # The step arrays [steps + 1, B, ...] and the value of a step and row not recorded. A
    # block of steps is filled with it just before it is recorded: one sequential write
    # (where the rows' scattered writes would fault the fresh pages in one by one), and
    # only the blocks a run until cut reaches.
    shape = (steps + 1, bsz, n)
    blank = {
        "x_true": (shape + (3,), np.float64, np.nan),
        "x_hat": (shape + (3,), np.float64, np.nan),
        "valid": (shape, bool, False),
        "setpoint": ((steps + 1, bsz, 2), np.float64, np.nan),
        "regime": ((steps + 1, bsz), np.int8, 0),
        "margin": (shape, np.float64, np.nan),
        "risk": (shape, np.float64, np.nan),
        "fallback": (shape, np.int8, -1),
        "intervention": (shape, np.float64, 0.0),
        "alive": ((steps + 1, bsz), bool, False),
    }
    arrays = {name: np.empty(size, dtype) for name, (size, dtype, _) in blank.items()}
    x_true, x_hat, valid, setpoint, regime = (arrays[k] for k in _STEP_ARRAYS[:5])
    margin, risk, fallback, intervention, alive = (arrays[k] for k in _STEP_ARRAYS[5:])

    filled = [0]  # the steps filled so far

    def prefill(t: int, block: int = _BLOCK) -> None:
        """Fill the steps from t on (a block of them, at least) unless they are filled."""
        if t >= filled[0]:
            for name, (_, _, value) in blank.items():
                arrays[name][t : t + block] = value
            filled[0] = t + block

    violated = np.zeros(bsz, dtype=bool)
    infeasible = np.zeros(bsz, dtype=bool)
    fail_step = np.full(bsz, steps + 1)

    # The world's rows are the batch's rows ``kept`` (all of them until rows are dropped);
    # the loop's state is the world's, the recorded arrays are the batch's.
    kept: np.ndarray | None = None

    def record(t: int, s) -> None:
        prefill(t)
        for arr, value in ((x_true, s.x_true), (x_hat, s.x_hat), (valid, s.detected),
                           (setpoint, s.setpoint), (regime, s.regime)):  # fmt: skip
            _put(arr, t, kept, value)

    # Rows dropped from the world: (rows, their last recorded step, its episode step, their
    # leader speeds); their later steps are filled once the arrays' length is known.
    dropped: list[tuple[np.ndarray, int, np.ndarray, np.ndarray]] = []

    # The margins of the filtered rows, found again only when those rows change.
    margins_of: list = [None, None]

    def subset_margins(rows_f: np.ndarray, inst: np.ndarray) -> RowMargins:
        if margins_of[0] is None or not np.array_equal(margins_of[0], rows_f):
            margins_of[:] = rows_f, row_margins.subset(inst)
        return margins_of[1]

    record(0, snap)
    alive[0] = True
    live = np.ones(bsz, dtype=bool)
    cut = snap.h < 0  # [B, N] trajectory already cut
    truth_rows = np.flatnonzero(use_truth)
    follower = np.arange(n)
    chunk = 0
    for t in range(steps):
        k = world.num_worlds
        # A step that starts unsafe is a violation (checked on the state the filter faces).
        viol_now = live & np.any(snap.h < -config.safety_tol, axis=-1)  # [k]
        act = live & ~viol_now
        rows_a = np.flatnonzero(act)
        u_nom = np.zeros((k, n, 2))
        if rows_a.size == k:
            u_nom[:] = controller(snap.obs)
        elif rows_a.size:  # the controller acts for the rows that move
            u_nom[rows_a] = controller(snap.obs[rows_a])
        u = np.zeros_like(u_nom)  # frozen rows stand still
        infeas_now = np.zeros(k, dtype=bool)
        rows_f = np.flatnonzero(act & filtered)
        if rows_f.size:
            every = rows_f.size == k  # the common case: views of the snapshot, no gathers
            sel = slice(None) if every else rows_f
            inst = slice(None) if every else (rows_f[:, None] * n + follower).reshape(-1)
            xin = snap.x_hat.reshape(-1, 3)[inst]
            valid_in = snap.detected.reshape(-1)[inst]
            since_in = snap.steps_since_detection.reshape(-1)[inst]
            if truth_rows.size:  # the oracle filters the true state, always fresh
                if every:
                    xin, valid_in, since_in = xin.copy(), valid_in.copy(), since_in.copy()
                truth = np.repeat(use_truth[sel], n)
                xin[truth] = snap.x_true.reshape(-1, 3)[inst][truth]
                valid_in[truth], since_in[truth] = True, 0
            uf, rep = shield.filter(
                xin,
                u_nom.reshape(-1, 2)[inst],
                snap.u_pred.reshape(-1, 2)[inst],
                estimate_valid=valid_in,
                steps_since_valid=since_in,
                margin=row_margins if every else subset_margins(rows_f, inst),
                broadcast_age=snap.broadcast_age_steps.reshape(-1)[inst],
            )
            u[sel] = uf.reshape(-1, n, 2)
            out = kept if every else (rows_f if kept is None else kept[rows_f])
            _put(margin, t, out, rep.margin.reshape(-1, n))
            _put(risk, t, out, rep.risk.reshape(-1, n))
            _put(fallback, t, out, rep.fallback.reshape(-1, n))
            _put(intervention, t, out, rep.intervention.reshape(-1, n))
            infeas_now[sel] = ~np.all(rep.feasible.reshape(-1, n), axis=-1)
        rows_u = np.flatnonzero(act & ~filtered)
        u[rows_u] = u_nom[rows_u]
        failed = viol_now | infeas_now  # [k], of live rows only
        if failed.any():
            violated[_rows_of(kept, viol_now)] = True
            infeasible[_rows_of(kept, infeas_now & live)] = True
            fail_step[_rows_of(kept, failed)] = t
            live = live & ~failed
        snap = world.step(u, need=live | ~np.all(cut, axis=-1))
        cut |= snap.h < 0
        record(t + 1, snap)
        _put(alive, t + 1, kept, live)
        chunk += 1
        done = ~live & cut.all(axis=-1)  # [k] nothing later of these rows is read
        if until_cut and done.all():
            chunk += steps - (t + 1)  # the steps left are done: nothing in them is read
            steps = t + 1
            break
        if compact and 4 * int(done.sum()) >= k:  # a quarter of the world's rows (or all)
            speed = world.speed_scale[done]
            if not done.all() and not world.keep(np.flatnonzero(~done)):
                compact = False  # the estimator cannot drop rows: every row steps
            else:
                rows = np.arange(k) if kept is None else kept
                dropped.append((rows[done], t + 1, snap.step[done], speed))
                if done.all():  # nothing left to step
                    chunk += steps - (t + 1)
                    break
                stay = np.flatnonzero(~done)
                snap, kept = snap.take(stay), rows[stay]
                live, cut = live[stay], cut[stay]
                use_truth, filtered = use_truth[stay], filtered[stay]
                truth_rows = np.flatnonzero(use_truth)
                row_margins = row_margins.subset((stay[:, None] * n + follower).reshape(-1))
                margins_of[:] = None, None
        if progress is not None and chunk == 50:
            progress(chunk)
            chunk = 0
    if live.any():
        viol_last = live & np.any(snap.h < -config.safety_tol, axis=-1)
        violated[_rows_of(kept, viol_last)] = True
        fail_step[_rows_of(kept, viol_last)] = steps
    if progress is not None and chunk:
        progress(chunk)
    if filled[0] <= steps:  # the steps after every row was done
        prefill(filled[0], steps + 1 - filled[0])
    for rows, t, step_t, speed in dropped:  # their states stay NaN, valid False
        _fill_script(setpoint, regime, rows, t, steps, step_t, speed, world.script, wcfg.dt_s)
    end = steps + 1
    return Rollout(
        x_true[:end], x_hat[:end], valid[:end], setpoint[:end], regime[:end], margin[:end],
        risk[:end], fallback[:end], intervention[:end], alive[:end], fail_step, violated,
        infeasible, wcfg.dt_s, wcfg.safe_set,
    )  # fmt: skip


def _put(arr: np.ndarray, t: int, rows: np.ndarray | None, value: np.ndarray) -> None:
    """``arr[t, rows] = value`` (``rows`` None: every row), through the view ``arr[t]``
    (numpy's indexing of one axis by an array is several times faster than of two by an int
    and an array)."""
    if rows is None:
        arr[t] = value
    else:
        arr[t][rows] = value


def _rows_of(kept: np.ndarray | None, mask: np.ndarray) -> np.ndarray:
    """The batch's rows of the world's rows ``mask`` ``[k]``."""
    at = np.flatnonzero(mask)
    return at if kept is None else kept[at]


def _fill_script(setpoint, regime, rows, t, steps, step_t, speed, script, dt_s) -> None:
    """The setpoint and regime of the recorded steps after ``t`` of rows ``rows`` that left
    the world after step t: the script's, as the world would have given them (at
    ``step * dt_s`` for the row's leader speed ``speed``).

    Args:
        setpoint: ``[T+1, B, 2]`` the recorded setpoints.
        regime: ``[T+1, B]`` the recorded regimes.
        rows: ``[k]`` the rows' indices in them.
        t: The last recorded step of the rows.
        steps: The last step of the arrays.
        step_t: ``[k]`` the rows' episode step at t (:attr:`Snapshot.step`).
        speed: ``[k]`` their leader speed factors (:attr:`lf_env.core.World.speed_scale`).
        script: The world's script.
        dt_s: Control period.
    """
    if t >= steps:
        return
    later = slice(t + 1, steps + 1)
    step = step_t[None, :] + np.arange(1, steps - t + 1)[:, None]  # [steps - t, k]
    _, setpoint[later, rows], regime[later, rows] = script.lookup(step * dt_s, speed[None, :])
