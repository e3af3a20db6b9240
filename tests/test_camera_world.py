"""The camera world of issue 12: both scene styles, chains on cameras, the learned detector,
the weights' checks, and a tiny camera chain protocol end to end."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

pytest.importorskip("pybullet")
torch = pytest.importorskip("torch")

from lf_env import leader_follower_v0  # noqa: E402
from lf_env.bullet import CameraRig, RenderConfig, SceneConfig  # noqa: E402
from lf_env.bullet import textures as tex  # noqa: E402
from lf_env.bullet.config import ROBOT_TYPES  # noqa: E402
from lf_env.bullet.env import mask_bbox  # noqa: E402
from lf_env.config import WorldConfig  # noqa: E402
from lf_env.geometry import follower_pose_from_relative  # noqa: E402
from perception import bearing_net, detector_net  # noqa: E402
from perception.dataset import SamplingConfig, sample_chain_poses  # noqa: E402
from perception.detector import PREDECESSOR_TYPES, detect_types, predecessor_types  # noqa: E402
from perception.metrics import box_iou, detection_report  # noqa: E402
from perception.pipeline import PerceptionPipeline, PipelineConfig  # noqa: E402
from perception.weights_file import WeightsError  # noqa: E402

D = 0.254
PRIMITIVE = RenderConfig(scene=SceneConfig(style="primitive"))


def _chain_poses(n: int, rel: list[tuple[float, float, float]]) -> np.ndarray:
    poses = [np.array([2.0, 0.3, 0.05])]
    for x in rel[:n]:
        poses.append(follower_pose_from_relative(poses[-1], np.array(x, float), D))
    return np.stack(poses)


# ---------------------------------------------------------------- scene
def test_textures_are_what_the_generators_make():
    for name, make in tex.TEXTURES.items():
        shipped = tex.read_png(tex.texture_path(name))
        fresh = make()
        assert shipped.shape == (tex.TEXTURE_SIZE, tex.TEXTURE_SIZE, 3)
        # Rounding of the FFT noise may differ by one level across numpy builds.
        assert np.abs(shipped.astype(int) - fresh).max() <= 1, name
    total = sum(tex.texture_path(n).stat().st_size for n in tex.TEXTURES)
    assert total < 300_000


def test_png_codec_round_trip_and_errors(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(tex.read_png(tex.write_png(tmp_path / "a.png", img)), img)
    with pytest.raises(ValueError, match="uint8"):
        tex.write_png(tmp_path / "b.png", img.astype(float))
    (tmp_path / "c.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="not a PNG"):
        tex.read_png(tmp_path / "c.png")
    with pytest.raises(ValueError, match="unknown texture"):
        tex.texture_path("marble")


def test_scene_config_validation():
    assert SceneConfig().style == "realistic"
    with pytest.raises(ValueError, match="style must be .realistic. or .primitive."):
        SceneConfig(style="photoreal")
    with pytest.raises(ValueError, match="num_trees must be an int >= 0"):
        SceneConfig(num_trees=-1)
    with pytest.raises(ValueError, match="props must be a bool"):
        SceneConfig(props=1)
    with pytest.raises(ValueError, match="sky_rgb"):
        SceneConfig(sky_rgb=(0.5, 0.5))


@pytest.mark.parametrize("style", ["realistic", "primitive"])
def test_each_follower_sees_its_predecessor_and_not_itself(style):
    world = WorldConfig(num_followers=3)
    rig = CameraRig(world, RenderConfig(scene=SceneConfig(style=style)))
    try:
        poses = _chain_poses(3, [(1.2, 0.1, 0.1), (1.3, -0.1, -0.1), (1.1, 0.0, 0.05)])
        frames = rig.capture(poses, np.random.default_rng(0), masks=True, segmentation=True)
        ids = rig.scene.robot_ids
        assert rig.scene.robot_types == [0, 1, 1, 1]
        for i, frame in enumerate(frames):
            assert frame.mask.sum() > 30, f"follower {i + 1} does not see its predecessor"
            assert not np.any(frame.segmentation == ids[i + 1]), "a camera sees its own robot"
        # Different cameras, different images.
        assert not np.array_equal(frames[0].rgb, frames[1].rgb)
        # The robot left out of a frame is back in place for the others.
        again = rig.capture(poses, None, masks=True)
        assert again[1].mask.sum() > 30
    finally:
        rig.close()


def test_hiding_a_robot_by_transparency_renders_what_moving_it_away_did():
    """Realistic robots are hidden from their own cameras by making them transparent; the
    frames of a three-follower chain (each follower seeing the one hidden from the
    previous camera) are bit for bit those of moving the robot away."""
    import pybullet as p

    world = WorldConfig(num_followers=3)
    chain = sample_chain_poses(np.random.default_rng(3), 12, world, SamplingConfig())
    rig = CameraRig(world, RenderConfig())
    scene, cam = rig.scene, rig.camera
    scene.cull = False
    followers = scene.follower_ids
    seen = 0
    try:
        for poses in chain["poses"]:
            for i, own in enumerate(followers):
                view = cam.view_matrix(poses[i + 1])
                args = (view, cam.projection_matrix, cam.width, cam.height, rig.appearance, True)
                scene.set_poses(poses)
                hidden = scene.render(*args, hide=(own,))
                away = [0.0, 0.0, -100.0], [0.0, 0.0, 0.0, 1.0]
                p.resetBasePositionAndOrientation(own, *away, physicsClientId=scene.client)
                moved = scene.render(*args)
                for a, b in zip(hidden, moved, strict=True):
                    np.testing.assert_array_equal(a, b)
                seen += np.isin(hidden[2], followers[:i]).any()
    finally:
        rig.close()
    assert seen >= 6  # the hidden robots are back for the cameras behind them


def _culling_views(world: WorldConfig, n: int) -> list[np.ndarray]:
    """Chain views: the dataset's, and cameras anywhere in the arena, facing anywhere, with
    the other robots around them (in view, at the edge, behind)."""
    from lf_env.bullet.surroundings import arena_bounds

    views = list(sample_chain_poses(np.random.default_rng(5), n, world, SamplingConfig())["poses"])
    rng = np.random.default_rng(11)
    lo, hi = arena_bounds(world, SceneConfig())
    for _ in range(n):
        poses = [np.array([*rng.uniform(lo - 1.0, hi + 1.0), rng.uniform(-np.pi, np.pi)])]
        for _ in range(world.num_followers):
            d, a, th = rng.uniform(0.0, 4.0), rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi)
            poses.insert(0, poses[0] + np.array([d * np.cos(a), d * np.sin(a), th]))
        views.append(np.stack(poses))
    return views


@pytest.mark.parametrize("style", ["realistic", "primitive"])
def test_culled_frames_are_those_rendered_without_culling(style):
    """Objects wholly outside a camera's view volume are made transparent before each frame;
    a three-follower chain's RGB, depth and segmentation are bit for bit those of rendering
    everything, over views that cull robots' parts and static bodies alike."""
    world = WorldConfig(num_followers=3)
    views = _culling_views(world, 15)
    frames, culled = {}, []
    for cull in (False, True):
        rig = CameraRig(world, RenderConfig(scene=SceneConfig(style=style)))
        rig.scene.cull = cull
        rng = np.random.default_rng(0)
        frames[cull] = []
        try:
            for k, poses in enumerate(views):
                if k % 10 == 0:
                    rig.new_episode(rng)
                for i in range(3):
                    frames[cull] += rig.capture(poses, rng, followers=[i], segmentation=True)
                    if cull:
                        culled.append(~rig.scene._shown)
        finally:
            rig.close()
    for a, b in zip(frames[True], frames[False], strict=True):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.exact_depth, b.exact_depth)
        np.testing.assert_array_equal(a.segmentation, b.segmentation)
    culled = np.array(culled)
    scene = rig.scene
    robot_part = scene._robot >= 0
    # Culling happened, of robots' parts and of static bodies, and most frames drew a part
    # of a robot (the dataset's views park the robots they do not need far away).
    assert culled[:, robot_part].mean() > 0.2
    assert culled[:, ~robot_part].mean() > 0.2
    assert (~culled[:, robot_part]).any(axis=1).mean() > 0.4


