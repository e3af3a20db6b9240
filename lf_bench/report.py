"""Run the protocol end to end and write its outputs atomically."""

from __future__ import annotations

import csv
import functools
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lf_bench.certification import row_certificates
from lf_bench.config import ProtocolConfig
from lf_bench.metrics import (
    TrialTable,
    coverage_test,
    group_labels,
    guarantee_line,
    summarise,
    trial_table,
    validity_mark,
    validity_verdict,
)
from lf_bench.outputs import publish
from lf_bench.protocol import Calibrations, collect, fit_calibrations, in_loop_methods
from lf_bench.rollout import Rollout, rollout
from lf_env import paper
from lf_env.config import SafeSetConfig
from safety_filters import Certificate, GlobalCP
from safety_filters.methods import METHODS as REGISTRY

__all__ = [
    "Run",
    "batch_rows",
    "calibration_json",
    "format_table",
    "run_reproduction",
    "write_outputs",
]

FORMAT_VERSION = 1


@dataclass
class Run:
    """A finished reproduction run.

    Attributes:
        config: The protocol.
        calibrations: Every margin method's calibrations.
        trials: The test trials' rollout (without the certification rows).
        row_methods, seeds: Its rows' methods and world seeds.
        table: The per-trial metrics.
        summary: The per-method summary (``summary.json``'s ``methods``).
        certificates: Calibrated method -> its certificate per follower (each calibration
            carries its own).
        timings_s: Wall time of the stages.
    """

    config: ProtocolConfig
    calibrations: Calibrations
    trials: Rollout
    row_methods: list[str]
    seeds: list[int]
    table: TrialTable
    summary: dict
    certificates: dict[str, list[Certificate]] = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)

    @property
    def safe_set(self) -> SafeSetConfig:
        return self.trials.safe_set


def run_reproduction(
    config: ProtocolConfig,
    progress: bool = True,
    step_callback: Callable[[int], None] | None = None,
    jobs: int = 1,
) -> Run:
    """Calibrate, test every method on the same fresh seeds and certify every calibrated one
    on its own fresh runs (in the batch of the trials), compute the metrics.

    Args:
        config: The protocol.
        progress: Show a tqdm progress bar (on stderr) over all simulated steps.
        step_callback: Also called with the number of steps simulated since the last call.
        jobs: Processes. With 2 or more, the trials (and certification runs) of the methods
            whose calibrations are final after the offline fits run in a second process
            while this one makes the in-loop calibrations, then their certificates there
            while this one computes the trials' metrics and makes the certificates that
            process has not reached (:class:`_TrialsAside`; not with torch loaded, e.g.
            under a policy or the camera estimator). The numbers are the same either way:
            the rows are independent.
    """
    from tqdm.auto import tqdm

    bar = tqdm(total=protocol_steps(config), desc="lf-bench", unit="step", disable=not progress,
               leave=False)  # fmt: skip

    def update(n: int) -> None:
        bar.update(n)
        if step_callback is not None:
            step_callback(n)

    aside: list[_TrialsAside] = []

    def offline_done(by_method: dict) -> None:
        early = [m for m in config.methods if m not in in_loop_methods(config)]
        if jobs > 1 and early and _can_fork(config):
            aside.append(_TrialsAside(config, by_method, early, update))

    try:
        t0 = time.perf_counter()
        bar.set_postfix_str(f"calibration: {config.calibration_runs} runs")
        cal = fit_calibrations(config, collect(config, update), update, offline_done)
        t1 = time.perf_counter()
        bar.set_postfix_str(
            f"test: {len(config.methods)} methods x {config.trials} trials"
            + (f" + {config.certify_runs} certification runs" if config.certify_runs else "")
        )
        certified_aside: list = []
        if aside:  # the methods calibrated offline are running beside
            rest = [m for m in config.methods if m not in aside[0].methods]
            own = [run_trials(config, cal, rest, progress=update)] if rest else []
            parts, groups = [aside[0].result(), *own], [aside[0].methods] + ([rest] if rest else [])
            certified_aside = [aside[0].certificates]
        else:
            parts, groups = [run_trials(config, cal, config.methods, update)], [config.methods]
        t2 = time.perf_counter()
        return _assemble(config, cal, parts, groups, certified_aside, {
            "calibration": t1 - t0, "trials": t2 - t1})  # fmt: skip
    finally:
        for worker in aside:
            worker.close()
        bar.close()


