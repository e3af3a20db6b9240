"""Calibrations know their world: the fingerprint, its comparison, the wrappers' check,
old files, and lf-bench's calibration files (docs/conventions.md §12)."""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import fields, replace

import gymnasium as gym
import numpy as np
import pytest

import lf_env  # noqa: F401  (registers the envs)
from lf_env import leader_follower_v0
from lf_env.config import (
    FINGERPRINT_PARTS,
    SensorConfig,
    TimingConfig,
    WorldConfig,
    override,
    world_fingerprint,
)
from lf_env.estimation import IMU_FIELDS, SurrogateEstimator
from safety_filters import (
    ConformalWarning,
    GlobalCP,
    ParallelSafetyFilterWrapper,
    RiskAwareMondrianCP,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    load_calibration,
)
from safety_filters.conformal import WORLD_RTOL, world_differences
from safety_filters.in_loop import inflate, pac_calibration, with_margins

TAU, DELTA, EPS = (0.1, 0.45), (0.01, 0.10, 0.45), 0.12
OTHER = override(WorldConfig(), {"sensor.range_bias_m": 0.118})


def calibration(world, **kw):
    return RiskAwareMondrianCP.from_quantiles(TAU, DELTA, [0.3, 0.2, 0.1], EPS, world=world, **kw)


def world_of(config=None):
    return gym.make("lf_env:LeaderFollower-v0", config=config).unwrapped.world_fingerprint


# ----------------------------------------------------------------------- the fingerprint
def test_fingerprint_holds_the_parts_that_shape_the_errors_as_json():
    fp = world_fingerprint(WorldConfig())
    assert list(fp) == ["estimator", *FINGERPRINT_PARTS, "sensor"]
    assert fp["estimator"] == "surrogate"
    assert set(fp["sensor"]) == {f.name for f in fields(SensorConfig)}
    assert json.loads(json.dumps(fp, allow_nan=False)) == fp  # plain JSON data
    assert fp["timing"] == {"latency_s": 0.0, "frame_rate_hz": None}
    # What it leaves out: the horizon, the chain's length, the labels, the termination.
    same = replace(
        WorldConfig(), horizon_s=3.0, num_followers=3, risk_thresholds=(0.2, 0.5),
        terminate_on_violation=False,
    )  # fmt: skip
    assert world_fingerprint(same) == fp
    # What it holds: each part of the world that shapes the errors.
    changes = (
        {"sensor.range_bias_m": 0.1}, {"timing.latency_s": 0.1}, {"faults.dropout_rate": 0.1},
        {"follower_limits.v_max_mps": 1.0}, {"scenario.speed_mps": 0.5}, {"dt_s": 0.1},
        {"camera.offset_m": 0.3}, {"gains.k_l": 2.0},
    )  # fmt: skip
    for change in changes:
        assert world_fingerprint(override(WorldConfig(), change)) != fp, change


def test_fingerprint_rejects_bad_arguments():
    with pytest.raises(ValueError, match="config must be a WorldConfig, got dict"):
        world_fingerprint({})
    with pytest.raises(ValueError, match="estimator must be a non-empty name"):
        world_fingerprint(WorldConfig(), "")
    with pytest.raises(ValueError, match=r"unknown sensor fields \['lens'\]"):
        world_fingerprint(WorldConfig(), sensor_fields=("lens",))
    with pytest.raises(ValueError, match="perception must be JSON-serialisable"):
        world_fingerprint(WorldConfig(), perception={"x": math.nan})


def test_every_env_gives_its_estimators_world():
    config = override(WorldConfig(), {"sensor": "paper", "timing.latency_s": 0.1})
    want = world_fingerprint(config)
    venv = gym.make_vec("lf_env:LeaderFollower-v0", num_envs=2, config=config,
                        vectorization_mode="vector_entry_point")  # fmt: skip
    penv = leader_follower_v0.parallel_env(config=replace(config, num_followers=2))
    assert world_of(config) == want
    assert venv.unwrapped.world_fingerprint == want
    assert penv.unwrapped.world_fingerprint == want
    # The estimator that measures nothing reads only the IMU's fields.
    raw = leader_follower_v0.parallel_env(estimator="none").unwrapped.world_fingerprint
    assert raw["estimator"] == "none" and set(raw["sensor"]) == set(IMU_FIELDS)


