"""lf_env.sb3.SB3VecEnv: SB3's VecEnv API over the native vector env, shielded or not.

The reference is SB3's own DummyVecEnv of ``gym.make`` envs: for the same seeds and actions
the adapter must give the same observations, rewards, dones and infos step by step,
through resets, terminations, truncations, faults, latency and the shield.
"""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.vec_env import (  # noqa: E402
    DummyVecEnv,
    VecCheckNan,
    VecEnv,
    VecMonitor,
    VecNormalize,
)

import lf_env  # noqa: E402, F401
from lf_env.config import FaultConfig, RobotLimits, TimingConfig  # noqa: E402
from lf_env.gym_env import LeaderFollowerVectorEnv  # noqa: E402
from lf_env.sb3 import SB3VecEnv, split_infos  # noqa: E402
from safety_filters import SafetyFilterWrapper, VectorSafetyFilterWrapper  # noqa: E402

HARD = dict(
    horizon_s=2.0,
    timing=TimingConfig(latency_s=0.1, frame_rate_hz=15.0),
    faults=FaultConfig(
        dropout_rate=0.2,
        broadcast_delay_s=0.1,
        broadcast_loss_rate=0.1,
        nan_rate=0.05,
        imu_drift_radps=0.01,
    ),
    follower_limits=RobotLimits(accel_max_mps2=2.0, yaw_accel_max_radps2=6.0),
)


def _pair(num: int, shielded: bool, **kw):
    venv = LeaderFollowerVectorEnv(num_envs=num, **kw)
    if shielded:
        venv = VectorSafetyFilterWrapper(venv, method="nominal")

    def one():
        env = gym.make("lf_env:LeaderFollower-v0", **kw)
        return SafetyFilterWrapper(env, method="nominal") if shielded else env

    return SB3VecEnv(venv), DummyVecEnv([one] * num)


