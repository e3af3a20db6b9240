"""The example scripts: small runs end to end, and their manners (every option's default in
--help, bad arguments a one-line usage error with exit code 2), run in this process as
``python examples/NAME`` runs them."""

from __future__ import annotations

import contextlib
import io
import re
import runpy
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


#: Small sizes shared by the RL examples' runs.
SMALL = ("--timesteps", "128", "--n-steps", "32", "--calibration-runs", "100", "--quiet")


def _run_example(monkeypatch, tmp_path, name: str, *argv: str) -> None:
    """Run an example as ``python examples/NAME`` would, small, into ``tmp_path``."""
    monkeypatch.setattr(sys, "argv", [name, *SMALL, *argv, "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    assert exc.value.code == 0


def test_train_ppo_example_smoke(monkeypatch, capsys, tmp_path):
    pytest.importorskip("stable_baselines3")
    import tempfile

    scratch = tmp_path / "system_tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))  # where SB3 would log
    args = ("--worlds", "4", "--episodes", "2", "--horizon-s", "3")
    _run_example(monkeypatch, tmp_path / "out", "train_ppo_shielded.py", *args)
    tmp_path = tmp_path / "out"
    assert not list(scratch.glob("SB3-*"))  # no logger folder left behind
    out = capsys.readouterr().out
    assert "nan" not in out
    for policy, shield in (("scripted", "no_filter"), ("ppo_shielded", "risk_aware"),
                           ("ppo_unshielded", "no_filter")):  # fmt: skip
        assert f"| {policy} | {shield} |" in out
    names = {p.name for p in tmp_path.iterdir()}
    want = {"training.csv", "evaluation.csv", "training_curves.png", "ppo_unshielded.zip"}
    assert want | {"ppo_shielded.zip"} <= names
    log = (tmp_path / "training.csv").read_text().splitlines()
    assert log[0].startswith("run,timesteps,wall_s,steps,episodes,violations,interventions")
    assert len((tmp_path / "evaluation.csv").read_text().splitlines()) == 1 + 6


def test_train_marl_example_smoke(monkeypatch, capsys, tmp_path):
    pytest.importorskip("supersuit")
    args = ("--worlds", "2", "--episodes", "1", "--horizon-s", "2")
    _run_example(monkeypatch, tmp_path, "train_marl_shielded.py", *args)
    out = capsys.readouterr().out
    assert "| ppo_shared | risk_aware |" in out and "0 violations" in out
    assert (tmp_path / "ppo_shared.zip").exists() and (tmp_path / "training_curves.png").exists()


SCRIPTS = sorted(p.name for p in EXAMPLES.glob("*.py") if not p.name.startswith("_"))


def _script(name: str, *argv: str) -> subprocess.CompletedProcess:
    """``python examples/NAME ARGV`` run in this process (the imports are paid once), with
    its exit code and printed output."""
    out, err = io.StringIO(), io.StringIO()
    code = 0
    saved = sys.argv, list(sys.path)
    sys.argv = [name, *argv]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            with warnings.catch_warnings():  # the scripts install their one-line warnings
                runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv, sys.path[:] = saved
    return subprocess.CompletedProcess([name, *argv], code, out.getvalue(), err.getvalue())


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_option_of_every_example_says_its_default(name):
    proc = _script(name, "--help")
    assert proc.returncode == 0, proc.stderr
    options = proc.stdout.split("options:")[1]
    # One entry per option: its flag line and the help lines indented below it.
    entries = re.split(r"\n  (?=-)", options)[1:]
    assert entries
    for entry in entries:
        flag = entry.split()[0]
        if flag not in ("-h,", "--quiet"):
            assert "default" in entry, f"{name} {flag} has no default in --help: {entry!r}"


@pytest.mark.parametrize("name", ["train_ppo_shielded.py", "train_marl_shielded.py"])
def test_timesteps_are_never_rounded_silently(name):
    proc = _script(name, "--timesteps", "2048")
    assert proc.returncode == 2
    assert "--timesteps 2,048 is not a whole number of PPO rollouts" in proc.stderr


@pytest.mark.parametrize("name", SCRIPTS)
def test_bad_arguments_of_every_example_exit_2_in_one_line(name, tmp_path):
    proc = _script(name, "--episodes", "0")
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.endswith("argument --episodes: expected a positive integer, got 0")
    if "--out" in _script(name, "--help").stdout:
        (tmp_path / "file").write_text("")
        proc = _script(name, "--out", str(tmp_path / "file" / "x"))
        assert proc.returncode == 2 and "--out" in proc.stderr.splitlines()[-1]


@pytest.mark.parametrize(
    ("name", "rollout"), [("train_ppo_shielded.py", 128), ("train_marl_shielded.py", 256)]
)
def test_a_batch_size_larger_than_a_rollout_is_an_error_not_a_silent_cut(name, rollout):
    proc = _script(name, "--worlds", "4", "--n-steps", "32", "--timesteps", str(rollout),
                   "--batch-size", "1024")  # fmt: skip
    assert proc.returncode == 2
    assert f"--batch-size 1,024 is larger than one PPO rollout of {rollout} steps" in proc.stderr


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--start-s", "28.03"], "--start-s 28.03 is not a whole number of control steps"),
        (["--seconds", "0.125"], "--seconds 0.125 is not a whole number of control steps"),
        (["--size", "2.5"], "argument --size: expected a positive integer, got '2.5'"),
        (["--every", "2.0"], "argument --every: expected a positive integer, got '2.0'"),
    ],
)
def test_render_episode_never_rounds_an_argument(argv, message, tmp_path):
    proc = _script("render_episode.py", *argv, "--out", str(tmp_path / "x.gif"))
    assert proc.returncode == 2
    assert message in proc.stderr.strip().splitlines()[-1]
    assert not any(tmp_path.iterdir())