def _can_fork(config: ProtocolConfig) -> bool:
    """A forked process can run this protocol's trials: POSIX, no torch in this process (its
    thread pools do not survive a fork), the surrogate estimator."""
    import sys

    return os.name == "posix" and "torch" not in sys.modules and config.estimator != "camera"


class _TrialsAside:
    """The trials of ``methods`` (:func:`run_trials`) in a forked process, started at once,
    then their certificates there, one method after another (the longest runs first,
    :func:`_certification_order`), while this process computes the trials' metrics:
    :meth:`result` waits for the rollout, :meth:`certificates` takes the certificates made
    there and makes the others here (the shortest first), so neither process waits for
    the other. Its progress reaches ``update`` as it goes (a thread of this process reads
    it), its warnings are re-emitted here."""

    def __init__(self, config, margins: dict, methods: list[str], update) -> None:
        import multiprocessing as mp
        import threading

        ctx = mp.get_context("fork")
        self.methods = methods
        receive, send = ctx.Pipe(duplex=False)
        cal = Calibrations({m: margins[m] for m in methods if m in margins}, None, [])
        # The rollout comes back as files in memory (tmpfs), mapped here: no copies.
        shm = Path("/dev/shm")
        self._folder = Path(tempfile.mkdtemp(prefix="lf-bench-", dir=shm if shm.is_dir() else None))
        args = (send, config, cal, methods, self._folder)
        self._proc = ctx.Process(target=_trials_aside, args=args)
        self._proc.daemon = True
        self._proc.start()
        send.close()
        # What came ("rollout", "error", the certificates by method) and whether the
        # process is over; the reader notifies each change.
        self._got: dict = {"certificates": {}, "over": False}
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, args=(receive, update), daemon=True)
        self._reader.start()

    def _read(self, receive, update) -> None:
        try:
            while True:
                kind, value = receive.recv()
                if kind == "steps":
                    update(value)
                    continue
                with self._changed:
                    if kind == "certificate":
                        self._got["certificates"][value[0]] = value[1:]
                    else:
                        self._got[kind] = value
                    self._changed.notify_all()
                if kind in ("certified", "error"):
                    return
        except EOFError:
            with self._changed:
                self._got["error"] = RuntimeError("the trials' process died (out of memory?)")
        finally:
            with self._changed:
                self._got["over"] = True
                self._changed.notify_all()
            receive.close()

    def result(self) -> Rollout:
        """The trials' rollout (re-raises the process's error)."""
        with self._changed:
            self._changed.wait_for(lambda: "rollout" in self._got or self._got["over"])
            if "rollout" not in self._got:
                raise self._got["error"]
            roll, mapped, caught = self._got.pop("rollout")
        _rewarn(caught)
        if mapped:
            roll = roll.mapped()
        shutil.rmtree(self._folder, ignore_errors=True)  # the mappings stay
        return roll

    def certificates(self, order: list[str], here) -> dict[str, list[Certificate]]:
        """The certificates of the methods, in the process's ``order``: those it has made,
        the others made here with ``here(method)``, from the last one on (re-raises the
        process's error)."""
        out = {}
        for m in reversed(order):
            with self._changed:
                if "error" in self._got:
                    raise self._got["error"]
                got = self._got["certificates"].pop(m, None)
            if got is None:
                out[m] = here(m)
            else:
                out[m], caught = got
                _rewarn(caught)
        return {m: out[m] for m in order}

    def close(self) -> None:
        """Stop the process if it still runs (its work done here, an error or Ctrl-C)."""
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=5)
        shutil.rmtree(self._folder, ignore_errors=True)


