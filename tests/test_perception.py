"""Tests for perception: detector, range, bearing network, pipeline, wrapper, training."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from lf_env.bullet import CameraRig, RenderConfig, SceneConfig
from lf_env.bullet.env import mask_bbox
from lf_env.config import WorldConfig
from lf_env.geometry import follower_pose_from_relative
from perception.detector import ColourTarget, colour_mask, detect
from perception.range import box_mean_depth, central_boxes, mask_median_depth, range_from_depth

torch = pytest.importorskip("torch")

from perception import bearing_net  # noqa: E402
from perception.bearing_net import WeightsError, load_model  # noqa: E402
from perception.pipeline import PerceptionPipeline, PipelineConfig  # noqa: E402

D = 0.254
PSI = 0.76


def _render(n: int, seed: int, phi_lim: float = 0.6, l_range=(0.5, 3.0), rig=None):
    """``n`` noisy frames of random fully-in-view poses: (rgb, depth, mask, x, poses)."""
    rng = np.random.default_rng(seed)
    own = rig is None
    rig = rig or CameraRig(WorldConfig(), RenderConfig())
    x = np.stack(
        [rng.uniform(*l_range, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-phi_lim, phi_lim, n)],
        axis=1,
    )
    lead = np.stack([rng.uniform(0, 8, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-3, 3, n)], 1)
    poses = np.stack([lead, follower_pose_from_relative(lead, x, D)], axis=1)
    frames = []
    try:
        for i in range(n):
            rig.new_episode(rng)
            frames.append(rig.capture(poses[i], rng, masks=True)[0])
    finally:
        if own:
            rig.close()
    rgb = np.stack([f.rgb for f in frames])
    depth = np.stack([f.depth for f in frames])
    mask = np.stack([f.mask for f in frames])
    return rgb, depth, mask, x, poses


@pytest.fixture(scope="module")
def rendered():
    return _render(80, seed=123)


@pytest.fixture(scope="module")
def rendered_primitive():
    """The primitive scene, where the colour detector's box is the robot's (a coloured
    box); in the realistic scene it covers the red parts only."""
    rig = CameraRig(WorldConfig(), RenderConfig(scene=SceneConfig(style="primitive")))
    try:
        return _render(80, seed=123, rig=rig)
    finally:
        rig.close()


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = iw * ih
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return inter / (area(a) + area(b) - inter)


# ---------------------------------------------------------------- detector
def test_detector_on_a_synthetic_image():
    img = np.full((2, 72, 96, 3), 120, np.uint8)
    img[0, 30:40, 10:25] = (200, 20, 15)
    img[0, 5:7, 80:82] = (200, 20, 15)  # a smaller red blob: not the largest
    det = detect(img)
    assert det.found.tolist() == [True, False]
    np.testing.assert_array_equal(det.boxes[0], [10, 30, 25, 40])
    np.testing.assert_array_equal(det.boxes[1], [-1, -1, -1, -1])
    assert det.area_px[0] == 150
    np.testing.assert_allclose(det.centers[0], [17.5, 35.0])
    # Other colours are not the leader; the hue window wraps around 0 degrees.
    assert not colour_mask(np.array([[[240, 220, 20]]], np.uint8)).any()  # yellow
    assert colour_mask(np.array([[[200, 10, 60]]], np.uint8)).all()  # hue ~ 343 deg


def test_detector_matches_the_segmentation_box(rendered_primitive):
    rgb, _, mask, _, _ = rendered_primitive
    gt = np.stack([mask_bbox(m) for m in mask])
    det = detect(rgb)
    assert np.all(det.found)
    iou = _iou(det.boxes, gt)
    # The mask also covers the dark wheels under the red body, which colour ignores.
    assert np.median(iou) > 0.7
    assert np.mean(iou > 0.5) > 0.95


def test_detector_validation():
    with pytest.raises(ValueError, match="uint8"):
        colour_mask(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="hue_deg"):
        ColourTarget(hue_deg=400.0)
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        detect(np.zeros((4, 4), np.uint8))


# ------------------------------------------------------------------- range
def test_box_mean_depth_ignores_missing_pixels():
    depth = np.zeros((2, 10, 10))
    depth[0, 2:6, 2:6] = 2.0
    depth[0, 3, 3] = 0.0  # missing
    depth[0, 4, 4] = np.nan  # missing
    depth[0, 5, 5] = 4.0
    boxes = np.array([[2, 2, 6, 6], [-1, -1, -1, -1]], float)
    mean, n = box_mean_depth(depth, boxes)
    assert n.tolist() == [14, 0]
    assert mean[0] == pytest.approx((13 * 2.0 + 4.0) / 14)
    assert np.isnan(mean[1])
    np.testing.assert_array_equal(central_boxes(np.array([[0, 0, 8, 4.0]])), [[2, 1, 6, 3]])
    assert range_from_depth(np.array([1.0]), np.array([np.pi / 3]))[0] == pytest.approx(2.0)
    assert range_from_depth(np.array([1.0]), np.array([1.0]), euclidean=False)[0] == 1.0


def test_mask_median_depth_against_a_loop_of_medians():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 4.0, (5, 6, 7))
    depth[depth < 0.8] = 0.0  # missing
    depth[0, 0, :3] = np.nan  # missing
    mask = rng.random((5, 6, 7)) < 0.4
    mask[3] = False  # nothing detected
    mask[4] = depth[4] == 0.0  # only missing pixels
    median, n = mask_median_depth(depth, mask)
    for i in range(5):
        good = mask[i] & np.isfinite(depth[i]) & (depth[i] > 0)
        assert n[i] == good.sum()
        if good.any():
            assert median[i] == np.median(depth[i][good])
        else:
            assert np.isnan(median[i])
    one, count = mask_median_depth(depth[1], mask[1])  # a single image
    assert one.shape == (1,) and one[0] == median[1] and count[0] == n[1]
    with pytest.raises(ValueError, match=r"mask must be \(5, 6, 7\)"):
        mask_median_depth(depth, mask[:, :3])


def test_range_from_rendered_depth(rendered):
    rgb, depth, _, x, _ = rendered
    pipe = PerceptionPipeline(config=PipelineConfig(bearing="box"))
    res = pipe.run(rgb, depth, np.zeros(len(x)), np.zeros(len(x)))
    err = res.x_hat[:, 0] - x[:, 0]
    assert np.all(res.valid)
    assert abs(np.median(err)) < 0.05
    assert np.quantile(np.abs(err), 0.9) < 0.15


# ------------------------------------------------------------- bearing net
def test_bearing_net_shapes_and_bins():
    net = bearing_net.BearingNet()
    for h, w in ((72, 96), (224, 224)):
        x = bearing_net.preprocess(np.zeros((2, h, w, 3), np.uint8))
        assert x.shape == (2, 4, h, w)
        assert net(x).shape == (2, 21)
    from lf_env.sensors import bearing_bin_centers

    np.testing.assert_allclose(net.config.bin_centers, bearing_bin_centers(PSI, 21))
    assert bearing_net.bin_of(np.array([-2.0, 0.0, 0.7599, 2.0]), PSI, 21).tolist() == [
        0,
        10,
        20,
        20,
    ]


def test_shipped_model_accuracy_on_fresh_images():
    model, meta = load_model()
    assert meta["classes"] == 21
    assert len(meta["bin_centers_rad"]) == 21
    rgb, _, _, x, _ = _render(150, seed=98765, phi_lim=PSI - 0.1)
    det = detect(rgb)
    cls, _ = model.predict(rgb[det.found])
    true = bearing_net.bin_of(x[det.found, 2], PSI, 21)
    accuracy = np.mean(cls == true)
    assert accuracy > 0.6  # chance is 1/21
    assert np.mean(np.abs(cls - true) <= 1) > 0.95


def test_training_smoke_run(tmp_path):
    from perception.dataset import build_dataset
    from perception.train import train

    data = build_dataset(tmp_path / "data", 60, seed=5, progress=False)
    meta = json.loads((data / "meta.json").read_text())
    assert meta["n"] == 60
    out = tmp_path / "w" / "net.pt"
    small = bearing_net.NetConfig(dims=(8, 16, 16), depths=(1, 1, 1))
    model, info = train(data, 1, out, batch_size=16, net=small, progress=False, threads=1)
    assert out.is_file() and out.with_suffix(".json").is_file()
    # Training flushes denormals to zero (process-wide) and must switch that back off.
    assert (np.array([1e-310]) * np.array([1.0]))[0] > 0.0
    loaded, meta = load_model(out)  # verified: train writes the sha256 into the sidecar
    assert meta["test_accuracy"] == info["test_accuracy"]
    assert meta["weights_sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    x = bearing_net.preprocess(np.zeros((2, 72, 96, 3), np.uint8), np.array([0, 1]))
    torch.testing.assert_close(loaded(x), model(x))


def test_missing_weights_say_what_to_do(tmp_path):
    with pytest.raises(WeightsError, match=r"not found.*python -m perception.train"):
        load_model(tmp_path / "nope.pt")
    with pytest.raises(WeightsError, match="not found"):
        PerceptionPipeline(config=PipelineConfig(weights=tmp_path / "nope.pt"))


def test_corrupted_weights_say_what_to_do(tmp_path):
    # verify=False: the file itself is the subject here (without it, the missing or stale
    # sidecar is found first; see the checksum tests below).
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage" * 50)
    with pytest.raises(WeightsError, match=r"corrupted.*python -m perception.train"):
        load_model(bad, verify=False)
    with pytest.raises(WeightsError, match="have no sidecar bad.json"):
        load_model(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(WeightsError, match="not a bearing-network weights file"):
        load_model(other, verify=False)
    wrong = tmp_path / "wrong.pt"
    net = bearing_net.BearingNet()
    bearing_net.save_model(wrong, net, {})
    payload = torch.load(wrong, weights_only=True)
    payload["config"]["dims"] = [8, 8, 8]
    torch.save(payload, wrong)
    with pytest.raises(WeightsError, match="do not fit the network"):
        load_model(wrong, verify=False)
    with pytest.raises(WeightsError, match="not the ones their sidecar describes"):
        load_model(wrong)


def _shipped_copy(tmp_path):
    """The shipped weights and sidecar, copied (weights path, sidecar path)."""
    import shutil

    pt = tmp_path / "net.pt"
    shutil.copyfile(bearing_net.DEFAULT_WEIGHTS, pt)
    shutil.copyfile(bearing_net.sidecar_path(bearing_net.DEFAULT_WEIGHTS), pt.with_suffix(".json"))
    return pt, pt.with_suffix(".json")


def test_shipped_sidecar_records_the_weights_sha256():
    meta = json.loads(bearing_net.sidecar_path(bearing_net.DEFAULT_WEIGHTS).read_text())
    digest = hashlib.sha256(bearing_net.DEFAULT_WEIGHTS.read_bytes()).hexdigest()
    assert meta["weights_sha256"] == digest
    _, loaded = load_model()
    assert loaded["weights_sha256"] == digest


def test_zeroed_weights_with_a_stale_sidecar_are_refused(tmp_path):
    """The issue's case: zeroed-out weights beside a sidecar recording another checksum."""
    pt, side = _shipped_copy(tmp_path)
    payload = torch.load(pt, weights_only=True)
    payload["state_dict"] = {k: torch.zeros_like(v) for k, v in payload["state_dict"].items()}
    torch.save(payload, pt)
    recorded = json.loads(side.read_text())["weights_sha256"]
    with pytest.raises(
        WeightsError,
        match=rf"not the ones their sidecar describes.*expected sha256 {recorded}.*found "
        r"[0-9a-f]{64}; retrain them.*verify=False",
    ):
        load_model(pt)
    with pytest.raises(WeightsError, match="not the ones their sidecar describes"):
        PerceptionPipeline(config=PipelineConfig(weights=pt))
    # The explicit opt-out, for one's own training runs: loads, with the stale metadata.
    model, meta = load_model(pt, verify=False)
    assert meta["weights_sha256"] == recorded
    assert all(float(p.detach().abs().sum()) == 0.0 for p in model.parameters())
    pipe = PerceptionPipeline(config=PipelineConfig(weights=pt, verify_weights=False))
    assert pipe.model is not None


