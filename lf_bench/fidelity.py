"""Surrogate fidelity: one condition's protocol on the surrogate and on the camera estimator,
compared (``lf-bench fidelity``, docs/camera.md "Surrogate fidelity").

Both runs are the same :class:`~lf_bench.config.ProtocolConfig` but for the estimator: the
surrogate with the condition's sensor preset, the camera with the condition's pipeline and
render settings. The comparison reads the calibration runs (the collector's closed loop,
each run cut at its first true violation, as the calibrations see them):

* per-step errors ``x - x_hat`` per component (L in m; alpha, phi wrapped, in rad), the
  inward bearing error ``sign(phi) (phi - phi_hat)`` (> 0: the estimate claims more FOV
  margin than there is; left and right of the image do not cancel) and the per-step score
  ``||x - x_hat||``, by risk group and by |phi| band of the TRUE state (the state the error
  models are functions of): count, bias, spread and the two-sample Kolmogorov-Smirnov
  distance with its p-value;
* the trajectory-level scores by risk group of h(x_hat) (what the calibrations rank):
  visits, median, 90th percentile, maximum and the risk-aware conformal quantile;
* every method's success rate, failures, mean margin and validity verdict.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from lf_bench.config import ProtocolConfig
from lf_bench.metrics import group_labels

__all__ = [
    "COMPONENTS",
    "DEFAULT_METHODS",
    "ESTIMATORS",
    "PHI_BANDS",
    "compare_steps",
    "fidelity_config",
    "fidelity_markdown",
    "run_fidelity",
    "write_fidelity",
    "score_quantiles",
    "step_errors",
]

#: The two estimators compared, the model first.
ESTIMATORS = ("surrogate", "camera")
#: The methods run by default: the collector, the two margins the paper contrasts, both
#: risk-aware scores, and the zero-margin oracle.
DEFAULT_METHODS = ("nominal", "global_low", "risk_aware", "risk_aware_barrier", "oracle")
#: Per-step error components: x - x_hat per state component, the inward bearing error
#: sign(phi) (phi - phi_hat), then the norm score.
COMPONENTS = ("L", "alpha", "phi", "phi_inward", "norm")
#: Inner edges of the |phi| bands (rad); the last band runs to psi_max.
PHI_BANDS = (0.2, 0.4, 0.6)


def fidelity_config(
    condition: Any,
    calibration_runs: int = 30,
    trials: int = 10,
    methods: tuple[str, ...] = DEFAULT_METHODS,
    certify_runs: int = 0,
    seed: int = 0,
    render_workers: int | None = None,
    world: Any = None,
) -> ProtocolConfig:
    """The surrogate run's protocol on ``condition`` (a :class:`~lf_bench.conditions.Condition`;
    ``world``: its world with further overrides, default ``condition.world()``); the camera
    run's is the same with ``estimator="camera"``."""
    return ProtocolConfig(
        world=condition.world() if world is None else world,
        condition=condition.name,
        pipeline=condition.pipeline_spec(),
        render=dict(condition.render),
        calibration_runs=calibration_runs,
        trials=trials,
        methods=tuple(methods),
        certify_runs=certify_runs,
        seed=seed,
        render_workers=render_workers,
        estimator="surrogate",
    )


def step_errors(
    trues: list[np.ndarray], ests: list[np.ndarray], safe_set: Any, thresholds: tuple[float, ...]
) -> dict[str, np.ndarray]:
    """The per-step errors of cut trajectory pairs, with each step's cells.

    Args:
        trues, ests: Paired trajectories ``[T_j, 3]`` (true state, estimate).
        safe_set: The :class:`lf_env.config.SafeSetConfig` (barriers and psi_max).
        thresholds: The Mondrian thresholds tau.

    Returns:
        ``error [S, 5]`` (the :data:`COMPONENTS`), ``group [S]`` (risk group of h(x)),
        ``band [S]`` (index of the |phi| band of x, :data:`PHI_BANDS`).
    """
    from lf_env.geometry import wrap_angle
    from lf_env.safe_set import barriers
    from safety_filters.conformal import risk_group

    x = np.concatenate([np.asarray(t, float).reshape(-1, 3) for t in trues])  # [S, 3]
    x_hat = np.concatenate([np.asarray(e, float).reshape(-1, 3) for e in ests])  # [S, 3]
    diff = x - x_hat
    diff[:, 1:] = wrap_angle(diff[:, 1:])
    inward = np.sign(x[:, 2:3]) * diff[:, 2:3]
    norm = np.linalg.norm(diff, axis=1, keepdims=True)
    error = np.concatenate([diff, inward, norm], axis=1)  # [S, 5]
    h = barriers(x, safe_set).min(-1) if x.shape[0] else np.zeros(0)
    group = risk_group(h, thresholds) if x.shape[0] else np.zeros(0, dtype=int)
    band = np.searchsorted(np.asarray(PHI_BANDS), np.abs(x[:, 2]), side="right")
    return {"error": error, "group": np.asarray(group), "band": band}


