"""Tests for lf_env.bullet: scene, camera geometry, RGB-D noise, camera envs."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import lf_env
from lf_env.bullet import (
    CameraModel,
    CameraParallelEnv,
    CameraRig,
    DepthNoiseConfig,
    ImageNoiseConfig,
    LeaderFollowerCameraEnv,
    RenderConfig,
    SceneConfig,
    degrade_depth,
    degrade_rgb,
)
from lf_env.bullet import scene as scene_module
from lf_env.bullet.env import ESTIMATE_INFO_KEYS, mask_bbox
from lf_env.bullet.noise import standard_normal
from lf_env.config import CameraConfig, WorldConfig
from lf_env.core import OBS_INDEX
from lf_env.geometry import follower_pose_from_relative

D = 0.254


@pytest.fixture(scope="module")
def clean_rig():
    rig = CameraRig(WorldConfig(), RenderConfig.clean())
    yield rig
    rig.close()


def _poses(x: np.ndarray, leader=(2.0, 0.0, 0.0)) -> np.ndarray:
    lead = np.asarray(leader, dtype=float)
    return np.stack([lead, follower_pose_from_relative(lead, np.asarray(x, float), D)])


# ----------------------------------------------------------------- camera
def test_camera_matrices_match_pybullet():
    import pybullet as p

    cam = CameraModel(CameraConfig(), 0.05, 30.0)
    ref = p.computeProjectionMatrixFOV(math.degrees(cam.fov_v_rad), 96 / 72, 0.05, 30.0)
    np.testing.assert_allclose(cam.projection_matrix, ref, atol=1e-6)
    pose = np.array([1.0, -2.0, 0.7])
    eye = cam.eye(pose)
    ref = p.computeViewMatrix(
        eye.tolist(), (eye + [math.cos(0.7), math.sin(0.7), 0]).tolist(), [0, 0, 1]
    )
    np.testing.assert_allclose(cam.view_matrix(pose), ref, atol=1e-6)


def test_intrinsics_follow_the_horizontal_fov():
    cam = CameraModel(CameraConfig(width_px=224, height_px=224))
    assert cam.fx == pytest.approx(112 / math.tan(0.76))
    assert cam.fy == pytest.approx(cam.fx)
    assert cam.fov_v_rad == pytest.approx(1.52)  # square image: vertical fov = horizontal
    cam = CameraModel(CameraConfig())
    assert cam.fov_v_rad < cam.fov_h_rad
    assert cam.bearing_of_column(0.0) == pytest.approx(0.76)  # image's left edge is +psi_max
    assert cam.bearing_of_column(96.0) == pytest.approx(-0.76)
    phi = np.linspace(-0.7, 0.7, 9)
    np.testing.assert_allclose(cam.bearing_of_column(cam.column_of_bearing(phi)), phi)


def test_extrinsics_are_consistent_with_projection():
    cam = CameraModel(CameraConfig())
    pose = np.array([0.5, 1.0, 0.3])
    t = cam.world_to_camera(pose)
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    point = cam.eye(pose) + 2.0 * np.array([math.cos(0.3), math.sin(0.3), 0.0])
    u, v, z = cam.project(point, pose)
    assert (u, v, z) == pytest.approx((48.0, 36.0, 2.0))
    body = np.array(
        [[math.cos(0.3), -math.sin(0.3), 0, 0.5], [math.sin(0.3), math.cos(0.3), 0, 1.0]]
    )
    base = np.vstack([body, [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(base @ cam.base_to_camera(), t, atol=1e-12)


# ------------------------------------------------------------------ scene
@pytest.mark.parametrize("size", [(96, 72), (224, 224)])
def test_frame_shapes_and_dtypes(size):
    cfg = WorldConfig(camera=CameraConfig(width_px=size[0], height_px=size[1]))
    rig = CameraRig(cfg, RenderConfig())
    try:
        frame = rig.capture(_poses([1.5, 0.0, 0.0]), np.random.default_rng(0), masks=True)[0]
    finally:
        rig.close()
    w, h = size
    assert frame.rgb.shape == (h, w, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (h, w) and frame.depth.dtype == np.float32
    assert frame.mask.shape == (h, w) and frame.mask.dtype == bool
    assert frame.mask.sum() > 10
    assert np.all((frame.depth == 0) | (frame.depth >= 0.15))


@pytest.mark.parametrize("dist", [0.4, 1.5, 2.7, 6.0])
def test_depth_at_a_known_distance(dist):
    import pybullet as p

    rig = CameraRig(WorldConfig(), RenderConfig.clean())
    try:
        # A wide panel facing the camera, its front face ``dist`` ahead of the lens.
        follower = np.array([-20.0, 0.0, 0.0])  # far from the robots' default poses
        poses = np.stack([np.array([30.0, 30.0, 0.0]), follower])
        eye = rig.camera.eye(follower)
        cid = rig.scene.client
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.05, 3.0, 2.0], rgbaColor=[0, 0, 1, 1], physicsClientId=cid
        )
        body = p.createMultiBody(
            0, -1, vis, basePosition=[eye[0] + dist + 0.05, eye[1], 0.0], physicsClientId=cid
        )
        frame = rig.capture(poses, None)[0]
        rows, cols = np.nonzero(np.abs(frame.exact_depth - dist) < 0.5)
        assert rows.size > 0.25 * frame.depth.size  # the panel fills much of the image
        centre = frame.exact_depth[30:42, 40:56]
        np.testing.assert_allclose(centre, dist, atol=0.01)
        np.testing.assert_allclose(frame.depth[30:42, 40:56], dist, atol=0.01)
        p.removeBody(body, physicsClientId=cid)
    finally:
        rig.close()


@pytest.mark.parametrize("style, rear_m", [("primitive", 0.12), ("realistic", 0.1035)])
def test_leader_rear_face_depth(style, rear_m):
    # Leader straight ahead, same heading: its rear face (the primitive box: half its
    # 0.24 m length; the ROSbot: its rear sensor panel) is perpendicular to the optical axis.
    dist = 1.5
    clean = RenderConfig.clean()
    rig = CameraRig(WorldConfig(), replace(clean, scene=SceneConfig(style=style)))
    try:
        frame = rig.capture(_poses([dist, 0.0, 0.0]), None, masks=True)[0]
    finally:
        rig.close()
    z = frame.exact_depth[frame.mask]
    assert z.min() == pytest.approx(dist - rear_m, abs=0.01)


def test_leader_appears_at_its_bearing(clean_rig):
    for phi in (-0.5, 0.0, 0.3):
        frame = clean_rig.capture(_poses([1.5, -phi, phi]), None, masks=True)[0]
        u0, _, u1, _ = mask_bbox(frame.mask)
        # The leader faces the camera's line of sight (alpha + phi = 0... it is seen from
        # behind), so its box is centred on its bearing to within a pixel.
        assert 0.5 * (u0 + u1) == pytest.approx(clean_rig.camera.column_of_bearing(phi), abs=1.0)


def test_leader_outside_the_fov_is_not_in_the_image(clean_rig):
    frame = clean_rig.capture(_poses([1.5, -1.2, 1.2]), None, masks=True)[0]
    assert not frame.mask.any()
    assert np.all(mask_bbox(frame.mask) == -1)


def test_same_seed_gives_identical_images():
    def run(seed):
        env = LeaderFollowerCameraEnv()
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        for _ in range(3):
            obs, *_ = env.step(np.array([0.5, 0.1], np.float32))
            frames.append(obs)
        env.close()
        return frames

    a, b, c = run(3), run(3), run(4)
    for fa, fb in zip(a, b, strict=True):
        for key in fa:
            np.testing.assert_array_equal(fa[key], fb[key])
    assert not np.array_equal(a[1]["rgb"], c[1]["rgb"])


def test_depth_noise_grows_with_range():
    rng = np.random.default_rng(0)
    cfg = DepthNoiseConfig(dropout_prob=0.0, edge_dropout_prob=0.0)
    stds = []
    for z in (1.0, 2.0, 4.0):
        exact = np.full((72, 96), z, np.float32)
        err = np.stack([degrade_depth(exact, rng, cfg) - z for _ in range(20)])
        stds.append(err.std())
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.25)
    assert stds[2] / stds[1] == pytest.approx(4.0, rel=0.25)


def test_standard_normal_is_the_standard_normal():
    """The Box-Muller draws against the normal CDF and against numpy's own normals: KS,
    moments, tail frequencies, and no dependence between the two normals of a pair or
    between neighbours."""
    from scipy import stats

    rng = np.random.default_rng(2)
    z = standard_normal(rng, 1_000_000).astype(float)
    ref = rng.standard_normal(1_000_000)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert stats.ks_2samp(z, ref).pvalue > 1e-3
    assert abs(z.mean()) < 5 * 1e-3 and abs(z.std() - 1.0) < 5 * 7.1e-4
    assert abs(stats.skew(z)) < 5 * 2.4e-3 and abs(stats.kurtosis(z)) < 5 * 4.9e-3
    for k, p in ((1.0, 0.3173), (2.0, 0.0455), (3.0, 0.0027)):
        assert stats.binomtest(int((np.abs(z) > k).sum()), z.size, p).pvalue > 1e-3
    assert np.abs(z).max() <= np.sqrt(-2.0 * np.log(2.0**-24)) + 1e-5
    pairs = standard_normal(rng, 200_000)
    for a, b in ((pairs[:100_000], pairs[100_000:]), (pairs[:-1], pairs[1:])):
        assert abs(np.corrcoef(a, b)[0, 1]) < 5 / np.sqrt(a.size)
        assert abs(np.corrcoef(a**2, b**2)[0, 1]) < 5 / np.sqrt(a.size)
    assert standard_normal(rng, (3, 4)).shape == (3, 4)
    assert standard_normal(rng, (3, 4)).dtype == np.float32
    assert standard_normal(rng, 0).shape == (0,)
    # Same generator state, same draws.
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    np.testing.assert_array_equal(standard_normal(a, 7), standard_normal(b, 7))


def test_noisy_images_are_distributed_as_with_numpys_normals():
    """The RGB and depth noise of one frame, against the same formulas with numpy's float32
    normals: the same distribution of output levels (chi-square) and of depth errors (KS)."""
    from scipy import stats

    rng = np.random.default_rng(3)
    image = ImageNoiseConfig(exposure_jitter=0.0)
    levels = np.array([0, 1, 2, 100, 128, 254, 255], dtype=np.uint8)
    rgb = np.broadcast_to(levels, (72, 96, 7)).reshape(72, 224, 3)[:, :96].copy()
    ref_rng = np.random.default_rng(4)

    def reference_rgb(img):
        out = img.astype(np.float32) + np.float32(image.pixel_std) * ref_rng.standard_normal(
            img.shape, dtype=np.float32
        )
        return (np.clip(out, 0.0, 255.0) + 0.5).astype(np.uint8)

    new = np.stack([degrade_rgb(rgb, rng, image) for _ in range(40)])
    old = np.stack([reference_rgb(rgb) for _ in range(40)])
    for level in levels:
        at = rgb == level
        a, b = new[:, at].ravel(), old[:, at].ravel()
        values = np.union1d(a, b)
        table = np.array([[np.sum(a == v) for v in values], [np.sum(b == v) for v in values]])
        table = table[:, table.sum(axis=0) >= 10]
        assert stats.chi2_contingency(table).pvalue > 1e-3, level
    depth = DepthNoiseConfig(dropout_prob=0.0, edge_dropout_prob=0.0, smooth_std_quad=0.0)
    exact = np.full((72, 96), 2.5, np.float32)
    err = np.stack([degrade_depth(exact, rng, depth) - exact for _ in range(20)]).ravel()
    std = depth.floor_std_m + depth.pixel_std_quad * 2.5**2
    assert stats.kstest(err / std, "norm").pvalue > 1e-3
    assert stats.ks_2samp(err / std, ref_rng.standard_normal(err.size)).pvalue > 1e-3


def test_depth_missing_pixels_are_zero():
    rng = np.random.default_rng(1)
    exact = np.full((72, 96), 2.0, np.float32)
    exact[:, :10] = 30.0  # no surface
    exact[:, 10:20] = 0.1  # too close
    out = degrade_depth(exact, rng, DepthNoiseConfig(dropout_prob=0.05))
    assert np.all(out[:, :20] == 0.0)
    frac = np.mean(out[:, 20:] == 0.0)
    assert 0.02 < frac < 0.1


def test_render_config_validation():
    with pytest.raises(ValueError, match="max_range_m"):
        RenderConfig(far_m=5.0)
    with pytest.raises(ValueError, match="min_range_m must be < max_range_m"):
        DepthNoiseConfig(min_range_m=3.0, max_range_m=2.0)
    with pytest.raises(ValueError, match="leader_rgb"):
        SceneConfig(leader_rgb=(1.2, 0.0, 0.0))
    with pytest.raises(ValueError, match="colour_jitter"):
        ImageNoiseConfig(colour_jitter=1.5)
    with pytest.raises(ValueError, match="render_mode"):
        LeaderFollowerCameraEnv(render_mode="video")
    with pytest.raises(ValueError, match="render_config must be a RenderConfig"):
        LeaderFollowerCameraEnv(render_config={"far_m": 3})


def test_human_mode_without_display_says_so(monkeypatch):
    monkeypatch.setattr(scene_module, "display_available", lambda: False)
    with pytest.raises(RuntimeError, match="no display is available"):
        LeaderFollowerCameraEnv(render_mode="human")


# ------------------------------------------------------------------- envs
def test_camera_env_passes_check_env():
    env = gym.make("LeaderFollowerCamera-v0", with_mask=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_camera_env_matches_the_fast_backend():
    fast = gym.make("LeaderFollower-v0")
    cam = LeaderFollowerCameraEnv(render_mode="rgb_array")
    vec, info_f = fast.reset(seed=11)
    obs, info_c = cam.reset(seed=11)
    for _ in range(5):
        a = np.array([0.7, -0.2], np.float32)
        vec, r_f, *_, info_f = fast.step(a)
        obs, r_c, *_, info_c = cam.step(a)
    assert r_f == r_c
    np.testing.assert_array_equal(info_f["x_true"], info_c["x_true"])
    for key in ("heading_imu", "heading_pred", "u_pred", "setpoint"):
        np.testing.assert_array_equal(obs[key], vec[OBS_INDEX[key]])
    # The raw camera env has no estimate: its keys are absent (no renamed surrogate).
    assert not any(k in info_c for k in ESTIMATE_INFO_KEYS)
    assert not any(k.startswith("surrogate") for k in info_c)
    assert set(info_f) - set(ESTIMATE_INFO_KEYS) <= set(info_c)
    fx, fy, cx, cy = info_c["camera_intrinsics"]
    assert (cx, cy) == (48.0, 36.0) and fx == pytest.approx(fy)
    assert info_c["camera_extrinsics"].shape == (4, 4)
    img = cam.render()
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    cam.close()
    fast.close()


def test_camera_parallel_env_api():
    env = CameraParallelEnv(num_followers=2, with_mask=True)
    parallel_api_test(env, num_cycles=50)
    obs, infos = env.reset(seed=0)
    assert obs["follower_2"]["leader_mask"].any()  # follower 2 sees follower 1
    assert obs["follower_1"]["rgb"].shape == (72, 96, 3)
    assert "camera_intrinsics" in infos["follower_2"]
    env.close()


def test_import_lf_env_imports_neither_torch_nor_pybullet():
    import subprocess
    import sys

    code = "import sys, lf_env; print('torch' in sys.modules, 'pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"
    assert "LeaderFollowerCamera-v0" in lf_env.ENV_IDS
