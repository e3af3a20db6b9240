"""lf-bench's manners: an output folder checked before any work, results rescued when
writing fails at the end, Ctrl-C acting at once, warnings summarised per method, plain
--help, --version, sweep.md; and calibration data of the wrong layout refused in every fit."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

from lf_bench import cli
from lf_bench.config import ProtocolConfig
from lf_bench.outputs import Destination, WriteError
from lf_bench.report import run_reproduction
from safety_filters import RiskAwareMondrianCP

SMALL = dict(trials=2, calibration_runs=10, methods=("nominal", "risk_aware"), certify_runs=10)
FAST = ["--trials", "2", "--calibration-runs", "10", "--methods", "nominal,risk_aware",
        "--certify-runs", "10", "--no-figures", "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def small_run():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_reproduction(ProtocolConfig(**SMALL), progress=False)


@pytest.fixture
def calibration_file(tmp_path):
    path = tmp_path / "cal.json"
    from lf_bench.conditions import get_condition
    from lf_bench.config import ProtocolConfig

    paper = get_condition("paper")  # the world of `lf-bench certify`'s default condition
    world = ProtocolConfig(world=paper.world(), condition="paper").world_fingerprint()
    cp = RiskAwareMondrianCP.from_quantiles(
        (0.1, 0.45), (0.01, 0.10, 0.45), [0.3, 0.2, 0.1], 0.12, counts=[400, 400, 400],
        world=world,
    )  # fmt: skip
    cp.save(path)
    return path


def _commands(calibration: Path) -> dict[str, list[str]]:
    """Every command that writes, small."""
    return {
        "reproduce": ["reproduce", *FAST],
        "sweep": ["sweep", "--seeds", "0", "1", *FAST],
        "suite": ["suite", "--conditions", "paper", *FAST],
        "fidelity": ["fidelity", "--calibration-runs", "2", "--trials", "1", "--quiet"],
        "certify": [
            "certify",
            "--calibration",
            str(calibration),
            "--method",
            "risk_aware",
            "--runs",
            "5",
            "--quiet",
        ],  # fmt: skip
    }


def _no_work(monkeypatch):
    """Make any protocol run fail the test (the check must come first)."""
    import lf_bench.certification as certification
    import lf_bench.report as report
    import lf_bench.suite as suite

    def work(*args, **kwargs):
        raise AssertionError("work started before --out was checked")

    for module, name in ((report, "run_reproduction"), (suite, "run_suite"),
                         (certification, "certify_calibration")):  # fmt: skip
        monkeypatch.setattr(module, name, work)


# ------------------------------------------------------------------------------ --out
@pytest.mark.parametrize("command", ["reproduce", "sweep", "suite", "certify", "fidelity"])
def test_an_out_that_cannot_be_created_is_exit_2_in_one_line_before_any_work(
    command, tmp_path, calibration_file, monkeypatch, capsys
):
    _no_work(monkeypatch)
    (tmp_path / "file").write_text("")
    bad = [tmp_path / "file" / "out"]  # a folder under a file: nobody can create it
    if Path("/sys").is_dir():
        bad.append(Path("/sys/lf-bench-test/out"))  # sysfs: not even root creates folders
    for out in bad:
        with pytest.raises(SystemExit) as exc:
            cli.main([*_commands(calibration_file)[command], "--out", str(out)])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert err[0].startswith(f"lf-bench: error: --out {out} cannot be written (")


@pytest.mark.parametrize("command", ["reproduce", "sweep", "suite", "certify", "fidelity"])
def test_out_is_created_and_test_written_before_any_work(
    command, tmp_path, calibration_file, monkeypatch
):
    import lf_bench.outputs as outputs

    out = tmp_path / "new" / "deeper"
    probes = []
    real = outputs.tempfile.mkstemp

    def mkstemp(*args, **kwargs):
        fd, path = real(*args, **kwargs)
        probes.append(Path(path))
        return fd, path

    def work(*args, **kwargs):
        assert out.is_dir() and probes and probes[0].parent == out
        assert not any(out.iterdir())  # the test file is gone again
        raise KeyboardInterrupt  # stop here

    monkeypatch.setattr(outputs.tempfile, "mkstemp", mkstemp)
    import lf_bench.certification as certification
    import lf_bench.report as report
    import lf_bench.suite as suite

    for module, name in ((report, "run_reproduction"), (suite, "run_suite"),
                         (certification, "certify_calibration")):  # fmt: skip
        monkeypatch.setattr(module, name, work)
    assert cli.main([*_commands(calibration_file)[command], "--out", str(out)]) == 130


def test_bad_options_leave_no_folder_behind(tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--thresholds", "0.45,0.1", "--out", str(out)])
    assert not out.exists()


# ------------------------------------------------------------------ a failing write
def test_destination_rescues_every_write_after_the_first_failure(tmp_path):
    dest = Destination(tmp_path / "out")
    (tmp_path / "out").write_text("not a folder")  # every write into it fails

    def write(folder: Path) -> list[Path]:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "a.txt").write_text("a")
        return [folder / "a.txt"]

    try:
        first = dest.write(write, "seed0")
        second = dest.write(write, "seed1")
        assert dest.rescue is not None and dest.folder == dest.rescue
        assert first == [dest.rescue / "seed0" / "a.txt"] and second[0].read_text() == "a"
        with pytest.raises(WriteError, match=r"could not write the results to .*out/ \(.*\); "
                           r"they are in .*lf-bench-results-"):  # fmt: skip
            dest.check()
    finally:
        if dest.rescue is not None:
            shutil.rmtree(dest.rescue)
    Destination(tmp_path / "fine").check()  # nothing failed: nothing to say


def _break_out_mid_run(monkeypatch, run, out: Path) -> None:
    """The run finishes, then ``out`` is gone and a file stands in its place."""
    import lf_bench.report as report

    def finished(*args, **kwargs):
        shutil.rmtree(out)
        out.write_text("someone else's file")
        return run

    monkeypatch.setattr(report, "run_reproduction", finished)


def _rescued(err: str, out: Path) -> Path:
    last = err.strip().splitlines()[-1]
    match = re.fullmatch(
        rf"lf-bench: failed: could not write the results to {re.escape(str(out))}/ \((.+)\); "
        r"they are in (.+)/",
        last,
    )
    assert match, last
    return Path(match[2])


@pytest.mark.parametrize("command", ["reproduce", "sweep"])
def test_a_write_that_fails_at_the_end_keeps_the_table_and_the_results(
    command, small_run, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "out"
    _break_out_mid_run(monkeypatch, small_run, out)
    argv = ["reproduce", *FAST] if command == "reproduce" else ["sweep", "--seeds", "3", *FAST]
    assert cli.main([*argv, "--out", str(out)]) == 1
    printed = capsys.readouterr()
    assert "| risk_aware |" in printed.out  # the table is printed all the same
    rescue = _rescued(printed.err, out)
    try:
        summary = rescue / ("" if command == "reproduce" else "seed3") / "summary.json"
        assert json.loads(summary.read_text())["complete"]
        if command == "sweep":
            assert (rescue / "sweep.md").exists() and (rescue / "sweep.json").exists()
        assert out.read_text() == "someone else's file"  # not ours: untouched
    finally:
        shutil.rmtree(rescue)


def test_a_suite_whose_write_fails_keeps_the_matrix_and_the_results(tmp_path, monkeypatch, capsys):
    import lf_bench.suite as suite
    from lf_bench.conditions import CONDITIONS

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = suite.run_suite(
            [CONDITIONS["paper"]], [0], ProtocolConfig(**SMALL), progress=False
        )
    out = tmp_path / "suite"

    def finished(*args, **kwargs):
        shutil.rmtree(out)
        out.write_text("")
        return result

    monkeypatch.setattr(suite, "run_suite", finished)
    assert cli.main(["suite", "--conditions", "paper", *FAST, "--out", str(out)]) == 1
    printed = capsys.readouterr()
    assert "| risk_aware |" in printed.out
    rescue = _rescued(printed.err, out)
    try:
        assert json.loads((rescue / "suite.json").read_text())["complete"]
    finally:
        shutil.rmtree(rescue)


# -------------------------------------------------------------------------- Ctrl-C
def _interrupt_when_running(argv: list[str], tmp_path: Path) -> tuple[float, float, str, int]:
    """Start ``lf-bench ARGV`` in its own process group, wait until its progress bar moves
    (the work is under way), send SIGINT to the group as a terminal's Ctrl-C does.

    Returns: (seconds from start to work, seconds from SIGINT to exit, stderr, exit code);
    every process of the group is gone by then.
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "lf_bench.cli", *argv, "--out", str(tmp_path / "out")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    t0 = time.monotonic()
    seen: list[str] = []
    moving = threading.Event()

    def read() -> None:
        for chunk in iter(lambda: proc.stderr.read(1), ""):
            seen.append(chunk)
            if chunk == "[" and re.search(r"\| *[1-9]\d*/\d+ \[$", "".join(seen[-60:])):
                moving.set()
        moving.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert moving.wait(300), "the run never started"
        started = time.monotonic() - t0
        assert proc.poll() is None, "".join(seen)
        t1 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=60)
        stopped = time.monotonic() - t1
        reader.join(timeout=10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # the group empties (workers are reaped)
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            raise AssertionError("processes of the interrupted run are still alive")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return started, stopped, "".join(seen), code


#: A camera protocol with render worker processes (in each cell's process in a suite).
CAMERA = ["reproduce", "--estimator", "camera", "--render-workers", "2", "--calibration-runs",
          "20", "--trials", "3", "--certify-runs", "5", "--methods", "nominal,risk_aware",
          "--no-figures"]  # fmt: skip


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "--trials", "20", "--calibration-runs", "200"],
        ["suite", "--jobs", "2", "--conditions", "paper,latency_50ms", "--trials", "20",
         "--calibration-runs", "200", "--no-figures"],
        pytest.param(CAMERA, marks=pytest.mark.slow),
        pytest.param(["suite", "--jobs", "2", "--conditions", "paper,latency_50ms", *CAMERA[1:]],
                     marks=pytest.mark.slow),
    ],
    ids=["reproduce", "suite-jobs-2", "reproduce-camera", "suite-jobs-2-camera"],
)  # fmt: skip
def test_ctrl_c_acts_at_once_with_one_line_and_exit_130(argv, tmp_path):
    started, stopped, err, code = _interrupt_when_running(argv, tmp_path)
    assert code == 130, err[-2000:]
    # Within the 2 s, plus the start-up time as a measure of the machine's load.
    assert stopped < 2.0 + started, (stopped, started)
    assert err.count(cli.INTERRUPTED) == 1
    assert "Traceback" not in err
    out = tmp_path / "out"
    assert not list(out.glob("*.json")) and not list(out.glob(".partial-*"))


