"""Evaluate the real pipeline on held-out renders: bearing, range and detection, by band.

``python -m perception.evaluate --data DIR --out OUT [--detector net|hsv] [--weights W]``
on a dataset rendered ``--with-depth``; what the report holds: perception/README.md
("Datasets, training and evaluation").
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from perception.detector import PREDECESSOR_TYPES
from perception.metrics import detection_report, format_detection

__all__ = ["BANDS", "evaluate_pipeline", "main"]

#: |phi| bands (rad) of the report; the last lies beyond the FOV edge (psi_max = 0.76).
BANDS = (0.0, 0.2, 0.4, 0.6, 0.76, math.inf)


def _band_rows(x, x_hat, valid, phi_hat, visible, full_view, bins, psi) -> list[dict]:
    from perception.bearing_net import bin_of

    rows = []
    phi = x[:, 2]
    a = np.abs(phi)
    for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True):
        sel = (a >= lo) & (a < hi) & visible
        det = sel & valid
        err = phi_hat[det] - phi[det]
        correct = bin_of(phi_hat[det], psi, bins) == bin_of(phi[det], psi, bins)
        rng_err = np.abs(x_hat[det & full_view, 0] - x[det & full_view, 0])
        rows.append(
            {
                "band": [lo, hi if math.isfinite(hi) else None],
                "n": int(sel.sum()),
                "detected": float(np.mean(valid[sel])) if sel.any() else None,
                "accuracy": float(np.mean(correct)) if det.any() else None,
                "mae_rad": float(np.mean(np.abs(err))) if det.any() else None,
                "toward_centre_rad": float(-np.mean(err * np.sign(phi[det])))
                if det.any()
                else None,
                "range_mae_m": float(np.mean(rng_err)) if rng_err.size else None,
            }
        )
    return rows


def evaluate_pipeline(
    data_dir: str | Path, pipeline, min_visible_px: int = 4, batch: int = 512
) -> dict[str, Any]:
    """Run ``pipeline`` on the dataset and compute the report (see the module docstring).

    Returns:
        ``{"types": {type: {"bands": [...], "all": {...}}}, "detection": {type: report},
        "errors": {"phi": ..., "phi_hat": ..., "type": ..., "valid": ...},
        "seconds_per_image"}``.
    """
    from perception.dataset import load_dataset

    data_dir = Path(data_dir)
    rgb, labels, meta = load_dataset(data_dir)
    if not (data_dir / "depth.npy").is_file():
        raise FileNotFoundError(
            f"{data_dir / 'depth.npy'} not found: render the evaluation set with "
            f"`python -m perception.dataset --out {data_dir} --n 4000 --seed 99 --with-depth`"
        )
    depth = np.load(data_dir / "depth.npy", mmap_mode="r")
    n = rgb.shape[0]
    kinds = labels["type"].astype(np.int64)
    other = None
    if (data_dir / "seg.npy").is_file():
        from perception.train_detector import same_type_px

        other = same_type_px(np.load(data_dir / "seg.npy"), kinds, labels["visible_px"])
    x = labels["x"].astype(float)
    x_hat = np.full((n, 3), np.nan)
    valid = np.zeros(n, bool)
    boxes = np.full((n, 4), -1.0)
    t0 = time.perf_counter()
    for s in range(0, n, batch):
        sl = slice(s, s + batch)
        m = kinds[sl].size
        res = pipeline.run(
            np.asarray(rgb[sl]), np.asarray(depth[sl], np.float32), np.zeros(m), np.zeros(m),
            kinds[sl],
        )  # fmt: skip
        x_hat[sl], valid[sl], boxes[sl] = res.x_hat, res.valid, res.boxes
    seconds = (time.perf_counter() - t0) / n
    psi = float(meta["psi_max_rad"])
    bins = int(meta["num_classes"])
    visible = labels["visible_px"] >= min_visible_px
    # Fully in view: the mask box does not touch the image's left or right border.
    w = rgb.shape[2]
    mb = labels["mask_box"]
    full_view = (mb[:, 0] > 0) & (mb[:, 2] < w)
    out: dict[str, Any] = {
        "data": str(data_dir),
        "dataset": {k: meta.get(k) for k in ("command", "n", "seed", "scene")},
        "image_size": [int(rgb.shape[1]), int(rgb.shape[2])],
        "min_visible_px": min_visible_px,
        "seconds_per_image": seconds,
        "types": {},
        "detection": {},
    }
    for k, name in enumerate(PREDECESSOR_TYPES):
        sel = kinds == k
        if not sel.any():
            continue
        args = (x[sel], x_hat[sel], valid[sel], x_hat[sel, 2], visible[sel], full_view[sel])
        bands = _band_rows(*args, bins, psi)
        inside = _band_rows(
            x[sel], x_hat[sel], valid[sel], x_hat[sel, 2],
            visible[sel] & (np.abs(x[sel, 2]) < psi), full_view[sel], bins, psi,
        )  # fmt: skip
        out["types"][name] = {"bands": bands, "inside_fov": _pool(inside)}
        out["detection"][name] = detection_report(
            valid[sel],
            boxes[sel],
            mb[sel],
            labels["visible_px"][sel],
            x[sel],
            other_px=None if other is None else other[sel],
        )
    out["errors"] = {
        "phi": x[:, 2],
        "phi_hat": x_hat[:, 2],
        "type": kinds,
        "valid": valid & visible,
    }
    return out


def _pool(rows: list[dict]) -> dict[str, Any]:
    """The rows' figures pooled (weighted by their counts) over the bands."""
    n = sum(r["n"] for r in rows)
    out: dict[str, Any] = {"n": n}
    for key in ("detected", "accuracy", "mae_rad", "range_mae_m"):
        vals = [(r[key], r["n"]) for r in rows if r[key] is not None]
        tot = sum(c for _, c in vals)
        out[key] = sum(v * c for v, c in vals) / tot if tot else None
    return out