def test_corrupt_sidecar_is_refused(tmp_path):
    pt, side = _shipped_copy(tmp_path)
    side.write_text('{"weights_sha256": "4541f9')
    with pytest.raises(
        WeightsError,
        match=r"sidecar .*net.json of the bearing-network weights is corrupted: expected a "
        r"JSON object with weights_sha256, found unparseable text \(JSONDecodeError",
    ):
        load_model(pt)
    side.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(WeightsError, match="corrupted: expected a JSON object.*UnicodeDecodeError"):
        load_model(pt)
    side.write_text("[1, 2]")
    with pytest.raises(WeightsError, match="found a JSON list"):
        load_model(pt)
    side.write_text(json.dumps({"weights_sha256": "abc123"}))
    with pytest.raises(WeightsError, match=r"64 lowercase hex digits, found 'abc123'"):
        load_model(pt)
    # Opted out: the weights load, the unreadable sidecar only warns.
    side.write_text("{not json")
    with pytest.warns(UserWarning, match=r"corrupted.*Loaded without metadata"):
        _, meta = load_model(pt, verify=False)
    assert set(meta) == {"config"}


def test_sidecar_without_checksum_or_missing_is_refused(tmp_path):
    pt, side = _shipped_copy(tmp_path)
    meta = json.loads(side.read_text())
    del meta["weights_sha256"]
    side.write_text(json.dumps(meta))
    with pytest.raises(
        WeightsError, match=r"has no weights_sha256: expected the sha256 of net.pt.*found only"
    ):
        load_model(pt)
    _, loaded = load_model(pt, verify=False)
    assert loaded["classes"] == 21
    side.unlink()
    with pytest.raises(WeightsError, match=r"have no sidecar net.json.*found none.*verify=False"):
        load_model(pt)
    _, loaded = load_model(pt, verify=False)
    assert set(loaded) == {"config"}


