"""``lf-bench suite``: every method on every condition and seed, as one matrix.

Each cell (condition x seed) is the whole protocol of :func:`lf_bench.report.run_reproduction`;
its numbers do not depend on the process that ran it, so any ``jobs`` gives the same
result. The files it writes: docs/benchmark.md ("Running it").
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from lf_bench.conditions import Condition
from lf_bench.config import ProtocolConfig
from lf_bench.metrics import (
    CAUSES,
    coverage_test,
    guarantee_line,
    validity_mark,
    validity_verdict,
    wilson_interval,
)

__all__ = [
    "COSTS",
    "FORMAT_VERSION",
    "cell_config",
    "equal_validity_ranking",
    "run_cell",
    "run_suite",
    "write_suite",
]

FORMAT_VERSION = 1
_ABBREV = {"violation": "V", "infeasible": "I", "no_certificate": "C", "estimate_lost": "L",
           "broadcast_lost": "M", "bad_input": "B"}  # fmt: skip
_MAX_STEP_SCORES = 4000  # per group and cell, for the score figure
#: What a margin costs, by which the methods certified in a condition are ranked (lower is
#: better): the tracking errors (successful trials), the mean margin, the mean intervention.
COSTS = ("e_L_mean", "e_alpha_mean", "mean_margin", "mean_intervention")


def cell_config(
    base: ProtocolConfig, condition: Condition, seed: int, overrides: dict | None = None
) -> ProtocolConfig:
    """The protocol of one cell: ``base``'s sizes and methods on ``condition``'s world, with
    ``overrides`` (``{"part.field": value}``) applied after the condition's. With the camera
    estimator, ``base.pipeline`` (when set) replaces the condition's pipeline and
    ``base.render`` is applied after the condition's render overrides (lf-bench's
    ``--pipeline`` and ``--render``)."""
    from lf_env.config import override

    return replace(
        base,
        world=override(condition.world(base.world), dict(overrides or {})),
        seed=seed,
        condition=condition.name,
        pipeline=condition.pipeline_spec() if base.pipeline is None else base.pipeline,
        render={**condition.render, **base.render},
    )


def _score_data(run) -> dict[str, list]:
    """Per risk group: per-step scores (subsampled) and trajectory maxima of follower 1's
    collector runs, judged on h(x_hat) as the calibration is."""
    from lf_env.safe_set import barriers, risk_group

    trues, ests = run.calibrations.pairs[0]
    tau = np.asarray(run.config.thresholds)
    per_step = [[] for _ in range(tau.size + 1)]
    traj = [[] for _ in range(tau.size + 1)]
    for x, xh in zip(trues, ests, strict=True):
        if len(x) == 0:
            continue
        g = risk_group(barriers(xh, run.safe_set).min(-1), tau)
        err = np.linalg.norm(x - xh, axis=-1)
        for r in np.unique(g):
            per_step[r].append(err[g == r])
            traj[r].append(float(err[g == r].max()))
    rng = np.random.default_rng(0)
    steps = []
    for r in range(tau.size + 1):
        s = np.concatenate(per_step[r]) if per_step[r] else np.zeros(0)
        if s.size > _MAX_STEP_SCORES:
            s = rng.choice(s, _MAX_STEP_SCORES, replace=False)
        steps.append(s.tolist())
    return {"per_step": steps, "trajectory": traj}


def run_cell(config: ProtocolConfig, progress_queue=None) -> dict[str, Any]:
    """One cell: the protocol, reduced to what the suite keeps (picklable)."""
    from lf_bench.report import run_reproduction

    def progress(n: int) -> None:
        if progress_queue is not None:
            progress_queue.put(n)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = run_reproduction(config, progress=False, step_callback=progress)
    return _cell(run, config, [str(w.message) for w in caught])


def _cell(run, config: ProtocolConfig, notes: list[str]) -> dict[str, Any]:
    """What the suite keeps of one finished protocol."""
    from lf_bench.report import calibration_json

    return {
        "condition": config.condition,
        "seed": config.seed,
        "summary": run.summary,
        "calibration": calibration_json(run),
        "scores": _score_data(run),
        "warnings": sorted({f"{config.condition}, seed {config.seed}: {m}" for m in notes}),
        "timings_s": run.timings_s,
    }


def run_suite(
    conditions: Sequence[Condition],
    seeds: Sequence[int],
    base: ProtocolConfig,
    jobs: int = 1,
    progress: bool = True,
    overrides: dict | None = None,
    engine: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run every cell and assemble the suite's result (the content of ``suite.json``).

    Args:
        conditions: The conditions, in table order.
        seeds: The seeds (each cell a whole protocol with that seed).
        base: Sizes, methods and estimator of every cell (its ``world`` is the base world the
            conditions override, normally the default).
        jobs: Processes running cells at once (1: in this process).
        progress: Show a progress bar over the simulated steps.
        overrides: World overrides applied after each condition's (``{"part.field": v}``).
        engine: ``"local"`` (cells in this process, or in ``jobs`` local processes) or
            ``"ray"`` (calibration and per-method trial tasks on a Ray cluster,
            :mod:`lf_bench.engines`); the numbers are the same.
        address: The Ray cluster to join (``"auto"``, ``"ray://host:10001"``); None starts
            a local one with ``jobs`` CPUs.
    """
    from lf_bench.engines import ray_protocols
    from lf_bench.report import protocol_steps
    from perception.estimator import ENGINES

    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    from tqdm.auto import tqdm

    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must not repeat, got {list(seeds)}")
    if not conditions:
        raise ValueError("the suite needs at least one condition")
    configs = [cell_config(base, c, s, overrides) for c in conditions for s in seeds]
    t0 = time.perf_counter()
    cells: list[dict] = []
    if engine == "ray":
        for cfg, run, notes in ray_protocols(configs, address, jobs, progress):
            cells.append(_cell(run, cfg, notes))
        _reemit(cells)
        return _assemble(conditions, seeds, base, cells, time.perf_counter() - t0)
    total = sum(protocol_steps(c) for c in configs)
    bar = tqdm(total=total, desc="lf-bench suite", unit="step", disable=not progress)
    try:
        if jobs <= 1 or len(configs) == 1:
            for cfg in configs:
                bar.set_postfix_str(f"{cfg.condition}, seed {cfg.seed}")
                cells.append(run_cell(cfg, _BarQueue(bar)))
        else:
            cells = _run_parallel(configs, jobs, bar)
    except BaseException:
        bar.leave = False  # a stopped run's bar is cleared, not left below its last words
        raise
    finally:
        bar.close()
    _reemit(cells)
    return _assemble(conditions, seeds, base, cells, time.perf_counter() - t0)