def markdown(report: dict[str, Any]) -> str:
    """The report's tables in Markdown."""

    def f(v, spec):
        return "n/a" if v is None else format(v, spec)

    lines = [
        f"Pipeline on {report['data']} ({report['image_size'][1]} x {report['image_size'][0]}),"
        f" {report['seconds_per_image'] * 1e3:.2f} ms per image.",
        "",
        "| predecessor | \\|phi\\| band (rad) | n | detected | bin accuracy | mean \\|err\\| (rad)"
        " | toward centre (rad) | range MAE, full view (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, rep in report["types"].items():
        for r in rep["bands"]:
            lo, hi = r["band"]
            band = f"[{lo:.2f}, {hi:.2f})" if hi is not None else f">= {lo:.2f}"
            lines.append(
                f"| {name} | {band} | {r['n']} | {f(r['detected'], '.3f')} | "
                f"{f(r['accuracy'], '.3f')} | {f(r['mae_rad'], '.4f')} | "
                f"{f(r['toward_centre_rad'], '+.4f')} | {f(r['range_mae_m'], '.3f')} |"
            )
        p = rep["inside_fov"]
        lines.append(
            f"| {name} | inside the FOV | {p['n']} | {f(p['detected'], '.3f')} | "
            f"**{f(p['accuracy'], '.3f')}** | {f(p['mae_rad'], '.4f')} | | "
            f"{f(p['range_mae_m'], '.3f')} |"
        )
    lines.append("")
    for name, rep in report["detection"].items():
        lines += ["```", format_detection(rep, f"detection of the {name}"), "```"]
    return "\n".join(lines) + "\n"


def plot_errors(reports: dict[str, dict[str, Any]], path: str | Path) -> Path:
    """Histograms of phi_hat - phi per |phi| band, one row per report (e.g. per resolution)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bands = BANDS[:-1]
    fig, axes = plt.subplots(
        len(reports), len(bands), figsize=(3.0 * len(bands), 2.4 * len(reports)), squeeze=False
    )
    edges = np.linspace(-0.3, 0.3, 41)
    for row, (label, rep) in zip(axes, reports.items(), strict=True):
        e = rep["errors"]
        phi, err = e["phi"], e["phi_hat"] - e["phi"]
        for ax, lo, hi in zip(row, bands, BANDS[1:], strict=True):
            for k, name in enumerate(PREDECESSOR_TYPES):
                sel = e["valid"] & (e["type"] == k) & (np.abs(phi) >= lo) & (np.abs(phi) < hi)
                # Positive = toward the image centre (the estimate claims margin).
                toward = -err[sel] * np.sign(phi[sel])
                ax.hist(np.clip(toward, edges[0], edges[-1]), edges, alpha=0.55, label=name)
            hi_txt = f"{hi:.2f}" if math.isfinite(hi) else "inf"
            ax.set_title(f"{label}: |phi| in [{lo:.2f}, {hi_txt})", fontsize=8)
            ax.set_yticks([])
            ax.tick_params(labelsize=7)
        row[0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("error toward the centre (rad)", fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    from lf_env.config import CameraConfig
    from perception.pipeline import DETECTORS, PerceptionPipeline, PipelineConfig

    parser = argparse.ArgumentParser(
        prog="python -m perception.evaluate", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--data", required=True, action="append", help="evaluation dataset(s)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--detector", choices=DETECTORS, default="net")
    parser.add_argument("--weights", default=None, help="bearing weights (default: shipped)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    import torch

    from perception.dataset import load_dataset

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    reports, text = {}, []
    for data in args.data:
        _, _, meta = load_dataset(data)
        camera = CameraConfig(width_px=int(meta["width_px"]), height_px=int(meta["height_px"]))
        config = PipelineConfig(detector=args.detector, weights=args.weights)
        rep = evaluate_pipeline(data, PerceptionPipeline(camera, config))
        label = f"{meta['width_px']}x{meta['height_px']}"
        reports[label] = rep
        text.append(f"## {label}, detector {args.detector}\n\n" + markdown(rep))
    (out / "evaluation.md").write_text("\n".join(text))
    clean = {k: {kk: vv for kk, vv in r.items() if kk != "errors"} for k, r in reports.items()}
    (out / "evaluation.json").write_text(json.dumps(clean, indent=1) + "\n")
    plot_errors(reports, out / "bearing_error_by_band.png")
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
