"""Per-follower-step cost of the camera world: render, perceive, and the whole step.

Run as ``python benchmarks/bench_camera.py [--quick]``; :func:`run` returns the numbers
(milliseconds are medians; rates are steps per second of one follower; torch is limited to
one thread: "on one core"). The machine may be shared, so the ratios measured within the
run (realistic / primitive, net / colour detector) are the robust figures.

* ``frame.*``: a render worker's frame (350 one-follower worlds, 128 with ``--quick``, at
  the fast backend's closed-loop poses, rendered and perceived in one fresh process: ms of
  each, their sum ``frame_ms`` and the process's CPU ``cpu_ms``), the best of three rounds
  (two with ``--quick``);
* ``render_ms.<style>``: one noisy RGB-D frame (pose the scene, tiny renderer, depth
  linearisation, RGB-D noise) at 96 x 72, median over 100 different views of a chain (the
  dataset's pose distribution: the cost depends on what is in view), for the realistic and
  the primitive scene; ``render_ratio`` realistic / primitive;
* ``detect_hsv_ms``, ``detect_net_ms``, ``bearing_net_ms``, ``range_ms``: the pipeline's
  parts on one frame, and per image in a batch of 64 (``..._batch64``: how the protocol
  runs them, batched across worlds); ``perceive_ms.<detector>`` the whole pipeline;
* ``tiny_renderer.*``: where a frame's time goes in pybullet's tiny renderer (mean ms):
  an empty view, a quad filling the image, a ground quad filling its lower half (clipped at
  the near plane) and the extra cost of the same quad again hidden below it, the realistic
  scene looking at an empty sky and the robots' part of that, a frame with and without
  leaving out what the camera cannot see (``frame_culled_ms``, ``frame_uncut_ms``), and
  one frame's RGB-D noise;
* ``worker.*``: a render worker's loop (a batch of 350 worlds, 128 with ``--quick``,
  rendered then perceived per call), ms per frame of each part, with glibc's default
  allocator settings and with the workers' (:func:`perception.estimator.keep_freed_memory`),
  two fresh processes side by side per setting (as the protocol's two workers);
  ``worker.perceive_ratio`` kept / default;
* ``camera_env_step_ms``: ``LeaderFollowerCamera-v0.step`` (core step + render);
* ``step_ms`` / ``steps_per_s``: the whole closed-loop step, ``LeaderFollower-v0`` with the
  camera estimator + formation controller (default scene and pipeline), the number the goal
  (>= 60 steps/s) is about; ``chain2_step_ms``: the same with two followers (two frames);
* ``fast_env_step_ms``: ``LeaderFollower-v0.step`` (the surrogate backend) for reference;
* without ``--quick`` also the 224 x 224 render (both styles) and closed-loop step.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# A render worker's loop in one process (torch on one thread): ``worlds`` one-follower
# worlds at the poses of the fast backend's closed loop under the formation controller
# (every second, so each call sees other views), rendered and perceived ``calls`` times;
# prints ms per frame of rendering, perceiving and this process's CPU.
_FRAME = r"""
import json, sys, time
import numpy as np
import torch
torch.set_num_threads(1)
from lf_env import FormationController
from lf_env.config import WorldConfig
from lf_env.gym_env import LeaderFollowerVectorEnv
from perception.estimator import _Renderer, keep_freed_memory
keep_freed_memory()
worlds, calls = int(sys.argv[1]), int(sys.argv[2])
env = LeaderFollowerVectorEnv(num_envs=worlds)
policy = FormationController()
obs, info = env.reset(seed=0)
poses = []
for step in range(20 * (calls + 1)):
    obs, _, _, _, info = env.step(policy(obs))
    if step % 20 == 19:
        poses.append(np.stack([info["predecessor_pose"], info["pose"]], axis=1))
