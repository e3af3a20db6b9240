"""The camera estimator behind LeaderFollower-v0: the same estimates as the pipeline called
directly, the surrogate's observation space and info keys, hold-last-valid, timing."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("torch")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import lf_env  # noqa: E402,F401
from lf_env import FormationController  # noqa: E402
from lf_env.bullet import LeaderFollowerCameraEnv  # noqa: E402
from lf_env.config import TimingConfig  # noqa: E402
from perception.pipeline import PerceptionPipeline  # noqa: E402


def _pair(**overrides):
    env = gym.make(
        "lf_env:LeaderFollower-v0", estimator="camera", terminate_on_violation=False, **overrides
    ).unwrapped
    cam = LeaderFollowerCameraEnv(terminate_on_violation=False, **overrides)
    return env, cam


def test_camera_estimator_equals_the_pipeline_called_directly():
    """Same seed and actions: LeaderFollower-v0(estimator="camera") gives, bit for bit, what
    the pipeline gives on LeaderFollowerCamera-v0's images with the hold-last-valid rule."""
    env, cam = _pair()
    pipe = PerceptionPipeline(cam.config.camera)
    ctrl = FormationController()
    obs, info = env.reset(seed=3)
    cobs, _ = cam.reset(seed=3)
    held, turns = None, 0
    for k in range(70):
        snap = cam._inner._snap  # the raw env's IMU and broadcast headings, float64
        res = pipe.run(
            cobs["rgb"][None], cobs["depth"][None], snap.heading_imu[0], snap.heading_pred[0]
        )
        if res.valid[0]:
            held = res.x_hat[0]
        assert held is not None
        np.testing.assert_array_equal(info["x_hat"], held)
        assert info["estimate_valid"] == bool(res.valid[0])
        # Later on, turn away so that the leader leaves the image: the hold is exercised.
        action = ctrl(obs) if k < 40 else np.array([0.0, 2.5], np.float32)
        turns += k >= 40 and not res.valid[0]
        obs, _, _, _, info = env.step(action)
        cobs, *_ = cam.step(action)
    assert turns >= 3, "the leader never left the image"
    env.close()
    cam.close()


def test_camera_estimator_has_the_surrogates_spaces_and_info_keys():
    cam = gym.make("lf_env:LeaderFollower-v0", estimator="camera")
    fast = gym.make("lf_env:LeaderFollower-v0")
    assert cam.observation_space == fast.observation_space
    assert cam.action_space == fast.action_space
    obs, info = cam.reset(seed=5)
    f_obs, f_info = fast.reset(seed=5)
    assert set(info) == set(f_info)
    np.testing.assert_array_equal(info["x_true"], f_info["x_true"])
    assert info["estimate_valid"] and abs(info["x_hat"][0] - info["x_true"][0]) < 0.2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        check_env(cam.unwrapped, skip_render_check=True)
    cam.close()


def test_camera_estimator_with_latency_delays_the_pipelines_estimate():
    fresh, _ = _pair()
    late, _ = _pair(timing=TimingConfig(latency_s=0.1))
    a = [fresh.reset(seed=8)[1]["x_hat"]]
    b = [late.reset(seed=8)[1]["x_hat"]]
    for _ in range(12):
        u = np.array([0.6, 0.3], np.float32)
        a.append(fresh.step(u)[4]["x_hat"])
        info = late.step(u)[4]
        b.append(info["x_hat"])
    assert info["estimate_age_s"] == pytest.approx(0.1)
    np.testing.assert_array_equal(np.array(b)[2:], np.array(a)[:-2])
    fresh.close()
    late.close()


def test_shield_runs_on_the_camera_estimate():
    from safety_filters.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(gym.make("lf_env:LeaderFollower-v0", estimator="camera"),
                              method="nominal")  # fmt: skip
    obs, _ = env.reset(seed=1)
    ctrl = FormationController()
    for _ in range(5):
        obs, _, _, _, info = env.step(np.clip(ctrl(obs), -0.5, 2.0).astype(np.float32))
    assert info["shield_feasible"]
    env.close()


def test_an_interrupted_exchange_stops_the_render_workers(monkeypatch):
    """Ctrl-C while a render worker's reply is pending leaves that reply in its pipe; the
    estimator stops its workers then, so nothing (a subclass's close reading ``stats``, a
    later step) reads a reply meant for another request."""
    from lf_env.config import WorldConfig
    from perception.estimator import CameraEstimator

    est = CameraEstimator(WorldConfig(), 2, workers=1)
    try:
        assert est.stats()["workers"]  # the pipe works
        calls = []

        def interrupted(conn):
            calls.append(conn)
            raise KeyboardInterrupt

        monkeypatch.setattr(CameraEstimator, "_recv", staticmethod(interrupted))
        with pytest.raises(KeyboardInterrupt):
            est.stats()
        assert calls and est._conns == [] and est._procs == []
    finally:
        est.close()
    est.close()  # closing again is a no-op
