"""lf-bench's figures, as PNG: the reproduction's (paper Figs. sim1, sim1_ts, Mondrian,
quantile-comp, heteroscedastic) and the suite's (success heatmap, margin against tracking
error, score distributions by risk group, test-trial coverage against its target)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lf_env.geometry import wrap_angle
from lf_env.safe_set import barriers

__all__ = ["write_figures", "write_suite_figures"]

_COLOURS = {
    "no_filter": "0.5", "nominal": "tab:red", "global_low": "tab:orange",
    "global_high": "tab:purple", "mondrian": "tab:brown", "risk_aware": "tab:green",
    "risk_aware_barrier": "tab:olive", "risk_aware_per_barrier": "tab:cyan",
    "risk_aware_closed_loop": "tab:pink", "risk_aware_certified": "tab:gray",
    "risk_aware_barrier_certified": "darkgoldenrod", "oracle": "tab:blue",
}  # fmt: skip
_REGIME_COLOURS = ("#d9f2d9", "#ffe5c2", "#ffd0d0")
_GROUP_NAMES = ("high risk", "medium risk", "low risk")
_GROUP_COLOURS = ("tab:purple", "tab:orange", "tab:green")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    tmp.replace(path)
    _plt().close(fig)
    return path


def fig_success(summary: dict, out: Path) -> Path:
    """Fig. sim1: success rate (95 % CI), tracking errors (successful runs), mean margin."""
    plt = _plt()
    methods = list(summary)
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    x = np.arange(len(methods))
    colours = [_COLOURS.get(m, "k") for m in methods]
    rate = [summary[m]["success_rate"] for m in methods]
    ci = np.array([summary[m]["success_ci95"] for m in methods])
    axes[0].bar(x, rate, color=colours)
    err = np.maximum(0.0, [np.subtract(rate, ci[:, 0]), ci[:, 1] - np.asarray(rate)])
    axes[0].errorbar(x, rate, yerr=err, fmt="none", ecolor="k")
    axes[0].set_ylim(0, 1.05)
    axes[0].set_title("success rate (95% CI)")
    for ax, key, title in (
        (axes[1], "e_L", "distance error e_L [m]*"),
        (axes[2], "e_alpha", "bearing error e_alpha [rad]*"),
    ):
        mean = [summary[m][f"{key}_mean"] or np.nan for m in methods]
        std = [summary[m][f"{key}_std"] or 0.0 for m in methods]
        ax.bar(x, mean, yerr=std, color=colours, capsize=3)
        ax.set_title(title)
    margin = [summary[m]["mean_margin"] or 0.0 for m in methods]
    axes[3].bar(x, margin, color=colours)
    axes[3].set_title("mean conformal margin q~")
    for ax in axes:
        ax.set_xticks(x, methods, rotation=35, ha="right", fontsize=8)
    fig.text(
        0.5, -0.12, "* over successful trials only (survivorship bias)", ha="center", fontsize=8
    )
    return _save(fig, out / "fig_sim1_success.png")


def _shade_regimes(ax, regime_t: np.ndarray, dt_s: float) -> None:
    t = np.arange(len(regime_t)) * dt_s
    start = 0
    for k in range(1, len(regime_t) + 1):
        if k == len(regime_t) or regime_t[k] != regime_t[start]:
            ax.axvspan(
                t[start], t[min(k, len(t) - 1)], color=_REGIME_COLOURS[int(regime_t[start])], lw=0
            )
            start = k


def fig_timeseries(rollout, row_methods, table, out: Path) -> Path:
    """Fig. sim1_ts: mean e_L, e_alpha and q~ over successful trials, regimes shaded."""
    plt = _plt()
    r = rollout
    methods = list(dict.fromkeys(row_methods))
    row_methods = np.asarray(row_methods)
    t = np.arange(r.x_true.shape[0]) * r.dt_s
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    regime_t = np.round(np.median(r.regime, axis=1)).astype(int)
    for ax in axes:
        _shade_regimes(ax, regime_t, r.dt_s)
    e = r.x_true[..., :2] - r.setpoint[:, :, None, :]
    for m in methods:
        rows = np.flatnonzero((row_methods == m) & table.success)
        if rows.size == 0:
            continue
        c = _COLOURS.get(m, "k")
        axes[0].plot(t, np.abs(e[:, rows][..., 0]).mean((1, 2)), color=c, label=m, lw=1.2)
        axes[1].plot(t, np.abs(wrap_angle(e[:, rows][..., 1])).mean((1, 2)), color=c, lw=1.2)
        q = r.margin[:, rows].reshape(len(t), -1)
        seen = np.isfinite(q)
        if seen.any():
            total = np.where(seen, q, 0.0).sum(-1)
            count = seen.sum(-1)
            mean_q = np.where(count > 0, total / np.maximum(count, 1), np.nan)
            axes[2].plot(t, mean_q, color=c, lw=1.2)
    axes[0].set_ylabel("|e_L| [m]")
    axes[1].set_ylabel("|e_alpha| [rad]")
    axes[2].set_ylabel("margin q~")
    axes[2].set_xlabel("time [s]  (shading: intended regime low / medium / high)")
    axes[0].legend(fontsize=8, ncol=4, loc="upper left")
    axes[0].set_title("mean over successful trials (survivorship bias)")
    return _save(fig, out / "fig_sim1_ts.png")


def fig_mondrian(margin_source, safe_set, out: Path) -> Path:
    """Fig. Mondrian: the risk-aware margin over the camera FOV (top view, camera frame)."""
    plt = _plt()
    dist = np.linspace(safe_set.d_min_m, safe_set.d_max_m, 160)
    phi = np.linspace(-safe_set.psi_max_rad, safe_set.psi_max_rad, 160)
    dd, pp = np.meshgrid(dist, phi)
    x = np.stack([dd, np.zeros_like(dd), pp], -1)
    h = barriers(x.reshape(-1, 3), safe_set).min(-1)
    q, _ = margin_source.margin(h)
    q = q.reshape(dd.shape)
    fig, ax = plt.subplots(figsize=(6, 5))
    mesh = ax.pcolormesh(dd * np.cos(pp), dd * np.sin(pp), q, cmap="RdYlGn_r", shading="auto")
    fig.colorbar(mesh, ax=ax, label="q~(h(x))")
    ax.plot([0], [0], "k^", ms=10)
    ax.set_aspect("equal")
    ax.set_xlabel("ahead of the camera [m]")
    ax.set_ylabel("left [m]")
    ax.set_title("risk-aware conformal margin over the FOV")
    return _save(fig, out / "fig_mondrian_fov.png")


def fig_quantile_comparison(margins: dict, thresholds, out: Path) -> Path:
    """Fig. quantile-comp: q~ against h for each margin method (follower 1)."""
    plt = _plt()
    h = np.linspace(-0.05, 0.9, 800)
    fig, ax = plt.subplots(figsize=(7, 4))
    for m, srcs in margins.items():
        q, _ = srcs[0].margin(h)
        colour, label = _COLOURS.get(m, "k"), m
        if np.ndim(q) == 2:  # one margin per barrier: range (h1, h2) and bearing (h3, h4)
            ax.plot(h, q[:, 0], color=colour, ls="--", label=f"{m} (range)")
            q, label = q[:, -1], f"{m} (bearing)"
        ax.plot(h, q, color=colour, label=label, lw=2 if m == "risk_aware" else 1.2)
    for tau in thresholds:
        ax.axvline(tau, color="k", ls=":", lw=0.8)
    ax.set_xlabel("h(x_hat) = min barrier")
    ax.set_ylabel("margin q~")
    ax.legend(fontsize=8)
    ax.set_title("smooth risk-aware margin vs global bounds (dotted: tau)")
    return _save(fig, out / "fig_quantile_comp.png")


def fig_heteroscedastic(pairs, safe_set, thresholds, out: Path) -> Path:
    """Fig. heteroscedastic: per-step and trajectory-level score distributions per group."""
    plt = _plt()
    trues, ests = pairs
    tau = np.asarray(thresholds)
    per_step = [[] for _ in range(len(tau) + 1)]
    traj = [[] for _ in range(len(tau) + 1)]
    for x, xh in zip(trues, ests, strict=True):
        if len(x) == 0:
            continue
        g = np.searchsorted(tau, barriers(xh, safe_set).min(-1), side="right")
        err = np.linalg.norm(x - xh, axis=-1)
        for r in np.unique(g):
            per_step[r].append(err[g == r])
            traj[r].append(err[g == r].max())
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for r in range(len(tau) + 1):
        label = _GROUP_NAMES[r] if len(tau) == 2 else f"group {r}"
        if per_step[r]:
            axes[0].hist(
                np.concatenate(per_step[r]),
                bins=60,
                density=True,
                histtype="step",
                lw=1.5,
                label=label,
            )
        if traj[r]:
            axes[1].hist(
                traj[r],
                bins=40,
                density=True,
                histtype="step",
                lw=1.5,
                label=f"{label} (n={len(traj[r])})",
            )
    axes[0].set_title("per-step score |x - x_hat| by group of h(x_hat)")
    axes[1].set_title("trajectory-level score (max in group)")
    for ax in axes:
        ax.set_xlabel("score")
        ax.legend(fontsize=8)
    return _save(fig, out / "fig_heteroscedastic.png")


def write_figures(run, out: Path) -> list[Path]:
    """All figures of a finished run into ``out``; returns the paths."""
    out = Path(out)
    paths = [
        fig_success(run.summary, out),
        fig_timeseries(run.trials, run.row_methods, run.table, out),
        fig_quantile_comparison(run.calibrations.by_method, run.config.thresholds, out),
        fig_heteroscedastic(run.calibrations.pairs[0], run.safe_set, run.config.thresholds, out),
    ]
    if "risk_aware" in run.calibrations.by_method:
        paths.append(fig_mondrian(run.calibrations.by_method["risk_aware"][0], run.safe_set, out))
    return paths


def fig_success_heatmap(result: dict, out: Path) -> Path:
    """Success rate of every method (rows) on every condition (columns)."""
    plt = _plt()
    conds = list(result["conditions"])
    methods = list(next(iter(result["conditions"].values()))["methods"])
    rate = np.array([[result["conditions"][c]["methods"][m]["success_rate"] for c in conds]
                     for m in methods])  # fmt: skip
    fig, ax = plt.subplots(figsize=(1.2 + 1.05 * len(conds), 0.9 + 0.42 * len(methods)))
    im = ax.imshow(rate, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
    ax.set_xticks(range(len(conds)), conds, rotation=35, ha="right")
    ax.set_yticks(range(len(methods)), methods)
    for i in range(len(methods)):
        for j in range(len(conds)):
            ax.text(j, i, f"{rate[i, j]:.2f}", ha="center", va="center", fontsize=8)
    fig.colorbar(im, ax=ax, label="success rate")
    ax.set_title("success rate by method and condition")
    return _save(fig, out / "fig_suite_success.png")


def _grid(n: int):
    cols = min(3, n)
    return math.ceil(n / cols), cols


def fig_margin_tracking(result: dict, out: Path) -> Path:
    """Per condition: each method's mean margin against its distance-tracking error (over its
    successful trials; a method that never succeeds has no point)."""
    plt = _plt()
    conds = list(result["conditions"])
    rows, cols = _grid(len(conds))
    fig, axes = plt.subplots(rows, cols, figsize=(4.3 * cols, 3.4 * rows), squeeze=False)
    for ax, c in zip(axes.flat, conds, strict=False):
        for m, e in result["conditions"][c]["methods"].items():
            if e["mean_margin"] is None or e["e_L_mean"] is None:
                continue
            ax.scatter(e["mean_margin"], e["e_L_mean"], color=_COLOURS.get(m, "k"), s=40,
                       marker="o" if e["success_rate"] >= 0.9 else "x", label=m)  # fmt: skip
        ax.set_title(c, fontsize=9)
        ax.set_xlabel("mean margin q~")
        ax.set_ylabel("e_L [m] (successful trials)")
    for ax in list(axes.flat)[len(conds) :]:
        ax.axis("off")
    handles, labels = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=8)
    fig.suptitle("margin against tracking (o: success >= 0.9, x: below)")
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    return _save(fig, out / "fig_suite_margin_tracking.png")


def fig_scores(result: dict, out: Path) -> Path:
    """Per condition: the collector's per-step and trajectory-level scores by risk group."""
    plt = _plt()
    cells = result["_cells"]
    conds = list(result["conditions"])
    fig, axes = plt.subplots(len(conds), 2, figsize=(10, 2.2 * len(conds)), squeeze=False)
    for i, c in enumerate(conds):
        mine = [cell for cell in cells if cell["condition"] == c]
        groups = len(mine[0]["scores"]["trajectory"])
        for j, key in enumerate(("per_step", "trajectory")):
            data = [np.concatenate([np.asarray(cell["scores"][key][r], float) for cell in mine])
                    for r in range(groups)]  # fmt: skip
            names = _GROUP_NAMES if groups == 3 else [f"group {r}" for r in range(groups)]
            keep = [(d, n) for d, n in zip(data, names, strict=True) if d.size]
            ax = axes[i, j]
            if keep:
                ax.boxplot([d for d, _ in keep], orientation="horizontal", showfliers=False)
                ax.set_yticks(range(1, len(keep) + 1), [n for _, n in keep], fontsize=8)
            ax.set_title(f"{c}: {'per-step' if j == 0 else 'trajectory-level'} score",
                         fontsize=9)  # fmt: skip
    for ax in axes[-1]:
        ax.set_xlabel("||x - x_hat||")
    fig.tight_layout()
    return _save(fig, out / "fig_suite_scores.png")