def _rewarn(caught: list) -> None:
    """Re-emit warnings another process caught (message, category)."""
    import warnings

    for message, category in caught:
        warnings.warn(message, category, stacklevel=3)


def _trials_aside(send, config, cal, methods, folder: Path) -> None:
    """The process of :class:`_TrialsAside`: Ctrl-C is the parent's to handle."""
    import pickle
    import signal
    import warnings

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            roll = run_trials(config, cal, methods, progress=lambda n: send.send(("steps", n)))
        try:
            sent, mapped = roll.to_files(folder), True
        except OSError:  # a full or missing tmpfs (a container's 64 MB /dev/shm): the pipe
            shutil.rmtree(folder, ignore_errors=True)
            sent, mapped = roll, False
        send.send(("rollout", (sent, mapped, [(str(w.message), w.category) for w in caught])))
        row_methods, _, is_trial = batch_rows(config, methods)
        for m in _certification_order(cal, roll, row_methods, is_trial, methods):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                certs = _row_certificates(config, cal, roll, row_methods, is_trial, m)
            send.send(("certificate", (m, certs, [(str(w.message), w.category) for w in caught])))
        send.send(("certified", None))
    except BaseException as exc:  # noqa: BLE001 - the parent re-raises it
        try:
            pickle.dumps(exc)
        except Exception:  # noqa: BLE001 - an exception that cannot travel: its text
            exc = RuntimeError(f"{type(exc).__name__}: {exc}")
        send.send(("error", exc))
    finally:
        send.close()


def protocol_steps(config: ProtocolConfig) -> int:
    """Batched steps a protocol simulates at most (for progress bars): the collector's runs,
    the in-loop batches (the closed-loop refinements and the certified methods' find
    iterations and inflation steps run together, batch k holding step k of each:
    :func:`lf_bench.protocol.run_together`), the trials with the certification runs."""
    from lf_bench.methods import CERTIFIED, CLOSED_LOOP
    from lf_env.core import horizon_steps
    from safety_filters.in_loop import DEFAULT_INFLATIONS

    rounds = config.calibration_iterations or int(any(m in CLOSED_LOOP for m in config.methods))
    certified = any(m in CERTIFIED for m in config.methods)
    per_certified = config.certified_find_iterations + len(DEFAULT_INFLATIONS) if certified else 0
    return (2 + max(rounds, per_certified)) * horizon_steps(config.world_config())


def calibrate(config: ProtocolConfig, progress: Callable[[int], None] | None = None):
    """The calibration runs under the collector and every margin method's calibration."""
    return fit_calibrations(config, collect(config, progress=progress), progress=progress)


def batch_rows(config: ProtocolConfig, methods) -> tuple[list[str], list[int], np.ndarray]:
    """The rows of the batch of ``methods``' trials: every method's trials (in order), then
    the certification runs of every method that is calibrated and not a certified method
    (whose certificate is its own), when ``config.certify_runs`` > 0. The trials come first
    so that they are one block of the batch (:meth:`~lf_bench.rollout.Rollout.take` of them
    is a view).

    Returns:
        ``(row_methods [B], seeds [B], is_trial [B] bool)``.
    """
    trials, cert = config.trial_seeds(), config.certification_seeds()
    blocks = [(m, trials, True) for m in methods]
    blocks += [(m, cert, False) for m in methods if _certified_in_batch(m)]
    row_methods: list[str] = []
    seeds: list[int] = []
    kinds: list[bool] = []
    for m, block, is_trial in blocks:
        row_methods += [m] * len(block)
        seeds += block
        kinds += [is_trial] * len(block)
    return row_methods, seeds, np.array(kinds, dtype=bool)


def _certified_in_batch(method: str) -> bool:
    spec = REGISTRY[method]
    return spec.calibration is not None and not spec.certified


