"""Render a labelled dataset of leader images for the bearing classifier.

``python -m perception.dataset --out DIR --n N`` writes

* ``DIR/rgb.npy``: ``[N, H, W, 3]`` uint8 camera images (noisy, randomised appearance);
* ``DIR/labels.npz``: ``x`` ``[N, 3]`` true relative states [L, alpha, phi], ``cls`` ``[N]``
  bearing classes (phi clipped to the FOV), ``visible_px`` ``[N]`` leader pixels in the
  segmentation mask, ``mask_box`` ``[N, 4]`` the mask's bounding box (-1 if none),
  ``detected`` ``[N]`` whether the colour detector finds the leader, ``det_box`` ``[N, 4]``;
* ``DIR/depth.npy`` (with ``--with-depth``): ``[N, H, W]`` float16 measured depth, m;
* ``DIR/meta.json``: the command, seed, image size, bins and sampling ranges.

Sampling: the follower stands somewhere on or near the oval track (lateral offset and
heading jitter, so the background varies like in the closed loop), and the leader is
placed at a relative state with L ~ U(l_min, l_max), phi ~ U(-psi_max - beyond,
psi_max + beyond) (across AND beyond the FOV: partly visible leaders at the image edge
are where the error matters) and alpha mostly in +-alpha_spread, sometimes anywhere.
Every image has its own randomised appearance (lighting, colours) and RGB-D noise.
Chunks of ``CHUNK`` samples have independent seeds spawned from ``--seed``, so the dataset
does not depend on ``--workers``.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lf_env.config import CameraConfig, WorldConfig
from lf_env.scenarios import track_centerline

__all__ = ["CHUNK", "SamplingConfig", "leader_pose_from_relative", "render_samples", "sample_poses"]

CHUNK = 500


@dataclass(frozen=True)
class SamplingConfig:
    """Distribution of the rendered relative poses.

    Attributes:
        l_range_m: Range of L, m.
        phi_beyond_rad: How far beyond the FOV edge phi is drawn, rad.
        alpha_spread_rad: alpha ~ U(-spread, spread) with probability 1 - p_any_alpha.
        p_any_alpha: Probability of alpha ~ U(-pi, pi).
        lateral_m: Follower's lateral offset from the track centre ~ U(-lateral, lateral).
        heading_jitter_rad: Std of the follower's heading about the track's direction.
    """

    l_range_m: tuple[float, float] = (0.3, 3.4)
    phi_beyond_rad: float = 0.35
    alpha_spread_rad: float = 1.3
    p_any_alpha: float = 0.2
    lateral_m: float = 0.8
    heading_jitter_rad: float = 0.35


def leader_pose_from_relative(
    follower_pose: np.ndarray, x: np.ndarray, camera_offset_m: float
) -> np.ndarray:
    """Place the leader so that the follower's relative state is ``x``.

    The other inverse of :func:`lf_env.geometry.relative_state`:
    ``c = p_f + d e(theta_f)``, ``beta = theta_f + phi``, ``p_l = c + L e(beta)``,
    ``theta_l = alpha + beta``.

    Args:
        follower_pose: ``[..., 3]`` follower pose.
        x: ``[..., 3]`` relative state [L, alpha, phi].
        camera_offset_m: Camera offset d, m.

    Returns:
        ``[..., 3]`` leader pose.
    """
    from lf_env.geometry import wrap_angle

    fp, x = np.asarray(follower_pose, float), np.asarray(x, float)
    th = fp[..., 2]
    cx = fp[..., 0] + camera_offset_m * np.cos(th)
    cy = fp[..., 1] + camera_offset_m * np.sin(th)
    beta = th + x[..., 2]
    return np.stack(
        [
            cx + x[..., 0] * np.cos(beta),
            cy + x[..., 0] * np.sin(beta),
            wrap_angle(x[..., 1] + beta),
        ],
        axis=-1,
    )


def sample_poses(
    rng: np.random.Generator, n: int, world: WorldConfig, sampling: SamplingConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` (follower pose, relative state) pairs.

    Returns:
        ``(poses [n, 2, 3] (leader, follower), x [n, 3])``.
    """
    psi = world.safe_set.psi_max_rad
    track = track_centerline(world.scenario, 720)
    k = rng.integers(0, track.shape[0] - 1, size=n)
    tangent = track[k + 1] - track[k]
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    pos = track[k] + rng.uniform(-sampling.lateral_m, sampling.lateral_m, (n, 1)) * normal
    theta = heading + sampling.heading_jitter_rad * rng.standard_normal(n)
    follower = np.concatenate([pos, theta[:, None]], axis=1)
    lim = psi + sampling.phi_beyond_rad
    alpha = np.where(
        rng.random(n) < sampling.p_any_alpha,
        rng.uniform(-math.pi, math.pi, n),
        rng.uniform(-sampling.alpha_spread_rad, sampling.alpha_spread_rad, n),
    )
    x = np.stack([rng.uniform(*sampling.l_range_m, n), alpha, rng.uniform(-lim, lim, n)], axis=1)
    leader = leader_pose_from_relative(follower, x, world.camera.offset_m)
    return np.stack([leader, follower], axis=1), x


