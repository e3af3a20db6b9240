"""Per-group statistics of the scores, the markdown table and the error diagnostics.

Groups are those of the paper's Mondrian taxonomy on h(x_hat) (tau: lf_env.paper).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lf_env import paper
from lf_env.config import WorldConfig
from lf_env.sensors import visibility

__all__ = ["GROUP_NAMES", "TAU", "comparison_markdown", "diagnostics", "group_table", "json_ready"]

TAU = paper.RISK_THRESHOLDS
GROUP_NAMES = ("B1 high risk (h<0.1)", "B2 medium (0.1<=h<0.45)", "B3 low risk (h>=0.45)")


def group_table(score: np.ndarray, group: np.ndarray, episode: np.ndarray) -> list[dict[str, Any]]:
    """Per-group statistics of per-step scores and of trajectory-level maxima."""
    rows = []
    for g, name in enumerate(GROUP_NAMES):
        sel = group == g
        row: dict[str, Any] = {"group": name, "steps": int(sel.sum())}
        if sel.any():
            s = score[sel]
            row.update(
                mean=float(s.mean()),
                median=float(np.median(s)),
                p90=float(np.quantile(s, 0.9)),
                p99=float(np.quantile(s, 0.99)),
                max=float(s.max()),
            )
            traj = [score[sel & (episode == e)].max() for e in np.unique(episode[sel])]
            row.update(
                trajectories=len(traj),
                traj_max_median=float(np.median(traj)),
                traj_max_p90=float(np.quantile(traj, 0.9)),
            )
        rows.append(row)
    return rows


def comparison_markdown(tables: dict[str, list[dict]]) -> str:
    lines = [
        f"Per-step scores ||x - x_hat|| by risk group of h(x_hat), tau = {TAU}; "
        "traj max = per-trajectory maximum in the group (the conformal score).",
        "",
        "| source | group | steps | mean | median | p90 | p99 | max | traj | traj max "
        "median | traj max p90 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for source, rows in tables.items():
        for r in rows:
            if r["steps"] == 0:
                lines.append(f"| {source} | {r['group']} | 0 | | | | | | | | |")
                continue
            lines.append(
                f"| {source} | {r['group']} | {r['steps']} | {r['mean']:.3f} | "
                f"{r['median']:.3f} | {r['p90']:.3f} | {r['p99']:.3f} | {r['max']:.3f} | "
                f"{r['trajectories']} | {r['traj_max_median']:.3f} | {r['traj_max_p90']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def diagnostics(
    x: np.ndarray, fresh: np.ndarray, valid: np.ndarray, world: WorldConfig, half_width_m: float
) -> dict[str, Any]:
    """Is the error heteroscedastic the way docs/conventions.md §9 says? (inward bias when cut,
    larger spread near the edge, range noise growing with L^2)."""
    psi = world.safe_set.psi_max_rad
    _, frac = visibility(x, psi, half_width_m)
    v = valid & np.isfinite(fresh[:, 2])
    e_phi = (fresh[:, 2] - x[:, 2]) * np.sign(x[:, 2])  # < 0: toward the image centre
    cut = v & (frac < 1.0)
    full = v & (frac >= 1.0)
    out: dict[str, Any] = {}
    for name, sel in (("fully_visible", full), ("cut", cut)):
        if sel.sum() > 0:
            out[f"bearing_{name}"] = {
                "n": int(sel.sum()),
                "mean_outward_error_rad": float(e_phi[sel].mean()),
                "std_rad": float((fresh[sel, 2] - x[sel, 2]).std()),
                "mean_abs_rad": float(np.abs(fresh[sel, 2] - x[sel, 2]).mean()),
            }
    e_l = fresh[:, 0] - x[:, 0]
    bands = []
    for lo, hi in ((0.3, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.5)):
        sel = full & (x[:, 0] >= lo) & (x[:, 0] < hi)
        if sel.sum() > 5:
            bands.append(
                {
                    "L": [lo, hi],
                    "n": int(sel.sum()),
                    "mean_m": float(e_l[sel].mean()),
                    "std_m": float(e_l[sel].std()),
                }
            )
    out["range_by_L_fully_visible"] = bands
    if cut.sum() > 0:
        out["range_cut_mean_rel_error"] = float(np.mean(e_l[cut] / x[cut, 0]))
    return out


def json_ready(obj):
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