def test_verify_switch_must_be_a_bool(tmp_path):
    with pytest.raises(ValueError, match="verify must be True or False, got 'no'"):
        load_model(verify="no")
    with pytest.raises(ValueError, match=r"verify_weights must be a bool \(True or False\), got 0"):
        PipelineConfig(verify_weights=0)


def test_save_model_refuses_meta_that_would_override_the_checksum(tmp_path):
    net = bearing_net.BearingNet(bearing_net.NetConfig(dims=(8, 8, 8)))
    with pytest.raises(ValueError, match=r"meta must not set \['weights_sha256'\]"):
        bearing_net.save_model(tmp_path / "n.pt", net, {"weights_sha256": "0" * 64})


def test_without_torch_the_error_names_the_extra():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import perception, perception.detector, perception.range\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
        "from perception.pipeline import PerceptionPipeline, PipelineConfig\n"
        "PerceptionPipeline(config=PipelineConfig(bearing='box'))\n"
        "import perception.bearing_net\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode != 0
    assert "pip install 'lf-env[perception]'" in out.stderr


# ---------------------------------------------------------------- pipeline
def test_pipeline_estimates_the_relative_state(rendered):
    rgb, depth, _, x, poses = rendered
    pipe = PerceptionPipeline()
    res = pipe.run(rgb, depth, poses[:, 1, 2], poses[:, 0, 2])
    x_hat, valid = res.x_hat, res.valid
    assert x_hat.shape == (len(x), 3) and valid.shape == (len(x),)
    assert np.all(valid)
    width = 2 * PSI / 21
    assert np.mean(np.abs(x_hat[:, 2] - x[:, 2]) <= 1.5 * width) > 0.95
    # alpha_hat = wrap(theta_pred - theta_imu - phi_hat): exact headings here.
    err_a = np.angle(np.exp(1j * (x_hat[:, 1] - x[:, 1])))
    np.testing.assert_allclose(err_a, -(x_hat[:, 2] - x[:, 2]), atol=1e-9)
    assert np.median(np.abs(x_hat[:, 0] - x[:, 0])) < 0.08


