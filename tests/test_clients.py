"""The clients users train with: Gymnasium's and PettingZoo's checkers on plain and shielded
envs (1-3 followers), every vectorisation route delivering a violation's info, and the
ecosystem's conventions (keywords, autoreset, specs, pickling, seeding, rendering)."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
)
from pettingzoo.test.state_test import state_test

import lf_env  # noqa: F401
from lf_env import leader_follower_v0
from lf_env.gym_env import LeaderFollowerEnv, LeaderFollowerVectorEnv
from lf_env.marl import FollowersOnly
from safety_filters import (
    ParallelSafetyFilterWrapper,
    RiskAwareMondrianCP,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
)
from safety_filters.wrappers import PREFIX, REPORT_KEYS

CP = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.2, 0.1, 0.05], 0.12)
#: Turning hard left: the leader leaves the FOV within a few steps (a known violation).
TURN = np.array([0.0, 2.5], np.float32)


@pytest.fixture(autouse=True)
def _quiet_checker_warnings():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        warnings.filterwarnings("ignore", message=".*different.*")
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped.*")
        yield


def _shielded_parallel(num_followers: int = 2, **kw):
    return ParallelSafetyFilterWrapper(
        leader_follower_v0.parallel_env(num_followers=num_followers, **kw),
        method="risk_aware",
        calibration=CP,
    )


# ----------------------------------------------------------------------------- checkers
@pytest.mark.parametrize("shielded", [False, True])
@pytest.mark.parametrize("normalize", [False, True])
def test_gymnasium_check_env_plain_and_shielded(shielded, normalize):
    env = LeaderFollowerEnv(normalize_actions=normalize)
    if shielded:
        env = SafetyFilterWrapper(env, method="risk_aware", calibration=CP)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no checker warning at all (box, determinism...)
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped.*")
        if not normalize:
            warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        check_env(env, skip_render_check=True)


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("shielded", [False, True])
def test_pettingzoo_suite_plain_and_shielded(n, shielded):
    def make(**kw):
        if shielded:
            return _shielded_parallel(n, **kw)
        return leader_follower_v0.parallel_env(num_followers=n, **kw)

    parallel_api_test(make(), num_cycles=30)
    parallel_seed_test(make, num_cycles=30)
    if not shielded:
        api_test(leader_follower_v0.env(num_followers=n), num_cycles=30)
        seed_test(lambda: leader_follower_v0.env(num_followers=n), num_cycles=30)
        state_test(leader_follower_v0.env(num_followers=n), make(), num_cycles=10)


def test_pettingzoo_max_cycles_and_render_tests(monkeypatch):
    max_cycles_test(leader_follower_v0)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # a window without a display server
    render_test(lambda render_mode=None: leader_follower_v0.env(render_mode=render_mode))


# ------------------------------------------------------------ the final step's info
def _turn_until_done(step, reset):
    reset()
    for t in range(1, 50):
        done, infos = step()
        if done:
            return t, infos
    raise AssertionError("no violation within 50 steps")


def test_every_route_delivers_the_violation_of_the_last_step():
    """The raw env ends at a violation (cost 1, safe False); every adapter must say so."""
    from lf_env.sb3 import SB3VecEnv, pettingzoo_vec_env

    acts = {"leader_0": 0, "follower_1": TURN, "follower_2": TURN}

    def wrapped():  # the wrapper's path (the shield would avoid the violation)
        return ParallelSafetyFilterWrapper(
            leader_follower_v0.parallel_env(num_followers=2), method="no_filter"
        )

    for make in (lambda: leader_follower_v0.parallel_env(num_followers=2), wrapped):
        raw = make()

        def raw_step(raw=raw):
            _, _, term, _, infos = raw.step(acts)
            return any(term.values()), [infos["follower_1"], infos["follower_2"]]

        t_raw, want = _turn_until_done(raw_step, lambda raw=raw: raw.reset(seed=0))
        assert any((i["cost"], i["safe"]) == (1.0, False) for i in want)
        venv = pettingzoo_vec_env(FollowersOnly(make()), 2)
        venv.seed(0)

        def sb3_step(venv=venv):
            _, _, dones, infos = venv.step(np.tile(TURN, (4, 1)))
            return dones[:2].any(), infos  # world 0

        t, infos = _turn_until_done(sb3_step, venv.reset)
        assert t == t_raw
        for info, ref in zip(infos[:2], want, strict=True):  # world 0's two followers
            assert (info["cost"], info["safe"]) == (ref["cost"], ref["safe"])
            np.testing.assert_array_equal(info["x_true"], ref["x_true"])
        # The new episode's first info is SB3's reset info, not merged into the last step's.
        assert venv.reset_infos[0]["time_s"] == 0.0 and "reset_info" not in infos[0]

    def single(**kw):
        return LeaderFollowerVectorEnv(2, **kw)

    for make in (
        lambda: single(),
        lambda: VectorSafetyFilterWrapper(single(), method="no_filter"),  # the wrapper's path
    ):
        venv = SB3VecEnv(make())
        venv.seed(0)
        t, infos = _turn_until_done(
            lambda venv=venv: (lambda o: (o[2][0], o[3]))(venv.step(np.tile(TURN, (2, 1)))),
            venv.reset,
        )
        assert (infos[0]["cost"], infos[0]["safe"]) == (1.0, False)
        assert "terminal_observation" in infos[0]
    for mode in ("NextStep", "SameStep"):
        venv = VectorSafetyFilterWrapper(single(autoreset_mode=mode), method="no_filter")
        venv.reset(seed=0)
        for _ in range(50):
            _, _, term, _, infos = venv.step(np.tile(TURN, (2, 1)))
            if term.any():
                break
        final = infos["final_info"] if mode == "SameStep" else infos
        assert final["cost"][0] == 1.0 and not final["safe"][0]
        assert final[PREFIX + "action"].shape == (2, 2)
        if mode == "SameStep":  # the top-level info is the new episode's
            assert infos["time_s"][0] == 0.0 and infos[PREFIX + "intervention"][0] == 0.0


# ------------------------------------------------------------------- the report as info
@pytest.mark.parametrize("wrap", ["single", "vector", "parallel", "no_filter"])
def test_report_keys_are_the_same_after_reset_and_step_and_numeric(wrap):
    keys = {PREFIX + k for k in REPORT_KEYS}
    if wrap == "parallel":
        env = _shielded_parallel(2)
        obs, infos = env.reset(seed=0)
        first = infos["follower_2"]
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        later = infos["follower_2"]
    else:
        if wrap == "vector":
            env = VectorSafetyFilterWrapper(
                LeaderFollowerVectorEnv(3), method="risk_aware", calibration=CP
            )
        else:
            method = "no_filter" if wrap == "no_filter" else "risk_aware"
            cal = None if wrap == "no_filter" else CP
            env = SafetyFilterWrapper(LeaderFollowerEnv(), method=method, calibration=cal)
        _, first = env.reset(seed=0)
        *_, later = env.step(env.action_space.sample())
    assert keys <= set(first) and set(first) == set(later)
    for key, value in later.items():
        assert isinstance(value, (np.ndarray, np.generic)), (key, type(value))
        assert value.dtype.kind in "biuf", key
    assert PREFIX + "solve_time_s" not in later  # opt-in: info is deterministic


def test_timing_is_opt_in():
    env = SafetyFilterWrapper(LeaderFollowerEnv(), method="nominal", report_timing=True)
    env.reset(seed=0)
    *_, info = env.step(np.zeros(2, np.float32))
    assert info[PREFIX + "solve_time_s"] > 0.0


# ------------------------------------------------------------------------ conventions
def test_unknown_keywords_raise_type_error_everywhere():
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['frameskip'\]"):
        gym.make("lf_env:LeaderFollower-v0", frameskip=4)
    with pytest.raises(TypeError, match="frameskip"):
        LeaderFollowerVectorEnv(2, frameskip=4)
    with pytest.raises(TypeError, match="frameskip"):
        leader_follower_v0.parallel_env(frameskip=4)
    with pytest.raises(TypeError, match="no such shield arguments"):
        SafetyFilterWrapper(LeaderFollowerEnv(), method="nominal", frameskip=4)


def test_vector_autoreset_modes():
    venv = LeaderFollowerVectorEnv(2, autoreset_mode="Disabled", horizon_s=0.2)
    assert venv.autoreset_mode == gym.vector.AutoresetMode.DISABLED
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.DISABLED
    shielded = VectorSafetyFilterWrapper(venv, method="nominal")
    assert shielded.autoreset_mode == gym.vector.AutoresetMode.DISABLED
    shielded.reset(seed=0)
    for _ in range(4):
        _, _, _, trunc, _ = shielded.step(np.zeros((2, 2)))
    assert trunc.all()
    with pytest.raises(lf_env.ResetNeeded, match=r"worlds \[0, 1\] have ended"):
        shielded.step(np.zeros((2, 2)))
    _, info = shielded.reset(options={"reset_mask": np.array([True, False])})
    assert info["time_s"].tolist() == [0.0, 0.2]  # world 1 keeps its state and info
    with pytest.raises(ValueError, match="autoreset_mode must be"):
        LeaderFollowerVectorEnv(2, autoreset_mode="sometimes")


def test_same_step_autoreset_hands_back_the_final_observation():
    venv = LeaderFollowerVectorEnv(2, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
                                   horizon_s=0.2)  # fmt: skip
    lone = LeaderFollowerEnv(horizon_s=0.2)
    venv.reset(seed=3)
    o, _ = lone.reset(seed=3)
    for _ in range(4):
        obs, _, _, trunc, infos = venv.step(np.zeros((2, 2)))
        o, *_ = lone.step(np.zeros(2))
    assert trunc.all() and infos["_final_obs"].all()
    np.testing.assert_array_equal(infos["final_obs"][0], o)
    again, _ = lone.reset()  # the next episode of the same world
    np.testing.assert_array_equal(obs[0], again)


def test_json_spec_round_trip_with_a_calibration_file(tmp_path):
    path = tmp_path / "cal.json"
    CP.save(path)
    shielded = SafetyFilterWrapper(
        gym.make("lf_env:LeaderFollower-v0"), method="risk_aware", calibration=str(path)
    )
    rebuilt = gym.make(EnvSpec.from_json(shielded.spec.to_json()))
    for env in (shielded, rebuilt):
        env.reset(seed=1)
    a = shielded.step(np.array([1.0, -2.0], np.float32))[-1]
    b = rebuilt.step(np.array([1.0, -2.0], np.float32))[-1]
    np.testing.assert_array_equal(a[PREFIX + "action"], b[PREFIX + "action"])
    assert a[PREFIX + "margin"] > 0


def test_stdlib_pickle_round_trips_the_envs_and_wrappers():
    for env in (
        LeaderFollowerEnv(),
        LeaderFollowerVectorEnv(2),
        SafetyFilterWrapper(LeaderFollowerEnv(), method="risk_aware", calibration=CP),
        VectorSafetyFilterWrapper(LeaderFollowerVectorEnv(2), method="nominal"),
        _shielded_parallel(2),
    ):
        env.reset(seed=0)
        clone = pickle.loads(pickle.dumps(env))
        step = (lambda e: e.step({a: np.zeros(2) for a in e.agents if a != "leader_0"}
                | {"leader_0": 0})) if hasattr(env, "agents") else (
            lambda e: e.step(np.zeros(e.action_space.shape)))  # fmt: skip
        np.testing.assert_array_equal(
            np.asarray(step(env)[1] if hasattr(env, "agents") else step(env)[0]),
            np.asarray(step(clone)[1] if hasattr(env, "agents") else step(clone)[0]),
        )


def test_parallel_env_np_random_is_seeded_by_reset():
    a = leader_follower_v0.parallel_env()
    b = leader_follower_v0.parallel_env()
    a.reset(seed=5)
    b.reset(seed=5)
    assert a.np_random.integers(1 << 30) == b.np_random.integers(1 << 30)
    supersuit = pytest.importorskip("supersuit")
    skipping = supersuit.frame_skip_v0(leader_follower_v0.parallel_env(), (2, 4))  # np_random
    skipping.reset(seed=0)
    *_, infos = skipping.step({"leader_0": 0, "follower_1": np.zeros(2)})
    assert np.isclose(infos["follower_1"]["time_s"], [0.1, 0.15, 0.2]).any()  # 2-4 steps


def test_normalised_actions_mean_the_box_and_the_shield_reports_both():
    plain = LeaderFollowerEnv()
    norm = LeaderFollowerEnv(normalize_actions=True)
    assert norm.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    lo, hi = plain.action_space.low.astype(float), plain.action_space.high.astype(float)
    plain.reset(seed=2)
    norm.reset(seed=2)
    a = np.array([0.5, -0.25])
    *_, info_p = plain.step(lo + (a + 1) * (hi - lo) / 2)
    *_, info_n = norm.step(a)
    np.testing.assert_allclose(info_n["applied_action"], info_p["applied_action"], rtol=1e-12)
    shielded = SafetyFilterWrapper(LeaderFollowerEnv(normalize_actions=True), method="risk_aware",
                                   calibration=CP)  # fmt: skip
    reference = SafetyFilterWrapper(LeaderFollowerEnv(), method="risk_aware", calibration=CP)
    shielded.reset(seed=4)
    reference.reset(seed=4)
    a = np.array([1.0, -1.0], np.float32)  # full speed, hardest right turn
    *_, info_s = shielded.step(a)
    *_, info_r = reference.step(hi.astype(np.float32) * np.array([1, 0]) + lo * np.array([0, 1]))
    np.testing.assert_allclose(info_s[PREFIX + "action"], info_r[PREFIX + "action"], atol=1e-6)
    np.testing.assert_allclose(info_s[PREFIX + "u_nom_normalized"], a, atol=1e-12)
    np.testing.assert_allclose(
        info_s[PREFIX + "action_normalized"],
        2 * (info_s[PREFIX + "action"] - lo) / (hi - lo) - 1,
        atol=1e-12,
    )


# ---------------------------------------------------------------------------- render
def test_render_keeps_the_global_matplotlib_backend():
    import matplotlib

    before = matplotlib.get_backend()
    env = LeaderFollowerEnv(render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    assert matplotlib.get_backend() == before


def test_shielded_frames_show_what_the_shield_did():
    plain = LeaderFollowerEnv(render_mode="rgb_array")
    shielded = SafetyFilterWrapper(
        LeaderFollowerEnv(render_mode="rgb_array"), method="risk_aware", calibration=CP
    )
    for env in (plain, shielded):
        env.reset(seed=0)
        env.step(TURN)  # the shield intervenes: the nominal and the applied paths differ
    frame_plain, frame_shielded = plain.render(), shielded.render()
    assert frame_plain.shape == frame_shielded.shape == (480, 480, 3)
    purple = np.all(np.abs(frame_shielded.astype(int) - [148, 103, 189]) < 30, axis=-1)
    assert purple.sum() > 50  # the tightened FOV
    assert not np.array_equal(frame_plain, frame_shielded)


def test_human_mode_needs_a_display(monkeypatch):
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(RuntimeError, match='render_mode="human" needs a display'):
        LeaderFollowerEnv(render_mode="human")
    assert "human" not in LeaderFollowerEnv.metadata["render_modes"]
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = LeaderFollowerEnv(render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    env.close()


def test_record_video_writes_a_shielded_episode(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = SafetyFilterWrapper(
        gym.make("lf_env:LeaderFollower-v0", render_mode="rgb_array", horizon_s=0.5),
        method="nominal",
    )
    env = RecordVideo(env, str(tmp_path), episode_trigger=lambda k: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, term, trunc, _ = env.step(np.zeros(2, np.float32))
        done = term or trunc
    env.close()
    assert list(tmp_path.glob("*.mp4"))


@pytest.mark.slow
def test_async_vector_env_with_the_camera_estimator_does_not_hang():
    """The parent makes an env to read the spaces, then forks: torch must not have started
    its thread pools there (they deadlock in the children). A subprocess, with a timeout."""
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, numpy as np, lf_env\n"
        "v = gym.make_vec('lf_env:LeaderFollower-v0', num_envs=2, vectorization_mode='async',"
        " estimator='camera')\n"
        "v.reset(seed=0)\n"
        "obs, *_ = v.step(np.zeros((2, 2), np.float32))\n"
        "print(obs.shape)\n"
        "v.close()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "(2, 10)" in proc.stdout


# ------------------------------------------------------------ as a new user would
def test_the_controller_checks_its_observations():
    from lf_env import FormationController

    ctrl = FormationController()
    with pytest.raises(ValueError, match=r"L_hat.*must be > 0, got 0.0"):
        ctrl(np.zeros(10))
    with pytest.raises(ValueError, match=r"obs must be finite, got nan"):
        ctrl(np.full(10, np.nan))
    obs = LeaderFollowerEnv().reset(seed=0)[0]
    assert np.all(np.isfinite(ctrl(obs)))


@pytest.mark.parametrize("layout", ["concatenated", "transposed"])
def test_calibration_data_of_the_wrong_layout_shows_the_expected_one(layout):
    x = np.tile([1.5, 0.0, 0.1], (50, 1))
    data = x if layout == "concatenated" else x.T
    cp = RiskAwareMondrianCP((0.1, 0.45), (0.01, 0.10, 0.45), 0.12)
    with pytest.raises(ValueError, match=r"one array of shape .*expected layout is a list of "
                       r"trajectories, each a \[T_j, n\] array"):  # fmt: skip
        cp.fit(data, data + 0.01, risk_fn=lambda xh: xh[:, 2])


def test_a_calibrations_certificate_is_reported_in_info():
    import copy

    class Stub:  # what a Certificate offers the wrappers
        certified, union_bound = True, 0.9

        def matches(self, calibration):
            return calibration is cal

    cal = copy.deepcopy(CP)
    plain = SafetyFilterWrapper(LeaderFollowerEnv(), method="risk_aware", calibration=cal)
    cal.certificate_ = Stub()
    certified = SafetyFilterWrapper(LeaderFollowerEnv(), method="risk_aware", calibration=cal)
    for env, want in ((plain, (False, 0.0)), (certified, (True, 0.9))):
        _, info = env.reset(seed=0)
        assert (info[PREFIX + "certified"], info[PREFIX + "union_bound"]) == want