def _reemit(cells: list[dict]) -> None:
    """The cells' warnings, once each, naming condition, seed and method."""
    from safety_filters import ConformalWarning

    for cell in cells:
        for message in cell["warnings"]:
            warnings.warn(message, ConformalWarning, stacklevel=3)


class _BarQueue:
    """A queue-like sink that advances a progress bar (the in-process case)."""

    def __init__(self, bar) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _stop_worker(signum, frame) -> None:
    """SIGTERM in a cell's process: stop its own workers (a camera's render processes, which
    would otherwise wait for it on their pipes), then exit at once."""
    import multiprocessing as mp

    children = mp.active_children()
    for child in children:
        child.terminate()
    for child in children:
        child.join(timeout=1)
    os._exit(1)


def _cell_worker(tasks, results) -> None:
    """A process of :func:`_run_parallel`: runs cells until told to stop. Ctrl-C is the
    parent's to handle (it terminates this process), so it is ignored here."""
    import pickle
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)

    class Progress:
        def put(self, n: int) -> None:
            results.put(("steps", None, n))

    while (task := tasks.get()) is not None:
        index, config = task
        try:
            results.put(("cell", index, run_cell(config, Progress())))
        except BaseException as exc:  # noqa: BLE001 - the parent re-raises it
            try:
                pickle.dumps(exc)
            except Exception:  # noqa: BLE001 - an exception that cannot travel: its text
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            results.put(("error", index, exc))
            return