def test_leader_out_of_view_or_occluded_is_invalid():
    import pybullet as p

    rig = CameraRig(WorldConfig(), RenderConfig())
    pipe = PerceptionPipeline()
    try:
        lead = np.array([2.0, 0.0, 0.0])
        rng = np.random.default_rng(0)
        frames = []
        for x in ([1.5, -1.3, 1.3], [1.5, 1.3, -1.3], [1.5, 0.0, 0.0]):
            pose = follower_pose_from_relative(lead, np.array(x), D)
            frames.append(rig.capture(np.stack([lead, pose]), rng)[0])
        # Fully occluded: a grey panel between the camera and the (in-view) leader.
        cam = rig.camera.eye(pose)
        vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=[0.02, 0.6, 0.5],
            rgbaColor=[0.5, 0.5, 0.5, 1],
            physicsClientId=rig.scene.client,
        )
        p.createMultiBody(
            0, -1, vis, basePosition=[cam[0] + 0.6, cam[1], 0.4], physicsClientId=rig.scene.client
        )
        frames.append(rig.capture(np.stack([lead, pose]), rng)[0])
    finally:
        rig.close()
    rgb = np.stack([f.rgb for f in frames])
    depth = np.stack([f.depth for f in frames])
    res = pipe.run(rgb, depth, np.zeros(4), np.zeros(4))
    x_hat, valid = res.x_hat, res.valid
    assert valid.tolist() == [False, False, True, False]
    assert np.all(np.isnan(x_hat[~valid]))