def run_trials(
    config: ProtocolConfig,
    cal: Calibrations,
    methods: tuple[str, ...] | list[str],
    progress: Callable[[int], None] | None = None,
) -> Rollout:
    """The test trials of ``methods`` (the protocol's seeds for each) and their
    certification runs, in one batch (:func:`batch_rows`)."""
    row_methods, seeds, _ = batch_rows(config, methods)
    return rollout(config, seeds, row_methods, cal.by_method, progress=progress)


def assemble(
    config: ProtocolConfig,
    cal: Calibrations,
    trials: list[Rollout],
    timings: dict | None = None,
    groups: list[list[str]] | None = None,
) -> Run:
    """The run of a protocol from its calibrations and its trials' rollouts: each the batch
    (:func:`batch_rows`) of one group of methods, ``groups`` (default: every method in
    one, or one per method in ``config.methods`` order). The rows are independent, so any
    grouping gives the same numbers; the trials are taken in ``config.methods`` order.

    Every calibrated method is certified on its certification rows; its calibrations carry
    their certificates from then on (a certified method's carry its own already).
    """
    if groups is None:
        groups = [config.methods] if len(trials) == 1 else [[m] for m in config.methods]
    return _assemble(config, cal, trials, groups, [], timings)


def _metrics_of_trials(config: ProtocolConfig, cal: Calibrations, roll: Rollout, methods):
    """The table, summary entries and coverage tests of the trials of ``methods``' batch
    ``roll`` (:func:`batch_rows`), the trials in ``config.methods`` order."""
    row_methods, row_seeds, is_trial = batch_rows(config, methods)
    if roll.num_rows != len(row_methods):
        raise ValueError(f"the trials have {roll.num_rows} rows, the protocol {len(row_methods)}")
    trials, rows = _trial_rows(config, roll, row_methods, is_trial)
    methods_of = np.array([row_methods[b] for b in rows])
    seeds_of = [row_seeds[b] for b in rows]
    margins = {m: cal.by_method[m] for m in config.methods if m in cal.by_method}
    # Per-group deltas of the Mondrian-type calibrations (their union bound, Theorem 1).
    deltas = {
        m: tuple(srcs[0].miscoverage)
        for m, srcs in cal.by_method.items()
        if isinstance(srcs[0].miscoverage, tuple)
    }
    tables, summary, tests = [], {}, {}
    for m in dict.fromkeys(methods_of.tolist()):  # a method's trials: a block of rows
        block = np.flatnonzero(methods_of == m)
        part = trials.take(block)
        for name in _READ:  # assembled once: every reading below is a view of these
            part.array(name)
        names, seeds = [m] * block.size, [seeds_of[j] for j in block]
        tables.append(trial_table(part, names, seeds))
        summary |= summarise(tables[-1], part, names, margins, config.thresholds, deltas)
        tests |= _coverage_tests(config, cal, part, names, seeds)
    return _joined(tables), summary, tests


#: The arrays of a method's trials the metrics read.
_READ = ("x_true", "x_hat", "valid", "setpoint", "margin", "risk", "fallback", "intervention",
         "alive")  # fmt: skip


def _joined(tables: list[TrialTable]) -> TrialTable:
    """The rows of ``tables`` one table after another."""
    fields = TrialTable.__dataclass_fields__
    return TrialTable(*(np.concatenate([getattr(t, name) for t in tables]) for name in fields))


def _trial_rows(config, roll: Rollout, row_methods, is_trial) -> tuple[Rollout, np.ndarray]:
    """The trials of a batch in ``config.methods`` order, and their rows in it."""
    rank = {m: i for i, m in enumerate(config.methods)}
    rows = np.array(sorted(np.flatnonzero(is_trial), key=lambda b: rank[row_methods[b]]), int)
    whole = is_trial.all() and np.array_equal(rows, np.arange(rows.size))
    return (roll if whole else roll.take(rows)), rows