def _run_parallel(configs: list[ProtocolConfig], jobs: int, bar) -> list[dict]:
    """Every cell in ``jobs`` processes (results in ``configs`` order). On an error or
    Ctrl-C in this process, the processes are stopped at once (their cells are lost)."""
    import multiprocessing as mp
    import queue as queue_module
    import sys

    method = "fork" if "torch" not in sys.modules and os.name == "posix" else "spawn"
    ctx = mp.get_context(method)
    tasks, results = ctx.Queue(), ctx.Queue()
    for index, config in enumerate(configs):
        tasks.put((index, config))
    procs = [
        ctx.Process(target=_cell_worker, args=(tasks, results))
        for _ in range(min(jobs, len(configs)))
    ]
    for _ in procs:
        tasks.put(None)
    cells: list[dict | None] = [None] * len(configs)
    try:
        for proc in procs:
            proc.start()
        left = len(configs)
        while left:
            try:
                kind, index, value = results.get(timeout=0.2)
            except queue_module.Empty:
                if not any(proc.is_alive() for proc in procs):
                    raise RuntimeError(
                        "the suite's worker processes died (out of memory?)"
                    ) from None
                continue
            if kind == "steps":
                bar.update(value)
            elif kind == "error":
                raise value
            else:
                cells[index] = value
                left -= 1
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        for proc in procs:
            proc.join(timeout=5)
        for q in (tasks, results):
            q.cancel_join_thread()
            q.close()
    return cells


def _pool_methods(cells: list[dict]) -> dict[str, dict]:
    """Method entries pooled over a condition's seeds (cells in seed order)."""
    out: dict[str, dict] = {}
    for m in cells[0]["summary"]:
        per = [c["summary"][m] for c in cells]
        n = sum(p["trials"] for p in per)
        k = sum(round(p["success_rate"] * p["trials"]) for p in per)
        causes = {c: sum(p["failure_causes"][c] for p in per) for c in CAUSES}
        margins = [p["mean_margin"] for p in per if p["mean_margin"] is not None]
        e_l = [p["e_L_mean"] for p in per if p["e_L_mean"] is not None]
        e_a = [p["e_alpha_mean"] for p in per if p["e_alpha_mean"] is not None]
        coverage = None
        if per[0]["coverage_by_group"] is not None:
            coverage = []
            for i, first in enumerate(per[0]["coverage_by_group"]):
                visits = np.sum([p["coverage_by_group"][i]["visits"] for p in per], axis=0)
                covered = np.sum([p["coverage_by_group"][i]["covered"] for p in per], axis=0)
                coverage.append({
                    "follower": first["follower"],
                    "visits": visits.tolist(),
                    "covered": covered.tolist(),
                    "rate": [c / v if v else None for c, v in zip(covered, visits, strict=True)],
                })  # fmt: skip
        fallbacks = {f: sum(p["fallback_steps"][f] for p in per) for f in per[0]["fallback_steps"]}
        interventions = [p["mean_intervention"] for p in per if p["mean_intervention"] is not None]
        certs = [c for p in per for c in p["certificate"] or []]
        calibrated = per[0]["coverage_test"] is not None
        out[m] = {
            "trials": n,
            "success_rate": k / n,
            "success_ci95": list(wilson_interval(k, n)),
            "safety_rate": 1.0 - causes["violation"] / n,
            "failure_causes": causes,
            "fallback_steps": fallbacks,
            "mean_margin": float(np.mean(margins)) if margins else None,
            "quantiles": _quantiles(cells[0]["calibration"][0], m),
            "e_L_mean": float(np.mean(e_l)) if e_l else None,
            "e_alpha_mean": float(np.mean(e_a)) if e_a else None,
            "coverage_by_group": coverage,
            "coverage_test": _pool_tests([p["coverage_test"] for p in per]) if calibrated else None,
            "mean_intervention": float(np.mean(interventions)) if interventions else None,
            "stated_bound": float(np.mean([p["stated_bound"] for p in per]))
            if calibrated
            else None,
            "certificate": certs or None,
            "certified": all(c["certified"] for c in certs) if certs else None,
            "certification": [p["certification"] for p in per if p["certification"]] or None,
            "per_seed": [
                {
                    "seed": c["seed"],
                    "success_rate": c["summary"][m]["success_rate"],
                    "mean_margin": c["summary"][m]["mean_margin"],
                    "quantiles": _quantiles(c["calibration"][0], m),
                    "validity": c["summary"][m]["validity"],
                }
                for c in cells
            ],
        }
        out[m]["validity"] = validity_verdict(out[m])
    return out