renderer = _Renderer(WorldConfig(), worlds, None, None, 1, own_process=False)
rows = np.arange(worlds)
renderer.start(rows, list(range(worlds)))
renderer.measure(rows, poses[0])  # warm-up
before = dict(renderer.counters)
cpu = time.process_time()
for k in range(1, calls + 1):
    renderer.measure(rows, poses[k])
cpu = time.process_time() - cpu
c = renderer.counters
frames = c["frames"] - before["frames"]
render = 1000 * (c["render_s"] - before["render_s"]) / frames
perceive = 1000 * (c["perceive_s"] - before["perceive_s"]) / frames
print(json.dumps({"render_ms": render, "perceive_ms": perceive,
                  "frame_ms": render + perceive, "cpu_ms": 1000 * cpu / frames}))
"""


def _median_ms(fn, n: int) -> float:
    fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def _closed_loop(config, n: int) -> tuple[float, float]:
    from lf_env.controllers import FormationController
    from lf_env.gym_env import LeaderFollowerEnv

    env = LeaderFollowerEnv(config, estimator="camera", terminate_on_violation=False)
    ctrl = FormationController.from_config(config)
    obs, _ = env.reset(seed=0)
    lo, hi = env.action_space.low, env.action_space.high
    times = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            obs, _, term, trunc, _ = env.step(np.clip(ctrl(obs), lo, hi).astype(np.float32))
            if term or trunc:
                obs, _ = env.reset()
            times.append(time.perf_counter() - t0)
    finally:
        env.close()
    med = float(np.median(times))
    return 1000.0 * med, float(len(times) / np.sum(times))


def _chain_step_ms(config, n: int) -> float:
    """Median step of the PettingZoo env with the camera estimator, two followers."""
    from dataclasses import replace

    from lf_env import leader_follower_v0
    from lf_env.controllers import FormationController

    chain = replace(config, num_followers=2, terminate_on_violation=False)
    env = leader_follower_v0.parallel_env(config=chain, estimator="camera")
    ctrl = FormationController.from_config(chain)
    obs, _ = env.reset(seed=0)
    lo, hi = env.action_space("follower_1").low, env.action_space("follower_1").high

    def step():
        nonlocal obs
        acts = {f: np.clip(ctrl(obs[f]), lo, hi).astype(np.float32) for f in env.followers}
        obs, _, term, trunc, _ = env.step({"leader_0": 0, **acts})
        if not env.agents:
            obs, _ = env.reset()

    try:
        return _median_ms(step, n)
    finally:
        env.close()


def _views(world, count: int) -> list[np.ndarray]:
    """``count`` chain views ([4, 3] poses: leader, two followers, camera follower)."""
    from perception.dataset import SamplingConfig, sample_chain_poses

    chain = sample_chain_poses(np.random.default_rng(0), count, world, SamplingConfig())
    return list(chain["poses"])


def _render_ms(world, style: str, views: list[np.ndarray]) -> float:
    from dataclasses import replace

    from lf_env.bullet import CameraRig, RenderConfig, SceneConfig

    rig = CameraRig(replace(world, num_followers=3), RenderConfig(scene=SceneConfig(style=style)))
    rng = np.random.default_rng(0)
    rig.new_episode(rng)
    try:
        k = iter(range(10**9))
        return _median_ms(lambda: rig.capture(views[next(k) % len(views)], rng, followers=[2]), 300)
    finally:
        rig.close()


def _tiny_renderer_costs(n: int = 300) -> dict:
    """Where a 96 x 72 frame's time goes in pybullet's tiny renderer (mean ms of
    ``getCameraImage``): bare quads in an empty client, the realistic scene looking at an
    empty sky (every triangle transformed, none drawn), frames with and without culling
    (the same views), and the RGB-D noise draws of one frame."""
    import pybullet as p

    from lf_env.bullet import CameraRig, RenderConfig
    from lf_env.bullet.camera import CameraModel, look_at
    from lf_env.bullet.noise import degrade_depth, degrade_rgb
    from lf_env.bullet.robots import DARK_RGBA, GREY_RGBA
    from lf_env.config import WorldConfig

    world, render = WorldConfig(), RenderConfig()
    cam = CameraModel(world.camera, render.near_m, render.far_m)
    proj = cam.projection_matrix
    flags = p.ER_NO_SEGMENTATION_MASK

    def mean_ms(fn) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return 1000.0 * (time.perf_counter() - t0) / n

    def image(client, view):
        return p.getCameraImage(
            cam.width, cam.height, view, proj, renderer=p.ER_TINY_RENDERER, flags=flags,
            physicsClientId=client,
        )  # fmt: skip

    def quad(client, corners, normal) -> None:
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=corners, indices=[0, 1, 2, 0, 2, 3], normals=[normal] * 4,
            physicsClientId=client,
        )  # fmt: skip
        p.createMultiBody(0.0, -1, vis, [0.0, 0.0, 0.0], physicsClientId=client)

    ahead = look_at(np.array([0.0, 0.0, 0.3]), np.array([5.0, 0.0, 0.3]), np.array([0, 0, 1.0]))
    out: dict = {}
    client = p.connect(p.DIRECT)
    try:
        out["empty_ms"] = mean_ms(lambda: image(client, ahead))
        quad(client, [[2, -20, -20], [2, -20, 20], [2, 20, 20], [2, 20, -20]], [-1, 0, 0])
        out["full_image_quad_ms"] = mean_ms(lambda: image(client, ahead))
    finally:
        p.disconnect(client)
    client = p.connect(p.DIRECT)
    try:
        ground = [[-20, -20, 0.0], [20, -20, 0.0], [20, 20, 0.0], [-20, 20, 0.0]]
        quad(client, ground, [0, 0, 1])
        out["ground_quad_ms"] = mean_ms(lambda: image(client, ahead))
        quad(client, [[x, y, -0.01] for x, y, _ in ground], [0, 0, 1])
        out["ground_quad_hidden_below_extra_ms"] = (
            mean_ms(lambda: image(client, ahead)) - out["ground_quad_ms"]
        )
    finally:
        p.disconnect(client)

    rig = CameraRig(world, render)
    scene = rig.scene
    try:
        scene.set_poses(np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
        sky = look_at(
            np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.001, 10.0]), np.array([0, 0, 1.0])
        )
        out["sky_view_ms"] = mean_ms(lambda: image(scene.client, sky))
        with_robots = out["sky_view_ms"]
        for body in scene.robot_ids:
            for link in (-1, 0, 1):
                p.changeVisualShape(
                    body, link, rgbaColor=[0, 0, 0, 0], physicsClientId=scene.client
                )
        out["sky_view_robots_ms"] = with_robots - mean_ms(lambda: image(scene.client, sky))
        scene.apply_appearance(rig.appearance)
        for body in scene.robot_ids:
            for link, rgba in ((0, DARK_RGBA), (1, GREY_RGBA)):
                p.changeVisualShape(body, link, rgbaColor=list(rgba), physicsClientId=scene.client)
        views = _views(world, 100)
        own = scene.robot_ids[1]
        view_of = [cam.view_matrix(v[3]) for v in views]
        k = iter(range(10**9))

        def frame(cull: bool) -> None:
            i = next(k) % len(views)
            scene.set_poses(views[i][[0, 3]])
            scene.cull = cull
            scene.render(view_of[i], proj, cam.width, cam.height, rig.appearance, hide=(own,))

        out["frame_uncut_ms"] = mean_ms(lambda: frame(False))
        out["frame_culled_ms"] = mean_ms(lambda: frame(True))
        rgb, zbuf, _ = scene.render(view_of[0], proj, cam.width, cam.height, rig.appearance)
        depth = cam.linearize_depth(zbuf)
        rng = np.random.default_rng(0)
        cfg = rig.render_config
        out["noise_ms"] = mean_ms(
            lambda: (degrade_rgb(rgb, rng, cfg.image), degrade_depth(depth, rng, cfg.depth))
        )
    finally:
        rig.close()
    return out


def _worker_loop(keep: bool, worlds: int, calls: int) -> dict:
    """A render worker's loop in this (fresh) process: ``calls`` frames of ``worlds``
    worlds, rendered and perceived as one batch each; ms per frame of each part."""
    import torch

    from lf_env.config import WorldConfig
    from perception.dataset import SamplingConfig, sample_chain_poses
    from perception.estimator import _Renderer, keep_freed_memory

    torch.set_num_threads(1)
    kept = keep_freed_memory() if keep else False
    world = WorldConfig()
    renderer = _Renderer(world, worlds, None, None, 1, own_process=False)
    chain = sample_chain_poses(np.random.default_rng(0), 3 * worlds, world, SamplingConfig())
    # One-follower worlds: the chain views' leader and camera follower.
    poses = chain["poses"][:, [0, 3]].reshape(3, worlds, 2, 3)
    rows = np.arange(worlds)
    renderer.start(rows, list(range(worlds)))
    try:
        renderer.measure(rows, poses[0])  # warm-up
        before = dict(renderer.counters)
        for k in range(calls):
            renderer.measure(rows, poses[k % 3])
        c = renderer.counters
        frames = c["frames"] - before["frames"]
        return {
            "kept": kept,
            "render_ms": 1000 * (c["render_s"] - before["render_s"]) / frames,
            "perceive_ms": 1000 * (c["perceive_s"] - before["perceive_s"]) / frames,
        }
    finally:
        renderer.close()


def _worker_frame_ms(worlds: int, calls: int) -> dict:
    """:func:`_worker_loop` with the allocator's default and with render workers' setting
    (:func:`perception.estimator.keep_freed_memory`): two fresh spawned processes at once
    per setting, as the protocol's two render workers run; their mean ms per frame."""
    import multiprocessing as mp

    out: dict = {}
    runs = {}
    for name, keep in (("default", False), ("kept", True)):
        with mp.get_context("spawn").Pool(2, maxtasksperchild=1) as pool:
            runs[name] = pool.starmap(_worker_loop, [(keep, worlds, calls)] * 2)
        for part in ("render_ms", "perceive_ms"):
            out[f"{part}.{name}"] = float(np.mean([r[part] for r in runs[name]]))
    out["perceive_ratio"] = out["perceive_ms.kept"] / out["perceive_ms.default"]
    # 0 where the setting could not be applied (not glibc): then the ratio measures nothing.
    out["setting_applied"] = float(all(r["kept"] for r in runs["kept"]))
    return out