def _assemble(config, cal: Calibrations, parts: list[Rollout], groups, certified: list,
              timings: dict | None) -> Run:  # fmt: skip
    """:func:`assemble`, the certificates of some groups made elsewhere too:
    ``certified[k](order, here)``, where given, returns those of ``parts[k]``'s methods
    (:func:`_certification_order`), made there or with ``here(method)``
    (:meth:`_TrialsAside.certificates`)."""
    t0 = time.perf_counter()
    if len(groups) != len(parts) or sorted(m for g in groups for m in g) != sorted(config.methods):
        raise ValueError(f"{len(parts)} rollouts for the method groups {groups}")
    certified = list(certified) + [None] * (len(parts) - len(certified))
    made = [_metrics_of_trials(config, cal, roll, g) for roll, g in zip(parts, groups, strict=True)]
    certificates = {m: [c.certificate_ for c in cal.by_method[m]] for m in cal.certified}
    # Here first, then with the groups whose certificates are being made elsewhere.
    for k in sorted(range(len(parts)), key=lambda k: certified[k] is not None):
        row_methods, _, is_trial = batch_rows(config, groups[k])
        here = functools.partial(_row_certificates, config, cal, parts[k], row_methods, is_trial)
        if certified[k] is None:
            todo = _certified_in_rows(cal, row_methods, is_trial, groups[k])
            certificates |= {m: here(m) for m in todo}
        else:
            order = _certification_order(cal, parts[k], row_methods, is_trial, groups[k])
            certificates |= certified[k](order, here)
    for m, certs in certificates.items():  # the calibrations carry them from now on
        if m not in cal.certified:
            for c, cert in zip(cal.by_method[m], certs, strict=True):
                c.set_certificate(cert)
    certificates = {m: certificates[m] for m in config.methods if m in certificates}
    summary = {m: part[1][m] for m in config.methods for part in made if m in part[1]}
    tests = {m: t for part in made for m, t in part[2].items()}
    for m, entry in summary.items():
        entry["coverage_test"] = tests.get(m)
        certs = certificates.get(m)
        entry["certificate"] = None if certs is None else [c.to_dict() for c in certs]
        entry["certified"] = None if certs is None else all(c.certified for c in certs)
        entry["certification"] = cal.certified.get(m)
        entry["validity"] = validity_verdict(entry)
        entry["stated_bound"] = _stated_bound(entry, cal.by_method.get(m))
    layouts = [batch_rows(config, g) for g in groups]
    row_methods = [m for layout in layouts for m in layout[0]]
    row_seeds = [s for layout in layouts for s in layout[1]]
    is_trial = np.concatenate([layout[2] for layout in layouts])
    trials, rows = _trial_rows(config, Rollout.concat(parts), row_methods, is_trial)
    # Each group's table is in config.methods order: so is their concatenation, once each
    # method's block is taken in that order.
    rank = {m: i for i, m in enumerate(config.methods)}
    joined = _joined([part[0] for part in made])
    order = np.argsort([rank[m] for m in joined.method], kind="stable")
    table = TrialTable(*(getattr(joined, name)[order] for name in TrialTable.__dataclass_fields__))
    methods = [row_methods[b] for b in rows]
    seeds = [row_seeds[b] for b in rows]
    timings = {**(timings or {}), **cal.timings_s, "metrics": time.perf_counter() - t0}
    return Run(config, cal, trials, methods, seeds, table, summary, certificates, timings)


def _coverage_tests(config, cal: Calibrations, trials: Rollout, methods, seeds) -> dict:
    """Every calibrated method's coverage test on its test trials, per follower and group:
    the trials that visit the group, those whose error stayed within the applied margin at
    every step there (the event its certificate counts) and the binomial test of their
    share against 1 - delta_r (:func:`~lf_bench.metrics.coverage_test`). A global bound
    has one group, the whole run."""
    out = {}
    for m, srcs in cal.by_method.items():
        rows = [b for b, rm in enumerate(methods) if rm == m]
        if not rows:
            continue
        certs = row_certificates(config, trials, rows, [seeds[b] for b in rows], m, srcs)
        out[m] = [
            [
                coverage_test(
                    g.group,
                    group_labels(len(c.groups))[g.group],
                    g.visits,
                    g.visits - g.exceedances,
                    1.0 - g.miscoverage,
                )  # fmt: skip
                for g in c.groups
            ]
            for c in certs
        ]
    return out


