"""Train the bearing classifier on a rendered dataset.

``python -m perception.train --data DIR --epochs E --out perception/weights/bearing_net.pt``

* uses the images in which the colour detector finds the leader (the pipeline asks the
  network only then), split 80/10/10 into train/validation/test by a seeded permutation;
* loss: cross-entropy against soft labels, a Gaussian over the bins around the true
  (FOV-clipped) phi with a std of half a bin, so that a neighbouring bin costs less than a
  far one (the classes are ordered);
* augmentation: horizontal flips (phi -> -phi, class k -> K-1-k; the principal point is
  the image centre, so a mirrored image is the mirrored pose);
* AdamW with a one-cycle schedule, ``torch.set_num_threads(--threads)`` (2 by default);
* keeps the epoch with the best validation accuracy, then reports the test accuracy, the
  within-one-bin accuracy and the mean absolute bearing error by |phi| band, and writes
  the weights and a JSON of the metadata beside them.
"""

from __future__ import annotations

import argparse
import copy
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from perception.bearing_net import BearingNet, NetConfig, bin_of, preprocess, save_model
from perception.dataset import load_dataset

__all__ = ["PHI_BANDS", "evaluate", "main", "train"]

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
    model: BearingNet, rgb: np.ndarray, phi: np.ndarray, batch_size: int = 512
) -> dict[str, Any]:
    """Accuracy and bearing error of ``model`` on images with true bearings ``phi``.

    Args:
        model: The network.
        rgb: ``[N, H, W, 3]`` uint8.
        phi: ``[N]`` true phi, rad (may lie beyond the FOV).
        batch_size: Images per forward pass.

    Returns:
        ``accuracy``, ``within_one`` (|class error| <= 1), ``mae_rad`` and, per |phi| band,
        ``bands``: a list of ``{"band": [lo, hi], "n", "accuracy", "mae_rad", "bias_rad"}``
        (bias = mean of (phi_hat - phi) * sign(phi): negative = toward the image centre).
    """
    cfg = model.config
    cls, phi_hat = model.predict(np.asarray(rgb), batch_size=batch_size)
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


def train(
    data_dir: str | Path,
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
) -> tuple[BearingNet, dict[str, Any]]:
    """Train a bearing network.

    Args:
        data_dir: Dataset from :mod:`perception.dataset`.
        epochs: Passes over the training split.
        out: Weights file to write (``None``: do not write).
        batch_size: Images per step.
        lr: Peak learning rate of the one-cycle schedule.
        weight_decay: AdamW weight decay.
        seed: Seed of the split, initialisation and batches.
        threads: torch CPU threads.
        net: Architecture (default :class:`NetConfig` at the dataset's resolution).
        progress: Show tqdm progress bars.
        command: The command line, recorded in the metadata.
        max_images: Use at most this many images (quick runs).

    Returns:
        ``(model, metadata)``; the metadata holds the validation history and the test
        figures.
    """
    import torch
    from torch.nn import functional as F
    from tqdm import tqdm

    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs!r}")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    # Denormal gradients make CPU training crawl; the flag is process-wide (it changes
    # numpy's arithmetic too), so it is switched back off on return.
    torch.set_flush_denormal(True)
    try:
        torch.manual_seed(seed)
        rgb_all, labels, meta = load_dataset(data_dir)
        keep = np.flatnonzero(labels["detected"])
        if max_images is not None:
            keep = keep[:max_images]
        if keep.size < 10:
            raise ValueError(
                f"{data_dir}: only {keep.size} images with a detected leader; need >= 10"
            )
        rgb = np.ascontiguousarray(rgb_all[keep])
        phi = labels["x"][keep, 2].astype(float)
        tr, va, te = split_indices(len(keep), seed)
        base = net or NetConfig()
        cfg = NetConfig(
            **{
                **base.to_dict(),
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
        steps_per_epoch = max(1, math.ceil(len(tr) / batch_size))
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
        sched = torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=lr, total_steps=epochs * steps_per_epoch, pct_start=0.15
        )
        gen = np.random.default_rng(seed + 1)
        history, best, best_state = [], -1.0, None
        t0 = time.perf_counter()
        for epoch in range(epochs):
            model.train()
            order = gen.permutation(tr)
            bar = tqdm(
                range(steps_per_epoch),
                desc=f"epoch {epoch + 1}/{epochs}",
                unit="batch",
                disable=not progress,
                leave=False,
            )
            total = 0.0
            for step in bar:
                idx = torch.from_numpy(order[step * batch_size : (step + 1) * batch_size])
                x = images[idx]
                y = targets[idx]
                flip = torch.from_numpy(gen.random(len(idx)) < 0.5)
                x = torch.where(flip[:, None, None, None], x.flip(2), x)
                y = torch.where(flip[:, None], flipped[idx], y)
                logits = model(preprocess(x))
                loss = torch.sum(-y * F.log_softmax(logits, dim=1), dim=1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += loss.detach().item()
                bar.set_postfix(loss=f"{total / (step + 1):.3f}")
            bar.close()
            val = evaluate(model, rgb[va], phi[va])
            history.append(
                {
                    "epoch": epoch + 1,
                    "loss": total / steps_per_epoch,
                    "val_accuracy": val["accuracy"],
                }
            )
            if progress:
                tqdm.write(
                    f"epoch {epoch + 1}: loss {total / steps_per_epoch:.3f}  "
                    f"val accuracy {val['accuracy']:.3f}  within one bin {val['within_one']:.3f}"
                )
            if val["accuracy"] > best:
                best, best_state = val["accuracy"], copy.deepcopy(model.state_dict())
        model.load_state_dict(best_state)
        model.eval()
        test = evaluate(model, rgb[te], phi[te])
        info = {
            "classes": cfg.num_classes,
            "image_size": [cfg.height_px, cfg.width_px],
            "training_command": command,
            "dataset": {k: meta.get(k) for k in ("command", "n", "seed", "sampling")},
            "images_used": int(len(keep)),
            "split": {"train": int(len(tr)), "val": int(len(va)), "test": int(len(te))},
            "epochs": epochs,
            "batch_size": batch_size,
            "lr": lr,
            "weight_decay": weight_decay,
            "seed": seed,
            "threads": threads,
            "train_seconds": round(time.perf_counter() - t0, 1),
            "history": history,
            "val_accuracy": best,
            "test": test,
            "test_accuracy": test["accuracy"],
            "torch_version": torch.__version__,
            "parameters": int(sum(p.numel() for p in model.parameters())),
        }
        if out is not None:
            save_model(out, model, info)
        return model, info
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(previous_threads)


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m perception.train", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--out", default="perception/weights/bearing_net.pt")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-images", type=int, default=None)
    parser.add_argument(
        "--dims", default=None, help="channels per stage, e.g. 24,48,96 (default NetConfig's)"
    )
    parser.add_argument("--depths", default=None, help="blocks per stage, e.g. 1,1,1")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    command = "python -m perception.train " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    net = NetConfig()
    if args.dims is not None or args.depths is not None:
        dims = tuple(int(v) for v in args.dims.split(",")) if args.dims else net.dims
        depths = tuple(int(v) for v in args.depths.split(",")) if args.depths else net.depths
        net = NetConfig(dims=dims, depths=depths)
    _, info = train(
        args.data,
        args.epochs,
        args.out,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        progress=not args.quiet,
        command=command,
        max_images=args.max_images,
        net=net,
    )
    print(format_report(info["test"]))
    print(f"trained in {info['train_seconds']} s; weights written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