def _frame_ms(worlds: int, calls: int, rounds: int) -> dict:
    """:data:`_FRAME` in a fresh process per round: the best (least) of ``rounds`` per part."""
    best: dict[str, float] = {}
    for _ in range(rounds):
        out = subprocess.run(
            [sys.executable, "-c", _FRAME, str(worlds), str(calls)],
            check=True, capture_output=True, text=True, cwd=ROOT,
        )  # fmt: skip
        for key, value in json.loads(out.stdout.strip().splitlines()[-1]).items():
            best[key] = min(best.get(key, np.inf), value)
    return best


def run(quick: bool = False) -> dict:
    """Measure and return the timings (ms) and rates (steps/s)."""
    import gymnasium as gym
    import torch

    import lf_env  # noqa: F401 - registers the envs
    from lf_env.bullet import CameraRig, LeaderFollowerCameraEnv, RenderConfig
    from lf_env.config import CameraConfig, WorldConfig
    from lf_env.geometry import follower_pose_from_relative
    from perception.detector import detect
    from perception.pipeline import PerceptionPipeline, PipelineConfig
    from perception.range import box_mean_depth, central_boxes

    torch.set_num_threads(1)
    n = 200 if quick else 1000
    out: dict = {"torch_threads": 1}
    out["frame"] = _frame_ms(
        worlds=128 if quick else 350, calls=2 if quick else 4, rounds=2 if quick else 3
    )
    world = WorldConfig()
    views = _views(world, 100)
    out["render_ms"] = {s: _render_ms(world, s, views) for s in ("realistic", "primitive")}
    out["render_ratio"] = out["render_ms"]["realistic"] / out["render_ms"]["primitive"]

    rig = CameraRig(world, RenderConfig())
    rng = np.random.default_rng(0)
    lead = np.array([2.0, 0.0, 0.0])
    poses = np.stack([lead, follower_pose_from_relative(lead, np.array([1.5, 0.0, 0.2]), 0.254)])
    frame = rig.capture(poses, rng)[0]
    rig.close()
    pipes = {
        d: PerceptionPipeline(world.camera, PipelineConfig(detector=d)) for d in ("net", "hsv")
    }
    rgb, depth = frame.rgb[None], frame.depth[None]
    rgb64, depth64 = np.repeat(rgb, 64, 0), np.repeat(depth, 64, 0)
    det = detect(rgb)
    net, detector = pipes["net"].model, pipes["net"].detector_model
    out["detect_hsv_ms"] = _median_ms(lambda: detect(rgb), n)
    out["detect_net_ms"] = _median_ms(lambda: detector.detect(rgb), n)
    out["bearing_net_ms"] = _median_ms(lambda: net.predict(rgb), n)
    out["range_ms"] = _median_ms(lambda: box_mean_depth(depth, central_boxes(det.boxes)), n)
    m = max(5, n // 20)
    out["detect_hsv_ms_batch64"] = _median_ms(lambda: detect(rgb64), m) / 64
    out["detect_net_ms_batch64"] = _median_ms(lambda: detector.detect(rgb64), m) / 64
    out["bearing_net_ms_batch64"] = _median_ms(lambda: net.predict(rgb64), m) / 64
    out["perceive_ms"] = {
        d: _median_ms(lambda p=p: p.run(rgb, depth, [0.0], [0.0]), n) for d, p in pipes.items()
    }
    out["perceive_ms_batch64"] = {
        d: _median_ms(lambda p=p: p.run(rgb64, depth64, np.zeros(64), np.zeros(64)), m) / 64
        for d, p in pipes.items()
    }

    out["tiny_renderer"] = _tiny_renderer_costs(100 if quick else 300)
    out["worker"] = _worker_frame_ms(worlds=128 if quick else 350, calls=2 if quick else 4)

    env = LeaderFollowerCameraEnv()
    env.reset(seed=0)
    action = np.array([0.6, 0.0], np.float32)

    def cam_step():
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset()

    out["camera_env_step_ms"] = _median_ms(cam_step, n)
    env.close()
    fast = gym.make("LeaderFollower-v0")
    fast.reset(seed=0)

    def fast_step():
        _, _, term, trunc, _ = fast.step(action)
        if term or trunc:
            fast.reset()

    out["fast_env_step_ms"] = _median_ms(fast_step, n)
    out["step_ms"], out["steps_per_s"] = _closed_loop(world, n)
    out["chain2_step_ms"] = _chain_step_ms(world, n // 2)
    out["goal_steps_per_s"] = 60.0
    if not quick:
        big = WorldConfig(camera=CameraConfig(width_px=224, height_px=224))
        out["render_224_ms"] = {s: _render_ms(big, s, views) for s in ("realistic", "primitive")}
        out["step_224_ms"], out["steps_per_s_224"] = _closed_loop(big, n // 4)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    for key, value in run(quick=args.quick).items():
        for sub, v in value.items() if isinstance(value, dict) else [("", value)]:
            name = f"{key}.{sub}" if sub else key
            print(f"  {name:34s} {v if isinstance(v, str) else f'{v:10.3f}'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