def test_an_estimator_without_its_own_fingerprint_is_named_by_its_class():
    class Plain:  # an Estimator without world_fingerprint
        def __init__(self, config, num_worlds):
            self.inner = SurrogateEstimator(config, num_worlds)
            self.num_worlds = num_worlds

        def reset(self, *a, **k):
            return self.inner.reset(*a, **k)

        def estimate(self, *a, **k):
            return self.inner.estimate(*a, **k)

        def close(self):
            pass

    env = gym.make("lf_env:LeaderFollower-v0", estimator=lambda config, n: Plain(config, n))
    fp = env.unwrapped.world_fingerprint
    assert fp["estimator"].endswith(":test_an_estimator_without_its_own_fingerprint_is_named_"
                                    "by_its_class.<locals>.Plain")  # fmt: skip
    assert fp["sensor"] == world_fingerprint(WorldConfig())["sensor"]


# ----------------------------------------------------------------------- the comparison
def test_the_comparison_names_each_differing_field():
    a = world_fingerprint(WorldConfig())
    segs = override(WorldConfig(), {"sensor.range_bias_m": 0.118, "sensor.range_z_depth": True})
    assert world_differences(a, world_fingerprint(segs)) == [
        "sensor.range_z_depth: calibration false, env true",
        "sensor.range_bias_m: calibration -0.0062, env 0.118",
    ]
    assert world_differences(a, a) == []
    b = json.loads(json.dumps(a))
    b["perception"] = {"weights": "x"}
    del b["gains"]
    b["scenario"]["init_l_range_m"] = [1.2, 1.8, 2.0]
    assert world_differences(a, b) == [
        'gains: calibration {"k_l": 3.0, "k_alpha": 1.85}, env absent',
        "scenario.init_l_range_m: calibration [1.2, 1.8], env [1.2, 1.8, 2.0]",
        'perception: calibration absent, env {"weights": "x"}',
    ]
    c = json.loads(json.dumps(a))
    c["scenario"]["init_l_range_m"][1] = 1.9
    assert world_differences(a, c) == ["scenario.init_l_range_m[1]: calibration 1.8, env 1.9"]


def test_floats_compare_to_a_relative_tolerance_the_rest_exactly():
    def diff(x, y):
        return world_differences({"v": x}, {"v": y})

    assert diff(0.76, 1.52 / 2) == [] and diff(0.1 + 0.2, 0.3) == []
    assert diff(0.76, 0.76 * (1 + 10 * WORLD_RTOL)) != []
    assert diff(2, 2.0) == []  # an int given for a float field
    assert diff(21, 22) != [] and diff(True, 1) != [] and diff(None, 0.0) != []
    assert diff("camera", "Camera") != [] and diff(0.0, 1e-300) != []
    with pytest.raises(ValueError, match="env must be a world fingerprint"):
        world_differences({}, [1])


# ------------------------------------------------------------------ the calibration's own
def test_fit_records_the_world_and_the_file_round_trips_it(tmp_path):
    world = world_of()
    rng = np.random.default_rng(0)
    trues = [rng.normal(size=(20, 3)) + [1.5, 0, 0] for _ in range(30)]
    ests = [t + rng.normal(scale=0.05, size=t.shape) for t in trues]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        cp = RiskAwareMondrianCP(TAU, DELTA, EPS).fit(
            trues, ests, risk_fn=lambda x: x[:, 2], world=world
        )
        g = GlobalCP(0.1).fit(trues, ests, world=world)
    assert cp.world_ == world and g.world_ == world
    world["sensor"]["range_bias_m"] = 1.0  # a private copy was kept
    assert cp.world_["sensor"]["range_bias_m"] == -0.0062
    cp.save(tmp_path / "c.json")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)  # its infinite group's
        warnings.filterwarnings("error", ".*carries no world", ConformalWarning)
        back = load_calibration(tmp_path / "c.json")
    assert back.world_ == cp.world_
    # Rebuilt calibrations keep their world.
    assert with_margins(cp, cp.margins_).world_ == cp.world_
    assert inflate(cp, 1.5).world_ == cp.world_
    assert pac_calibration(cp, 0.9).world_ == cp.world_


@pytest.mark.parametrize(
    "world, message",
    [([1, 2], "world must be a world fingerprint .* got list"),
     ({"x": math.inf}, "world must be JSON-serialisable")],
)  # fmt: skip
def test_a_bad_world_is_refused(world, message):
    with pytest.raises(ValueError, match=message):
        calibration(world)