def _certified_in_rows(cal: Calibrations, row_methods, is_trial, methods) -> list[str]:
    """The methods of ``methods`` certified on their certification rows of a batch: the
    calibrated ones that have such rows (a certified method carries its own)."""
    with_rows = {m for m, t in zip(row_methods, is_trial, strict=True) if not t}
    return [m for m in methods if m in with_rows and m not in cal.certified]


def _certification_order(cal: Calibrations, roll: Rollout, row_methods, is_trial, methods):
    """:func:`_certified_in_rows` by the work of their certificates, the most first (ties in
    ``methods`` order): the steps their certification rows ran, times the margins a step
    compares (one per barrier for a margin per barrier)."""
    todo = _certified_in_rows(cal, row_methods, is_trial, methods)
    ran = np.minimum(roll.fail_step, roll.num_steps - 1) + 1  # [B] steps each row ran
    work = {m: 0 for m in todo}
    for m, t, n in zip(row_methods, is_trial, ran.tolist(), strict=True):
        if not t and m in work:
            work[m] += n
    for m in todo:
        margins = cal.by_method[m][0].margins_
        work[m] *= margins.shape[1] if margins.ndim == 2 else 1
    return sorted(todo, key=lambda m: -work[m])


def _row_certificates(config, cal: Calibrations, full: Rollout, row_methods, is_trial, method):
    """``method``'s certificate per follower from its certification rows of the batch."""
    rows = [b for b, (rm, t) in enumerate(zip(row_methods, is_trial, strict=True))
            if rm == method and not t]  # fmt: skip
    return row_certificates(config, full, rows, config.certification_seeds(), method,
                            cal.by_method[method], {"block": "certification"})  # fmt: skip


def calibration_json(run: Run) -> list[dict]:
    """Per follower, each margin method's quantiles (high to low risk; +inf as "inf"), and
    the risk-aware calibration's group counts."""
    out = []
    for i in range(run.config.followers):
        entry: dict = {"follower": i + 1}
        for m, srcs in run.calibrations.by_method.items():
            cal = srcs[i]
            if isinstance(cal, GlobalCP):
                entry[f"{m}_quantile"] = _num(cal.quantile_)
            elif getattr(cal, "barrier_quantiles_", None) is not None:
                entry[f"{m}_quantiles"] = [[_num(q) for q in row] for row in cal.barrier_quantiles_]
            else:
                entry[f"{m}_quantiles"] = [_num(q) for q in cal.quantiles_]
        if "risk_aware" in run.calibrations.by_method:
            ra = run.calibrations.by_method["risk_aware"][i]
            entry["counts"] = ra.counts_.tolist()
            entry["min_n_for_finite"] = ra.min_n_for_finite_.tolist()
        out.append(entry)
    return out


def _num(value: float) -> float | str:
    return float(value) if np.isfinite(value) else "inf"