# ------------------------------------------------------------------------ warnings
def test_protocol_warnings_name_their_method_and_follower():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_reproduction(
            ProtocolConfig(**{**SMALL, "methods": ("risk_aware", "mondrian"), "followers": 2}),
            progress=False,
        )
    from safety_filters import ConformalWarning

    messages = [str(w.message) for w in caught if issubclass(w.category, ConformalWarning)]
    assert any("non-monotone quantiles" in m or "+inf" in m for m in messages)
    for m in messages:
        assert re.match(r"(risk_aware|mondrian), follower [12]: ", m), m


def test_repeated_warnings_are_summarised_once_per_method_and_kind():
    from safety_filters import ConformalWarning

    def caught(message: str):
        return warnings.WarningMessage(message, ConformalWarning, "x.py", 1)

    mono = "non-monotone quantiles (group 2 (h >= 0.45) q_hat={:.2f} > ...): a lower-risk ..."
    inf = "group 0 (h < 0.1) has only n=30 trajectories; ...: q_hat = +inf, no finite margin"
    notes = [
        caught(f"{cond}, seed {s}: {m}, follower {i}: {mono.format(0.1 * s + 0.01 * i)}")
        for cond in ("paper", "latency_50ms", "edge_bias", "dropout", "near_d_max")
        for s in range(4)
        for m in ("risk_aware", "mondrian")
        for i in (1, 2)
    ]  # 40 per method
    notes += [caught(f"paper, seed 0: risk_aware, follower 1: {inf}"),
              caught("a warning of no method")]  # fmt: skip
    lines = cli._warning_summary(notes)
    assert len(lines) == 4, lines
    assert lines[0].startswith("  risk_aware: ConformalWarning: non-monotone quantiles (40 times: ")
    assert "paper, seed 0, follower 1; paper, seed 0, follower 2;" in lines[0]
    assert lines[0].endswith("; 36 more)")
    assert lines[1].startswith("  mondrian: ConformalWarning: non-monotone quantiles (40 times")
    assert lines[2] == (
        "  risk_aware: ConformalWarning: infinite quantile in group 0 (h < 0.1) (once: paper, "
        "seed 0, follower 1)"
    )
    assert lines[3] == "  ConformalWarning: a warning of no method (once)"