def test_a_file_without_a_world_warns_that_it_goes_unchecked(tmp_path):
    calibration(None).save(tmp_path / "new.json")
    data = json.loads((tmp_path / "new.json").read_text())
    assert data["world"] is None
    del data["world"]  # a file written before calibrations recorded their world
    (tmp_path / "old.json").write_text(json.dumps(data))
    for name in ("new.json", "old.json"):
        with pytest.warns(ConformalWarning, match="carries no world .* uses it unchecked"):
            cp = load_calibration(tmp_path / name)
        assert cp.world_ is None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            SafetyFilterWrapper(gym.make("lf_env:LeaderFollower-v0", config=OTHER),
                                calibration=tmp_path / name)  # fmt: skip


# --------------------------------------------------------------------- the three wrappers
def _gym(config):
    return gym.make("lf_env:LeaderFollower-v0", config=config)


def _vector(config):
    return gym.make_vec("lf_env:LeaderFollower-v0", num_envs=2, config=config,
                        vectorization_mode="vector_entry_point")  # fmt: skip


def _parallel(config):
    return leader_follower_v0.parallel_env(config=config)


WRAPPERS = [(SafetyFilterWrapper, _gym), (VectorSafetyFilterWrapper, _vector),
            (ParallelSafetyFilterWrapper, _parallel)]  # fmt: skip


@pytest.mark.parametrize("wrapper, make", WRAPPERS)
def test_the_same_world_passes(wrapper, make, tmp_path):
    cp = calibration(world_of())
    cp.save(tmp_path / "c.json")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConformalWarning)
        for given in (cp, tmp_path / "c.json"):
            env = wrapper(make(None), method="risk_aware", calibration=given)
            env.reset(seed=0)
        # Settings the fingerprint leaves out do not matter.
        wrapper(make(replace(WorldConfig(), horizon_s=2.0)), calibration=cp)


@pytest.mark.parametrize("wrapper, make", WRAPPERS)
def test_another_world_raises_naming_the_fields(wrapper, make):
    cp = calibration(world_of(OTHER), source={"condition": "wide_leader"})
    message = (
        r"the calibration \(made under the condition 'wide_leader'\) was fitted in another "
        r"world than the env's.*\n  sensor.range_bias_m: calibration 0.118, env -0.0062\n"
        r"Its margins cover .* check_world=False"
    )
    with pytest.raises(ValueError, match=message):
        wrapper(make(None), method="risk_aware", calibration=cp)
    with pytest.raises(ValueError, match=r"timing.latency_s: calibration 0.0, env 0.1"):
        wrapper(make(replace(OTHER, timing=TimingConfig(latency_s=0.1))), calibration=cp)


@pytest.mark.parametrize("wrapper, make", WRAPPERS)
def test_opting_out_warns_and_shields_anyway(wrapper, make):
    cp = calibration(world_of(OTHER))
    with pytest.warns(ConformalWarning, match="check_world=False: the world the calibration"):
        env = wrapper(make(None), method="risk_aware", calibration=cp, check_world=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="check_world must be True or False, got 'no'"):
        wrapper(make(None), method="risk_aware", calibration=cp, check_world="no")


def test_the_parallel_wrapper_checks_each_agents_calibration():
    config = replace(WorldConfig(), num_followers=2)
    good, bad = calibration(world_of()), calibration(world_of(OTHER))
    ParallelSafetyFilterWrapper(_parallel(config), calibration={"follower_1": good,
                                                                "follower_2": good})  # fmt: skip
    with pytest.raises(ValueError, match=r"(?s)the env's \(agent 'follower_2'\).*range_bias_m"):
        ParallelSafetyFilterWrapper(
            _parallel(config), calibration={"follower_1": good, "follower_2": bad}
        )


class WorldlessEnv(gym.Env):
    """A generic env with what the wrappers read but no world fingerprint."""

    def __init__(self):
        from lf_env import LeaderFollowerModel

        self.control_affine_model = model = LeaderFollowerModel()
        self.action_space = gym.spaces.Box(np.float32(model.u_min), np.float32(model.u_max))
        self.observation_space = gym.spaces.Box(-10, 10, (3,), np.float32)
        self.risk_thresholds = TAU


def test_an_env_without_a_fingerprint_is_refused_for_a_calibration_with_a_world():
    cp = calibration(world_of())
    with pytest.raises(ValueError, match="WorldlessEnv has no world_fingerprint attribute"):
        SafetyFilterWrapper(WorldlessEnv(), method="risk_aware", calibration=cp)
    SafetyFilterWrapper(WorldlessEnv(), method="risk_aware", calibration=calibration(None))
    with pytest.warns(ConformalWarning, match="check_world=False"):
        SafetyFilterWrapper(WorldlessEnv(), calibration=cp, check_world=False)


