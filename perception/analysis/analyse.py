"""The whole analysis: records, fit, per-group comparison, figures and files."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from lf_env.config import WorldConfig
from lf_env.safe_set import min_barrier, risk_group
from perception import fit as F
from perception.analysis.figures import plot_all
from perception.analysis.provenance import fitted_to
from perception.analysis.runs import (
    range_study,
    run_closed_loop,
    run_static,
    surrogate_closed_loop,
)
from perception.analysis.surrogate_fit import fit_surrogate
from perception.analysis.tables import (
    TAU,
    comparison_markdown,
    diagnostics,
    group_table,
    json_ready,
)

__all__ = ["analyse"]


def analyse(
    out: str | Path,
    episodes: int = 30,
    seed: int = 1000,
    static: int = 0,
    terminate: bool = True,
    weights: str | None = None,
    bearing: str = "net",
    surrogate_episodes: int = 200,
    progress: bool = True,
    range_renders: int = 0,
    control_on: str = "estimate",
    reuse: bool = False,
    pipeline_preset: str = "improved_range",
    scene: str | None = None,
    detector: str | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Run the whole analysis (see the module docstring) and write its files to ``out``.

    ``pipeline_preset`` names the pipeline (:data:`perception.pipeline.PIPELINE_PRESETS`);
    ``bearing``, ``weights`` and ``detector`` override its bearing estimator, network
    weights and detector; ``scene`` is the scene style (:class:`lf_env.bullet.SceneConfig`,
    None: the default; the surrogate presets are fits of the default scene, detector and
    weights). The surrogate is fitted with the estimator's structure fixed: a z-depth range
    (``range_z_depth``) when the pipeline does not convert by cos(phi_hat), and bearing
    classes of half a pixel (``2 * width_px``) for the box-centre bearing.

    The result's ``"fitted_to"`` records what the fit was made on
    (:func:`perception.analysis.provenance.fitted_to`, with ``command`` as the command
    line) and ``"sensor"`` is the fitted :class:`lf_env.config.SensorConfig`.
    """
    from lf_env.bullet import RenderConfig, SceneConfig
    from perception.pipeline import PIPELINE_PRESETS, PerceptionPipeline

    if pipeline_preset not in PIPELINE_PRESETS:
        raise ValueError(
            f"unknown pipeline preset {pipeline_preset!r}; expected one of "
            f"{sorted(PIPELINE_PRESETS)}"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = replace(PIPELINE_PRESETS[pipeline_preset], bearing=bearing, weights=weights)
    if detector is not None:
        config = replace(config, detector=detector)
    render = RenderConfig() if scene is None else RenderConfig(scene=SceneConfig(style=scene))
    world = WorldConfig(terminate_on_violation=terminate)
    bins = 2 * world.camera.width_px if bearing == "box" else world.sensor.num_bearing_bins
    world = replace(
        world,
        sensor=replace(world.sensor, range_z_depth=not config.euclidean, num_bearing_bins=bins),
    )
    pipeline = PerceptionPipeline(world.camera, config)
    if reuse and (out / "records.npz").is_file():
        real = dict(np.load(out / "records.npz"))
        stat = dict(np.load(out / "static.npz")) if (out / "static.npz").is_file() else None
    else:
        real = run_closed_loop(
            episodes, seed, world, pipeline, render, progress=progress, control_on=control_on
        )
        stat = run_static(static, seed + 7, world, pipeline, render) if static > 0 else None
        np.savez(out / "records.npz", **real)
        if stat is not None:
            np.savez(out / "static.npz", **stat)

    # --- fit on the detected steps (closed loop + static sweep)
    xs, fr, det = [real["x_true"]], [real["fresh"]], [real["valid"]]
    if stat is not None:
        xs.append(stat["x_true"])
        fr.append(stat["fresh"])
        det.append(stat["valid"])
    fitted, fit_info = fit_surrogate(
        real, np.concatenate(xs), np.concatenate(fr), np.concatenate(det), world
    )
    ep, valid = real["episode"], real["valid"]
    base = world.sensor
    bfit = F.BearingFit(**fit_info["bearing"])
    x_all, fresh_all = np.concatenate(xs), np.concatenate(fr)

    # --- per-group comparison
    score_real = F.scores(real["x_true"], real["x_hat"])
    group_real = risk_group(min_barrier(real["x_hat"], world.safe_set)[0], TAU)
    compare = {"real pipeline": (score_real, group_real)}
    tables = {"real pipeline": group_table(score_real, group_real, ep)}
    for name, sens in (("surrogate default (replay)", base), ("surrogate fitted (replay)", fitted)):
        held, _, _ = F.replay_surrogate(
            real["x_true"],
            real["heading_own"],
            real["heading_pred"],
            ep,
            sens,
            world.safe_set,
            seed=2,
        )
        s, g = F.scores(real["x_true"], held), risk_group(min_barrier(held, world.safe_set)[0], TAU)
        compare[name] = (s, g)
        tables[name] = group_table(s, g, ep)
    cl = surrogate_closed_loop(surrogate_episodes, seed, world, fitted)
    s, g = (
        F.scores(cl["x_true"], cl["x_hat"]),
        risk_group(min_barrier(cl["x_hat"], world.safe_set)[0], TAU),
    )
    compare["surrogate fitted (own closed loop)"] = (s, g)
    tables["surrogate fitted (own closed loop)"] = group_table(s, g, cl["episode"])
    plot_all(out, real, group_real, score_real, stat, compare, world)

    diag = diagnostics(x_all, fresh_all, np.isfinite(fresh_all[:, 0]), world, bfit.half_width_m)
    if range_renders > 0:
        diag["range_study"] = range_study(range_renders, seed + 11, world, pipeline, render)
    fields = (
        "leader_half_width_m",
        "bearing_noise_rad",
        "bearing_noise_cut_rad",
        "misclass_prob",
        "misclass_prob_cut",
        "range_noise_m",
        "range_noise_quad",
        "range_bias_cut",
        "range_z_depth",
        "range_bias_m",
        "num_bearing_bins",
        "detect_min_visible",
        "correlation",
    )
    result = {
        "sensor_config": {f: getattr(fitted, f) for f in fields},
        "default_sensor_config": {f: getattr(base, f) for f in fields},
        "fit": fit_info,
        "diagnostics": diag,
        "run": {
            "episodes": episodes,
            "seed": seed,
            "static": static,
            "terminate_on_violation": terminate,
            "control_on": control_on,
            "bearing": bearing,
            "pipeline_preset": pipeline_preset,
            "pipeline": {k: str(v) for k, v in vars(config).items()},
            "weights": str(weights) if weights else "shipped",
            "steps": int(len(ep)),
            "detected_fraction": float(np.mean(valid)),
            "terminated_episodes": int(np.sum(real["terminated"])),
            "steps_per_second": float(real["steps_per_second"]),
        },
    }
    sizes = {"episodes": episodes, "static": static, "range_renders": range_renders}
    sizes["surrogate_episodes"] = surrogate_episodes
    result["fitted_to"] = fitted_to(
        world,
        render,
        config,
        pipeline_preset,
        command or "perception.analysis.analyse",
        seed,
        sizes,
    )
    (out / "fitted_sensor_config.json").write_text(json.dumps(json_ready(result), indent=2) + "\n")
    (out / "comparison.json").write_text(json.dumps(json_ready(tables), indent=2) + "\n")
    (out / "comparison.md").write_text(comparison_markdown(tables))
    return {"result": result, "tables": tables, "sensor": fitted}
