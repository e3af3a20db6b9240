"""Render a labelled dataset of predecessor images for the bearing network and the detector.

``python -m perception.dataset --out DIR --n N [--scene mixed] [--with-seg]``; the files it
writes and how it samples a chain's views: perception/README.md ("Datasets, training and
evaluation").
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

__all__ = [
    "CHUNK",
    "SCENES",
    "SamplingConfig",
    "build_dataset",
    "leader_pose_from_relative",
    "load_dataset",
    "render_samples",
    "sample_chain_poses",
    "sample_poses",
]

CHUNK = 500
#: Values of ``--scene``: one style, or both (alternating chunks).
SCENES = ("realistic", "primitive", "mixed")
# The rig of a dataset: leader, two followers to stand in front of the camera, the camera's.
_RIG_FOLLOWERS = 3
# Where robots not in a sample are parked: far beyond the far clipping plane.
_PARKED = np.array([5000.0, 5000.0, 0.0])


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
        p_follower_target: Probability that the target is a Jackal (else the ROSbot).
        p_ahead: Probability that a Jackal target has a robot in front of it.
        p_ahead_jackal: Probability that the robot in front is a Jackal (else the ROSbot).
        ahead_l_range_m: Range of L of the robot in front, seen from the target's camera.
        ahead_phi_rad: Its |phi| bound, seen from the target's camera.
        ahead_alpha_rad: Its |alpha| bound, seen from the target's camera.
    """

    l_range_m: tuple[float, float] = (0.3, 3.4)
    phi_beyond_rad: float = 0.35
    alpha_spread_rad: float = 1.3
    p_any_alpha: float = 0.2
    lateral_m: float = 0.8
    heading_jitter_rad: float = 0.35
    p_follower_target: float = 0.5
    p_ahead: float = 0.7
    p_ahead_jackal: float = 0.5
    ahead_l_range_m: tuple[float, float] = (0.6, 2.4)
    ahead_phi_rad: float = 0.6
    ahead_alpha_rad: float = 0.8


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


def sample_chain_poses(
    rng: np.random.Generator, n: int, world: WorldConfig, sampling: SamplingConfig
) -> dict[str, np.ndarray]:
    """Draw ``n`` chain scenes for the dataset's rig (leader, follower 1, follower 2, camera).

    The target's relative state comes from :func:`sample_poses` (same draws), then its type
    and the robot in front of it (see the module docstring).

    Returns:
        ``poses [n, 4, 3]`` (leader, f1, f2, camera follower; robots not in a sample are
        parked far away), ``x [n, 3]``, ``type [n]``, ``ahead [n]`` (0, 1 ROSbot, 2 Jackal),
        ``x_ahead [n, 3]`` (from the camera; NaN where none).
    """
    from lf_env.geometry import relative_state

    pair, x = sample_poses(rng, n, world, sampling)
    target, camera = pair[:, 0], pair[:, 1]
    kind = (rng.random(n) < sampling.p_follower_target).astype(np.int8)
    has_ahead = (kind == 1) & (rng.random(n) < sampling.p_ahead)
    ahead_jackal = rng.random(n) < sampling.p_ahead_jackal
    rel = np.stack(
        [
            rng.uniform(*sampling.ahead_l_range_m, n),
            rng.uniform(-sampling.ahead_alpha_rad, sampling.ahead_alpha_rad, n),
            rng.uniform(-sampling.ahead_phi_rad, sampling.ahead_phi_rad, n),
        ],
        axis=1,
    )
    front = leader_pose_from_relative(target, rel, world.camera.offset_m)
    poses = np.broadcast_to(_PARKED, (n, _RIG_FOLLOWERS + 1, 3)).copy()
    poses[:, 0] = np.where((kind == 0)[:, None], target, poses[:, 0])
    poses[:, 2] = np.where((kind == 1)[:, None], target, poses[:, 2])
    poses[:, 0] = np.where((has_ahead & ~ahead_jackal)[:, None], front, poses[:, 0])
    poses[:, 1] = np.where((has_ahead & ahead_jackal)[:, None], front, poses[:, 1])
    poses[:, 3] = camera
    ahead = np.where(has_ahead, np.where(ahead_jackal, 2, 1), 0).astype(np.int8)
    x_ahead = relative_state(front, camera, world.camera.offset_m)
    x_ahead[~has_ahead] = np.nan
    return {"poses": poses, "x": x, "type": kind, "ahead": ahead, "x_ahead": x_ahead}