# ----------------------------------------------------------------------------- lf-bench
def test_lf_bench_files_carry_their_world_and_round_trip(tmp_path, capsys):
    from lf_bench import cli
    from lf_bench.conditions import get_condition
    from lf_bench.config import ProtocolConfig

    out = tmp_path / "r"
    argv = ["reproduce", "--trials", "2", "--calibration-runs", "10", "--methods",
            "nominal,global_low,risk_aware", "--no-certify", "--no-figures", "--quiet",
            "--condition", "improved_range", "--out", str(out)]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main(argv) == 0
    world = get_condition("improved_range").world()
    expected = ProtocolConfig(world=world).world_fingerprint()
    assert expected == world_of(world)
    for method in ("global_low", "risk_aware"):
        path = out / f"calibration_{method}_follower1.json"
        data = json.loads(path.read_text())
        assert data["world"] == expected
        assert data["source"]["condition"] == "improved_range"
        assert data["source"]["collector"] == "nominal"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)  # its infinite group
            cp = load_calibration(path)
        assert cp.world_ == expected
        SafetyFilterWrapper(_gym(world), method=method, calibration=cp)
        with pytest.raises(ValueError, match="(?s)condition 'improved_range'.*range_bias_m"):
            SafetyFilterWrapper(_gym(None), method=method, calibration=cp)
    # lf-bench certify refuses it under another condition, with the same fields named.
    capsys.readouterr()
    certify = ["certify", "--calibration", str(out / "calibration_risk_aware_follower1.json"),
               "--method", "risk_aware", "--runs", "3", "--quiet", "--out",
               str(tmp_path / "c")]  # fmt: skip
    with warnings.catch_warnings(), pytest.raises(SystemExit) as exc:
        warnings.simplefilter("ignore")
        cli.main([*certify, "--condition", "paper"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "another world than that of condition 'paper'" in err
    assert "sensor.range_bias_m: calibration 0.1176, env 0.378" in err
    assert not (tmp_path / "c").exists()
    # So does the library function, before any run.
    from lf_bench.certification import certify_calibration

    paper = get_condition("paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        cp = load_calibration(out / "calibration_risk_aware_follower1.json")
    with pytest.raises(ValueError, match="(?s)condition 'paper'.*range_bias_m"):
        certify_calibration(
            ProtocolConfig(world=paper.world(), condition="paper", certify_runs=3), "risk_aware", cp
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main([*certify, "--condition", "improved_range"]) == 0
    again = json.loads((tmp_path / "c" / "calibration.json").read_text())
    assert again["world"] == expected and again["certificate"] is not None


def test_the_camera_world_records_its_pipeline_and_weights():
    pytest.importorskip("pybullet")
    from lf_bench.config import ProtocolConfig
    from lf_env.config import SENSOR_PRESET_PROVENANCE
    from perception.analysis.provenance import _plain, camera_world_fingerprint
    from perception.pipeline import PIPELINE_PRESETS

    fp = camera_world_fingerprint(WorldConfig())
    assert fp["estimator"] == "camera" and set(fp["sensor"]) == set(IMU_FIELDS)
    shipped = SENSOR_PRESET_PROVENANCE["default"]  # what the default preset was fitted to
    for part in ("pipeline", "weights", "render"):
        assert fp["perception"][part] == shipped[part], part
    paper = ProtocolConfig(estimator="camera", pipeline="paper").world_fingerprint()
    assert paper["perception"]["pipeline"] == _plain(PIPELINE_PRESETS["paper"])
    assert world_differences(fp, paper)  # another pipeline, another world
    # A surrogate-only sensor field does not make another camera world.
    assert camera_world_fingerprint(OTHER) == fp


def test_the_camera_world_a_rollout_builds_has_the_fingerprint_its_calibrations_record():
    """What lf-bench records in a camera run's calibrations (ProtocolConfig, without
    starting the estimator) is what the World its rollout builds reports."""
    pytest.importorskip("pybullet")
    from lf_bench.config import ProtocolConfig, camera_kwargs
    from lf_env.core import World

    config = ProtocolConfig(estimator="camera", pipeline="paper", render_workers=0,
                            render={"scene.style": "primitive"})  # fmt: skip
    world = World(config.world_config(), 1, estimator="camera",
                  estimator_kwargs=camera_kwargs(config))  # fmt: skip
    try:
        got = world.world_fingerprint
    finally:
        world.close()
    assert got == config.world_fingerprint()
    assert got["perception"]["render"]["scene"]["style"] == "primitive"
    assert world_differences(got, ProtocolConfig(estimator="camera").world_fingerprint())
