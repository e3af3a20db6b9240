"""Run the protocol end to end and write its outputs atomically."""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lf_bench.config import ProtocolConfig
from lf_bench.metrics import TrialTable, summarise, trial_table
from lf_bench.outputs import publish
from lf_bench.protocol import Calibrations, collect, fit_calibrations
from lf_bench.rollout import Rollout, rollout
from lf_env import paper
from lf_env.config import SafeSetConfig
from safety_filters import GlobalCP

__all__ = ["Run", "calibration_json", "format_table", "run_reproduction", "write_outputs"]

FORMAT_VERSION = 1


@dataclass
class Run:
    """A finished reproduction run."""

    config: ProtocolConfig
    calibrations: Calibrations
    trials: Rollout
    row_methods: list[str]
    seeds: list[int]
    table: TrialTable
    summary: dict
    timings_s: dict = field(default_factory=dict)

    @property
    def safe_set(self) -> SafeSetConfig:
        return self.trials.safe_set


def run_reproduction(
    config: ProtocolConfig,
    progress: bool = True,
    step_callback: Callable[[int], None] | None = None,
) -> Run:
    """Calibrate, test every method on the same fresh seeds, compute the metrics.

    Args:
        config: The protocol.
        progress: Show a tqdm progress bar (on stderr) over all simulated steps.
        step_callback: Also called with the number of steps simulated since the last call.
    """
    from tqdm.auto import tqdm

    bar = tqdm(total=protocol_steps(config), desc="lf-bench", unit="step", disable=not progress,
               leave=False)  # fmt: skip

    def update(n: int) -> None:
        bar.update(n)
        if step_callback is not None:
            step_callback(n)

    try:
        t0 = time.perf_counter()
        bar.set_postfix_str(f"calibration: {config.calibration_runs} runs")
        cal = calibrate(config, progress=update)
        t1 = time.perf_counter()
        bar.set_postfix_str(f"test: {len(config.methods)} methods x {config.trials} trials")
        trials = run_trials(config, cal, config.methods, progress=update)
        t2 = time.perf_counter()
    finally:
        bar.close()
    return assemble(config, cal, [trials], {"calibration": t1 - t0, "trials": t2 - t1})


def protocol_steps(config: ProtocolConfig) -> int:
    """Batched steps a protocol simulates (for progress bars): the collector's runs, the
    closed-loop refinements, the trials."""
    from lf_bench.methods import CLOSED_LOOP
    from lf_env.core import World

    rounds = config.calibration_iterations or int(any(m in CLOSED_LOOP for m in config.methods))
    return (2 + rounds) * World(config.world_config()).horizon_steps


def calibrate(config: ProtocolConfig, progress: Callable[[int], None] | None = None):
    """The calibration runs under the collector and every margin method's calibration."""
    return fit_calibrations(config, collect(config, progress=progress), progress=progress)


def run_trials(
    config: ProtocolConfig,
    cal: Calibrations,
    methods: tuple[str, ...] | list[str],
    progress: Callable[[int], None] | None = None,
) -> Rollout:
    """The test trials of ``methods`` (the protocol's seeds for each) in one batch."""
    seeds = config.trial_seeds()
    row_methods = [m for m in methods for _ in seeds]
    return rollout(config, seeds * len(methods), row_methods, cal.by_method, progress=progress)


def assemble(
    config: ProtocolConfig, cal: Calibrations, trials: list[Rollout], timings: dict | None = None
) -> Run:
    """The run of a protocol from its calibrations and its trials' rollouts (one for all
    methods, or one per method in ``config.methods`` order: the rows are independent, so
    both give the same numbers)."""
    t0 = time.perf_counter()
    seeds = config.trial_seeds()
    row_methods = [m for m in config.methods for _ in seeds]
    all_seeds = seeds * len(config.methods)
    trials = Rollout.concat(trials)
    if trials.x_true.shape[1] != len(row_methods):
        raise ValueError(
            f"the trials have {trials.x_true.shape[1]} rows, the protocol {len(row_methods)}"
        )
    table = trial_table(trials, row_methods, all_seeds)
    margins = {m: cal.by_method[m] for m in config.methods if m in cal.by_method}
    # Per-group deltas of the Mondrian-type calibrations (their union bound, Theorem 1).
    deltas = {
        m: tuple(srcs[0].miscoverage)
        for m, srcs in cal.by_method.items()
        if isinstance(srcs[0].miscoverage, tuple)
    }
    summary = summarise(table, trials, row_methods, margins, config.thresholds, deltas)
    timings = {**(timings or {}), "metrics": time.perf_counter() - t0}
    return Run(config, cal, trials, row_methods, all_seeds, table, summary, timings)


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
    """The summary as a Markdown table with the paper's success rates beside ours; every
    failure cause with its count."""
    head = (
        "| method | success | 95% CI | paper | failures | e_L* | e_alpha* | mean q~ |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for m, s in summary.items():
        reported = paper.PAPER_SUCCESS.get(m)

        def fmt(v, spec=".3f"):
            return "n/a" if v is None else format(v, spec)

        fails = ", ".join(f"{c} {n}" for c, n in s["failure_causes"].items() if n) or "-"
        lines.append(
            f"| {m} | {s['success_rate']:.2f} | [{s['success_ci95'][0]:.2f}, "
            f"{s['success_ci95'][1]:.2f}] | {'' if reported is None else f'{reported:.2f}'} | "
            f"{fails} | {fmt(s['e_L_mean'])} ± {fmt(s['e_L_std'])} | "
            f"{fmt(s['e_alpha_mean'])} ± {fmt(s['e_alpha_std'])} | {fmt(s['mean_margin'])} |"
        )
    return "\n".join(lines)


def _camera_world(cfg: ProtocolConfig) -> str:
    """The camera world of a camera-estimator run in words: scene, detector, bearing, range."""
    from lf_bench.rollout import camera_kwargs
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
        "## Guarantee vs observation",
        "",
    ]
    for m in run.summary:
        if run.summary[m]["union_bound"] is not None:
            s = run.summary[m]
            parts.append(
                f"- `{m}`: union bound 1 - sum of delta over the groups each follower visits = "
                f"{s['union_bound']:.2f} (mean over trials); empirical safety rate "
                f"{1 - s['violation_rate']:.2f}, success rate {s['success_rate']:.2f}."
            )
    parts += ["", "## Empirical per-group coverage on the test trials", ""]
    for m, s in run.summary.items():
        for cov in s["coverage_by_group"] or []:
            rates = ", ".join(
                "n/a" if r is None else f"{r:.2f} ({c}/{v})"
                for r, c, v in zip(cov["rate"], cov["covered"], cov["visits"], strict=True)
            )
            parts.append(f"- `{m}` follower {cov['follower']}: groups (high, medium, low) {rates}")
    parts += [
        "",
        "Risk-aware targets: coverage >= 1 - delta = "
        + ", ".join(f"{1 - d:.2f}" for d in cfg.miscoverage)
        + " within sampling error.",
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
