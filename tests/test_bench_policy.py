"""``lf-bench reproduce --policy PATH.zip``: an SB3 policy as every method's nominal controller."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402

import lf_env  # noqa: E402, F401  (registers LeaderFollower-v0)
from lf_bench import cli  # noqa: E402
from lf_bench.config import ProtocolConfig  # noqa: E402
from lf_bench.policy import PolicyController, load_policy, nominal_controller  # noqa: E402
from lf_bench.rollout import rollout  # noqa: E402
from lf_env import FormationController, World, WorldConfig  # noqa: E402


@pytest.fixture(scope="module")
def policy_zip(tmp_path_factory):
    """An (untrained) PPO on the envs' layout, saved as SB3 saves it."""
    path = tmp_path_factory.mktemp("policy") / "ppo.zip"
    PPO("MlpPolicy", gym.make("lf_env:LeaderFollower-v0"), seed=0, device="cpu").save(path)
    return str(path)


def test_the_default_controller_is_the_scripted_one():
    ctrl = nominal_controller(None, ProtocolConfig().world_config())
    assert isinstance(ctrl, FormationController)


def test_policy_acts_on_batched_observations_like_predict(policy_zip):
    ctrl = load_policy(policy_zip)
    obs = np.random.default_rng(0).uniform(0.0, 1.0, (5, 3, 10))
    u = ctrl(obs)
    assert u.shape == (5, 3, 2) and u.dtype == np.float64
    want, _ = ctrl.model.predict(obs.reshape(-1, 10).astype(np.float32), deterministic=True)
    np.testing.assert_array_equal(u.reshape(-1, 2), want)


def test_a_rows_action_does_not_depend_on_its_batch(policy_zip):
    """Same observation, same action, whatever else is evaluated with it: batches of 1 to 40
    rows and random subsets against one batch of 4,000 (torch's matrix product gives other
    last bits for a few rows, which the controller pads away)."""
    ctrl = load_policy(policy_zip)
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(4000, 10))
    full = ctrl(obs)
    for m in range(1, 41):
        np.testing.assert_array_equal(ctrl(obs[:m]), full[:m], err_msg=f"batch of {m}")
    for m in (3, 7, 11, 100, 1333):
        rows = np.sort(rng.choice(4000, m, replace=False))
        np.testing.assert_array_equal(ctrl(obs[rows]), full[rows], err_msg=f"{m} rows")
    assert ctrl(obs[:0]).shape == (0, 2)


def test_other_sb3_algorithms_load_too(tmp_path):
    path = tmp_path / "sac.zip"
    SAC("MlpPolicy", gym.make("lf_env:LeaderFollower-v0"), buffer_size=10, device="cpu").save(path)
    assert load_policy(str(path))(np.zeros((2, 10))).shape == (2, 2)


def test_bad_policies_are_refused_in_one_line(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        ProtocolConfig(policy=str(tmp_path / "missing.zip"))
    (tmp_path / "text.zip").write_text("not a zip")
    with pytest.raises(ValueError, match=r"not a stable-baselines3 model \(.zip\) file"):
        ProtocolConfig(policy=str(tmp_path / "text.zip"))
    other = tmp_path / "pendulum.zip"
    PPO("MlpPolicy", gym.make("Pendulum-v1"), device="cpu").save(other)
    with pytest.raises(ValueError, match=r"the envs' layout, Box\(10,\) observations"):
        ProtocolConfig(policy=str(other))
    with pytest.raises(ValueError, match="the envs' layout"):
        PolicyController(PPO("MlpPolicy", gym.make("Pendulum-v1"), device="cpu"))


def test_cli_bad_policy_path_exits_2_with_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--policy", str(tmp_path / "nope.zip"), "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"lf-bench: error: --policy {tmp_path / 'nope.zip'}: no such file"]


def test_the_policy_drives_every_method_and_is_recorded(policy_zip, tmp_path):
    small = dict(trials=2, calibration_runs=3, world=WorldConfig(horizon_s=2.0))
    config = ProtocolConfig(**small, policy=policy_zip)
    scripted = rollout(ProtocolConfig(**small), [1, 2], ["no_filter", "nominal"])
    learned = rollout(config, [1, 2], ["no_filter", "nominal"])
    assert not np.allclose(scripted.x_true[-1], learned.x_true[-1])
    # The no_filter row moved by the policy's own action on its first observation (up to
    # torch's float32 rounding, which depends on the batch size).
    world = World(config.world_config(), 1)
    snap = world.reset(seeds=[1])
    first = world.step(load_policy(policy_zip)(snap.obs))
    np.testing.assert_allclose(learned.x_true[1, 0], first.x_true[0], atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = cli.main(
            [
                "reproduce",
                "--trials",
                "2",
                "--calibration-runs",
                "3",
                "--methods",
                "no_filter,nominal",
                "--set",
                "horizon_s=2.0",
                "--policy",
                policy_zip,
                "--no-figures",
                "--quiet",
                "--out",
                str(tmp_path / "r"),
            ]
        )
    assert code == 0
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["config"]["policy"] == policy_zip
    assert (
        f"the stable-baselines3 policy `{policy_zip}` under every method"
        in (tmp_path / "r" / "summary.md").read_text()
    )
