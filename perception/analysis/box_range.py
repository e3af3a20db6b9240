"""Why the paper's box range goes wrong: L_hat - L by |phi| and range band, and its parts.

``python -m perception.analysis.box_range --out results/box_range [--n 3000]``

The paper's range is the mean depth of the valid pixels inside the detector's whole box,
as z-depth, with no offset (``PIPELINE_PRESETS["paper"]``). For renders of a follower
behind its leader (on the track, the leader at a chain-like relative state across and
just beyond the FOV), in each scene style, this splits ``L_hat - L`` into

* ``axis``: ``L cos(phi) - L``, the z-depth's shortfall off the optical axis;
* ``surface``: the mean z-depth of the leader's own pixels in the box minus
  ``L cos(phi)``: its visible surface lies nearer than its centre;
* ``background``: the box's mean minus its leader pixels' mean: pixels of whatever is
  behind (or below) the leader around its mast and wheels, and their share of the box's
  valid pixels (``background_fraction``);

and tabulates them per |phi| band and range band (``box_range.json``, ``box_range.md``),
with a figure of the error against the background fraction (``box_range.png``) and a few
frames with their box and background pixels (``box_range_frames.png``).

``--records DIR/records.npz`` (the closed-loop records of ``python -m perception.analysis
--pipeline paper``) adds, per risk group of h(x_hat), the trajectory maxima of the
conformal score ||x - x_hat|| and of its range and angle parts (:func:`score_parts`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from lf_env.config import WorldConfig

__all__ = [
    "PHI_BANDS",
    "RANGE_BANDS",
    "box_range_records",
    "box_range_tables",
    "main",
    "score_parts",
]

#: |phi| bands (rad): inside the FOV in four, and beyond its edge (psi_max = 0.76).
PHI_BANDS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.76), (0.76, 1.1))
#: Range bands (m).
RANGE_BANDS = ((0.3, 1.0), (1.0, 2.0), (2.0, 3.2))


def box_range_records(
    n: int, seed: int, style: str, world: WorldConfig | None = None
) -> dict[str, np.ndarray]:
    """Render ``n`` views in scene ``style`` and run the paper's pipeline on them.

    Returns:
        Per view: ``x`` ``[n, 3]`` true state; ``valid`` detected with valid depth;
        ``l_hat`` the paper's range; ``z_leader`` mean z-depth of the leader's pixels in
        the box; ``background_fraction`` of the box's valid pixels; ``rgb`` ``[n, H, W, 3]``,
        ``depth`` ``[n, H, W]``, ``mask`` (the leader's pixels), ``boxes`` ``[n, 4]``.
    """
    from lf_env.bullet import CameraRig, RenderConfig, SceneConfig
    from perception.dataset import SamplingConfig, leader_pose_from_relative, sample_poses
    from perception.pipeline import PIPELINE_PRESETS, PerceptionPipeline

    world = world or WorldConfig()
    rng = np.random.default_rng(seed)
    psi = world.safe_set.psi_max_rad
    poses, _ = sample_poses(rng, n, world, SamplingConfig())
    x = np.stack(
        [
            rng.uniform(0.3, 3.2, n),
            rng.uniform(-1.0, 1.0, n),
            rng.choice([-1.0, 1.0], n) * rng.uniform(0.0, psi + 0.25, n),
        ],
        axis=1,
    )
    poses[:, 0] = leader_pose_from_relative(poses[:, 1], x, world.camera.offset_m)
    rig = CameraRig(world, RenderConfig(scene=SceneConfig(style=style)))
    h, w = world.camera.height_px, world.camera.width_px
    rgb = np.empty((n, h, w, 3), np.uint8)
    depth = np.empty((n, h, w), np.float32)
    mask = np.empty((n, h, w), bool)
    try:
        for i in range(n):
            rig.new_episode(rng)
            frame = rig.capture(poses[i], rng, masks=True)[0]
            rgb[i], depth[i], mask[i] = frame.rgb, frame.depth, frame.mask
    finally:
        rig.close()
    pipeline = PerceptionPipeline(world.camera, PIPELINE_PRESETS["paper"])
    res = pipeline.run(rgb, depth, poses[:, 1, 2], poses[:, 0, 2])
    u = np.arange(w)[None, None, :]
    v = np.arange(h)[None, :, None]
    b = res.boxes[:, :, None, None]
    inside = (u >= b[:, 0]) & (u < b[:, 2]) & (v >= b[:, 1]) & (v < b[:, 3])
    measured = inside & (depth > 0)
    leader = measured & mask
    count = measured.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        z_leader = (depth * leader).sum(axis=(1, 2)) / leader.sum(axis=(1, 2))
        background = 1.0 - leader.sum(axis=(1, 2)) / count
    return {
        "x": x,
        "valid": res.valid & (leader.sum(axis=(1, 2)) > 0),
        "l_hat": res.x_hat[:, 0],
        "z_leader": z_leader,
        "background_fraction": background,
        "rgb": rgb,
        "depth": depth,
        "mask": mask,
        "boxes": res.boxes,
    }


def _parts(rec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``L_hat - L`` and its three parts (see the module docstring), per view."""
    ell, phi = rec["x"][:, 0], rec["x"][:, 2]
    on_axis = ell * np.cos(phi)
    return {
        "error": rec["l_hat"] - ell,
        "axis": on_axis - ell,
        "surface": rec["z_leader"] - on_axis,
        "background": rec["l_hat"] - rec["z_leader"],
        "background_fraction": rec["background_fraction"],
    }


def box_range_tables(rec: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per |phi| band and per range band (each over the other): the views, and the mean
    of each part, the median and 90th percentile of the error and of |error|."""
    parts = _parts(rec)
    ok = rec["valid"]
    ell, phi = rec["x"][:, 0], np.abs(rec["x"][:, 2])

    def row(sel: np.ndarray) -> dict[str, float]:
        sel = sel & ok
        out: dict[str, float] = {"n": int(sel.sum())}
        if not sel.any():
            return out
        for name, value in parts.items():
            out[f"{name}_mean"] = float(np.mean(value[sel]))
        err = parts["error"][sel]
        out["error_median"] = float(np.median(err))
        out["error_p90"] = float(np.quantile(err, 0.9))
        out["abs_error_p90"] = float(np.quantile(np.abs(err), 0.9))
        return out

    return {
        "views": int(ok.size),
        "detected": int(ok.sum()),
        "phi": {f"{lo:.2f}-{hi:.2f}": row((phi >= lo) & (phi < hi)) for lo, hi in PHI_BANDS},
        "range": {f"{lo:.1f}-{hi:.1f}": row((ell >= lo) & (ell < hi)) for lo, hi in RANGE_BANDS},
        "all": row(np.ones_like(ok)),
    }


def score_parts(records: dict[str, np.ndarray], world: WorldConfig | None = None) -> dict:
    """Per risk group of h(x_hat): the trajectories that visit it, and the median and 90th
    percentile over them of the maximum, over their steps in the group, of the score
    ``||x - x_hat||``, of ``|L_hat - L|`` and of ``||(alpha, phi) - (alpha_hat, phi_hat)||``
    (the conformal score of :mod:`safety_filters.conformal` and its two parts).

    Args:
        records: ``x_true``, ``x_hat`` ``[T, 3]`` and ``episode`` ``[T]`` of closed-loop
            runs (:func:`perception.analysis.run_closed_loop`).
    """
    from perception.analysis.tables import GROUP_NAMES, risk_group

    world = world or WorldConfig()
    x, xh, ep = records["x_true"], records["x_hat"], records["episode"]
    err = xh - x
    err[:, 1:] = (err[:, 1:] + np.pi) % (2 * np.pi) - np.pi
    parts = {
        "score": np.linalg.norm(err, axis=1),
        "range": np.abs(err[:, 0]),
        "angles": np.linalg.norm(err[:, 1:], axis=1),
    }
    group = risk_group(xh, world)
    out = {}
    for g, name in enumerate(GROUP_NAMES):
        row: dict[str, float] = {}
        in_g = (group == g) & np.isfinite(parts["score"])
        runs = np.unique(ep[in_g])
        row["trajectories"] = int(runs.size)
        for part, value in parts.items():
            if runs.size:
                peak = np.array([value[in_g & (ep == e)].max() for e in runs])
                row[f"{part}_median"] = float(np.median(peak))
                row[f"{part}_p90"] = float(np.quantile(peak, 0.9))
        out[name] = row
    return out


def _markdown(tables: dict[str, dict[str, Any]]) -> str:
    cols = ("n", "error_mean", "error_median", "error_p90", "abs_error_p90", "axis_mean")
    cols += ("surface_mean", "background_mean", "background_fraction_mean")
    lines = []
    for style, t in tables.items():
        lines += [f"## {style} scene ({t['detected']} of {t['views']} views detected)", ""]
        lines.append("| band | " + " | ".join(cols) + " |")
        lines.append("|---" * (len(cols) + 1) + "|")
        for kind, label in (("phi", "|phi| "), ("range", "L ")):
            for band, r in t[kind].items():
                cells = [
                    str(r[c]) if c == "n" else (f"{r[c]:.3f}" if c in r else "")
                    for c in cols
                ]  # fmt: skip
                lines.append(f"| {label}{band} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _figures(out: Path, records: dict[str, dict[str, np.ndarray]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(records), figsize=(5 * len(records), 3.8), sharey=True)
    for ax, (style, rec) in zip(np.atleast_1d(axes), records.items(), strict=True):
        p, ok = _parts(rec), rec["valid"]
        sc = ax.scatter(
            p["background_fraction"][ok], p["error"][ok], s=4, c=rec["x"][ok, 0], cmap="viridis"
        )
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(f"{style} scene: the paper's box range")
        ax.set_xlabel("background share of the box's depth pixels")
        ax.set_ylabel("L_hat - L (m)")
        fig.colorbar(sc, ax=ax, label="L (m)")
    fig.tight_layout()
    fig.savefig(out / "box_range.png", dpi=110)
    plt.close(fig)

    rec = records["realistic"]
    p, ok = _parts(rec), rec["valid"]
    # Four views: the largest errors at short and long range, and two typical ones.
    err = np.where(ok, p["error"], np.nan)
    near, far = ok & (rec["x"][:, 0] < 1.5), ok & (rec["x"][:, 0] >= 1.5)
    picks = [
        int(np.nanargmax(np.where(near, err, np.nan))),
        int(np.nanargmax(np.where(far, err, np.nan))),
        int(np.nanargmin(np.abs(np.where(near, err - np.nanmedian(err[near]), np.nan)))),
        int(np.nanargmin(np.abs(np.where(far, err - np.nanmedian(err[far]), np.nan)))),
    ]
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.2))
    for k, i in enumerate(picks):
        u0, v0, u1, v1 = rec["boxes"][i]
        shown = rec["rgb"][i].copy()
        inside = np.zeros(shown.shape[:2], bool)
        inside[int(v0) : int(v1), int(u0) : int(u1)] = True
        shown[inside & ~rec["mask"][i] & (rec["depth"][i] > 0)] = (255, 0, 255)
        axes[0, k].imshow(shown)
        axes[0, k].add_patch(
            plt.Rectangle((u0 - 0.5, v0 - 0.5), u1 - u0, v1 - v0, fill=False, ec="cyan")
        )
        x = rec["x"][i]
        axes[0, k].set_title(
            f"L {x[0]:.2f} m, phi {x[2]:+.2f}\nL_hat - L {p['error'][i]:+.2f} m, "
            f"background {p['background_fraction'][i]:.0%}",
            fontsize=9,
        )
        # The depth around the box, zoomed, on a scale from the leader's range.
        pad = max(4, int(0.5 * max(u1 - u0, v1 - v0)))
        r0, r1 = max(0, int(v0) - pad), min(shown.shape[0], int(v1) + pad)
        c0, c1 = max(0, int(u0) - pad), min(shown.shape[1], int(u1) + pad)
        crop = rec["depth"][i][r0:r1, c0:c1]
        im = axes[1, k].imshow(
            np.where(crop > 0, crop, np.nan), vmin=max(0.0, x[0] - 0.5), vmax=x[0] + 3.0
        )
        axes[1, k].add_patch(
            plt.Rectangle((u0 - c0 - 0.5, v0 - r0 - 0.5), u1 - u0, v1 - v0, fill=False, ec="red")
        )
        axes[1, k].set_title("depth around the box (white: no measurement)", fontsize=8)
        fig.colorbar(im, ax=axes[1, k], label="depth (m)", shrink=0.8)
        for ax in axes[:, k]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(
        "The paper's range on the realistic scene: the detector's box (cyan) and its depth "
        "pixels that are not the leader (magenta)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out / "box_range_frames.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m perception.analysis.box_range", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--n", type=int, default=3000, help="views per scene style")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--records",
        default=None,
        help="records.npz of 'python -m perception.analysis --pipeline paper': add the "
        "trajectory scores by risk group and their parts",
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records = {s: box_range_records(args.n, args.seed, s) for s in ("realistic", "primitive")}
    tables = {s: box_range_tables(r) for s, r in records.items()}
    command = f"python -m perception.analysis.box_range --n {args.n} --seed {args.seed}"
    record: dict[str, Any] = {"command": command, "scenes": tables}
    text = _markdown(tables)
    if args.records:
        record["scores"] = score_parts(dict(np.load(args.records)))
        record["records"] = str(args.records)
        text += "\n## trajectory maxima by risk group (closed loop, " + args.records + ")\n\n"
        text += "| group | trajectories | score median / p90 | range | angles |\n"
        text += "|---|---|---|---|---|\n"
        for name, r in record["scores"].items():
            cells = [
                f"{r[f'{p}_median']:.3f} / {r[f'{p}_p90']:.3f}" if f"{p}_median" in r else ""
                for p in ("score", "range", "angles")
            ]
            text += f"| {name} | {r['trajectories']} | " + " | ".join(cells) + " |\n"
    (out / "box_range.json").write_text(json.dumps(record, indent=2) + "\n")
    (out / "box_range.md").write_text(text)
    _figures(out, records)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
