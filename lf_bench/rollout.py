"""One batched run of the protocol's closed loop (a method and a seed per row) and the arrays
it records (:class:`Rollout`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lf_bench.config import ProtocolConfig, camera_kwargs
from lf_bench.policy import nominal_controller
from lf_env.config import SafeSetConfig
from lf_env.core import World
from lf_env.model import LeaderFollowerModel
from lf_env.safe_set import barriers_and_min
from lf_env.scenarios import Script
from safety_filters import ConformalCBFShield
from safety_filters.conformal import MarginSource, ZeroMargin
from safety_filters.methods import METHODS as REGISTRY
from safety_filters.shield import RowMargins

__all__ = ["Rollout", "rollout"]

#: The recorded arrays, each with a time axis first and a row axis second: name -> (dtype,
#: the value of a step and row not recorded, the shape of one entry: "n" a value per
#: follower, "n3" a state per follower, "2" a setpoint, "" one value per row).
_BLANKS = {
    "x_true": (np.float64, np.nan, "n3"),
    "x_hat": (np.float64, np.nan, "n3"),
    "valid": (np.bool_, False, "n"),
    "setpoint": (np.float64, np.nan, "2"),
    "regime": (np.int8, 0, ""),
    "margin": (np.float64, np.nan, "n"),
    "risk": (np.float64, np.nan, "n"),
    "fallback": (np.int8, -1, "n"),
    "intervention": (np.float64, 0.0, "n"),
    "alive": (np.bool_, False, ""),
}
#: What the world gives at a step (recorded as it happens), the rest being the shield's.
_WORLD_ARRAYS = ("x_true", "x_hat", "valid", "setpoint", "regime", "alive")

#: Steps of the recorded arrays filled at once before they are recorded (see _Recorder).
_BLOCK = 64


def _entry(name: str, n: int) -> tuple[int, ...]:
    return {"n3": (n, 3), "n": (n,), "2": (2,), "": ()}[_BLANKS[name][2]]


@dataclass(frozen=True)
class _Segment:
    """Steps ``start .. start + len - 1`` of some rows: ``arrays[name]`` ``[len, k, ...]``, its
    column j the rollout's row ``rows[j]``."""

    start: int
    rows: np.ndarray
    arrays: dict[str, np.ndarray]

    @property
    def stop(self) -> int:
        return self.start + self.arrays["alive"].shape[0]

    def take(self, cols: np.ndarray, rows: np.ndarray) -> _Segment:
        """The columns ``cols`` (views where they are consecutive) as rows ``rows``."""
        if cols.size and np.all(np.diff(cols) == 1):
            cols = slice(int(cols[0]), int(cols[-1]) + 1)
        return _Segment(self.start, rows, {k: a[:, cols] for k, a in self.arrays.items()})


@dataclass(frozen=True)
class _Tail:
    """Rows that left the world after step ``last``: their setpoints and regimes at the later
    steps are the script's, as the world would have given them (``step`` ``[k]`` their
    episode step at ``last``, ``speed`` ``[k]`` their leader speed factors)."""

    last: int
    rows: np.ndarray
    step: np.ndarray
    speed: np.ndarray
    script: Script

    def take(self, keep: np.ndarray, rows: np.ndarray) -> _Tail:
        return _Tail(self.last, rows, self.step[keep], self.speed[keep], self.script)