def render_samples(
    seed_seq: np.random.SeedSequence,
    n: int,
    world: WorldConfig,
    sampling: SamplingConfig,
    with_depth: bool,
    render_config=None,
    with_seg: bool = False,
) -> dict[str, np.ndarray]:
    """Render ``n`` labelled samples with one physics client.

    Args:
        seed_seq: Seed of this chunk.
        n: Samples.
        world: World configuration (camera, track; its follower count is ignored).
        sampling: Pose distribution.
        with_depth: Also return the measured depth images (float16).
        render_config: Camera world configuration (default :class:`RenderConfig`).
        with_seg: Also return the per-pixel labels (``seg``, see the module docstring).

    Returns:
        Arrays ``rgb``, ``x``, ``type``, ``cls``, ``visible_px``, ``mask_box``, ``ahead``,
        ``x_ahead``, ``style``, ``detected``, ``det_box`` (and ``depth``, ``seg``).
    """
    from dataclasses import replace

    from lf_env.bullet import CameraRig, RenderConfig
    from lf_env.bullet.config import SCENE_STYLES
    from lf_env.bullet.env import mask_bbox
    from perception.bearing_net import bin_of
    from perception.detector import detect_types

    render_config = render_config or RenderConfig()
    rng = np.random.default_rng(seed_seq)
    chain = sample_chain_poses(rng, n, world, sampling)
    rig_world = replace(world, num_followers=_RIG_FOLLOWERS)
    rig = CameraRig(rig_world, render_config)
    cam = world.camera
    shape = (n, cam.height_px, cam.width_px)
    out = {
        "rgb": np.empty((*shape, 3), np.uint8),
        "visible_px": np.empty(n, np.int64),
        "mask_box": np.empty((n, 4)),
    }
    if with_depth:
        out["depth"] = np.empty(shape, np.float16)
    if with_seg:
        out["seg"] = np.empty(shape, np.uint8)
    ids = np.array(rig.scene.robot_ids)
    # Body id -> label: 1 the ROSbot, 2 the target Jackal (follower 2 of the rig, or a
    # Jackal nearer than any other), 3 a Jackal farther ahead (follower 1 of the rig, in
    # front of the target), 0 anything else.
    lut = np.zeros(int(ids.max()) + 2, np.uint8)
    lut[ids[0]] = 1
    lut[ids[2]] = 2
    lut[ids[1]] = 3
    try:
        for i in range(n):
            rig.new_episode(rng)
            frame = rig.capture(chain["poses"][i], rng, followers=[2], segmentation=True)[0]
            seg = frame.segmentation
            target = ids[0] if chain["type"][i] == 0 else ids[2]
            mask = seg == target
            out["rgb"][i] = frame.rgb
            out["visible_px"][i] = int(mask.sum())
            out["mask_box"][i] = mask_bbox(mask)
            if with_depth:
                out["depth"][i] = frame.depth
            if with_seg:
                out["seg"][i] = lut[np.clip(seg, -1, lut.size - 2)]
    finally:
        rig.close()
    det = detect_types(out["rgb"], chain["type"])
    out["detected"], out["det_box"] = det.found, det.boxes
    out["x"] = chain["x"].astype(np.float32)
    out["type"] = chain["type"]
    out["ahead"] = chain["ahead"]
    out["x_ahead"] = chain["x_ahead"].astype(np.float32)
    out["style"] = np.full(n, SCENE_STYLES.index(render_config.scene.style), np.int8)
    out["cls"] = bin_of(chain["x"][:, 2], world.safe_set.psi_max_rad, world.sensor.num_bearing_bins)
    return out


def _chunk_job(args) -> dict[str, np.ndarray]:
    seed_seq, n, world, sampling, with_depth, with_seg, style = args
    from lf_env.bullet import RenderConfig, SceneConfig

    render = RenderConfig(scene=SceneConfig(style=style))
    return render_samples(seed_seq, n, world, sampling, with_depth, render, with_seg)


def _styles(scene: str, chunks: int) -> list[str]:
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    if scene != "mixed":
        return [scene] * chunks
    return ["realistic" if k % 2 == 0 else "primitive" for k in range(chunks)]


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
    scene: str = "mixed",
    with_seg: bool = False,
) -> Path:
    """Render ``n`` samples into ``out_dir`` (see the module docstring for the files).

    Args:
        scene: ``"realistic"``, ``"primitive"`` or ``"mixed"`` (alternating chunks).
        with_seg: Also write ``seg.npy``, the per-pixel type labels.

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
    styles = _styles(scene, len(sizes))
    jobs = [
        (sq, m, world, sampling, with_depth, with_seg, st)
        for sq, m, st in zip(seqs, sizes, styles, strict=True)
    ]
    shape = (n, cam.height_px, cam.width_px)
    arrays = {"rgb": np.lib.format.open_memmap(out_dir / "rgb.npy", "w+", np.uint8, (*shape, 3))}
    if with_depth:
        arrays["depth"] = np.lib.format.open_memmap(out_dir / "depth.npy", "w+", np.float16, shape)
    if with_seg:
        arrays["seg"] = np.lib.format.open_memmap(out_dir / "seg.npy", "w+", np.uint8, shape)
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
            for key, arr in arrays.items():
                arr[start : start + m] = res.pop(key)
            for key, val in res.items():
                labels.setdefault(key, []).append(val)
            start += m
            bar.update(m)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    for arr in arrays.values():
        arr.flush()
    np.savez(out_dir / "labels.npz", **{k: np.concatenate(v) for k, v in labels.items()})
    meta = {
        "command": command,
        "n": n,
        "seed": seed,
        "width_px": cam.width_px,
        "height_px": cam.height_px,
        "psi_max_rad": world.safe_set.psi_max_rad,
        "num_classes": world.sensor.num_bearing_bins,
        "scene": scene,
        "sampling": {
            k: list(v) if isinstance(v, tuple) else v for k, v in sampling.__dict__.items()
        },
        "with_depth": with_depth,
        "with_seg": with_seg,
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
                f"`python -m perception.dataset --out {data_dir} --n 30000 --with-seg`"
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
    parser.add_argument(
        "--with-seg", action="store_true", help="also store per-pixel type labels (detector)"
    )
    parser.add_argument(
        "--scene", choices=SCENES, default="mixed", help="scene style (mixed: alternate chunks)"
    )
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
        scene=args.scene,
        with_seg=args.with_seg,
    )
    with np.load(out / "labels.npz") as f:
        vis, det, kind = f["visible_px"], f["detected"], f["type"]
    print(
        f"wrote {args.n} images to {out} ({np.mean(kind == 1):.0%} Jackal targets): target "
        f"visible in {np.mean(vis > 0):.1%}, found by the colour detector in {np.mean(det):.1%}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