def _pool_tests(per_seed: list[list[list[dict]]]) -> list[list[dict]]:
    """Coverage tests pooled over seeds: counts summed per follower and group, the test
    redone on the sums (each seed's coverage meeting its target makes the pooled count
    stochastically at least Binomial(n, target), so the pooled test keeps its level)."""
    return [
        [
            coverage_test(
                tests[0]["group"],
                tests[0]["label"],
                sum(t["n"] for t in tests),
                sum(t["covered"] for t in tests),
                tests[0]["target"],
            )  # fmt: skip
            for tests in zip(*followers, strict=True)
        ]
        for followers in zip(*per_seed, strict=True)
    ]


def equal_validity_ranking(methods: dict[str, dict]) -> list[dict]:
    """The methods certified in a condition (every certificate certified, no group's
    test-trial coverage below target), ranked by what their margin costs.

    Each of :data:`COSTS` ranks the methods (1 = lowest, ties share a rank; the methods
    without a value, e.g. tracking errors of a method with no successful trial, share the
    rank after every value); the order is by the mean of the four ranks, then by name.

    Returns:
        ``[{method, mean_rank, ranks: {cost: rank}, costs: {cost: value}}]``, best first.
    """
    valid = [m for m, e in methods.items() if e.get("validity") == "certified"]
    ranks: dict[str, dict[str, int]] = {m: {} for m in valid}
    for cost in COSTS:
        values = [methods[m][cost] for m in valid if methods[m][cost] is not None]
        for m in valid:
            v = methods[m][cost]
            ranks[m][cost] = 1 + sum(w < v for w in values) if v is not None else 1 + len(values)
    rows = [
        {
            "method": m,
            "mean_rank": float(np.mean(list(ranks[m].values()))),
            "ranks": ranks[m],
            "costs": {cost: methods[m][cost] for cost in COSTS},
            "success_rate": methods[m]["success_rate"],
        }
        for m in valid
    ]
    return sorted(rows, key=lambda row: (row["mean_rank"], row["method"]))


def _quantiles(calibration: dict, method: str) -> list | None:
    """Follower 1's group quantiles (high to low risk) of a method, or None."""
    if f"{method}_quantile" in calibration:  # one global bound, in every group
        return [calibration[f"{method}_quantile"]] * len(calibration["min_n_for_finite"])
    q = calibration.get(f"{method}_quantiles")
    if q is None:
        return None
    if q and isinstance(q[0], list):  # one margin per barrier: the largest
        return [max(row, key=lambda v: float("inf") if v == "inf" else v) for row in q]
    return q


def _score_summary(cells: list[dict]) -> dict[str, list]:
    groups = len(cells[0]["scores"]["trajectory"])
    out: dict[str, list] = {"per_step_median": [], "per_step_p90": [], "trajectory_median": [],
                            "trajectory_p90": [], "trajectories": []}  # fmt: skip
    for r in range(groups):
        step = np.concatenate([c["scores"]["per_step"][r] for c in cells])
        traj = np.concatenate([c["scores"]["trajectory"][r] for c in cells])
        for key, arr in (("per_step", step), ("trajectory", traj)):
            out[f"{key}_median"].append(float(np.median(arr)) if arr.size else None)
            out[f"{key}_p90"].append(float(np.quantile(arr, 0.9)) if arr.size else None)
        out["trajectories"].append(int(traj.size))
    return out


def _condition(cond: Condition, cells: list[dict]) -> dict:
    methods = _pool_methods(cells)
    return {
        **cond.to_dict(),
        "methods": methods,
        "ranking_at_equal_validity": equal_validity_ranking(methods),
        "scores": _score_summary(cells),
    }