class _Recorded:
    """One recorded array of a :class:`Rollout` ``[T+1, B, ...]``, assembled from its
    segments when first read."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, roll, owner=None):
        if roll is None:
            return self
        return roll.array(self.name)


@dataclass(eq=False)
class Rollout:
    """Recorded arrays of a batched run: T+1 time steps, B rows, N followers.

    The arrays are kept as the run recorded them, a segment of rows and steps at a time (a
    row that is done is not recorded further, see :func:`rollout`); each is assembled as
    the ``[T+1, B, ...]`` array below when first read. Read big rollouts a block of rows
    at a time (:meth:`take`), which assembles only those.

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
        num_steps: T+1.
        num_followers: N.
    """

    fail_step: np.ndarray
    violated: np.ndarray
    infeasible: np.ndarray
    dt_s: float
    safe_set: SafeSetConfig
    num_steps: int
    num_followers: int
    _segments: list[_Segment] = field(repr=False)
    _tails: list[_Tail] = field(default_factory=list, repr=False)
    #: The rollout this one was taken from and its rows there (:meth:`take`).
    _source: tuple[Rollout, slice | np.ndarray] | None = field(default=None, repr=False)
    _arrays: dict[str, np.ndarray] = field(default_factory=dict, init=False, repr=False)

    x_true = _Recorded()
    x_hat = _Recorded()
    valid = _Recorded()
    setpoint = _Recorded()
    regime = _Recorded()
    margin = _Recorded()
    risk = _Recorded()
    fallback = _Recorded()
    intervention = _Recorded()
    alive = _Recorded()

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], fail_step, violated, infeasible, dt_s, safe_set
    ) -> Rollout:
        """A rollout of whole ``[T+1, B, ...]`` arrays (every name of :data:`_BLANKS`)."""
        steps, bsz, n = arrays["x_true"].shape[:3]
        segment = _Segment(0, np.arange(bsz), {k: arrays[k] for k in _BLANKS})
        return cls(fail_step, violated, infeasible, dt_s, safe_set, steps, n, [segment])

    @property
    def num_rows(self) -> int:
        """B."""
        return self.fail_step.shape[0]

    def array(self, name: str) -> np.ndarray:
        """The recorded array ``name`` ``[T+1, B, ...]`` (assembled once, then kept; taken
        from the rollout this one was taken from when that one has it)."""
        if name not in self._arrays:
            kept = self._kept(name)
            self._arrays[name] = self._assemble(name) if kept is None else kept
        return self._arrays[name]

    def _kept(self, name: str) -> np.ndarray | None:
        """The array ``name`` from the rollouts this one was taken from, if one of them has
        it already (a view where the rows are consecutive), else None."""
        if self._source is None:
            return None
        source, rows = self._source
        whole = source._arrays.get(name)
        if whole is None:
            whole = source._kept(name)
        return None if whole is None else whole[: self.num_steps, rows]

    def _assemble(self, name: str) -> np.ndarray:
        steps, bsz = self.num_steps, self.num_rows
        if len(self._segments) == 1 and not self._tails:
            (seg,) = self._segments
            whole = seg.start == 0 and seg.stop >= steps and seg.rows.size == bsz
            if whole and np.array_equal(seg.rows, np.arange(bsz)):
                return seg.arrays[name][:steps]
        dtype, blank, _ = _BLANKS[name]
        out = np.full((steps, bsz) + _entry(name, self.num_followers), blank, dtype)
        for seg in self._segments:  # in order: a later segment's steps are newer
            stop = min(seg.stop, steps)
            if stop > seg.start:
                out[seg.start : stop, seg.rows] = seg.arrays[name][: stop - seg.start]
        if name in ("setpoint", "regime"):
            for tail in self._tails:
                if tail.last + 1 < steps:
                    k = steps - tail.last - 1
                    step = tail.step[None, :] + np.arange(1, k + 1)[:, None]  # [k, rows]
                    _, sp, regime = tail.script.lookup(step * self.dt_s, tail.speed[None, :])
                    out[tail.last + 1 :, tail.rows] = sp if name == "setpoint" else regime
        return out

    @classmethod
    def concat(cls, parts: Sequence[Rollout]) -> Rollout:
        """The rollouts of several batches side by side (their rows in order; the same
        number of steps)."""
        first = parts[0]
        if len(parts) == 1:
            return first
        if len({p.num_steps for p in parts}) != 1:
            raise ValueError(f"the rollouts have {[p.num_steps for p in parts]} steps")
        segments, tails, offset = [], [], 0
        for p in parts:
            segments += [_Segment(s.start, s.rows + offset, s.arrays) for s in p._segments]
            tails += [replace(t, rows=t.rows + offset) for t in p._tails]
            offset += p.num_rows
        rows = {k: np.concatenate([getattr(p, k) for p in parts])
                for k in ("fail_step", "violated", "infeasible")}  # fmt: skip
        return cls(**rows, dt_s=first.dt_s, safe_set=first.safe_set, num_steps=first.num_steps,
                   num_followers=first.num_followers, _segments=segments, _tails=tails)  # fmt: skip

    def take(self, rows: Sequence[int], stop: int | None = None) -> Rollout:
        """The rollout of the rows ``rows`` only (distinct), in that order, and of its steps
        before ``stop`` (default all). Nothing is assembled: it shares these arrays (views
        where it can; the arrays this one has assembled already, too), so treat both as
        read-only."""
        rows = np.asarray(rows, dtype=int).reshape(-1)
        where = np.full(self.num_rows, -1)
        where[rows] = np.arange(rows.size)
        if np.unique(rows).size != rows.size:
            raise ValueError(f"take needs distinct rows, got {rows.tolist()}")
        segments, tails = [], []
        for seg in self._segments:
            pos = where[seg.rows]
            cols = np.flatnonzero(pos >= 0)
            if cols.size:
                segments.append(seg.take(cols, pos[cols]))
        for tail in self._tails:
            pos = where[tail.rows]
            keep = np.flatnonzero(pos >= 0)
            if keep.size:
                tails.append(tail.take(keep, pos[keep]))
        steps = self.num_steps if stop is None else min(int(stop), self.num_steps)
        consecutive = rows.size and np.all(np.diff(rows) == 1)
        at = slice(int(rows[0]), int(rows[-1]) + 1) if consecutive else rows
        return Rollout(
            self.fail_step[rows], self.violated[rows], self.infeasible[rows], self.dt_s,
            self.safe_set, steps, self.num_followers, segments, tails, (self, at),
        )  # fmt: skip

    def to_files(self, folder: Path) -> Rollout:
        """This rollout with its recorded arrays written to ``.npy`` files in ``folder`` and
        replaced by their paths: a small object to send to another process, which reads
        it back with :meth:`mapped`."""
        segments = []
        for i, seg in enumerate(self._segments):
            paths = {name: str(Path(folder) / f"{i}-{name}.npy") for name in seg.arrays}
            for name, arr in seg.arrays.items():
                np.save(paths[name], arr)
            segments.append(_Segment(seg.start, seg.rows, paths))
        return self._with(segments)

    def mapped(self) -> Rollout:
        """The rollout of :meth:`to_files`, its arrays memory-mapped from their files
        (read-only; the files may be deleted once this returns)."""
        return self._with([
            _Segment(s.start, s.rows, {k: _mapped(p) for k, p in s.arrays.items()})
            for s in self._segments
        ])  # fmt: skip

    def _with(self, segments: list[_Segment]) -> Rollout:
        return Rollout(
            self.fail_step, self.violated, self.infeasible, self.dt_s, self.safe_set,
            self.num_steps, self.num_followers, segments, self._tails,
        )  # fmt: skip

    def cut_ends(self, rows: Sequence[int], follower: int) -> np.ndarray:
        """``[k]`` the length of each row's trajectory of one follower up to (excluding) its
        first true violation (h(x) < 0)."""
        x = self.take(rows).x_true[:, :, follower]
        _, h = barriers_and_min(x, self.safe_set, check_values=False)
        bad = h < 0  # [T+1, k]
        return np.where(bad.any(axis=0), bad.argmax(axis=0), h.shape[0])

    def cut_pairs(self, rows: Sequence[int], follower: int) -> tuple[list, list]:
        """Per row, one follower's (x ``[T_j, 3]``, x_hat ``[T_j, 3]``) up to (excluding) its
        first true violation (:meth:`cut_ends`); two lists in the order of ``rows``."""
        part = self.take(rows)
        if not part.num_rows:
            return [], []
        ends = part.cut_ends(range(part.num_rows), follower)
        # Each row's steps gathered into one block, a row after another: every trajectory
        # is a contiguous view of it (a fit reads them all).
        kept = np.arange(part.num_steps)[None, :] < ends[:, None]  # [k, T+1]
        split = np.cumsum(ends)[:-1]
        trues, ests = (
            np.split(np.moveaxis(a[:, :, follower], 0, 1)[kept], split)
            for a in (part.x_true, part.x_hat)
        )
        return trues, ests


def _mapped(path: str) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r")
    except ValueError:  # an empty array cannot be mapped
        return np.load(path)


class _Recorder:
    """The recording of a rollout's arrays: its segments so far and the current one (the
    world's rows, from step ``start`` on), whose steps are filled with their blanks a block
    at a time just before they are recorded: one sequential write (where the rows' scattered
    writes would fault the fresh pages in one by one), and only the blocks a run reaches."""

    def __init__(self, start: int, rows: np.ndarray, steps: int, n: int) -> None:
        self.done: list[_Segment] = []
        self._open(start, rows, steps, n)

    def _open(self, start: int, rows: np.ndarray, steps: int, n: int) -> None:
        self.start, self.rows, self.filled, self.last = start, rows, start, start - 1
        size = (steps + 1 - start, rows.size)
        self.arrays = {k: np.empty(size + _entry(k, n), dtype)
                       for k, (dtype, *_) in _BLANKS.items()}  # fmt: skip

    def at(self, t: int, *names: str) -> list[np.ndarray]:
        """The current segment's arrays ``names`` at step ``t`` (``[k, ...]`` views to write
        into), the step's blanks filled first."""
        if t >= self.filled:
            block = slice(t - self.start, t - self.start + _BLOCK)
            for name, (_, blank, _) in _BLANKS.items():
                self.arrays[name][block] = blank
            self.filled = t + _BLOCK
        self.last = max(self.last, t)
        return [self.arrays[k][t - self.start] for k in names]

    def close(self) -> None:
        """End the current segment at the last step recorded."""
        arrays = {k: a[: self.last + 1 - self.start] for k, a in self.arrays.items()}
        self.done.append(_Segment(self.start, self.rows, arrays))

    def keep(self, stay: np.ndarray, t: int, steps: int, n: int) -> None:
        """Go on from step ``t`` (recorded for every current row) with the current rows
        ``stay`` only: a new segment that starts with their step ``t`` as the world recorded
        it."""
        before = [self.arrays[k][t - self.start][stay] for k in _WORLD_ARRAYS]
        self.close()
        self._open(t, self.rows[stay], steps, n)
        for view, value in zip(self.at(t, *_WORLD_ARRAYS), before, strict=True):
            view[...] = value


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

    # The recorded arrays: a segment of the world's rows from the step they were kept on.
    recorder = _Recorder(0, np.arange(bsz), steps, n)

    violated = np.zeros(bsz, dtype=bool)
    infeasible = np.zeros(bsz, dtype=bool)
    fail_step = np.full(bsz, steps + 1)

    # The world's rows are the batch's rows ``kept`` (all of them until rows are dropped);
    # the loop's state is the world's, the recorded arrays are the batch's.
    kept: np.ndarray | None = None

    def record(t: int, s) -> None:
        values = (s.x_true, s.x_hat, s.detected, s.setpoint, s.regime)
        for view, value in zip(recorder.at(t, *_WORLD_ARRAYS[:5]), values, strict=True):
            view[...] = value

    # Rows dropped from the world, whose later setpoints and regimes are the script's.
    tails: list[_Tail] = []

    # The margins of the filtered rows, found again only when those rows change.
    margins_of: list = [None, None]

    def subset_margins(rows_f: np.ndarray, inst: np.ndarray) -> RowMargins:
        if margins_of[0] is None or not np.array_equal(margins_of[0], rows_f):
            margins_of[:] = rows_f, row_margins.subset(inst)
        return margins_of[1]

    record(0, snap)
    recorder.at(0, "alive")[0][...] = True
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
            names = ("margin", "risk", "fallback", "intervention")
            for view, name in zip(recorder.at(t, *names), names, strict=True):
                view[sel] = getattr(rep, name).reshape(-1, n)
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
        recorder.at(t + 1, "alive")[0][...] = live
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
                tails.append(_Tail(t + 1, rows[done], snap.step[done], speed, world.script))
                if done.all():  # nothing left to step
                    chunk += steps - (t + 1)
                    break
                stay = np.flatnonzero(~done)
                recorder.keep(stay, t + 1, steps, n)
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
    recorder.close()
    return Rollout(
        fail_step, violated, infeasible, wcfg.dt_s, wcfg.safe_set, steps + 1, n,
        recorder.done, tails,
    )  # fmt: skip


def _rows_of(kept: np.ndarray | None, mask: np.ndarray) -> np.ndarray:
    """The batch's rows of the world's rows ``mask`` ``[k]``."""
    at = np.flatnonzero(mask)
    return at if kept is None else kept[at]