@pytest.fixture
def made_envs(monkeypatch):
    """Every env ``gym.make`` and ``gym.make_vec`` return while the test runs, each marked
    when closed (``closed`` in the list of the test's records)."""
    import gymnasium as gym

    records: list[dict] = []

    def tracking(make):
        def wrapped(*args, **kwargs):
            env = make(*args, **kwargs)
            record = {"env": env, "closed": False}
            close = env.close

            def marking_close(*a, **k):
                record["closed"] = True
                return close(*a, **k)

            env.close = marking_close
            records.append(record)
            return env

        return wrapped

    monkeypatch.setattr(gym, "make", tracking(gym.make))
    monkeypatch.setattr(gym, "make_vec", tracking(gym.make_vec))
    return records


@pytest.mark.parametrize(
    ("name", "argv"),
    [
        ("quickstart.py", ["--runs", "3", "--episodes", "1", "--quiet"]),
        (
            "render_episode.py",
            [
                "--episodes",
                "4",
                "--start-s",
                "0",
                "--seconds",
                "0.5",
                "--every",
                "5",
                "--size",
                "48",
            ],
        ),  # fmt: skip
    ],
)
def test_the_examples_close_their_envs_and_leave_only_their_outputs(
    name, argv, made_envs, tmp_path, monkeypatch
):
    import tempfile

    import matplotlib

    backend = matplotlib.get_backend()
    scratch = tmp_path / "system_tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.chdir(out)
    if name == "render_episode.py":
        argv = [*argv, "--out", "episode.gif"]
    proc = _script(name, *argv)
    assert proc.returncode == 0, proc.stderr
    assert made_envs and all(r["closed"] for r in made_envs), made_envs
    assert not any(scratch.iterdir())  # no temporary file or folder left
    left = sorted(p.name for p in out.iterdir())
    assert left == (["episode.gif"] if name == "render_episode.py" else [])
    assert matplotlib.get_backend() == backend