def _assemble(conditions, seeds, base: ProtocolConfig, cells: list[dict], wall_s: float) -> dict:
    by_cond: dict[str, list[dict]] = {}
    for c in cells:
        by_cond.setdefault(c["condition"], []).append(c)
    config = base.to_dict()
    config.pop("world")
    for key in ("seed", "condition"):
        config.pop(key, None)
    for key in ("pipeline", "render"):  # kept when given for every cell (--pipeline, --render)
        if not config.get(key):
            config.pop(key, None)
    return {
        "format": "lf-bench-suite",
        "version": FORMAT_VERSION,
        "complete": True,
        "config": {**config, "seeds": list(seeds)},
        "conditions": {cond.name: _condition(cond, by_cond[cond.name]) for cond in conditions},
        "warnings": [w for c in cells for w in c["warnings"]],
        "timings_s": {
            "wall": wall_s,
            "cells": {f"{c['condition']}, seed {c['seed']}": c["timings_s"] for c in cells},
        },
        "_cells": cells,  # kept for the figures; not written
    }


def _cell_text(entry: dict) -> str:
    text = f"{entry['success_rate']:.2f}"
    mark = validity_mark(entry)
    text += f" {mark}" if mark else ""
    causes = [f"{_ABBREV[c]}{n}" for c, n in entry["failure_causes"].items() if n]
    return f"{text} ({' '.join(causes)})" if causes else text