def test_pipeline_validation():
    with pytest.raises(ValueError, match="bearing must be"):
        PipelineConfig(bearing="magic")
    with pytest.raises(ValueError, match="range_box"):
        PipelineConfig(range_box="half")
    pipe = PerceptionPipeline(config=PipelineConfig(bearing="box"))
    with pytest.raises(ValueError, match=r"rgb must be \[B, H, W, 3\]"):
        pipe.run(np.zeros((72, 96, 3), np.uint8), np.zeros((72, 96)), [0.0], [0.0])


def test_class_probability_is_the_quantised_gaussian_with_slips():
    """Against the distribution built by its definition, bin by bin: each bin's Gaussian
    mass, then half the slip probability to each neighbour (kept at the ends)."""
    from scipy.stats import norm

    from perception.fit import class_probability

    rng = np.random.default_rng(3)
    t, k = 400, 7
    center = rng.uniform(-1.0, 1.0, t)
    sigma = rng.uniform(0.01, 0.4, t)
    p_slip = rng.uniform(0.0, 0.5, t)
    edges = np.concatenate([[-np.inf], np.linspace(-PSI, PSI, k + 1)[1:-1], [np.inf]])
    mass = np.diff(norm.cdf((edges[None, :] - center[:, None]) / sigma[:, None]), axis=1)
    ref = (1.0 - p_slip)[:, None] * mass
    for j in range(k):
        for nb in (j - 1, j + 1):
            ref[:, min(max(nb, 0), k - 1)] += 0.5 * p_slip * mass[:, j]
    got = np.stack([class_probability(center, sigma, p_slip, PSI, k, np.full(t, j))
                    for j in range(k)], axis=1)  # fmt: skip
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-12)