def test_the_cli_prints_the_summary_after_the_table_not_each_warning(tmp_path, capsys):
    argv = ["reproduce", *FAST, "--methods", "risk_aware,mondrian", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    assert "| risk_aware |" in printed.out
    err = printed.err.strip().splitlines()
    assert err[0].startswith("lf-bench: ") and "warnings, by method and kind" in err[0]
    assert all(re.match(r"  (risk_aware|mondrian): ConformalWarning: ", line) for line in err[1:])
    kinds = [line.split(" (")[0] for line in err[1:]]
    assert len(kinds) == len(set(kinds))  # each method and kind once


def test_certify_names_the_method_and_follower_of_the_files_warnings(tmp_path, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cp = RiskAwareMondrianCP(*((0.1, 0.45), (0.01, 0.10, 0.45), 0.12))
        x, xh = _data(n=20)
        cp.fit(list(x), list(xh), lambda e: e[:, 0] - 1.0, source={"follower": 2})
    cp.save(tmp_path / "cal.json")
    argv = ["certify", "--calibration", str(tmp_path / "cal.json"), "--method", "risk_aware",
            "--runs", "5", "--quiet", "--out", str(tmp_path / "cert")]  # fmt: skip
    assert cli.main(argv) == 0
    lines = capsys.readouterr().err.strip().splitlines()[1:]
    assert lines and all(line.startswith("  risk_aware: ConformalWarning: ") for line in lines)
    assert any("follower 2" in line for line in lines)


# ------------------------------------------------------------------ --help, --version
def _subparsers():
    parser = cli._parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return parser, action.choices


def test_version_prints_the_installed_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"lf-bench (lf-env) {version('lf-env')}"


def test_every_help_is_plain_text_with_one_default_per_option():
    parser, commands = _subparsers()
    pages = {"lf-bench": parser.format_help()}
    pages.update({name: p.format_help() for name, p in commands.items()})
    assert set(commands) == {"reproduce", "sweep", "suite", "certify", "conditions", "fidelity"}
    for name, text in pages.items():
        for markup in ("``", ":func:", ":class:", ":mod:", ":data:", ":meth:", "**", "\\*"):
            assert markup not in text, (name, markup)
        if name == "lf-bench":
            continue
        for action in commands[name]._actions:
            if not action.option_strings or action.help is argparse_suppress():
                continue
            entry = _entry(text, action.option_strings[-1])
            defaults = len(re.findall(r"\bdefault[: ]", entry))
            takes_value = action.nargs != 0
            repeatable = action.default == []  # nothing by default: nothing to say
            if takes_value and not action.required and not repeatable:
                assert defaults == 1, (name, entry)
            else:
                assert defaults == 0, (name, entry)
    assert len(re.findall(r"\bdefault[: ]", pages["sweep"])) >= 20


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS


def _entry(text: str, flag: str) -> str:
    """An option's entry in a help page: its flag line and the help lines below it."""
    options = text.split("options:")[1]
    for entry in re.split(r"\n  (?=-)", options):
        if re.match(rf"(-\w, )?{re.escape(flag)}(\s|$)", entry.strip()):
            return " ".join(entry.split())
    raise AssertionError(f"{flag} not in help")


def test_defaults_are_shown_as_the_options_take_them():
    _, commands = _subparsers()
    text = " ".join(commands["sweep"].format_help().split())
    assert "(default: 0.1,0.45)" in text and "(default: 0 1 2 3 4)" in text
    assert "(default: [" not in text and "(default: (" not in text


# ------------------------------------------------------------------------- sweep.md
def test_sweep_writes_a_markdown_summary_with_the_validity_marks(tmp_path, capsys):
    argv = ["sweep", "--seeds", "0", "1", *FAST, "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    text = (tmp_path / "sweep.md").read_text()
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert data["seeds"] == [0, 1]
    ra = data["methods"]["risk_aware"]
    assert len(ra["validity"]) == 2 and all(v for v in ra["validity"])
    per_seed = [json.loads((tmp_path / f"seed{s}" / "summary.json").read_text()) for s in (0, 1)]
    from lf_bench.metrics import validity_mark

    marks = [validity_mark(p["methods"]["risk_aware"]) for p in per_seed]
    rates = [p["methods"]["risk_aware"]["success_rate"] for p in per_seed]
    cells = ", ".join(f"{r:.2f}{' ' + m if m else ''}" for r, m in zip(rates, marks, strict=True))
    assert f"| risk_aware | {cells} | {np.mean(rates):.2f} |" in text
    for verdict in dict.fromkeys(ra["validity"]):
        assert f"**{verdict}**" in text
    assert "| nominal |" in text and "`nominal`" not in text  # no calibration: no verdict
    assert "| risk_aware |" in capsys.readouterr().out


# --------------------------------------------------------- calibration data layouts
def _data(n: int = 30, steps: int = 40):
    rng = np.random.default_rng(0)
    x = np.stack(
        [np.column_stack([1.5 + 0.1 * rng.standard_normal(steps),
                          0.1 * rng.standard_normal((2, steps)).T]) for _ in range(n)]
    )  # fmt: skip
    return x, x + 0.02 * rng.standard_normal(x.shape)


def _fits():
    from lf_env import LeaderFollowerModel, paper
    from safety_filters import BarrierScore, GlobalCP, PerBarrierMondrianCP

    model = LeaderFollowerModel()

    def risk(xh):
        return model.barriers(xh).min(-1)

    score = BarrierScore(model.barriers, model.lipschitz)
    return {
        "risk_aware": lambda t, e: RiskAwareMondrianCP(**paper.RISK_AWARE).fit(t, e, risk),
        "per_barrier": lambda t, e: PerBarrierMondrianCP(**paper.RISK_AWARE).fit(
            t, e, risk, score=score
        ),
        "global": lambda t, e: GlobalCP(0.1).fit(t, e),
        "global_group": lambda t, e: GlobalCP(0.1).fit(t, e, risk, group=0, thresholds=(0.1, 0.45)),
    }


def _layouts():
    x, xh = _data()
    return {
        "concatenated (T, 3)": (x.reshape(-1, 3), xh.reshape(-1, 3),
                                r"one array of shape \(1200, 3\)"),
        "transposed (N, 3, T)": (x.transpose(0, 2, 1), xh.transpose(0, 2, 1), r"shape \(3, 40\)"),
        "transposed, different lengths": ([x[0].T, x[1, :30].T], [xh[0].T, xh[1, :30].T],
                                          r"shape \(3, 30\)"),  # fmt: skip
        "the two lists as one": ((list(x), list(xh)), list(xh), r"got 2 true and 30 estimated"),
        "unequal pairs": ([x[0], x[1, :10]], [xh[0], xh[1, :12]], r"\(10, 3\).*\(12, 3\)"),
        "steps of one component": ([a[:, 0] for a in x], [a[:, 0] for a in xh], r"\(40,\)"),
    }  # fmt: skip


@pytest.mark.parametrize("layout", list(_layouts()))
@pytest.mark.parametrize("fit", list(_fits()))
def test_calibration_data_of_the_wrong_layout_is_a_value_error_showing_the_layout(fit, layout):
    trues, ests, received = _layouts()[layout]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="expected layout is a list of trajectories") as exc:
            _fits()[fit](trues, ests)
    assert re.search(received, str(exc.value)), str(exc.value)


def test_the_right_layout_fits(rng):
    x, xh = _data()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for fit in _fits().values():
            fit(list(x), list(xh))
            fit(x, xh)  # one [N, T, n] array


# ----------------------------------------------------------------------- controller
@pytest.mark.parametrize(
    ("obs", "message"),
    [
        (np.zeros(10), r"L_hat, the estimated distance .* must be > 0, got 0.0"),
        (np.zeros(9), r"must have shape \[\.\.\., 10\].*got shape \(9,\)"),
        (np.full(10, np.nan), "must be finite, got nan"),
        (np.array(["x"] * 10), "must hold real numbers"),
    ],
)
def test_the_controller_checks_its_input(obs, message):
    from lf_env import FormationController

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning on the way
        with pytest.raises(ValueError, match=message):
            FormationController()(obs)