def format_table(summary: dict) -> str:
    """The summary as a Markdown table with the paper's success rates beside ours; the
    validity mark (:func:`~lf_bench.metrics.validity_mark`: ✓ certified, ✗ not certified,
    ↓ test-trial coverage below target); every failure cause with its count."""
    head = (
        "| method | success | valid | 95% CI | paper | failures | e_L* | e_alpha* | mean q~ "
        "| mean intervention |\n|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for m, s in summary.items():
        reported = paper.PAPER_SUCCESS.get(m)

        def fmt(v, spec=".3f"):
            return "n/a" if v is None else format(v, spec)

        fails = ", ".join(f"{c} {n}" for c, n in s["failure_causes"].items() if n) or "-"
        lines.append(
            f"| {m} | {s['success_rate']:.2f} | {validity_mark(s)} | "
            f"[{s['success_ci95'][0]:.2f}, {s['success_ci95'][1]:.2f}] | "
            f"{'' if reported is None else f'{reported:.2f}'} | {fails} | "
            f"{fmt(s['e_L_mean'])} ± {fmt(s['e_L_std'])} | "
            f"{fmt(s['e_alpha_mean'])} ± {fmt(s['e_alpha_std'])} | {fmt(s['mean_margin'])} | "
            f"{fmt(s.get('mean_intervention'))} |"
        )
    return "\n".join(lines)


def _stated_bound(summary_entry: dict, srcs) -> float | None:
    """The bound a method's calibration states for the test trials: Theorem 1's union bound
    (mean over the trials of 1 - sum of delta over the groups each follower visits) for a
    Mondrian calibration, 1 - (sum of the followers' delta) for a global one; None without
    a calibration."""
    if summary_entry["union_bound"] is not None:
        return summary_entry["union_bound"]
    if srcs and isinstance(srcs[0], GlobalCP):
        return 1.0 - sum(src.miscoverage for src in srcs)
    return None


def _camera_world(cfg: ProtocolConfig) -> str:
    """The camera world of a camera-estimator run in words: scene, detector, bearing, range."""
    from lf_bench.config import camera_kwargs
    from lf_env.bullet import RenderConfig
    from perception.pipeline import PipelineConfig

    kwargs = camera_kwargs(cfg)
    pipe = kwargs["pipeline"] or PipelineConfig()
    scene = (kwargs["render_config"] or RenderConfig()).scene.style
    return (
        f"{scene} scene, {pipe.detector} detector, {pipe.bearing} bearing, "
        f"{pipe.range_box} range from depth"
    )


def _markdown(run: Run) -> str:
    cfg = run.config
    parts = [
        "# lf-bench reproduction",
        "",
        f"Estimator `{cfg.estimator}`: "
        + (
            "the estimate comes from the real camera pipeline on pybullet RGB-D renders "
            f"({_camera_world(cfg)}, alpha from IMU/broadcast)."
            if cfg.estimator == "camera"
            else "the estimate comes from the surrogate perception error model."
        ),
        "",
        (f"Condition `{cfg.condition}`" if cfg.condition else "The default world")
        + " (`lf-bench conditions` says what each condition is and where its values come "
        "from).",
        "",
        "Nominal controller: "
        + (
            f"the stable-baselines3 policy `{cfg.policy}` under every method (and in the "
            "calibration runs); run without `--policy` for the scripted one."
            if cfg.policy
            else "the scripted formation controller (K_L, K_alpha of the paper)."
        ),
        "",
        f"{cfg.calibration_runs} calibration runs (collector: `{cfg.collector}`), "
        f"{cfg.trials} test trials per method on the same seeds, {cfg.followers} follower(s), "
        f"seed {cfg.seed}. tau = {cfg.thresholds}, delta = {cfg.miscoverage}, "
        f"epsilon = {cfg.buffer}. Success = the true state stays in the safe set "
        f"(h >= -{cfg.safety_tol:g}) for the whole horizon AND the QP is feasible at every step.",
        "",
        format_table(run.summary),
        "",
        "\\* Tracking errors are means over the SUCCESSFUL trials only (survivorship bias): a "
        "method that fails often is judged on its easy runs. The paper's column gives its "
        "success rates (Gazebo, camera pipeline, 100 trials).",
        "",
        "## Validity: the guarantee, certified in the loop that uses it",
        "",
        (
            f"Every calibrated method's shield is certified on {cfg.certify_runs} fresh runs "
            "of its own closed loop (seeds disjoint from the calibration's and the trials'), "
            f"each group at confidence {cfg.certification_confidence:g} "
            "(docs/conventions.md §11); a certified method carries the certificate of its "
            "own find-and-certify procedure. "
            if cfg.certify_runs
            else "No certification runs (--no-certify): only the certified methods carry a "
            "certificate. "
        )
        + "A union bound is printed only beside its verdict: certified, not certified, "
        "unchecked, or not valid here (a group's test-trial coverage below its target, "
        "one-sided binomial test, p < 0.01).",
        "",
        *(line for m, e in run.summary.items() if (line := guarantee_line(m, e))),
        "",
        "## Empirical per-group coverage on the test trials",
        "",
        "Per risk group (high, medium, low) of the test trials visiting it: first those whose "
        "error stayed within the margin the shield applied at every step there (the event "
        "a certificate counts; the one-sided binomial test against 1 - delta), then those "
        "whose trajectory maximum stayed within the group's quantile q_hat_r (Theorem 1's "
        "coverage; the smooth margin is never below q_hat_r, so it may cover where this "
        "does not).",
        "",
    ]
    for m, s in run.summary.items():
        for i, tests in enumerate(s.get("coverage_test") or []):
            cells = ", ".join(
                f"{t['label']} n/a" if t["p_value"] is None else
                f"{t['label']} {t['covered']}/{t['n']} (target {t['target']:.2f}, p = "
                f"{t['p_value']:.2g}{', below' if t['below'] else ''})"
                for t in tests
            )  # fmt: skip
            cov = s["coverage_by_group"][i]
            quantile = ", ".join(
                "n/a" if v == 0 else f"{c}/{v}"
                for c, v in zip(cov["covered"], cov["visits"], strict=True)
            )
            parts.append(f"- `{m}` follower {i + 1}: applied margin {cells}; within q_hat_r "
                         f"{quantile}")  # fmt: skip
    parts += [
        "",
        "## Calibration",
        "",
    ]
    for c in calibration_json(run):
        items = "; ".join(
            f"{k.removesuffix('_quantiles').removesuffix('_quantile')} {v}"
            for k, v in c.items()
            if k.endswith(("_quantile", "_quantiles"))
        )
        counts = f" (trajectories per group: {c['counts']})" if "counts" in c else ""
        parts.append(f"- follower {c['follower']}: {items}{counts}")
    parts += [
        "",
        f"Timings (s): {json.dumps({k: round(v, 2) for k, v in run.timings_s.items()})}",
        "",
    ]
    return "\n".join(parts)


def write_outputs(run: Run, out: str | os.PathLike, figures: bool = True) -> list[Path]:
    """Write summary.json, trials.csv, summary.md, calibration files and figures.

    Through :func:`lf_bench.outputs.publish`: into a temporary folder first, moved in when
    complete, summary.json last; files of an earlier run that this one does not write
    (calibrations of other methods, figures) are removed.
    """

    def write(tmp: Path) -> list[Path]:
        t0 = time.perf_counter()
        written = []
        if figures:
            from lf_bench.figures import write_figures

            written += write_figures(run, tmp)
        run.timings_s["figures"] = time.perf_counter() - t0
        with open(tmp / "trials.csv", "w", newline="") as fh:
            rows = run.table.rows()
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        written.append(tmp / "trials.csv")
        for i in range(run.config.followers):
            for m, srcs in run.calibrations.by_method.items():
                path = tmp / f"calibration_{m}_follower{i + 1}.json"
                srcs[i].save(path)
                written.append(path)
        (tmp / "summary.md").write_text(_markdown(run))
        written.append(tmp / "summary.md")
        summary = {
            "format": "lf-bench-summary",
            "version": FORMAT_VERSION,
            "complete": True,
            "methods": run.summary,
            "paper_success": paper.PAPER_SUCCESS,
            "calibration": calibration_json(run),
            "config": run.config.to_dict(),
            "seeds": {
                "calibration": run.config.calibration_seeds(),
                "trials": run.config.trial_seeds(),
                "certification": run.config.certification_seeds(),
            },
            "seed_blocks": {
                name: [block.start, block.stop - 1]
                for name, block in run.config.seed_blocks().items()
                if len(block)
            },
            "timings_s": run.timings_s,
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        return [*written, tmp / "summary.json"]

    patterns = ("summary.json", "summary.md", "trials.csv", "calibration_*.json", "fig_*.png")
    return publish(out, write, "summary.json", patterns)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if hasattr(obj, "__dataclass_fields__"):
        from dataclasses import asdict

        return asdict(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
