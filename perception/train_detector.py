"""Train the learned detector on a rendered dataset with ground-truth masks.

``python -m perception.train_detector --data DIR --epochs E --out weights/detector_net.pt``
(a dataset rendered ``--with-seg``); its classes, loss and report: perception/README.md
("Datasets, training and evaluation").
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from perception.dataset import load_dataset
from perception.detector import PREDECESSOR_TYPES, detect_types
from perception.detector_net import DetectorConfig, DetectorNet, preprocess, save_model
from perception.metrics import detection_report, format_detection
from perception.train import (
    fit_loop,
    split_indices,
    training_arguments,
    training_kwargs,
    training_torch,
)

__all__ = ["main", "report", "same_type_px", "train_detector"]


def same_type_px(seg: np.ndarray, kinds: np.ndarray, visible_px: np.ndarray) -> np.ndarray:
    """``[N]`` pixels of robots of each image's target type that are not the target (labels
    of :mod:`perception.dataset`: 1 ROSbot, 2 and 3 Jackals)."""
    rosbot = (seg == 1).sum(axis=(1, 2))
    jackal = (seg >= 2).sum(axis=(1, 2))
    return np.where(np.asarray(kinds) == 0, rosbot, jackal) - visible_px


def report(
    model: DetectorNet,
    rgb: np.ndarray,
    labels: dict[str, np.ndarray],
    seg: np.ndarray | None = None,
) -> dict[str, Any]:
    """Detection quality of ``model`` and of the colour baseline on ``rgb``, per type.

    Args:
        model: The network.
        rgb: ``[N, H, W, 3]`` images.
        labels: The dataset's label arrays for these images (``type``, ``mask_box``,
            ``visible_px``, ``x``).
        seg: ``[N, H, W]`` their label maps (to tell distractors from other Jackals).

    Returns:
        ``{"net" | "hsv": {type name: detection_report}}``.
    """
    kinds = labels["type"].astype(np.int64)
    other = None if seg is None else same_type_px(seg, kinds, labels["visible_px"])
    out: dict[str, Any] = {}
    for name, det in (("net", model.detect(rgb, kinds)), ("hsv", detect_types(rgb, kinds))):
        out[name] = {}
        for k, kind in enumerate(PREDECESSOR_TYPES):
            sel = kinds == k
            if sel.any():
                out[name][kind] = detection_report(
                    det.found[sel],
                    det.boxes[sel],
                    labels["mask_box"][sel],
                    labels["visible_px"][sel],
                    labels["x"][sel],
                    other_px=None if other is None else other[sel],
                )
    return out


def train_detector(
    data_dir: str | Path,
    epochs: int,
    out: str | Path | None,
    batch_size: int = 64,
    lr: float = 4e-3,
    weight_decay: float = 1e-4,
    fg_weight: float = 4.0,
    seed: int = 0,
    threads: int = 2,
    config: DetectorConfig | None = None,
    progress: bool = True,
    command: str | None = None,
    max_images: int | None = None,
) -> tuple[DetectorNet, dict[str, Any]]:
    """Train a detector network (see the module docstring).

    Returns:
        ``(model, metadata)`` with the history and the test report.
    """
    import torch
    from torch.nn import functional as F

    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs!r}")
    data_dir = Path(data_dir)
    if not (data_dir / "seg.npy").is_file():
        raise FileNotFoundError(
            f"{data_dir / 'seg.npy'} not found: the detector trains on ground-truth masks; "
            f"render the dataset with `python -m perception.dataset --out {data_dir} --n "
            "48000 --scene mixed --with-seg`"
        )
    with training_torch(threads, seed):
        rgb_all, labels, meta = load_dataset(data_dir)
        n = len(labels["x"]) if max_images is None else min(max_images, len(labels["x"]))
        rgb = np.array(rgb_all[:n])
        seg = np.array(np.load(data_dir / "seg.npy", mmap_mode="r")[:n])
        labels = {k: v[:n] for k, v in labels.items()}
        tr, va, te = split_indices(n, seed)
        base = config or DetectorConfig()
        cfg = DetectorConfig(
            num_types=base.num_types,
            extra_classes=base.extra_classes,
            dims=base.dims,
            width_px=int(meta["width_px"]),
            height_px=int(meta["height_px"]),
        )
        model = DetectorNet(cfg)
        images = torch.from_numpy(rgb)
        targets = torch.from_numpy(seg.astype(np.int64))
        weight = torch.tensor([1.0] + [fg_weight] * (cfg.num_types + cfg.extra_classes))

        def batch_loss(rows, gen):
            idx = torch.from_numpy(rows)
            x, y = images[idx], targets[idx]
            flip = torch.from_numpy(gen.random(len(idx)) < 0.5)
            x = torch.where(flip[:, None, None, None], x.flip(2), x)
            y = torch.where(flip[:, None, None], y.flip(2), y)
            return F.cross_entropy(model(preprocess(x)), y, weight=weight)

        val_labels = {k: v[va] for k, v in labels.items()}

        def validate():
            det = model.detect(rgb[va], val_labels["type"])
            rep = detection_report(
                det.found,
                det.boxes,
                val_labels["mask_box"],
                val_labels["visible_px"],
                val_labels["x"],
            )["all"]
            return rep["hit_rate"], (
                f"val hit rate {rep['hit_rate']:.3f}  miss {rep['miss_rate']:.3f}  "
                f"IoU {rep['iou']:.3f}  false det {rep['false_detection_rate']:.3f}"
            )

        t0 = time.perf_counter()
        history, best = fit_loop(
            model, tr, batch_loss, validate, epochs, batch_size, lr, weight_decay, seed, progress
        )
        seconds = time.perf_counter() - t0
        test = report(model, rgb[te], {k: v[te] for k, v in labels.items()}, seg[te])
        info = {
            "training_command": command,
            "dataset": {k: meta.get(k) for k in ("command", "n", "seed", "scene", "sampling")},
            "images_used": int(n),
            "split": {"train": int(len(tr)), "val": int(len(va)), "test": int(len(te))},
            "epochs": epochs,
            "batch_size": batch_size,
            "lr": lr,
            "weight_decay": weight_decay,
            "fg_weight": fg_weight,
            "seed": seed,
            "threads": threads,
            "train_seconds": round(seconds, 1),
            "history": history,
            "val_hit_rate": best,
            "test": test,
            "torch_version": torch.__version__,
            "parameters": int(sum(p.numel() for p in model.parameters())),
        }
        if out is not None:
            save_model(out, model, info)
        return model, info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m perception.train_detector", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--data", required=True, help="dataset directory (with seg.npy)")
    training_arguments(parser, 8, "perception/weights/detector_net.pt", 64, 4e-3)
    parser.add_argument("--fg-weight", type=float, default=4.0)
    args = parser.parse_args(argv)
    _, info = train_detector(
        args.data,
        args.epochs,
        args.out,
        **training_kwargs(args, "perception.train_detector", argv),
        fg_weight=args.fg_weight,
    )
    for detector, per_type in info["test"].items():
        for kind, rep in per_type.items():
            print(format_detection(rep, f"{detector}, {kind} (test split)"))
    print(f"trained in {info['train_seconds']} s; weights written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