def render_samples(
    seed_seq: np.random.SeedSequence,
    n: int,
    world: WorldConfig,
    sampling: SamplingConfig,
    with_depth: bool,
    render_config=None,
) -> dict[str, np.ndarray]:
    """Render ``n`` labelled samples with one physics client.

    Args:
        seed_seq: Seed of this chunk.
        n: Samples.
        world: World configuration (camera, track).
        sampling: Pose distribution.
        with_depth: Also return the measured depth images (float16).
        render_config: Camera backend configuration (default :class:`RenderConfig`).

    Returns:
        Arrays ``rgb``, ``x``, ``cls``, ``visible_px``, ``mask_box``, ``detected``,
        ``det_box`` (and ``depth``).
    """
    from lf_env.bullet import CameraRig, RenderConfig
    from lf_env.bullet.env import mask_bbox
    from perception.bearing_net import bin_of
    from perception.detector import detect

    rng = np.random.default_rng(seed_seq)
    poses, x = sample_poses(rng, n, world, sampling)
    rig = CameraRig(world, render_config or RenderConfig())
    cam = world.camera
    out = {
        "rgb": np.empty((n, cam.height_px, cam.width_px, 3), np.uint8),
        "visible_px": np.empty(n, np.int64),
        "mask_box": np.empty((n, 4)),
    }
    if with_depth:
        out["depth"] = np.empty((n, cam.height_px, cam.width_px), np.float16)
    try:
        for i in range(n):
            rig.new_episode(rng)
            frame = rig.capture(poses[i], rng, masks=True)[0]
            out["rgb"][i] = frame.rgb
            out["visible_px"][i] = int(frame.mask.sum())
            out["mask_box"][i] = mask_bbox(frame.mask)
            if with_depth:
                out["depth"][i] = frame.depth
    finally:
        rig.close()
    det = detect(out["rgb"])
    out["detected"], out["det_box"] = det.found, det.boxes
    out["x"] = x.astype(np.float32)
    out["cls"] = bin_of(x[:, 2], world.safe_set.psi_max_rad, world.sensor.num_bearing_bins)
    return out


def _chunk_job(args) -> dict[str, np.ndarray]:
    seed_seq, n, world, sampling, with_depth = args
    return render_samples(seed_seq, n, world, sampling, with_depth)