def test_fit_recovers_known_surrogate_parameters():
    from lf_env.config import SafeSetConfig, SensorConfig
    from lf_env.sensors import NoiseState, perceive, visibility
    from perception import fit as F

    rng = np.random.default_rng(0)
    n = 6000
    x = np.stack(
        [rng.uniform(0.5, 3.0, n), rng.uniform(-1, 1, n), rng.uniform(-0.9, 0.9, n)], axis=1
    )
    truth = SensorConfig(
        leader_half_width_m=0.12,
        bearing_noise_rad=0.01,
        bearing_noise_cut_rad=0.04,
        misclass_prob=0.05,
        misclass_prob_cut=0.3,
        range_noise_m=0.02,
        range_noise_quad=0.01,
        range_bias_cut=0.1,
    )
    noise = NoiseState.fresh(rng.standard_normal((n, 4)))
    out = perceive(
        x, np.zeros(n), np.zeros(n), noise, rng.uniform(size=(n, 2)), truth, SafeSetConfig()
    )
    det = out.detected
    cls = bearing_net.bin_of(out.x_hat[det, 2], PSI, 21)
    bfit = F.fit_bearing(x[det], cls, PSI, 21, half_widths=np.array([0.08, 0.12, 0.16]))
    assert bfit.half_width_m == pytest.approx(0.12)
    assert bfit.bearing_noise_rad == pytest.approx(0.01, rel=0.3)
    assert bfit.misclass_prob == pytest.approx(0.05, abs=0.02)
    assert bfit.misclass_prob_cut == pytest.approx(0.3, abs=0.12)
    _, frac = visibility(x[det], PSI, 0.12)
    rfit = F.fit_range(x[det, 0], out.x_hat[det, 0], 1.0 - frac)
    assert rfit.range_noise_quad == pytest.approx(0.01, rel=0.15)
    assert rfit.range_bias_cut == pytest.approx(0.1, abs=0.03)
    _, frac_all = visibility(x, PSI, 0.12)
    assert F.fit_detection(frac_all, det) == pytest.approx(truth.detect_min_visible, abs=0.02)
    episode = np.repeat(np.arange(6), 1000)
    series = np.zeros(n)
    for t in range(1, n):
        series[t] = 0.7 * series[t - 1] + rng.standard_normal()
    assert F.autocorr_lag1(series, episode, np.ones(n, bool)) == pytest.approx(0.7, abs=0.05)


def test_fit_recovers_a_z_depth_range_with_a_constant_bias():
    from lf_env.config import SafeSetConfig, SensorConfig
    from lf_env.sensors import NoiseState, perceive, visibility
    from perception import fit as F

    rng = np.random.default_rng(3)
    n = 8000
    x = np.stack(
        [rng.uniform(0.5, 3.0, n), rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n)], axis=1
    )
    truth = SensorConfig(range_z_depth=True, range_bias_m=-0.11, range_noise_m=0.02,
                         range_noise_quad=0.01, range_bias_cut=0.05)  # fmt: skip
    noise = NoiseState.fresh(rng.standard_normal((n, 4)))
    out = perceive(x, np.zeros(n), np.zeros(n), noise, rng.uniform(size=(n, 2)), truth,
                   SafeSetConfig())  # fmt: skip
    det = out.detected
    _, frac = visibility(x[det], PSI, truth.leader_half_width_m)
    rfit = F.fit_range(x[det, 0], out.x_hat[det, 0], 1.0 - frac, x[det, 2], z_depth=True)
    assert rfit.range_z_depth and rfit.range_bias_m == pytest.approx(-0.11, abs=0.005)
    assert rfit.range_noise_quad == pytest.approx(0.01, rel=0.15)
    assert abs(rfit.residual_bias_m) < 0.005
    # Fitted as a distance, the cos(phi) shortfall has nowhere to go but the noise.
    wrong = F.fit_range(x[det, 0], out.x_hat[det, 0], 1.0 - frac)
    assert wrong.nll > rfit.nll + 100
    with pytest.raises(ValueError, match="needs the true bearing"):
        F.fit_range(x[det, 0], out.x_hat[det, 0], 1.0 - frac, z_depth=True)