def test_view_volume_and_outside_view():
    from lf_env.bullet.camera import look_at, outside_view, perspective, view_volume

    view = look_at(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 1.0]), np.array([0, 0, 1.0]))
    proj = perspective(np.radians(60.0), 4 / 3, 0.05, 30.0)
    planes = view_volume(view, proj)
    half = np.full(3, 0.1)
    centres = {
        "ahead": ([3.0, 0.0, 1.0], False),
        "at the left edge": ([3.0, 3.0 * np.tan(np.radians(40.0)), 1.0], False),
        "beyond the left edge": ([3.0, 4.0, 1.0], True),
        "beyond the right edge": ([3.0, -4.0, 1.0], True),
        "above": ([3.0, 0.0, 4.0], True),
        "below": ([3.0, 0.0, -2.0], True),
        "behind": ([-1.0, 0.0, 1.0], True),
        "before the near plane": ([0.03 - 0.1, 0.0, 1.0], True),
        "across the near plane": ([0.1, 0.0, 1.0], False),
        "beyond the far plane": ([31.0, 0.0, 1.0], True),
        "across the far plane": ([30.05, 0.0, 1.0], False),
    }
    for name, (centre, expected) in centres.items():
        assert outside_view(np.array(centre), half, planes) == expected, name
    # Batched, and the planes moved into another frame: a body turned away from the camera.
    c = np.array([[3.0, 0.0, 1.0], [3.0, 4.0, 1.0]])
    np.testing.assert_array_equal(outside_view(c, np.full((2, 3), 0.1), planes), [False, True])
    turn = np.eye(4)
    turn[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # body x along world y
    np.testing.assert_array_equal(
        outside_view(np.array([4.0, -3.0, 1.0]), half, turn.T @ planes), True
    )
    with pytest.raises(ValueError, match="perspective"):
        view_volume(view, np.eye(4).reshape(-1).tolist())


def test_look_at_is_the_vector_form_bit_for_bit():
    """The scalar view matrix equals gluLookAt's vector form, float for float."""
    from lf_env.bullet.camera import look_at

    def vector_form(eye, target, up):
        f = target - eye
        f = f / np.sqrt(np.sum(f * f))
        s = np.cross(f, up)
        s = s / np.sqrt(np.sum(s * s))
        u = np.cross(s, f)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = s, u, -f
        m[:3, 3] = (-(s * eye).sum(), -(u * eye).sum(), (f * eye).sum())
        return m.T.reshape(-1).tolist()

    rng = np.random.default_rng(0)
    for _ in range(2000):
        eye, up = rng.uniform(-10, 10, 3), np.array([0.0, 0.0, 1.0])
        th = rng.uniform(-7, 7)
        target = eye + (
            np.array([np.cos(th), np.sin(th), 0.0]) if rng.random() < 0.7 else rng.normal(size=3)
        )
        assert look_at(eye, target, up) == vector_form(eye, target, up)


#: sha256 of six RGB-D frames of LeaderFollowerCamera-v0 (seed 7, the actions below: each
#: episode's appearance drawn from the seed, no per-pixel noise), per scene style: the
#: primitive scene's as rendered by commit 1e45539, before the realistic scene existed; the
#: realistic scene's as rendered by commit 5274cb3, before the scene culled what a camera
#: cannot see and its bands and props became bodies of their own.
SCENE_FRAMES = {
    "primitive": "ae1122753d332a2dd60160f33774d6765db6c7802caa14f03b71da933dabae31",
    "realistic": "4f6d4f69e5d9ce5f2fb69edcf9e15b088303a03419004cd2c4598f340b672fd9",
}


@pytest.mark.parametrize("style", sorted(SCENE_FRAMES))
def test_scene_renders_what_it_rendered_before(style):
    import hashlib

    import gymnasium as gym

    from lf_env.bullet import DepthNoiseConfig, ImageNoiseConfig

    render = RenderConfig(
        scene=SceneConfig(style=style),
        depth=DepthNoiseConfig(enabled=False, dropout_prob=0.0, edge_dropout_prob=0.0),
        image=ImageNoiseConfig(pixel_std=0.0, exposure_jitter=0.0),
    )
    env = gym.make("lf_env:LeaderFollowerCamera-v0", render_config=render)
    digest = hashlib.sha256()
    obs, _ = env.reset(seed=7)
    for t in range(6):
        digest.update(obs["rgb"].tobytes())
        digest.update(obs["depth"].tobytes())
        obs, *_ = env.step(np.array([0.6, 0.1 * t], np.float32))
    env.close()
    assert digest.hexdigest() == SCENE_FRAMES[style]


def test_realistic_robots_have_their_datasheet_sizes():
    rig = CameraRig(WorldConfig(), RenderConfig.clean())
    try:
        # Straight behind, same heading: the ROSbot's rear panel is 0.1035 m behind its
        # centre (body 0.197 long + the rear sensor panel).
        frame = rig.capture(_chain_poses(1, [(1.5, 0.0, 0.0)]), None, masks=True)[0]
        assert frame.exact_depth[frame.mask].min() == pytest.approx(1.5 - 0.1035, abs=0.01)
        u0, v0, u1, v1 = mask_bbox(frame.mask)
        fx = rig.camera.fx
        # Seen from 1.5 m: 0.235 m wide (wheels), 0.22 m tall with its camera and LiDAR.
        assert (u1 - u0) == pytest.approx(fx * 0.235 / 1.4, abs=2.0)
        assert (v1 - v0) == pytest.approx(fx * 0.22 / 1.4, abs=2.0)
    finally:
        rig.close()


def test_realistic_scene_has_a_sky_and_the_primitive_one_does_not():
    frames = {}
    for style in ("realistic", "primitive"):
        rig = CameraRig(WorldConfig(), RenderConfig(scene=SceneConfig(style=style)))
        frames[style] = rig.capture(_chain_poses(1, [(1.5, 0.0, 0.0)]), None)[0].rgb
        rig.close()
    assert np.all(frames["primitive"][0] == 255)  # the renderer's white
    top = frames["realistic"][0].astype(int)
    assert np.all(top[:, 2] > top[:, 0])  # blue-ish


# ---------------------------------------------------------------- chains
def test_two_follower_camera_env_passes_the_api_test_and_sees_two_images():
    env = leader_follower_v0.parallel_env(estimator="none", num_followers=2, with_mask=True)
    parallel_api_test(env, num_cycles=30)
    obs, _ = env.reset(seed=0)
    a, b = obs["follower_1"], obs["follower_2"]
    assert a["rgb"].shape == b["rgb"].shape == (72, 96, 3)
    assert not np.array_equal(a["rgb"], b["rgb"])
    assert not np.array_equal(a["depth"], b["depth"])
    assert a["leader_mask"].any() and b["leader_mask"].any()  # each sees its predecessor
    env.close()


@pytest.mark.parametrize("followers", [3, 4])
def test_longer_camera_chains_render_every_follower(followers):
    env = leader_follower_v0.parallel_env(estimator="none", num_followers=followers)
    obs, _ = env.reset(seed=1)
    images = [obs[f"follower_{i + 1}"]["rgb"] for i in range(followers)]
    assert len({im.tobytes() for im in images}) == followers
    obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    env.close()


def test_predecessor_types_of_a_chain():
    assert predecessor_types(1).tolist() == [0]
    assert predecessor_types(4).tolist() == [0, 1, 1, 1]
    assert PREDECESSOR_TYPES == ROBOT_TYPES


def test_chain_dataset_poses():
    world = WorldConfig()
    chain = sample_chain_poses(np.random.default_rng(0), 400, world, SamplingConfig())
    kind, ahead = chain["type"], chain["ahead"]
    assert chain["poses"].shape == (400, 4, 3)
    assert 0.4 < kind.mean() < 0.6
    assert np.all(ahead[kind == 0] == 0)  # nobody stands in front of the leader
    assert set(np.unique(ahead[kind == 1])) == {0, 1, 2}
    assert np.all(np.isnan(chain["x_ahead"][ahead == 0]))
    # The target's relative state is where the camera follower sees its body.
    from lf_env.geometry import relative_state

    target = np.where((kind == 0)[:, None], chain["poses"][:, 0], chain["poses"][:, 2])
    x = relative_state(target, chain["poses"][:, 3], D)
    np.testing.assert_allclose(x[:, 0], chain["x"][:, 0], atol=1e-9)


# ---------------------------------------------------------------- detectors
def _held_out(style: str, n: int = 24, seed: int = 4321):
    """Fresh renders of both predecessor types (fully in view), with their mask boxes."""
    from dataclasses import replace

    world = WorldConfig()
    rng = np.random.default_rng(seed)
    sampling = replace(SamplingConfig(), phi_beyond_rad=-0.25, l_range_m=(0.6, 2.6))
    chain = sample_chain_poses(rng, n, world, sampling)
    rig = CameraRig(replace(world, num_followers=3), RenderConfig(scene=SceneConfig(style=style)))
    ids = rig.scene.robot_ids
    rgb, boxes, vis = [], [], []
    try:
        for i in range(n):
            rig.new_episode(rng)
            frame = rig.capture(chain["poses"][i], rng, followers=[2], segmentation=True)[0]
            mask = frame.segmentation == (ids[0] if chain["type"][i] == 0 else ids[2])
            rgb.append(frame.rgb)
            boxes.append(mask_bbox(mask))
            vis.append(mask.sum())
    finally:
        rig.close()
    return np.stack(rgb), chain["type"], np.stack(boxes), np.array(vis), chain["x"]


@pytest.mark.parametrize("style", ["realistic", "primitive"])
def test_learned_detector_finds_both_robot_types_in_held_out_renders(style):
    rgb, kind, boxes, vis, x = _held_out(style)
    model, meta = detector_net.load_model()
    det = model.detect(rgb, kind)
    iou = box_iou(det.boxes, boxes)
    for k, name in enumerate(PREDECESSOR_TYPES):
        sel = (kind == k) & (vis >= 10)
        assert sel.sum() >= 5, name
        assert det.found[sel].mean() >= 0.9, name
        assert np.median(iou[sel]) > 0.6, name
    rep = detection_report(det.found, det.boxes, boxes, vis, x)
    assert rep["all"]["miss_rate"] < 0.1


def test_detector_fast_inference_is_its_forward():
    """``infer`` (BatchNorm folded, no concatenation) computes ``forward`` in eval mode: the
    same labels on held-out renders, logits equal to float32 rounding, and it follows a
    change of the weights (the folded copy is not stale)."""
    import torch

    rgb, *_ = _held_out("realistic", n=16, seed=77)
    model, _ = detector_net.load_model()
    x = detector_net.preprocess(rgb)
    with torch.inference_mode():
        ref, fast = model(x), model.infer(x)
    np.testing.assert_allclose(fast.numpy(), ref.numpy(), rtol=0, atol=1e-4)
    np.testing.assert_array_equal(fast.argmax(1).numpy(), ref.argmax(1).numpy())
    labels = model.labels(rgb)
    np.testing.assert_array_equal(labels, ref.argmax(1).numpy())
    with torch.no_grad():
        model.enc1[1].running_mean.add_(0.5)
        model.dec1[0].weight.mul_(1.5)
    with torch.inference_mode():
        np.testing.assert_allclose(model.infer(x).numpy(), model(x).numpy(), rtol=0, atol=1e-4)
        assert not np.allclose(model.infer(x).numpy(), fast.numpy(), atol=1e-2)


def test_colour_detector_finds_both_types_in_the_primitive_scene():
    rgb, kind, boxes, vis, _ = _held_out("primitive", seed=99)
    det = detect_types(rgb, kind)
    sel = vis >= 10
    assert det.found[sel].mean() > 0.9
    assert np.median(box_iou(det.boxes, boxes)[sel]) > 0.5


def test_bearing_network_reports_the_predecessor_of_each_type():
    rgb, kind, boxes, vis, x = _held_out("realistic", seed=7)
    model, meta = bearing_net.load_model()
    assert model.config.num_types == 2
    _, phi_hat = model.predict(rgb, kind)
    ok = vis >= 10
    width = 2 * 0.76 / 21
    assert np.mean(np.abs(phi_hat[ok] - x[ok, 2]) <= 1.5 * width) > 0.9
    v1, _ = bearing_net.load_model(bearing_net.DEFAULT_WEIGHTS.with_name("bearing_net_v1.pt"))
    with pytest.raises(ValueError, match="know the leader's look only"):
        v1.predict(rgb, kind)


def test_pipeline_with_each_detector_estimates_both_types():
    rgb, kind, _, vis, x = _held_out("realistic", seed=11)
    depth = np.zeros(rgb.shape[:3], np.float32)
    for detector in ("net", "hsv"):
        pipe = PerceptionPipeline(config=PipelineConfig(detector=detector, bearing="box"))
        res = pipe.run(rgb, depth + 1.0, np.zeros(len(x)), np.zeros(len(x)), kind)
        ok = vis >= 10
        assert res.valid[ok].mean() > 0.85, detector
    with pytest.raises(ValueError, match="detector must be .net. or .hsv."):
        PipelineConfig(detector="yolo")
    pipe = PerceptionPipeline(config=PipelineConfig(detector="hsv", bearing="box"))
    with pytest.raises(ValueError, match="types must be"):
        pipe.run(rgb[:2], depth[:2], [0, 0], [0, 0], types=[0, 2])


# ---------------------------------------------------------------- weights
MODULES = {"bearing": bearing_net, "detector": detector_net}
NOUN = {"bearing": "bearing-network", "detector": "detector-network"}


def _copy(tmp_path, module):
    pt = tmp_path / "net.pt"
    shutil.copyfile(module.DEFAULT_WEIGHTS, pt)
    shutil.copyfile(module.DEFAULT_WEIGHTS.with_suffix(".json"), pt.with_suffix(".json"))
    return pt, pt.with_suffix(".json")


@pytest.mark.parametrize("name", list(MODULES))
def test_shipped_weights_load_verified(name):
    module = MODULES[name]
    import hashlib

    model, meta = module.load_model()
    digest = hashlib.sha256(module.DEFAULT_WEIGHTS.read_bytes()).hexdigest()
    assert meta["weights_sha256"] == digest
    assert not model.training


@pytest.mark.parametrize("name", list(MODULES))
def test_weights_fail_alike_when_missing_corrupted_or_mismatched(name, tmp_path):
    module, noun = MODULES[name], NOUN[name]
    with pytest.raises(WeightsError, match=rf"{noun} weights not found.*retrain them"):
        module.load_model(tmp_path / "nope.pt")
    pt, side = _copy(tmp_path, module)
    # Corrupted file: the checksum fails first; without verification, the load does.
    pt.write_bytes(pt.read_bytes()[:-100] + b"\x00" * 100)
    with pytest.raises(WeightsError, match=rf"{noun} weights at .* are not the ones"):
        module.load_model(pt)
    with pytest.raises(WeightsError, match="corrupted or unreadable"):
        module.load_model(pt, verify=False)
    # Zeroed weights beside the old sidecar: a sha mismatch.
    pt, side = _copy(tmp_path, module)
    payload = torch.load(pt, weights_only=True)
    payload["state_dict"] = {k: torch.zeros_like(v) for k, v in payload["state_dict"].items()}
    torch.save(payload, pt)
    recorded = json.loads(side.read_text())["weights_sha256"]
    with pytest.raises(WeightsError, match=rf"expected sha256 {recorded}.*verify=False"):
        module.load_model(pt)
    model, _ = module.load_model(pt, verify=False)  # the explicit opt-out
    floats = [p for p in model.parameters() if p.dtype.is_floating_point]
    assert all(float(p.detach().abs().sum()) == 0.0 for p in floats)
    # Missing or broken sidecar.
    side.write_text("{not json")
    with pytest.raises(WeightsError, match=rf"sidecar .* of the {noun} weights is corrupted"):
        module.load_model(pt)
    side.unlink()
    with pytest.raises(WeightsError, match=r"have no sidecar net.json.*verify=False"):
        module.load_model(pt)
    # A file of the other network is refused by its format.
    other = MODULES["detector" if name == "bearing" else "bearing"]
    pt2, _ = _copy(tmp_path, other)
    with pytest.raises(WeightsError, match=rf"is not a {noun} weights file"):
        module.load_model(pt2, verify=False)
    with pytest.raises(WeightsError, match="detector-network weights not found"):
        PerceptionPipeline(config=PipelineConfig(detector_weights=tmp_path / "nope.pt"))


# ---------------------------------------------------------------- estimator and protocol
def test_camera_estimator_runs_a_chain_with_each_type():
    env = leader_follower_v0.parallel_env(
        num_followers=2, estimator="camera", terminate_on_violation=False
    )
    obs, infos = env.reset(seed=4)
    for _ in range(3):
        obs, _, _, _, infos = env.step({a: env.action_space(a).sample() * 0 for a in env.agents})
    for f in ("follower_1", "follower_2"):
        assert infos[f]["estimate_valid"], f
        err = np.abs(infos[f]["x_hat"] - infos[f]["x_true"])
        assert err[0] < 0.25 and err[2] < 0.1, (f, err)
    env.close()


def test_tiny_camera_chain_protocol_end_to_end(tmp_path):
    from lf_bench import cli

    args = [
        "reproduce", "--estimator", "camera", "--followers", "2", "--calibration-runs", "2",
        "--trials", "1", "--methods", "nominal,risk_aware", "--seed", "1",
        "--set", "horizon_s=3.0", "--render-workers", "0", "--quiet", "--no-figures",
        "--certify-runs", "2", "--out", str(tmp_path),
    ]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] and summary["config"]["followers"] == 2
    assert summary["config"]["estimator"] == "camera"
