"""Train the bearing classifier on a rendered dataset.

``python -m perception.train --data DIR --epochs E --out perception/weights/bearing_net.pt``;
its split, loss, augmentation and report: perception/README.md ("Datasets, training and
evaluation").
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import math
import shlex
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from perception.bearing_net import BearingNet, NetConfig, bin_of, preprocess, save_model
from perception.dataset import load_dataset
from perception.detector import PREDECESSOR_TYPES

__all__ = [
    "PHI_BANDS",
    "evaluate",
    "fit_loop",
    "main",
    "split_indices",
    "train",
    "training_arguments",
    "training_torch",
    "training_kwargs",
]

#: |phi| bands (rad) of the error report; the last one is beyond the FOV edge.
PHI_BANDS = (0.0, 0.2, 0.4, 0.6, 0.76, math.inf)


def _soft_targets(phi: np.ndarray, centers: np.ndarray, psi: float, sigma_bins: float):
    import torch

    width = centers[1] - centers[0]
    clipped = np.clip(phi, -psi + 1e-6, psi - 1e-6)
    d = (clipped[:, None] - centers[None, :]) / (sigma_bins * width)
    w = np.exp(-0.5 * d * d)
    return torch.as_tensor(w / w.sum(axis=1, keepdims=True), dtype=torch.float32)


def evaluate(
    model: BearingNet,
    rgb: np.ndarray,
    phi: np.ndarray,
    types: np.ndarray | None = None,
    batch_size: int = 512,
) -> dict[str, Any]:
    """Accuracy and bearing error of ``model`` on images with true bearings ``phi``.

    Args:
        model: The network.
        rgb: ``[N, H, W, 3]`` uint8.
        phi: ``[N]`` true phi, rad (may lie beyond the FOV).
        types: ``[N]`` predecessor type of each image (None: the leader's).
        batch_size: Images per forward pass.

    Returns:
        ``accuracy``, ``within_one`` (|class error| <= 1), ``mae_rad`` and, per |phi| band,
        ``bands``: a list of ``{"band": [lo, hi], "n", "accuracy", "mae_rad", "bias_rad"}``
        (bias = mean of (phi_hat - phi) * sign(phi): negative = toward the image centre).
    """
    cfg = model.config
    cls, phi_hat = model.predict(np.asarray(rgb), types, batch_size=batch_size)
    true_cls = bin_of(phi, cfg.psi_max_rad, cfg.num_classes)
    err = phi_hat - phi
    out: dict[str, Any] = {
        "n": int(len(phi)),
        "accuracy": float(np.mean(cls == true_cls)),
        "within_one": float(np.mean(np.abs(cls - true_cls) <= 1)),
        "mae_rad": float(np.mean(np.abs(err))),
        "bands": [],
    }
    a = np.abs(phi)
    for lo, hi in zip(PHI_BANDS[:-1], PHI_BANDS[1:], strict=True):
        sel = (a >= lo) & (a < hi)
        if not sel.any():
            continue
        out["bands"].append(
            {
                "band": [lo, hi if math.isfinite(hi) else None],
                "n": int(sel.sum()),
                "accuracy": float(np.mean(cls[sel] == true_cls[sel])),
                "mae_rad": float(np.mean(np.abs(err[sel]))),
                "bias_rad": float(np.mean(err[sel] * np.sign(phi[sel]))),
            }
        )
    return out


def split_indices(n: int, seed: int, val_frac: float = 0.1, test_frac: float = 0.1):
    """Seeded train/validation/test split of ``range(n)``."""
    perm = np.random.default_rng(seed).permutation(n)
    n_test, n_val = int(round(test_frac * n)), int(round(val_frac * n))
    return perm[n_test + n_val :], perm[n_test : n_test + n_val], perm[:n_test]


def fit_loop(
    model,
    train_rows: np.ndarray,
    batch_loss,
    validate,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    seed: int,
    progress: bool,
) -> tuple[list[dict[str, Any]], float]:
    """The training loop both networks share: AdamW with a one-cycle schedule, shuffled
    batches, a validation score after each epoch, the best epoch's weights kept.

    Args:
        model: The torch module (left in eval mode with the best epoch's weights).
        train_rows: ``[n]`` indices of the training split.
        batch_loss: ``(rows [b] int64, rng) -> loss tensor`` of one batch (augmentation
            draws from ``rng``).
        validate: ``() -> (score, text)``: higher is better; ``text`` is printed.
        epochs, batch_size, lr, weight_decay, seed, progress: as :func:`train`.

    Returns:
        ``(history, best validation score)``.
    """
    import torch
    from tqdm import tqdm

    steps_per_epoch = max(1, math.ceil(len(train_rows) / batch_size))
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=lr, total_steps=epochs * steps_per_epoch, pct_start=0.15
    )
    gen = np.random.default_rng(seed + 1)
    history, best, best_state = [], -math.inf, None
    for epoch in range(epochs):
        model.train()
        order = gen.permutation(train_rows)
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"epoch {epoch + 1}/{epochs}",
            unit="batch",
            disable=not progress,
            leave=False,
        )
        total = 0.0
        for step in bar:
            loss = batch_loss(order[step * batch_size : (step + 1) * batch_size], gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += loss.detach().item()
            bar.set_postfix(loss=f"{total / (step + 1):.3f}")
        bar.close()
        model.eval()
        score, text = validate()
        history.append({"epoch": epoch + 1, "loss": total / steps_per_epoch, "val": score})
        if progress:
            tqdm.write(f"epoch {epoch + 1}: loss {total / steps_per_epoch:.3f}  {text}")
        if score > best:
            best, best_state = score, copy.deepcopy(model.state_dict())
    model.load_state_dict(best_state)
    model.eval()
    return history, best


@contextlib.contextmanager
def training_torch(threads: int, seed: int) -> Iterator[None]:
    """torch set up for CPU training: ``threads`` threads, seeded, denormals flushed.

    Denormal gradients make CPU training crawl; the flag is process-wide (it changes numpy's
    arithmetic too), so it and the thread count are restored on exit.
    """
    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    try:
        torch.manual_seed(seed)
        yield
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(previous_threads)


def train(
    data_dir: str | Path | list[str | Path],
    epochs: int,
    out: str | Path | None,
    batch_size: int = 128,
    lr: float = 3e-3,
    weight_decay: float = 0.05,
    seed: int = 0,
    threads: int = 2,
    net: NetConfig | None = None,
    progress: bool = True,
    command: str | None = None,
    max_images: int | None = None,
    min_visible_px: int = 4,
) -> tuple[BearingNet, dict[str, Any]]:
    """Train a bearing network.

    Args:
        data_dir: Dataset from :mod:`perception.dataset`, or a list of them (same image
            size and bins), used together.
        epochs: Passes over the training split.
        out: Weights file to write (``None``: do not write).
        batch_size: Images per step.
        lr: Peak learning rate of the one-cycle schedule.
        weight_decay: AdamW weight decay.
        seed: Seed of the split, initialisation and batches.
        threads: torch CPU threads.
        net: Architecture (default :class:`NetConfig` at the dataset's resolution; two
            predecessor types when the dataset has Jackal targets).
        progress: Show tqdm progress bars.
        command: The command line, recorded in the metadata.
        max_images: Use at most this many images (quick runs).
        min_visible_px: Use the images whose target shows at least this many pixels (the
            pipeline asks the network only when a detector found the target).

    Returns:
        ``(model, metadata)``; the metadata holds the validation history and the test
        figures (overall, by |phi| band, and per predecessor type and scene style).
    """
    import torch
    from torch.nn import functional as F

    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs!r}")
    with training_torch(threads, seed):
        rgb, labels, meta, datasets = _load_visible(data_dir, min_visible_px, max_images)
        keep = np.arange(len(rgb))
        phi = labels["x"][:, 2].astype(float)
        kinds = labels["type"].astype(np.int64)
        tr, va, te = split_indices(len(keep), seed)
        base = net or NetConfig()
        cfg = NetConfig(
            **{
                **base.to_dict(),
                "num_types": 2 if kinds.max() > 0 else 1,
                "dims": base.dims,
                "depths": base.depths,
                "num_classes": int(meta["num_classes"]),
                "psi_max_rad": float(meta["psi_max_rad"]),
                "width_px": int(meta["width_px"]),
                "height_px": int(meta["height_px"]),
            }
        )
        model = BearingNet(cfg)
        centers = cfg.bin_centers
        images = torch.from_numpy(rgb)
        targets = _soft_targets(phi, centers, cfg.psi_max_rad, sigma_bins=0.5)
        flipped = targets.flip(1)
        typed = cfg.num_types > 1

        def batch_loss(rows, gen):
            idx = torch.from_numpy(rows)
            x, y = images[idx], targets[idx]
            flip = torch.from_numpy(gen.random(len(idx)) < 0.5)
            x = torch.where(flip[:, None, None, None], x.flip(2), x)
            y = torch.where(flip[:, None], flipped[idx], y)
            logits = model(preprocess(x, kinds[rows] if typed else None))
            return torch.sum(-y * F.log_softmax(logits, dim=1), dim=1).mean()

        def validate():
            val = evaluate(model, rgb[va], phi[va], kinds[va])
            return val["accuracy"], (
                f"val accuracy {val['accuracy']:.3f}  within one bin {val['within_one']:.3f}"
            )

        t0 = time.perf_counter()
        history, best = fit_loop(
            model, tr, batch_loss, validate, epochs, batch_size, lr, weight_decay, seed, progress
        )
        seconds = time.perf_counter() - t0
        test = evaluate(model, rgb[te], phi[te], kinds[te])
        by = {}
        styles = labels["style"]
        for name, sel in _groups(kinds[te], styles[te]).items():
            if sel.any():
                by[name] = evaluate(model, rgb[te][sel], phi[te][sel], kinds[te][sel])
        info = {
            "classes": cfg.num_classes,
            "image_size": [cfg.height_px, cfg.width_px],
            "training_command": command,
            "dataset": datasets[0] if len(datasets) == 1 else datasets,
            "images_used": int(len(keep)),
            "min_visible_px": min_visible_px,
            "split": {"train": int(len(tr)), "val": int(len(va)), "test": int(len(te))},
            "epochs": epochs,
            "batch_size": batch_size,
            "lr": lr,
            "weight_decay": weight_decay,
            "seed": seed,
            "threads": threads,
            "train_seconds": round(seconds, 1),
            "history": history,
            "val_accuracy": best,
            "test": test,
            "test_by_group": by,
            "test_accuracy": test["accuracy"],
            "torch_version": torch.__version__,
            "parameters": int(sum(p.numel() for p in model.parameters())),
        }
        if out is not None:
            save_model(out, model, info)
        return model, info


def _load_visible(data_dirs, min_visible_px: int, max_images: int | None):
    """The images of one or several datasets whose target shows ``min_visible_px`` pixels:
    ``(rgb [n, H, W, 3], labels (type, x, style), meta of the first, dataset records)``."""
    dirs = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    sets, records = [], []
    for d in dirs:
        rgb_all, labels, meta = load_dataset(d)
        shape = (meta["width_px"], meta["height_px"], meta["num_classes"], meta["psi_max_rad"])
        if sets and shape != sets[0][3]:
            raise ValueError(f"{d} has (width, height, classes, psi_max) {shape}, not {sets[0][3]}")
        n = len(labels["x"])
        labels = {
            "x": labels["x"],
            "type": labels.get("type", np.zeros(n, np.int64)),
            "style": labels.get("style", np.zeros(n, np.int8)),
            "visible_px": labels["visible_px"],
        }
        sets.append((rgb_all, labels, meta, shape))
        records.append({k: meta.get(k) for k in ("command", "n", "seed", "scene", "sampling")})
    keeps = [np.flatnonzero(lab["visible_px"] >= min_visible_px) for _, lab, _, _ in sets]
    if max_images is not None:
        left, cut = max_images, []
        for k in keeps:
            cut.append(k[: max(left, 0)])
            left -= len(cut[-1])
        keeps = cut
    total = sum(len(k) for k in keeps)
    if total < 10:
        raise ValueError(f"{dirs}: only {total} images with a visible target; need >= 10")
    # One array filled in place: the images of a 224 x 224 dataset are gigabytes.
    rgb = np.empty((total, *sets[0][0].shape[1:]), np.uint8)
    at = 0
    for (rgb_all, _, _, _), keep in zip(sets, keeps, strict=True):
        for start in range(0, len(keep), 2000):
            part = keep[start : start + 2000]
            rgb[at : at + len(part)] = rgb_all[part]
            at += len(part)
    pairs = list(zip([lab for _, lab, _, _ in sets], keeps, strict=True))
    labels = {
        key: np.concatenate([lab[key][keep] for lab, keep in pairs])
        for key in ("x", "type", "style")
    }
    return rgb, labels, sets[0][2], records


def _groups(kinds: np.ndarray, styles: np.ndarray) -> dict[str, np.ndarray]:
    """Test-set groups of the report: per predecessor type, and per type and scene style."""
    from lf_env.bullet.config import SCENE_STYLES

    out = {}
    for k, name in enumerate(PREDECESSOR_TYPES):
        out[name] = kinds == k
        for j, style in enumerate(SCENE_STYLES):
            out[f"{name}/{style}"] = (kinds == k) & (styles == j)
    return out


def format_report(test: dict[str, Any]) -> str:
    """Human-readable test figures (CLI output)."""
    lines = [
        f"test accuracy {test['accuracy']:.3f}  within one bin {test['within_one']:.3f}  "
        f"mean |phi_hat - phi| {test['mae_rad']:.4f} rad  (n = {test['n']})",
        "  |phi| band (rad)     n   accuracy  mae (rad)  bias toward centre (rad)",
    ]
    for b in test["bands"]:
        lo, hi = b["band"]
        band = f"[{lo:.2f}, {hi:.2f})" if hi is not None else f"[{lo:.2f}, inf)"
        lines.append(
            f"  {band:<16} {b['n']:>5}   {b['accuracy']:.3f}    {b['mae_rad']:.4f}     "
            f"{-b['bias_rad']:+.4f}"
        )
    return "\n".join(lines)


def training_arguments(parser, epochs: int, out: str, batch_size: int, lr: float) -> None:
    """The command-line options of both training scripts, with their defaults."""
    parser.add_argument("--epochs", type=int, default=epochs)
    parser.add_argument("--out", default=out)
    parser.add_argument("--batch-size", type=int, default=batch_size)
    parser.add_argument("--lr", type=float, default=lr)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-images", type=int, default=None)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def training_kwargs(args, module: str, argv: list[str] | None) -> dict[str, Any]:
    """The training function's keyword arguments from :func:`training_arguments`' options,
    with the command line that ran (recorded in the weights' metadata)."""
    words = sys.argv[1:] if argv is None else argv
    return {
        "batch_size": args.batch_size,
        "lr": args.lr,
        "seed": args.seed,
        "threads": args.threads,
        "progress": not args.quiet,
        "command": f"python -m {module} " + " ".join(shlex.quote(w) for w in words),
        "max_images": args.max_images,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m perception.train", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--data", required=True, action="append", help="dataset directory (repeatable)"
    )
    training_arguments(parser, 6, "perception/weights/bearing_net.pt", 128, 3e-3)
    parser.add_argument(
        "--min-visible", type=int, default=4, help="use images whose target shows >= N pixels"
    )
    parser.add_argument(
        "--dims", default=None, help="channels per stage, e.g. 24,48,96 (default NetConfig's)"
    )
    parser.add_argument("--depths", default=None, help="blocks per stage, e.g. 1,1,1")
    parser.add_argument(
        "--stem-stride", type=int, default=None, help="patchify stem stride (default 4)"
    )
    args = parser.parse_args(argv)
    net = None
    if args.dims is not None or args.depths is not None or args.stem_stride is not None:
        base = NetConfig()
        dims = tuple(int(v) for v in args.dims.split(",")) if args.dims else base.dims
        depths = tuple(int(v) for v in args.depths.split(",")) if args.depths else base.depths
        stride = args.stem_stride or base.stem_stride
        net = NetConfig(dims=dims, depths=depths, stem_stride=stride)
    _, info = train(
        args.data,
        args.epochs,
        args.out,
        **training_kwargs(args, "perception.train", argv),
        net=net,
        min_visible_px=args.min_visible,
    )
    print(format_report(info["test"]))
    for name, group in info["test_by_group"].items():
        print(f"{name}: accuracy {group['accuracy']:.3f} (n = {group['n']})")
    print(f"trained in {info['train_seconds']} s; weights written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