def test_fit_keeps_gross_errors_out_of_the_noise():
    """A share of gross errors (classes uniform over the bins, ranges uniform over metres)
    is fitted as outliers: the noise and slip parameters are those of the other steps."""
    from lf_env.config import SafeSetConfig, SensorConfig
    from lf_env.sensors import NoiseState, perceive, visibility
    from perception import fit as F

    rng = np.random.default_rng(4)
    n = 8000
    x = np.stack(
        [rng.uniform(0.5, 3.0, n), rng.uniform(-1, 1, n), rng.uniform(-0.9, 0.9, n)], axis=1
    )
    truth = SensorConfig(leader_half_width_m=0.12, bearing_noise_rad=0.01,
                         bearing_noise_cut_rad=0.04, misclass_prob=0.05, misclass_prob_cut=0.3,
                         range_noise_m=0.02, range_noise_quad=0.01, range_bias_cut=0.1)  # fmt: skip
    noise = NoiseState.fresh(rng.standard_normal((n, 4)))
    out = perceive(x, np.zeros(n), np.zeros(n), noise, rng.uniform(size=(n, 2)), truth,
                   SafeSetConfig())  # fmt: skip
    det = out.detected
    cls = bearing_net.bin_of(out.x_hat[det, 2], PSI, 21)
    l_hat = out.x_hat[det, 0].copy()
    gross = rng.random(det.sum()) < 0.05
    cls[gross] = rng.integers(0, 21, gross.sum())
    l_hat[gross] = rng.uniform(0.0, 8.0, gross.sum())
    bfit = F.fit_bearing(x[det], cls, PSI, 21, half_widths=np.array([0.12]))
    assert bfit.outlier_prob == pytest.approx(0.05, abs=0.015)
    assert bfit.bearing_noise_rad == pytest.approx(0.01, rel=0.3)
    assert bfit.bearing_noise_cut_rad == pytest.approx(0.04, rel=0.5)
    assert bfit.misclass_prob == pytest.approx(0.05, abs=0.02)
    _, frac = visibility(x[det], PSI, 0.12)
    rfit = F.fit_range(x[det, 0], l_hat, 1.0 - frac)
    assert rfit.outlier_prob == pytest.approx(0.05, abs=0.01)
    assert rfit.range_noise_quad == pytest.approx(0.01, rel=0.15)
    assert rfit.range_bias_cut == pytest.approx(0.1, abs=0.03)
    clean = F.fit_range(x[det, 0], out.x_hat[det, 0], 1.0 - frac)
    assert clean.outlier_prob < 0.005


def test_analysis_command_line_options():
    """``python -m perception.analysis --help`` runs and offers the same options."""
    out = subprocess.run(
        [sys.executable, "-m", "perception.analysis", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage: python -m perception.analysis [-h] --out OUT")
    for option in (
        "--episodes", "--seed", "--static", "--no-terminate", "--weights", "--bearing {net,box}",
        "--surrogate-episodes", "--range-study", "--control-on {estimate,truth}", "--reuse",
        "--pipeline",
        "--quiet",
    ):  # fmt: skip
        assert option in out.stdout, option
    assert "Error analysis of the real camera pipeline in the closed loop" in out.stdout


@pytest.mark.slow
def test_analysis_end_to_end(tmp_path):
    from perception.analysis import analyse

    res = analyse(
        tmp_path, episodes=2, static=200, surrogate_episodes=5, progress=False, range_renders=100
    )
    for name in (
        "heteroscedastic.png",
        "errors.png",
        "real_vs_surrogate.png",
        "fitted_sensor_config.json",
        "comparison.md",
        "records.npz",
    ):
        assert (tmp_path / name).is_file()
    from dataclasses import replace

    from lf_env.config import SensorConfig

    replace(SensorConfig(), **res["result"]["sensor_config"])  # valid values


def test_box_range_analysis_end_to_end(tmp_path):
    """``python -m perception.analysis.box_range`` on a few views: its tables, figures, and
    the realistic scene's box holding more background than the primitive scene's."""
    import json

    from perception.analysis import box_range

    assert box_range.main(["--out", str(tmp_path), "--n", "40", "--seed", "3"]) == 0
    record = json.loads((tmp_path / "box_range.json").read_text())
    scenes = record["scenes"]
    assert set(scenes) == {"realistic", "primitive"}
    for table in scenes.values():
        assert table["views"] == 40 and 0 < table["detected"] <= 40
        assert set(table["phi"]) == {f"{lo:.2f}-{hi:.2f}" for lo, hi in box_range.PHI_BANDS}
        whole = table["all"]
        parts = whole["axis_mean"] + whole["surface_mean"] + whole["background_mean"]
        assert parts == pytest.approx(whole["error_mean"], abs=1e-9)
    share = {s: t["all"]["background_fraction_mean"] for s, t in scenes.items()}
    assert share["realistic"] > share["primitive"]
    for name in ("box_range.md", "box_range.png", "box_range_frames.png"):
        assert (tmp_path / name).stat().st_size > 0