def _band_labels(psi_max: float) -> list[str]:
    edges = [0.0, *PHI_BANDS, psi_max]
    return [f"[{a:g}, {b:.2f})" if b != psi_max else f"[{a:g}, {b:.2f}]"
            for a, b in zip(edges, edges[1:], strict=False)]  # fmt: skip


def _stats(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {"bias": None, "spread": None}
    return {"bias": float(values.mean()), "spread": float(values.std())}


def compare_steps(
    model: dict[str, np.ndarray], camera: dict[str, np.ndarray], by: str, labels: list[str]
) -> list[dict]:
    """Per cell of ``by`` (``"group"`` or ``"band"``) and component: counts, bias and spread
    on each side, and the two-sample KS distance and p-value (None when a side is empty).

    The p-value treats the steps as independent; consecutive steps of a run are correlated,
    so it overstates the evidence against equal distributions (the distance does not
    depend on it)."""
    from scipy.stats import ks_2samp

    rows = []
    for cell, label in enumerate(labels):
        a = model["error"][model[by] == cell]
        b = camera["error"][camera[by] == cell]
        for k, component in enumerate(COMPONENTS):
            sa, sb = _stats(a[:, k]), _stats(b[:, k])
            ks = ks_2samp(a[:, k], b[:, k]) if a.shape[0] and b.shape[0] else None
            rows.append({
                by: label, "component": component,
                "n_surrogate": int(a.shape[0]), "n_camera": int(b.shape[0]),
                "bias_surrogate": sa["bias"], "bias_camera": sb["bias"],
                "spread_surrogate": sa["spread"], "spread_camera": sb["spread"],
                "ks_distance": None if ks is None else float(ks.statistic),
                "ks_p_value": None if ks is None else float(ks.pvalue),
            })  # fmt: skip
    return rows


def score_quantiles(trues, ests, config: ProtocolConfig, model: Any) -> list[dict]:
    """Per risk group of h(x_hat): the trajectory-level scores' visits, median, 90th
    percentile, maximum, and the risk-aware conformal quantile at the group's delta
    (+inf as None when there are too few visits)."""
    from safety_filters.conformal import ConformalWarning, conformal_quantile, trajectory_scores

    def risk_fn(x_hat):
        return model.barriers(x_hat).min(-1)

    kept = [(t, e) for t, e in zip(trues, ests, strict=True) if len(t)]
    scores = trajectory_scores([t for t, _ in kept], [e for _, e in kept], config.thresholds,
                               risk_fn)  # fmt: skip
    out = []
    for label, s, delta in zip(group_labels(len(scores)), scores, config.miscoverage,
                               strict=True):  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            q = conformal_quantile(s, delta) if s.size else np.inf
        out.append({
            "group": label, "visits": int(s.size), "miscoverage": float(delta),
            "median": float(np.median(s)) if s.size else None,
            "p90": float(np.quantile(s, 0.9)) if s.size else None,
            "max": float(s.max()) if s.size else None,
            "quantile": float(q) if np.isfinite(q) else None,
        })  # fmt: skip
    return out


def _methods(summary: dict) -> dict[str, dict]:
    keys = ("trials", "success_rate", "success_ci95", "failure_causes", "mean_margin",
            "validity", "certified")  # fmt: skip
    return {m: {k: entry.get(k) for k in keys} for m, entry in summary.items()}


def run_fidelity(config: ProtocolConfig, progress: bool = True) -> tuple[dict, dict]:
    """Run ``config``'s protocol on both :data:`ESTIMATORS` and compare them.

    Args:
        config: The protocol (its ``estimator`` is replaced by each of :data:`ESTIMATORS`).
        progress: Show each run's progress bar.

    Returns:
        ``(comparison, runs)``: the comparison (``fidelity.json``) and each estimator's
        :class:`lf_bench.report.Run`, for :func:`write_fidelity`.
    """
    from lf_bench.report import run_reproduction
    from lf_env.model import LeaderFollowerModel

    if config.followers != 1:
        raise ValueError(f"fidelity compares one follower, got followers={config.followers}")
    model = LeaderFollowerModel.from_config(config.world_config())
    steps, scores, methods, wall, runs = {}, {}, {}, {}, {}
    safe_set = None
    for estimator in ESTIMATORS:
        t0 = time.perf_counter()
        run = run_reproduction(replace(config, estimator=estimator), progress=progress)
        wall[estimator] = time.perf_counter() - t0
        runs[estimator] = run
        trues, ests = run.calibrations.pairs[0]
        safe_set = run.safe_set
        steps[estimator] = step_errors(trues, ests, safe_set, config.thresholds)
        scores[estimator] = score_quantiles(trues, ests, config, model)
        methods[estimator] = _methods(run.summary)
    n_groups = len(config.thresholds) + 1
    result = {
        "format": "lf-bench-fidelity",
        "condition": config.condition,
        "calibration_runs": config.calibration_runs,
        "trials": config.trials,
        "certify_runs": config.certify_runs,
        "methods": list(config.methods),
        "seed": config.seed,
        "wall_s": wall,
        "steps_by_group": compare_steps(
            steps["surrogate"], steps["camera"], "group", group_labels(n_groups)
        ),
        "steps_by_phi_band": compare_steps(
            steps["surrogate"], steps["camera"], "band", _band_labels(safe_set.psi_max_rad)
        ),
        "trajectory_scores": scores,
        "results": methods,
    }
    return result, runs


def write_fidelity(result: dict, runs: dict, out: str | os.PathLike) -> list[Path]:
    """Write ``fidelity.json``, ``fidelity.md`` and each run's outputs
    (:func:`lf_bench.report.write_outputs`, without figures) in ``out/<estimator>/``; the
    runs first, ``fidelity.json`` last. Returns the files written."""
    from lf_bench.outputs import publish
    from lf_bench.report import write_outputs

    out = Path(out)
    paths = [p for estimator, run in runs.items()
             for p in write_outputs(run, out / estimator, figures=False)]  # fmt: skip

    def write(folder: Path) -> list[Path]:
        (folder / "fidelity.md").write_text(fidelity_markdown(result))
        (folder / "fidelity.json").write_text(json.dumps(result, indent=1) + "\n")
        return [folder / "fidelity.md", folder / "fidelity.json"]

    return paths + publish(out, write, "fidelity.json", ("fidelity.*",))


def _f(value: float | None, digits: int = 3) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def _step_table(rows: list[dict], by: str) -> list[str]:
    lines = [
        f"| {by} | component | steps s / c | bias s / c | spread s / c | KS D | KS p |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not (r["n_surrogate"] or r["n_camera"]):
            continue
        p = r["ks_p_value"]
        lines.append(
            f"| {r[by]} | {r['component']} | {r['n_surrogate']} / {r['n_camera']} | "
            f"{_f(r['bias_surrogate'])} / {_f(r['bias_camera'])} | "
            f"{_f(r['spread_surrogate'])} / {_f(r['spread_camera'])} | "
            f"{_f(r['ks_distance'], 2)} | {'' if p is None else f'{p:.1g}'} |"
        )
    return lines


def fidelity_markdown(result: dict) -> str:
    """The comparison as Markdown (``fidelity.md``)."""
    wall = ", ".join(f"{e} {s / 60:.1f} min" for e, s in result["wall_s"].items())
    lines = [
        f"# Surrogate fidelity: condition `{result['condition']}`",
        "",
        f"{result['calibration_runs']} calibration runs (nominal collector), "
        f"{result['trials']} trials per method, {result['certify_runs']} certification runs, "
        f"seed {result['seed']}; wall time {wall}. s = surrogate, c = camera.",
        "",
        "## Per-step errors x - x_hat on the calibration runs, by risk group of h(x)",
        "",
        *_step_table(result["steps_by_group"], "group"),
        "",
        "## The same by |phi| band of x (rad)",
        "",
        *_step_table(result["steps_by_phi_band"], "band"),
        "",
        "KS p treats the steps as independent (they are correlated within a run): it "
        "overstates the evidence; the distance D does not depend on it.",
        "",
        "## Trajectory scores by risk group of h(x_hat)",
        "",
        "| group | visits s / c | median s / c | p90 s / c | max s / c | quantile s / c |",
        "|---|---|---|---|---|---|",
    ]
    for s, c in zip(*result["trajectory_scores"].values(), strict=True):
        lines.append(
            f"| {s['group']} | {s['visits']} / {c['visits']} | {_f(s['median'])} / "
            f"{_f(c['median'])} | {_f(s['p90'])} / {_f(c['p90'])} | {_f(s['max'])} / "
            f"{_f(c['max'])} | {_f(s['quantile']) or 'inf'} / {_f(c['quantile']) or 'inf'} |"
        )
    lines += [
        "",
        "## Methods",
        "",
        "| method | success s / c | failures s / c | mean margin s / c | validity s / c |",
        "|---|---|---|---|---|",
    ]
    model, camera = result["results"]["surrogate"], result["results"]["camera"]
    for m in model:
        a, b = model[m], camera[m]

        def causes(entry: dict) -> str:
            return ", ".join(f"{k} {v}" for k, v in entry["failure_causes"].items() if v)

        lines.append(
            f"| {m} | {a['success_rate']:.2f} / {b['success_rate']:.2f} | {causes(a)} / "
            f"{causes(b)} | {_f(a['mean_margin'])} / {_f(b['mean_margin'])} | "
            f"{a['validity'] or ''} / {b['validity'] or ''} |"
        )
    return "\n".join(lines) + "\n"
