"""Wrappers on a stub env (no simulator), on lf_env's envs, and with stable-baselines3."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from lf_env import FormationController, LeaderFollowerModel, leader_follower_v0
from lf_env.gym_env import LeaderFollowerEnv, LeaderFollowerVectorEnv
from safety_filters import (
    ConformalCBFShield,
    GlobalCP,
    ParallelSafetyFilterWrapper,
    RiskAwareMondrianCP,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
)
from safety_filters.shield import FALLBACK_ACTIONS, FALLBACKS
from safety_filters.wrappers import PREFIX, REPORT_KEYS, make_shield

MODEL = LeaderFollowerModel()
CP = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.2, 0.1, 0.05], 0.12)


class EchoEnv(gym.Env):
    """Stub env: a fixed estimate in info, and the executed action echoed back in info."""

    def __init__(self, x_hat=(1.5, 0.0, 0.7), x_true=(1.5, 0.0, 0.0), valid=True):
        self.action_space = gym.spaces.Box(
            np.array(MODEL.u_min, np.float32), np.array(MODEL.u_max, np.float32)
        )
        self.observation_space = gym.spaces.Box(-10, 10, (3,), np.float32)
        self._x_hat = np.array(x_hat)
        self._x_true = np.array(x_true)
        self._valid = valid
        self.control_affine_model = MODEL
        self.risk_thresholds = (0.1, 0.45)

    def _info(self, executed=None):
        return {
            "x_hat": self._x_hat.copy(),
            "x_true": self._x_true.copy(),
            "u_pred": np.array([0.5, 0.0]),
            "estimate_valid": self._valid,
            "steps_since_detection": 0 if self._valid else 50,
            "executed": executed,
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), self._info()

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, False, False, self._info(np.array(action))


def test_wrapper_executes_the_filtered_action_and_reports():
    env = SafetyFilterWrapper(EchoEnv(), method="risk_aware", calibration=CP)
    env.reset(seed=0)
    # Turning right (omega < 0) moves the leader left in the image: phi = 0.7 leaves the FOV.
    u_nom = np.array([1.0, -2.5], np.float32)
    _, _, _, _, info = env.step(u_nom)
    rep = info
    expected, _ = ConformalCBFShield(MODEL, CP).filter(
        np.array([[1.5, 0.0, 0.7]]), u_nom[None].astype(float), np.array([[0.5, 0.0]])
    )
    np.testing.assert_allclose(info["executed"], expected[0], rtol=1e-6)
    assert not np.allclose(info["executed"], u_nom)
    assert rep["shield_feasible"] and rep["shield_fallback"] == 0 and env.method == "risk_aware"
    assert rep["shield_intervention"] > 0.1 and rep["shield_margin"] == pytest.approx(0.2)


def test_no_filter_passes_and_oracle_reads_truth():
    env = SafetyFilterWrapper(EchoEnv(), method="no_filter")
    env.reset()
    _, _, _, _, info = env.step(np.array([1.0, 2.5], np.float32))
    np.testing.assert_allclose(info["executed"], [1.0, 2.5])
    assert env.method == "no_filter" and info["shield_fallback"] == 0
    np.testing.assert_array_equal(info["shield_action"], [1.0, 2.5])
    # The estimate (phi = 0.7) would make the CBF intervene; the truth (phi = 0) does not.
    oracle = SafetyFilterWrapper(EchoEnv(), method="oracle")
    oracle.reset()
    _, _, _, _, info = oracle.step(np.array([1.0, -0.5], np.float32))
    np.testing.assert_allclose(info["executed"], [1.0, -0.5], rtol=1e-6)
    cbf = SafetyFilterWrapper(EchoEnv(), method="nominal")
    cbf.reset()
    _, _, _, _, info = cbf.step(np.array([1.0, -0.5], np.float32))
    assert not np.allclose(info["executed"], [1.0, -0.5])


def test_lost_estimate_stops_in_wrapper_and_nan_policy_output_is_safe():
    env = SafetyFilterWrapper(EchoEnv(valid=False), method="nominal", max_hold_steps=5)
    env.reset()
    _, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    assert FALLBACKS[info["shield_fallback"]] == "estimate_lost"
    assert FALLBACK_ACTIONS[info["shield_fallback_action"]] == "stop"
    np.testing.assert_array_equal(info["executed"], [0.0, 0.0])
    env = SafetyFilterWrapper(EchoEnv(), method="nominal")
    env.reset()
    _, _, _, _, info = env.step(np.array([np.nan, 0.0], np.float32))
    assert FALLBACKS[info["shield_fallback"]] == "bad_input"
    np.testing.assert_array_equal(info["executed"], [0.0, 0.0])


def test_wrapper_construction_errors():
    with pytest.raises(ValueError, match="unknown method"):
        SafetyFilterWrapper(EchoEnv(), method="magic")
    with pytest.raises(ValueError, match="needs a fitted RiskAwareMondrianCP"):
        SafetyFilterWrapper(
            EchoEnv(), method="risk_aware", calibration=GlobalCP.from_quantile(0.1, 0.2)
        )
    with pytest.raises(ValueError, match="needs a fitted GlobalCP"):
        SafetyFilterWrapper(EchoEnv(), method="global_low", calibration=CP)
    with pytest.raises(ValueError, match="uses no margin"):
        make_shield("nominal", MODEL, CP)
    bare = EchoEnv()
    del bare.control_affine_model
    with pytest.raises(ValueError, match="pass model="):
        SafetyFilterWrapper(bare, method="nominal")
    with pytest.raises(ValueError, match="Box action space"):
        SafetyFilterWrapper(gym.make("CartPole-v1"), method="nominal", model=MODEL)


def test_missing_info_key_is_explained():
    class NoKeys(EchoEnv):
        def _info(self, executed=None):
            return {"executed": executed}

    env = SafetyFilterWrapper(NoKeys(), method="nominal")
    with pytest.raises(KeyError, match=r"reads info\['x_hat'\]"):
        env.reset()  # the reset's report reads it first


def _shielded_run(env, policy, steps):
    obs, info = env.reset(seed=3)
    hs = []
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(policy(obs))
        hs.append(info["h"])
        if term or trunc:
            break
    return np.array(hs), info


def test_oracle_cbf_keeps_true_state_safe_through_high_risk_segment():
    """The oracle (the CBF on the true state) rides the FOV boundary; the continuous-time
    CBF condition under a zero-order hold lets the true state leak below it. While the
    solution chatters on the boundary the leak is first order in the step (the condition
    holds at the sampling instants only): halving dt halves it."""
    leaks = []
    for dt in (0.05, 0.025):
        steps = round(60.0 / dt)
        env = LeaderFollowerEnv(dt_s=dt, horizon_s=60.0, terminate_on_violation=False)
        hs, _ = _shielded_run(
            SafetyFilterWrapper(env, method="oracle"), FormationController(), steps
        )
        assert len(hs) == steps
        leaks.append(max(0.0, -hs.min()))
    assert leaks[0] < 5 * 0.05**2  # at most a few mm at 20 Hz
    assert leaks[1] <= 0.6 * leaks[0] + 1e-6, leaks
    none = SafetyFilterWrapper(LeaderFollowerEnv(), method="no_filter")
    hs_none, _ = _shielded_run(none, FormationController(), 1200)
    assert hs_none.min() < 0  # the scenario really needs the filter


def test_vector_wrapper_equals_single_wrappers():
    venv = VectorSafetyFilterWrapper(
        LeaderFollowerVectorEnv(num_envs=3), method="risk_aware", calibration=CP
    )
    pol = FormationController()
    obs, _ = venv.reset(seed=10)
    vec_actions = []
    for _ in range(80):
        obs, _, _, _, infos = venv.step(pol(obs))
        vec_actions.append(infos["shield_action"])
    vec_actions = np.array(vec_actions)
    assert infos["shield_margin"].shape == (3,)
    for b in range(3):
        single = SafetyFilterWrapper(LeaderFollowerEnv(), method="risk_aware", calibration=CP)
        o, _ = single.reset(seed=10 + b)
        for t in range(80):
            o, _, _, _, info = single.step(pol(o))
            np.testing.assert_allclose(info["shield_action"], vec_actions[t, b], rtol=1e-6)


def test_make_vec_then_wrap():
    venv = gym.make_vec(
        "lf_env:LeaderFollower-v0", num_envs=4, vectorization_mode="vector_entry_point"
    )
    venv = VectorSafetyFilterWrapper(venv, method="nominal")
    obs, _ = venv.reset(seed=0)
    obs, *_, infos = venv.step(FormationController()(obs))
    assert infos["shield_feasible"].shape == (4,)


def test_parallel_wrapper_shields_each_follower_with_its_own_calibration():
    cal = {
        "follower_1": CP,
        "follower_2": RiskAwareMondrianCP.from_quantiles(
            (0.1, 0.45), (0.01, 0.1, 0.45), [0.3, 0.15, 0.08], 0.12
        ),
    }
    penv = ParallelSafetyFilterWrapper(
        leader_follower_v0.parallel_env(num_followers=2), method="risk_aware", calibration=cal
    )
    pol = FormationController()
    obs, infos = penv.reset(seed=1)
    for _ in range(30):
        acts = {"leader_0": 0, **{f: pol(obs[f]) for f in ("follower_1", "follower_2")}}
        obs, _, _, _, infos = penv.step(acts)
    assert infos["follower_1"]["shield_margin"] == pytest.approx(
        float(CP.margin(np.array([infos["follower_1"]["shield_risk"]]))[0][0])
    )
    assert "shield_margin" not in infos["leader_0"]
    with pytest.raises(ValueError, match="no calibration given for agent 'follower_2'"):
        ParallelSafetyFilterWrapper(
            leader_follower_v0.parallel_env(num_followers=2), method="risk_aware",
            calibration={"follower_1": CP}, agents=["follower_1", "follower_2"],
        )  # fmt: skip


def test_stable_baselines3_trains_and_evaluates_through_the_wrapper():
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    env = SafetyFilterWrapper(LeaderFollowerEnv(horizon_s=5.0), method="risk_aware", calibration=CP)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=1)
    assert np.isfinite(mean)


def test_every_registry_name_resolves_in_the_wrappers():
    """Each method name (the names lf-bench prints) builds a wrapper with the right kind of
    calibration, and refuses the wrong kinds with a message saying what it needs."""
    from safety_filters.methods import METHODS, get_method

    low = GlobalCP.from_quantile(0.45, 0.1, group=2, thresholds=(0.1, 0.45))
    high = GlobalCP.from_quantile(0.01, 0.2, group=0, thresholds=(0.1, 0.45))
    mondrian = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), 0.1, [0.2, 0.1, 0.05], 0.12)
    good = {"global_low": low, "global_high": high, "mondrian": mondrian, "risk_aware": CP,
            "risk_aware_closed_loop": CP}  # fmt: skip
    for name, spec in METHODS.items():
        if name in ("risk_aware_per_barrier", "risk_aware_barrier") or spec.certified:
            continue  # their calibrations: their classes' tests, tests/test_bench_certified.py
        env = SafetyFilterWrapper(EchoEnv(), method=name, calibration=good.get(name))
        assert env.method == name
        obs, info = env.reset()
        *_, info = env.step(np.array([0.5, 0.0], np.float32))
        assert set(info) >= {PREFIX + k for k in REPORT_KEYS}
        assert get_method(name) is spec
    with pytest.raises(ValueError, match=r"low-risk group only \(group=2.*group 0"):
        SafetyFilterWrapper(EchoEnv(), method="global_low", calibration=high)
    with pytest.raises(ValueError, match=r"high-risk group only.*all steps"):
        SafetyFilterWrapper(
            EchoEnv(), method="global_high", calibration=GlobalCP.from_quantile(0.1, 0.2)
        )
    with pytest.raises(ValueError, match="one delta for every group"):
        SafetyFilterWrapper(EchoEnv(), method="mondrian", calibration=CP)
    with pytest.raises(ValueError, match="'barrier' score, got one with the 'norm'"):
        SafetyFilterWrapper(EchoEnv(), method="risk_aware_barrier", calibration=CP)


def test_lf_bench_prints_only_registry_names():
    from lf_bench.methods import ALL_METHODS
    from safety_filters.methods import METHODS

    assert set(ALL_METHODS) <= set(METHODS)


# ------------------------------------------------------------------------- robustness
def _message(call) -> str:
    with pytest.raises(ValueError) as err:
        call()
    return str(err.value)


@pytest.mark.parametrize("method", ["no_filter", "nominal", "risk_aware"])
@pytest.mark.parametrize(
    "action", [np.zeros(3), np.zeros((1, 2)), np.zeros(4), ["a", "b"], [1j, 0.0], None]
)
def test_a_wrongly_shaped_action_raises_the_unwrapped_envs_error(method, action):
    cal = CP if method == "risk_aware" else None
    plain = LeaderFollowerEnv()
    plain.reset(seed=0)
    shielded = SafetyFilterWrapper(LeaderFollowerEnv(), method=method, calibration=cal)
    shielded.reset(seed=0)
    want = _message(lambda: plain.step(action))
    assert "action of follower_1 in world 0" in want
    assert _message(lambda: shielded.step(action)) == want


@pytest.mark.parametrize("method", ["no_filter", "risk_aware"])
def test_the_vector_wrapper_never_reshapes_actions_into_worlds(method):
    cal = CP if method == "risk_aware" else None
    plain = LeaderFollowerVectorEnv(num_envs=2)
    plain.reset(seed=0)
    shielded = VectorSafetyFilterWrapper(
        LeaderFollowerVectorEnv(num_envs=2), method=method, calibration=cal
    )
    shielded.reset(seed=0)
    for action in (np.zeros(4), np.zeros((4, 1)), np.zeros((2, 3)), np.zeros((1, 2, 2))):
        want = _message(lambda a=action: plain.step(a))
        assert _message(lambda a=action: shielded.step(a)) == want


def test_the_parallel_wrapper_raises_the_envs_error_for_a_wrong_action():
    plain = leader_follower_v0.parallel_env(num_followers=2)
    plain.reset(seed=0)
    shielded = ParallelSafetyFilterWrapper(
        leader_follower_v0.parallel_env(num_followers=2), method="risk_aware", calibration=CP
    )
    shielded.reset(seed=0)
    acts = {"leader_0": 0, "follower_1": np.zeros(2), "follower_2": np.zeros(3)}
    want = _message(lambda: plain.step(acts))
    assert "action of follower_2 in world 0 must have shape (2,)" in want
    assert _message(lambda: shielded.step(acts)) == want


def test_an_env_without_check_action_gets_the_spaces_check():
    env = SafetyFilterWrapper(EchoEnv(), method="nominal")
    env.reset()
    with pytest.raises(ValueError, match=r"the action must be real numbers of shape \(2,\)"):
        env.step(np.zeros(4, np.float32))


def test_no_filter_passes_nan_to_the_env_as_the_readme_says():
    """README: no_filter passes the action unchanged, so the env's own check rejects NaN;
    every other method answers it with the stop of the "bad_input" cause."""
    env = SafetyFilterWrapper(LeaderFollowerEnv(), method="no_filter")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"non-finite action for follower_1 in world 0"):
        env.step(np.array([np.nan, 0.0]))
    shielded = SafetyFilterWrapper(LeaderFollowerEnv(), method="nominal")
    shielded.reset(seed=0)
    *_, info = shielded.step(np.array([np.nan, 0.0]))
    assert FALLBACKS[info["shield_fallback"]] == "bad_input"
    # no_filter executes the action exactly as given (no cast, no reshape)
    echo = SafetyFilterWrapper(EchoEnv(), method="no_filter")
    echo.reset()
    action = np.array([0.1234567891, 0.0])
    *_, info = echo.step(action)
    assert info["executed"].dtype == np.float64 and info["executed"][0] == action[0]


def test_unknown_agents_calibration_keys_and_methods_raise_at_construction():
    def penv():
        return leader_follower_v0.parallel_env(num_followers=2)

    with pytest.raises(ValueError, match=r"unknown agents \['follower_9'\] to shield"):
        ParallelSafetyFilterWrapper(penv(), method="nominal", agents=["follower_9"])
    with pytest.raises(ValueError, match=r"calibrations given for unknown agents \['follower_9'\]"):
        ParallelSafetyFilterWrapper(
            penv(), method="risk_aware", calibration={"follower_1": CP, "follower_9": CP}
        )
    with pytest.raises(ValueError, match=r"no calibration given for agent 'follower_2'"):
        ParallelSafetyFilterWrapper(penv(), method="risk_aware", calibration={"follower_1": CP})
    with pytest.raises(ValueError, match=r"agents \['follower_2'\] that are not shielded"):
        ParallelSafetyFilterWrapper(
            penv(), method="risk_aware", calibration={"follower_1": CP, "follower_2": CP},
            agents=["follower_1"],
        )  # fmt: skip
    with pytest.raises(ValueError, match=r"'leader_0' cannot be shielded: it needs a Box"):
        ParallelSafetyFilterWrapper(penv(), method="nominal", agents=["leader_0"])
    with pytest.raises(ValueError, match=r"agents must be distinct agent names"):
        ParallelSafetyFilterWrapper(penv(), method="nominal", agents=["follower_1"] * 2)
    for make in (
        lambda **kw: SafetyFilterWrapper(LeaderFollowerEnv(), **kw),
        lambda **kw: VectorSafetyFilterWrapper(LeaderFollowerVectorEnv(num_envs=2), **kw),
        lambda **kw: ParallelSafetyFilterWrapper(penv(), **kw),
    ):
        with pytest.raises(ValueError, match=r"unknown method 'magic'"):
            make(method="magic")
        with pytest.raises(TypeError, match=r"unexpected keyword arguments \['cbf_gainz'\]"):
            make(method="nominal", cbf_gainz=1.0)
        with pytest.raises(ValueError, match=r"'no_filter' has no shield.*\['cbf_gain'\]"):
            make(method="no_filter", cbf_gain=1.0)
    with pytest.raises(ValueError, match=r"a dict of calibrations .* is for Parallel"):
        SafetyFilterWrapper(LeaderFollowerEnv(), method="risk_aware", calibration={"a": CP})


def test_the_parallel_wrapper_never_shields_nobody_silently():
    from lf_env.bullet import CameraParallelEnv

    shielded = ParallelSafetyFilterWrapper(leader_follower_v0.parallel_env(num_followers=2),
                                           method="nominal")  # fmt: skip
    assert shielded.shielded_agents == ["follower_1", "follower_2"]  # known at construction
    # The raw camera envs have no estimate: shielding them is refused at construction.
    camera = CameraParallelEnv()
    with pytest.raises(ValueError, match=r"CameraParallelEnv cannot be shielded.*'x_hat'"):
        ParallelSafetyFilterWrapper(camera, method="nominal")
    camera.close()
    single = gym.make("lf_env:LeaderFollowerCamera-v0")
    with pytest.raises(ValueError, match=r"LeaderFollowerCameraEnv cannot be shielded"):
        SafetyFilterWrapper(single, method="nominal")
    single.close()
    # The oracle reads the truth, which the camera envs have.
    oracle = ParallelSafetyFilterWrapper(CameraParallelEnv(), method="oracle")
    assert oracle.shielded_agents == ["follower_1"]
    oracle.close()

    class Generic(EchoEnv):  # a PettingZoo-like env without lf_env's attributes
        possible_agents = ["a"]

        def reset(self, seed=None, options=None):
            return {"a": np.zeros(3)}, {"a": {"no_estimate": 1}}

        def action_space(self, agent):
            return gym.spaces.Box(-1.0, 1.0, (2,))

    with pytest.raises(ValueError, match=r"no agent's info has 'x_hat': nothing to shield"):
        ParallelSafetyFilterWrapper(Generic(), method="nominal").reset()


@pytest.mark.parametrize("wrap", ["single", "vector", "parallel"])
def test_calibration_thresholds_are_checked_against_the_envs(wrap):
    other = RiskAwareMondrianCP.from_quantiles(
        (0.2, 0.5), (0.01, 0.1, 0.45), [0.2, 0.1, 0.05], 0.12
    )
    make = {
        "single": lambda **kw: SafetyFilterWrapper(LeaderFollowerEnv(), **kw),
        "vector": lambda **kw: VectorSafetyFilterWrapper(LeaderFollowerVectorEnv(num_envs=2), **kw),
        "parallel": lambda **kw: ParallelSafetyFilterWrapper(
            leader_follower_v0.parallel_env(num_followers=2), **kw
        ),
    }[wrap]
    with pytest.raises(
        ValueError,
        match=r"thresholds \[0.2, 0.5\] differ from the env's "
        r"risk_thresholds \[0.1, 0.45\].*check_thresholds=False",
    ):
        make(method="risk_aware", calibration=other)  # fmt: skip
    make(method="risk_aware", calibration=other, check_thresholds=False)  # the opt-out
    make(method="risk_aware", calibration=CP)
    with pytest.raises(ValueError, match="check_thresholds must be True or False"):
        make(method="risk_aware", calibration=CP, check_thresholds="no")


def test_threshold_check_reads_the_envs_config_and_group_calibrations():
    env = LeaderFollowerEnv(risk_thresholds=(0.2, 0.5))
    assert env.risk_thresholds == (0.2, 0.5)
    with pytest.raises(ValueError, match=r"\[0.1, 0.45\] differ from the env's risk_thresholds"):
        SafetyFilterWrapper(env, method="risk_aware", calibration=CP)
    high = GlobalCP.from_quantile(0.01, 0.2, group=0, thresholds=(0.1, 0.45))
    with pytest.raises(ValueError, match="differ from the env's risk_thresholds"):
        SafetyFilterWrapper(env, method="global_high", calibration=high)
    SafetyFilterWrapper(env, method="global_low", calibration=GlobalCP.from_quantile(0.45, 0.1,
                        group=2, thresholds=(0.2, 0.5)))  # fmt: skip
    bare = EchoEnv()
    del bare.risk_thresholds
    with pytest.raises(ValueError, match="EchoEnv has no risk_thresholds attribute"):
        SafetyFilterWrapper(bare, method="risk_aware", calibration=CP)
    SafetyFilterWrapper(bare, method="nominal")  # no calibration, nothing to check


def _applied(env, steps=60, seed=3):
    pol = FormationController.from_config(env.unwrapped.config)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        obs, *_, info = env.step(pol(obs))
        out.append(info["shield_action"])
    return np.array(out)


def test_gym_make_rebuilds_a_shielded_stack_from_its_spec():
    shielded = SafetyFilterWrapper(
        gym.make("lf_env:LeaderFollower-v0", dt_s=0.1), method="risk_aware", calibration=CP,
        max_hold_steps=4,
    )  # fmt: skip
    spec = shielded.spec
    (wrapper,) = spec.additional_wrappers
    assert wrapper.entry_point == "safety_filters.wrappers:SafetyFilterWrapper"
    assert wrapper.kwargs["method"] == "risk_aware" and wrapper.kwargs["max_hold_steps"] == 4
    # The spec holds a copy of the calibration, taken at construction.
    assert wrapper.kwargs["calibration"] is not CP
    np.testing.assert_array_equal(wrapper.kwargs["calibration"].quantiles_, CP.quantiles_)
    rebuilt = gym.make(spec)
    assert isinstance(rebuilt, SafetyFilterWrapper) and rebuilt.method == "risk_aware"
    assert rebuilt.unwrapped.config.dt_s == 0.1
    np.testing.assert_array_equal(_applied(rebuilt), _applied(shielded))


def test_vector_and_parallel_wrappers_record_their_arguments():
    venv = gym.make_vec(
        "lf_env:LeaderFollower-v0", num_envs=3, vectorization_mode="vector_entry_point"
    )
    shielded = VectorSafetyFilterWrapper(venv, method="risk_aware", calibration=CP)
    with pytest.raises(gym.error.Error, match="additional_wrappers"):
        gym.make_vec(shielded.spec)  # refused, never rebuilt without the shield
    rebuilt = VectorSafetyFilterWrapper(gym.make_vec(shielded.env.spec), **shielded._saved_kwargs)
    np.testing.assert_array_equal(_applied(rebuilt, 30), _applied(shielded, 30))
    penv = ParallelSafetyFilterWrapper(
        leader_follower_v0.parallel_env(num_followers=2), method="risk_aware", calibration=CP
    )
    assert penv._saved_kwargs["agents"] is None  # as given: the rebuilt env's default
    again = ParallelSafetyFilterWrapper(
        leader_follower_v0.parallel_env(num_followers=2), **penv._saved_kwargs
    )
    assert again.shielded_agents == penv.shielded_agents