def build_dataset(
    out_dir: str | Path,
    n: int,
    world: WorldConfig | None = None,
    sampling: SamplingConfig | None = None,
    seed: int = 0,
    with_depth: bool = False,
    workers: int = 1,
    progress: bool = True,
    command: str | None = None,
) -> Path:
    """Render ``n`` samples into ``out_dir`` (see the module docstring for the files).

    Returns:
        The output directory.
    """
    from tqdm import tqdm

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    world = world or WorldConfig()
    sampling = sampling or SamplingConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cam = world.camera
    sizes = [min(CHUNK, n - s) for s in range(0, n, CHUNK)]
    seqs = np.random.SeedSequence(seed).spawn(len(sizes))
    jobs = [(sq, m, world, sampling, with_depth) for sq, m in zip(seqs, sizes, strict=True)]
    rgb = np.lib.format.open_memmap(
        out_dir / "rgb.npy", mode="w+", dtype=np.uint8, shape=(n, cam.height_px, cam.width_px, 3)
    )
    depth = None
    if with_depth:
        depth = np.lib.format.open_memmap(
            out_dir / "depth.npy",
            mode="w+",
            dtype=np.float16,
            shape=(n, cam.height_px, cam.width_px),
        )
    labels: dict[str, list[np.ndarray]] = {}
    t0 = time.perf_counter()
    bar = tqdm(total=n, desc="rendering", unit="img", disable=not progress)
    if workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers)
        results = pool.imap(_chunk_job, jobs)
    else:
        pool = None
        results = map(_chunk_job, jobs)
    start = 0
    try:
        for res in results:
            m = res["rgb"].shape[0]
            rgb[start : start + m] = res.pop("rgb")
            if depth is not None:
                depth[start : start + m] = res.pop("depth")
            for key, val in res.items():
                labels.setdefault(key, []).append(val)
            start += m
            bar.update(m)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    rgb.flush()
    if depth is not None:
        depth.flush()
    np.savez(out_dir / "labels.npz", **{k: np.concatenate(v) for k, v in labels.items()})
    meta = {
        "command": command,
        "n": n,
        "seed": seed,
        "width_px": cam.width_px,
        "height_px": cam.height_px,
        "psi_max_rad": world.safe_set.psi_max_rad,
        "num_classes": world.sensor.num_bearing_bins,
        "sampling": {
            k: list(v) if isinstance(v, tuple) else v for k, v in sampling.__dict__.items()
        },
        "with_depth": with_depth,
        "render_seconds": round(time.perf_counter() - t0, 1),
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out_dir


def load_dataset(data_dir: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """Open a dataset: ``(rgb memmap [N, H, W, 3], labels, meta)``."""
    data_dir = Path(data_dir)
    for name in ("rgb.npy", "labels.npz", "meta.json"):
        if not (data_dir / name).is_file():
            raise FileNotFoundError(
                f"{data_dir / name} not found; render a dataset with "
                f"`python -m perception.dataset --out {data_dir} --n 30000`"
            )
    rgb = np.load(data_dir / "rgb.npy", mmap_mode="r")
    with np.load(data_dir / "labels.npz") as f:
        labels = {k: f[k] for k in f.files}
    meta = json.loads((data_dir / "meta.json").read_text())
    return rgb, labels, meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m perception.dataset", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--n", type=int, required=True, help="number of images")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=CameraConfig.width_px)
    parser.add_argument("--height", type=int, default=CameraConfig.height_px)
    parser.add_argument("--with-depth", action="store_true", help="also store depth (float16)")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes")
    args = parser.parse_args(argv)
    world = WorldConfig(camera=CameraConfig(width_px=args.width, height_px=args.height))
    command = "python -m perception.dataset " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    out = build_dataset(
        args.out,
        args.n,
        world,
        seed=args.seed,
        with_depth=args.with_depth,
        workers=args.workers,
        command=command,
    )
    with np.load(out / "labels.npz") as f:
        vis, det = f["visible_px"], f["detected"]
    print(
        f"wrote {args.n} images to {out}: leader visible in {np.mean(vis > 0):.1%}, "
        f"detected in {np.mean(det):.1%}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