def format_matrix(result: dict) -> str:
    """The success matrix (methods x conditions) as Markdown: each cell the success rate,
    the validity mark (✓ certified, ✗ not certified, ↓ test-trial coverage below target)
    and the failure causes."""
    conds = list(result["conditions"])
    methods = list(next(iter(result["conditions"].values()))["methods"])
    lines = [
        "| method | " + " | ".join(conds) + " |",
        "|---|" + "---|" * len(conds),
    ]
    for m in methods:
        cells = [_cell_text(result["conditions"][c]["methods"][m]) for c in conds]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _markdown(result: dict) -> str:
    cfg = result["config"]
    parts = [
        "# lf-bench suite",
        "",
        f"Estimator `{cfg['estimator']}`, {cfg['calibration_runs']} calibration runs (collector "
        f"`{cfg['collector']}`) and {cfg['trials']} trials per method and seed, seeds "
        f"{cfg['seeds']}, {cfg['followers']} follower(s). A cell is the success rate (true "
        "state in the safe set for the whole horizon and a feasible QP at every step); in "
        "brackets the failures by cause: V violation, I infeasible QP, C no certificate "
        "(infinite margin), L estimate lost, M broadcast (messages) lost, B bad input. "
        "Beside the rate, each calibrated method's validity: ✓ certified in its own closed "
        + (
            f"loop ({cfg['certify_runs']} fresh runs per seed, the certified methods on their "
            "own procedure's runs"
            if cfg["certify_runs"]
            else "loop (--no-certify: only the certified methods have a certificate"
        )
        + f", each group at confidence {cfg['certification_confidence']:g}), ✗ not certified, "
        "↓ its coverage on the test trials significantly below target in some group "
        "(one-sided binomial test, p < 0.01, pooled over the seeds).",
        "",
        format_matrix(result),
        "",
    ]
    every = [f"pipeline `{json.dumps(cfg['pipeline'])}`"] if cfg.get("pipeline") else []
    every += [f"render `{json.dumps(cfg['render'])}`"] if cfg.get("render") else []
    if every:
        parts += [
            "Every cell's camera world, after its condition's: " + "; ".join(every) + ".",
            "",
        ]
    for name, cond in result["conditions"].items():
        parts += [
            f"## {name}",
            "",
            cond["description"],
            "",
            f"Source: {cond['source']}",
            "",
            f"Overrides: `{json.dumps(cond['overrides'])}`"
            + (f"; pipeline `{json.dumps(cond['pipeline'])}`" if cond["pipeline"] else "")
            + (f"; render `{json.dumps(cond['render'])}`" if cond["render"] else ""),
            "",
            "| method | success | valid | 95% CI | failures | mean q~ | quantiles (high, med, "
            "low) | e_L* | e_alpha* | mean intervention | test-trial coverage (covered/n, "
            "target) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m, e in cond["methods"].items():
            fails = ", ".join(f"{c} {n}" for c, n in e["failure_causes"].items() if n) or "-"
            q = "-" if e["quantiles"] is None else ", ".join(
                v if isinstance(v, str) else f"{v:.3f}" for v in e["quantiles"]
            )  # fmt: skip
            parts.append(
                f"| {m} | {e['success_rate']:.2f} | {validity_mark(e)} | "
                f"[{e['success_ci95'][0]:.2f}, {e['success_ci95'][1]:.2f}] | {fails} | "
                f"{_fmt(e['mean_margin'])} | {q} | {_fmt(e['e_L_mean'])} | "
                f"{_fmt(e['e_alpha_mean'])} | {_fmt(e['mean_intervention'])} | "
                f"{_coverage_text(e)} |"
            )
        parts += ["", "Guarantees (a union bound only beside its verdict):", ""]
        parts += [line for m, e in cond["methods"].items() if (line := guarantee_line(m, e))]
        parts += ["", *_ranking_text(cond["ranking_at_equal_validity"]), ""]
        s = cond["scores"]
        parts += [
            "",
            "Collector's scores ||x - x_hat|| by risk group (high, medium, low): per-step "
            f"median {_list(s['per_step_median'])}, trajectory-level median "
            f"{_list(s['trajectory_median'])} over {s['trajectories']} trajectories.",
            "",
        ]
    parts += [
        "\\* Tracking errors are means over the successful trials only (survivorship bias).",
        "",
        f"Wall time: {result['timings_s']['wall']:.1f} s.",
        "",
    ]
    return "\n".join(parts)


def _coverage_text(entry: dict) -> str:
    """Follower 1's coverage tests, e.g. ``high -, medium 98/100 (0.90), low 55/100 (0.55)↓``."""
    tests = (entry.get("coverage_test") or [None])[0]
    if tests is None:
        return "-"
    return ", ".join(
        f"{t['label']} -" if not t["n"] else
        f"{t['label']} {t['covered']}/{t['n']} ({t['target']:.2f}){'↓' if t['below'] else ''}"
        for t in tests
    )  # fmt: skip


def _ranking_text(ranking: list[dict]) -> list[str]:
    """The methods certified in a condition, ranked by what their margin costs."""
    if not ranking:
        return ["Compared at equal validity: no method is certified here (none ranked)."]
    lines = [
        "Compared at equal validity (the methods certified here, by the mean of their ranks in "
        "e_L, e_alpha, mean margin and mean intervention; tracking over successful trials):",
        "",
        "| rank | method | e_L* | e_alpha* | mean q~ | mean intervention | success |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, row in enumerate(ranking, start=1):
        c, r = row["costs"], row["ranks"]
        cells = " | ".join(f"{_fmt(c[cost])} ({r[cost]})" for cost in COSTS)
        lines.append(f"| {k} | {row['method']} | {cells} | {row['success_rate']:.2f} |")
    return lines


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _list(values) -> str:
    return "(" + ", ".join(_fmt(v) for v in values) + ")"


def write_suite(result: dict, out: str | os.PathLike, figures: bool = True) -> list[Path]:
    """Write suite.json, suite.md and (optionally) the figures into ``out``, through
    :func:`lf_bench.outputs.publish` (atomically, ``suite.json`` last, stale suite files of
    an earlier run removed)."""
    from lf_bench.outputs import publish

    def write(tmp: Path) -> list[Path]:
        written = []
        if figures:
            from lf_bench.figures import write_suite_figures

            written += write_suite_figures(result, tmp)
        (tmp / "suite.md").write_text(_markdown(result))
        public = {k: v for k, v in result.items() if not k.startswith("_")}
        (tmp / "suite.json").write_text(json.dumps(public, indent=2))
        return [*written, tmp / "suite.md", tmp / "suite.json"]

    return publish(out, write, "suite.json", ("suite.json", "suite.md", "fig_suite_*.png"))
