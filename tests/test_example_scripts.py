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
