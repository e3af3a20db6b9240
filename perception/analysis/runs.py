"""The records the analysis works on: the camera closed loop, static renders, the range
study, and the closed loop with the surrogate estimator."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from lf_env.config import SensorConfig, WorldConfig

__all__ = ["range_study", "run_closed_loop", "run_static", "surrogate_closed_loop"]


def run_closed_loop(
    episodes: int,
    seed: int,
    world: WorldConfig,
    pipeline=None,
    render_config=None,
    progress: bool = True,
    control_on: str = "estimate",
) -> dict[str, np.ndarray]:
    """Closed-loop rollouts of ``LeaderFollower-v0`` with the camera estimator (the real
    pipeline on rendered frames) under the nominal controller.

    ``control_on="truth"`` feeds the controller the true state instead of the estimate
    (the pipeline still runs): a diagnostic that separates the pipeline's own error
    structure from what the feedback of its errors does to the trajectories.

    Returns:
        Per-step arrays (episodes concatenated): ``episode``, ``step``, ``x_true``,
        ``x_hat`` (held), ``fresh`` (this step's estimate, NaN if none), ``valid``,
        ``since``, ``heading_own``, ``heading_pred`` (true), ``phi_box`` (bearing of the
        detector's box centre), ``terminated`` (per episode, at its last step), and timing
        ``seconds``.
    """
    from tqdm import tqdm

    from lf_env.controllers import FormationController
    from lf_env.core import OBS_INDEX
    from lf_env.gym_env import LeaderFollowerEnv

    if control_on not in ("estimate", "truth"):
        raise ValueError(f"control_on must be 'estimate' or 'truth', got {control_on!r}")

    kwargs = {"workers": 0, "pipeline": pipeline, "render_config": render_config}
    env = LeaderFollowerEnv(world, estimator="camera", estimator_kwargs=kwargs)
    estimator = env.world.estimator
    ctrl = FormationController.from_config(world)
    lo, hi = env.action_space.low, env.action_space.high
    rec: dict[str, list] = {
        k: []
        for k in (
            "episode",
            "step",
            "x_true",
            "x_hat",
            "fresh",
            "valid",
            "since",
            "heading_own",
            "heading_pred",
            "phi_box",
            "terminated",
        )
    }
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, desc="closed loop", unit="episode", disable=not progress)

    def record(e, k, obs, info, term):
        rec["episode"].append(e)
        rec["step"].append(k)
        rec["x_true"].append(info["x_true"])
        rec["x_hat"].append(info["x_hat"])
        rec["valid"].append(info["estimate_valid"])
        rec["fresh"].append(info["x_hat"] if info["estimate_valid"] else np.full(3, np.nan))
        rec["since"].append(info["steps_since_detection"])
        rec["heading_own"].append(info["pose"][2])
        rec["heading_pred"].append(info["predecessor_pose"][2])
        rec["phi_box"].append(float(estimator.last_phi_box[0, 0]))
        rec["terminated"].append(term)

    n_steps = 0
    try:
        for e in range(episodes):
            obs, info = env.reset(seed=seed + e)
            record(e, 0, obs, info, False)
            k = 0
            while True:
                if control_on == "truth":
                    obs = obs.copy()
                    obs[OBS_INDEX["x_hat"]] = info["x_true"]
                action = np.clip(ctrl(obs), lo, hi).astype(np.float32)
                obs, _, term, trunc, info = env.step(action)
                k += 1
                record(e, k, obs, info, term)
                if term or trunc:
                    break
            n_steps += k
            bar.update(1)
    finally:
        bar.close()
        env.close()
    out = {k: np.asarray(v) for k, v in rec.items()}
    out["seconds"] = np.asarray(time.perf_counter() - t0)
    out["steps_per_second"] = np.asarray(n_steps / float(out["seconds"]))
    return out


def run_static(
    n: int, seed: int, world: WorldConfig, pipeline=None, render_config=None
) -> dict[str, np.ndarray]:
    """The pipeline on ``n`` independent renders concentrated around the FOV edges.

    Relative poses: L ~ U(0.5, 3.0), alpha ~ U(-1, 1), |phi| ~ U(psi - 0.35, psi + 0.3) with a
    random sign (true headings: no IMU noise).
    """
    from perception.dataset import leader_pose_from_relative, sample_poses
    from perception.pipeline import PerceptionPipeline

    pipeline = pipeline or PerceptionPipeline(world.camera)
    rng = np.random.default_rng(seed)
    psi = world.safe_set.psi_max_rad
    poses, _ = sample_poses(rng, n, world, _static_sampling())
    x = np.stack(
        [
            rng.uniform(0.5, 3.0, n),
            rng.uniform(-1.0, 1.0, n),
            rng.choice([-1.0, 1.0], n) * rng.uniform(psi - 0.35, psi + 0.3, n),
        ],
        axis=1,
    )
    poses[:, 0] = leader_pose_from_relative(poses[:, 1], x, world.camera.offset_m)
    rgb, depth = _render(world, poses, rng, render_config)
    res = pipeline.run(rgb, depth, poses[:, 1, 2], poses[:, 0, 2])
    return {"x_true": x, "fresh": res.x_hat, "valid": res.valid, "phi_box": res.phi_box}


def range_study(
    n: int, seed: int, world: WorldConfig, pipeline=None, render_config=None
) -> dict[str, Any]:
    """Compare range estimators on ``n`` renders with the leader fully in view.

    Variants: mean z-depth in the full box (the paper) or in the central half box, each as
    z-depth or converted to distance with cos(phi_hat). L ~ U(0.4, 3.2), alpha ~ U(-pi, pi)
    (every side of the leader), phi inside the FOV with the whole leader visible.

    Returns:
        ``{variant: {"bias_m", "std_m", "rmse_no_offset_m", "rmse_m", "p95_abs_m"}}``:
        bias = mean(L_hat - L) without any offset; rmse and p95 after subtracting the
        bias (i.e. with the best constant surface offset); plus ``best`` (lowest rmse) and
        its ``surface_offset_m`` (= -bias).
    """
    from perception.dataset import leader_pose_from_relative, sample_poses
    from perception.pipeline import PerceptionPipeline
    from perception.range import box_mean_depth, central_boxes

    pipeline = pipeline or PerceptionPipeline(world.camera)
    rng = np.random.default_rng(seed)
    psi = world.safe_set.psi_max_rad
    poses, _ = sample_poses(rng, n, world, _static_sampling())
    dist = rng.uniform(0.4, 3.2, n)
    lim = psi - np.arctan2(0.16, dist) - 0.02
    x = np.stack([dist, rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n) * lim], axis=1)
    poses[:, 0] = leader_pose_from_relative(poses[:, 1], x, world.camera.offset_m)
    rgb, depth = _render(world, poses, rng, render_config)
    res = pipeline.run(rgb, depth, np.zeros(n), np.zeros(n))
    ok = res.valid
    phi_hat = res.x_hat[:, 2]
    out: dict[str, Any] = {"n": int(ok.sum())}
    for box_name, boxes in (("full", res.boxes), ("central", central_boxes(res.boxes))):
        mean_z, _ = box_mean_depth(depth, boxes)
        for conv in ("z", "euclidean"):
            est = mean_z / np.cos(phi_hat) if conv == "euclidean" else mean_z
            err = (est - x[:, 0])[ok & np.isfinite(est)]
            bias = float(err.mean())
            out[f"{box_name}_{conv}"] = {
                "bias_m": bias,
                "std_m": float(err.std()),
                "rmse_no_offset_m": float(np.sqrt(np.mean(err**2))),
                "rmse_m": float(np.sqrt(np.mean((err - bias) ** 2))),
                "p95_abs_m": float(np.quantile(np.abs(err - bias), 0.95)),
            }
    best = min((k for k in out if k != "n"), key=lambda k: out[k]["rmse_m"])
    out["best"] = best
    out["surface_offset_m"] = -out[best]["bias_m"]
    return out


def _render(
    world: WorldConfig, poses: np.ndarray, rng: np.random.Generator, render_config=None
) -> tuple[np.ndarray, np.ndarray]:
    """RGB ``[n, H, W, 3]`` and depth ``[n, H, W]`` of ``n`` independent scenes, one camera
    frame each (``poses [n, 2, 3]``: leader and follower world poses), each a new episode
    of the rig (randomised scene) drawn from ``rng``."""
    from lf_env.bullet import CameraRig, RenderConfig

    n = poses.shape[0]
    rig = CameraRig(world, render_config or RenderConfig())
    rgb = np.empty((n, world.camera.height_px, world.camera.width_px, 3), np.uint8)
    depth = np.empty((n, world.camera.height_px, world.camera.width_px), np.float32)
    try:
        for i in range(n):
            rig.new_episode(rng)
            frame = rig.capture(poses[i], rng)[0]
            rgb[i], depth[i] = frame.rgb, frame.depth
    finally:
        rig.close()
    return rgb, depth


def _static_sampling():
    from perception.dataset import SamplingConfig

    return SamplingConfig()


def surrogate_closed_loop(
    episodes: int, seed: int, world: WorldConfig, sensor: SensorConfig
) -> dict[str, np.ndarray]:
    """The closed loop with the surrogate estimator of parameters ``sensor`` (same controller).

    All episodes run batched in one :class:`lf_env.core.World`; a world's steps are
    recorded until its episode ends.
    """
    from lf_env.controllers import FormationController
    from lf_env.core import OBS_INDEX, World

    cfg = replace(world, sensor=sensor)
    w = World(cfg, num_worlds=episodes)
    snap = w.reset(seeds=[seed + e for e in range(episodes)])
    ctrl = FormationController.from_config(cfg)
    lo, hi = np.array(cfg.follower_limits.lower), np.array(cfg.follower_limits.upper)
    alive = np.ones(episodes, dtype=bool)
    xs, xh, ep, valid = [], [], [], []
    while alive.any():
        xs.append(snap.x_true[alive, 0])
        xh.append(snap.x_hat[alive, 0])
        valid.append(snap.obs[alive, 0, OBS_INDEX["valid"].start] > 0.5)
        ep.append(np.flatnonzero(alive))
        act = np.clip(ctrl(snap.obs[:, 0]), lo, hi)[:, None, :]
        snap = w.step(act)
        done = snap.terminated | snap.truncated
        # The step that ends an episode is recorded too, then the world stops.
        xs.append(snap.x_true[alive & done, 0])
        xh.append(snap.x_hat[alive & done, 0])
        valid.append(snap.obs[alive & done, 0, OBS_INDEX["valid"].start] > 0.5)
        ep.append(np.flatnonzero(alive & done))
        alive &= ~done
    return {
        "x_true": np.concatenate(xs),
        "x_hat": np.concatenate(xh),
        "valid": np.concatenate(valid),
        "episode": np.concatenate(ep),
    }