def fig_coverage(result: dict, out: Path) -> Path:
    """Per condition: every calibrated method's test-trial coverage in each group (follower
    1, pooled over the seeds) with its 95 % Clopper–Pearson band, against its target 1 -
    delta_r (a black tick); red where the one-sided binomial test puts it below target."""
    from safety_filters.conformal.ranks import clopper_pearson_lower, clopper_pearson_upper

    plt = _plt()
    conds = list(result["conditions"])
    rows, cols = _grid(len(conds))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.6 * rows), squeeze=False)
    for ax, c in zip(axes.flat, conds, strict=False):
        methods = [(m, e) for m, e in result["conditions"][c]["methods"].items()
                   if e.get("coverage_test")]  # fmt: skip
        for x, (_, e) in enumerate(methods):
            tests = e["coverage_test"][0]
            for k, t in enumerate(tests):
                pos = x + (k - (len(tests) - 1) / 2) * 0.22
                ax.plot([pos - 0.09, pos + 0.09], [t["target"]] * 2, color="k", lw=1.2)
                if not t["n"]:
                    continue
                rate = t["covered"] / t["n"]
                lo = float(clopper_pearson_lower(t["covered"], t["n"], 0.975))
                hi = float(clopper_pearson_upper(t["covered"], t["n"], 0.975))
                colour = "tab:red" if t["below"] else _GROUP_COLOURS[k % len(_GROUP_COLOURS)]
                ax.errorbar(pos, rate, yerr=[[rate - lo], [hi - rate]], fmt="o", ms=3,
                            color=colour, capsize=2, lw=1)  # fmt: skip
        ax.set_xticks(range(len(methods)), [m for m, _ in methods], rotation=40, ha="right",
                      fontsize=7)  # fmt: skip
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(c, fontsize=9)
        ax.set_ylabel("test-trial coverage")
    for ax in list(axes.flat)[len(conds) :]:
        ax.axis("off")
    fig.suptitle(
        "coverage on the test trials per group (left to right: high, medium, low risk; one "
        "point for a global bound), 95% bands; tick: target; red: below target (p < 0.01)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _save(fig, out / "fig_suite_coverage.png")


def write_suite_figures(result: dict, out: Path) -> list[Path]:
    """The four figures of a suite result into ``out``; returns the paths."""
    out = Path(out)
    return [fig_success_heatmap(result, out), fig_margin_tracking(result, out),
            fig_scores(result, out), fig_coverage(result, out)]  # fmt: skip