def _same_info(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in b.items():
        np.testing.assert_array_equal(a[key], value, err_msg=key)


@pytest.mark.parametrize("shielded", [False, True], ids=["plain", "shielded"])
def test_same_as_dummy_vec_env_of_gym_make_step_by_step(shielded):
    adapter, dummy = _pair(4, shielded, **HARD)
    adapter.seed(7)
    dummy.seed(7)
    np.testing.assert_array_equal(adapter.reset(), dummy.reset())
    for a, b in zip(adapter.reset_infos, dummy.reset_infos, strict=True):
        _same_info(a, b)
    actions = np.random.default_rng(0).uniform([-0.5, -2.5], [2.0, 2.5], (130, 4, 2))
    ends = {"terminated": 0, "truncated": 0}
    for t, act in enumerate(actions.astype(np.float32)):
        oa, ra, da, ia = adapter.step(act)
        ob, rb, db, ib = dummy.step(act)
        np.testing.assert_array_equal(oa, ob, err_msg=f"step {t}")
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        assert ra.dtype == rb.dtype and oa.dtype == ob.dtype
        for a, b in zip(ia, ib, strict=True):
            _same_info(a, b)
        for b, done in enumerate(db):
            if done:
                ends["truncated" if ib[b]["TimeLimit.truncated"] else "terminated"] += 1
                _same_info(adapter.reset_infos[b], dummy.reset_infos[b])
    # The check went through both kinds of episode end (horizon: 40 steps).
    assert ends["truncated"] >= 4 and (shielded or ends["terminated"] >= 4), ends


def test_is_an_sb3_vec_env_with_its_api():
    venv = SB3VecEnv(
        VectorSafetyFilterWrapper(
            LeaderFollowerVectorEnv(num_envs=3, horizon_s=1.0), method="nominal"
        )
    )
    assert isinstance(venv, VecEnv) and venv.num_envs == 3
    assert venv.observation_space.shape == (10,) and venv.action_space.shape == (2,)
    assert venv.seed(4) == [4, 5, 6]
    obs = venv.reset()
    assert obs.shape == (3, 10) and obs.dtype == np.float32
    lone = gym.make("lf_env:LeaderFollower-v0", horizon_s=1.0).reset(seed=5)[0]
    np.testing.assert_array_equal(obs[1], lone)  # world b is seeded with s + b
    venv.step_async(np.zeros((3, 2), np.float32))
    obs, rewards, dones, infos = venv.step_wait()
    assert rewards.shape == (3,) and dones.dtype == bool and len(infos) == 3
    assert {"cost", "safe", "x_true", "shield_margin", "TimeLimit.truncated"} <= set(infos[0])
    assert not any(k.startswith("_") for k in infos[0])
    for _ in range(25):  # past the horizon of 20 steps: every world truncates once
        obs, rewards, dones, infos = venv.step(np.zeros((3, 2), np.float32))
        if dones.any():
            break
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all(i["terminal_observation"].shape == (10,) for i in infos)
    assert not np.array_equal(obs, np.stack([i["terminal_observation"] for i in infos]))
    assert venv.get_attr("method") == ["nominal"] * 3
    assert venv.get_attr("num_envs", indices=[0]) == [3]
    assert venv.env_is_wrapped(VectorSafetyFilterWrapper) == [True] * 3
    assert venv.env_is_wrapped(gym.Wrapper, indices=1) == [False]
    venv.set_attr("probe", 1)
    assert venv.get_attr("probe") == [1, 1, 1]
    assert venv.env_method("render") == [None] * 3  # one call, its result per world


def test_refusals_say_what_was_expected():
    venv = SB3VecEnv(LeaderFollowerVectorEnv(num_envs=2))
    with pytest.raises(ValueError, match="indices must be None or all of them"):
        venv.set_attr("x", 1, indices=[0])
    with pytest.raises(ValueError, match="indices must be None or all of them"):
        venv.env_method("render", indices=[1])
    with pytest.raises(AttributeError, match="no 'nonsense'"):
        venv.get_attr("nonsense")
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()
    venv.set_options([{"a": 1}, {"a": 2}])
    with pytest.raises(ValueError, match="one options dict"):
        venv.reset()
    with pytest.raises(ValueError, match="gymnasium.vector.VectorEnv"):
        SB3VecEnv(gym.make("lf_env:LeaderFollower-v0"))
    same_step = gym.vector.SyncVectorEnv(
        [lambda: gym.make("CartPole-v1")], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    with pytest.raises(ValueError, match="next-step or disabled autoreset"):
        SB3VecEnv(same_step)
    discrete = gym.vector.SyncVectorEnv([lambda: gym.make("FrozenLake-v1")])
    with pytest.raises(ValueError, match="Box observation space"):
        SB3VecEnv(discrete)


def test_render_tiles_every_worlds_top_view():
    venv = SB3VecEnv(LeaderFollowerVectorEnv(num_envs=2, render_mode="rgb_array"))
    venv.reset()
    frames = venv.get_images()
    assert len(frames) == 2 and frames[0].ndim == 3
    assert venv.render().shape[2] == 3
    assert SB3VecEnv(LeaderFollowerVectorEnv(num_envs=2)).get_images() == [None, None]


def test_info_keys_restrict_what_is_copied():
    venv = SB3VecEnv(LeaderFollowerVectorEnv(num_envs=2, horizon_s=0.1), info_keys=("cost",))
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((2, 2), np.float32))
    _, _, dones, infos = venv.step(np.zeros((2, 2), np.float32))
    assert dones.all()
    assert set(infos[0]) == {"cost", "TimeLimit.truncated", "terminal_observation"}


def test_split_infos_uses_gymnasium_masks_and_splits_nested_reports():
    infos = {
        "a": np.array([1.0, 2.0]),
        "_a": np.array([True, False]),
        "rep": {"u": np.array([[1, 2], [3, 4]]), "name": "nominal"},
        "t": 0.5,
    }
    out = split_infos(infos, 2)
    assert out[0]["a"] == 1.0 and "a" not in out[1]
    np.testing.assert_array_equal(out[1]["rep"]["u"], [3, 4])
    assert out[1]["rep"]["name"] == "nominal" and out[0]["t"] == 0.5
    assert split_infos(infos, 2, keys=("t", "missing")) == [{"t": 0.5}, {"t": 0.5}]


def test_sb3_wrappers_and_ppo_run_on_it():
    venv = VectorSafetyFilterWrapper(
        LeaderFollowerVectorEnv(num_envs=8, horizon_s=1.0), method="nominal"
    )
    env = VecNormalize(VecCheckNan(VecMonitor(SB3VecEnv(venv)), raise_exception=True))
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256
    assert len(model.ep_info_buffer) >= 8  # VecMonitor's episode statistics reached PPO
    mean, _ = evaluate_policy(model, env, n_eval_episodes=4, warn=False)
    assert np.isfinite(mean)


def test_import_lf_env_does_not_import_sb3_and_a_missing_sb3_names_the_extra():
    code = (
        "import sys, lf_env, lf_env.marl\n"
        "bad = [m for m in ('torch', 'stable_baselines3', 'supersuit') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "sys.modules['stable_baselines3'] = None\n"
        "try:\n    import lf_env.sb3\nexcept ImportError as exc:\n    print(exc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "pip install 'lf-env[rl]'" in proc.stdout
