"""lf-bench end to end on a small protocol: schema, files, determinism, CLI errors."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from lf_bench import cli
from lf_bench.config import ProtocolConfig
from lf_bench.methods import ALL_METHODS, CERTIFIED
from lf_bench.metrics import wilson_interval
from lf_bench.report import run_reproduction, write_outputs

#: Every method but the certified ones (tests/test_bench_certified.py runs those), each
#: calibrated one certified on 20 runs.
SMALL = dict(trials=6, calibration_runs=30, seed=1, certify_runs=20,
             methods=tuple(m for m in ALL_METHODS if m not in CERTIFIED))  # fmt: skip
KEYS = {
    "success_rate", "success_ci95", "violation_rate", "infeasible_rate", "e_L_mean", "e_L_std",
    "e_alpha_mean", "e_alpha_std", "mean_margin", "coverage_by_group", "union_bound",
    "coverage_test", "certificate", "certified", "validity", "stated_bound", "mean_intervention",
}  # fmt: skip


@pytest.fixture(scope="module")
def small_run():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_reproduction(ProtocolConfig(**SMALL), progress=False)


def test_small_protocol_end_to_end(small_run, tmp_path):
    paths = write_outputs(small_run, tmp_path)
    names = {p.name for p in paths}
    for fig in ("fig_sim1_success.png", "fig_sim1_ts.png", "fig_quantile_comp.png",
                "fig_heteroscedastic.png", "fig_mondrian_fov.png"):  # fmt: skip
        assert fig in names and (tmp_path / fig).stat().st_size > 5000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is True
    assert set(summary["methods"]) == set(SMALL["methods"])
    for entry in summary["methods"].values():
        assert KEYS <= set(entry)
        assert 0.0 <= entry["success_rate"] <= 1.0
        lo, hi = entry["success_ci95"]
        assert lo <= entry["success_rate"] <= hi
    ra = summary["methods"]["risk_aware"]
    assert ra["union_bound"] == pytest.approx(0.44, abs=0.2)
    assert len(ra["coverage_by_group"][0]["rate"]) == 3
    assert summary["methods"]["no_filter"]["coverage_by_group"] is None
    csv_lines = (tmp_path / "trials.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 1 + 6 * len(SMALL["methods"])
    md = (tmp_path / "summary.md").read_text()
    assert "survivorship" in md and "| risk_aware |" in md
    assert not list(tmp_path.glob(".partial-*"))


def test_success_is_consistent_with_recorded_trajectories(small_run):
    r, table = small_run.trials, small_run.table
    from lf_env.safe_set import barriers

    # A row dropped from the world once done has NaN states after it (never read here).
    h = barriers(r.x_true, r.safe_set, check_values=False).min(-1).min(-1)  # [T+1, B]
    for b in range(len(table.success)):
        end = int(min(r.fail_step[b], h.shape[0] - 1))
        if table.success[b]:
            assert h[: end + 1, b].min() >= -small_run.config.safety_tol
            assert np.all(r.fallback[:end, b][r.fallback[:end, b] >= 0] == 0)
        elif table.cause[b] == "violation":
            assert h[end, b] < -small_run.config.safety_tol


def test_same_seed_same_numbers(small_run):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = run_reproduction(ProtocolConfig(**SMALL), progress=False)
    assert json.dumps(again.summary, sort_keys=True) == json.dumps(
        small_run.summary, sort_keys=True
    )
    np.testing.assert_array_equal(again.trials.x_true, small_run.trials.x_true)


def test_interrupted_write_leaves_no_summary(small_run, tmp_path, monkeypatch):
    import lf_bench.figures as figures

    def boom(run, out):
        raise KeyboardInterrupt

    monkeypatch.setattr(figures, "write_figures", boom)
    with pytest.raises(KeyboardInterrupt):
        write_outputs(small_run, tmp_path)
    assert not (tmp_path / "summary.json").exists()
    assert not list(tmp_path.glob(".partial-*"))


def test_chain_two_followers_each_calibrated():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_reproduction(
            ProtocolConfig(
                trials=3, calibration_runs=20, followers=2, methods=("risk_aware", "oracle")
            ),
            progress=False,
        )
    cals = run.calibrations.by_method["risk_aware"]
    assert len(cals) == 2 and not np.array_equal(cals[0].scores_[2], cals[1].scores_[2])
    assert len(run.summary["risk_aware"]["coverage_by_group"]) == 2
    # The chain's bound sums both followers' visited groups: below any single follower's.
    assert run.summary["risk_aware"]["union_bound"] < 1 - 0.45 - 0.10 + 1e-9


def test_wilson_interval_against_known_values():
    lo, hi = wilson_interval(95, 100)
    assert lo == pytest.approx(0.8882, abs=1e-3) and hi == pytest.approx(0.9785, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["reproduce", "--trials", "-3"], "expected a positive integer"),
        (["reproduce", "--trials", "many"], "expected a positive integer"),
        (["reproduce", "--thresholds", "0.45,0.1"], "strictly increasing"),
        (["reproduce", "--miscoverage", "0.01,1.5,0.45"], r"must be in \(0, 1\)"),
        (["reproduce", "--miscoverage", "0.01,0.1"], "needs 3 values"),
        (["reproduce", "--methods", "risk_aware,magic"], "unknown methods"),
        (["reproduce", "--buffer", "0.5"], "buffer must be"),
        (["reproduce", "--seed", "-1"], "non-negative integer"),
        (["reproduce", "--collector", "risk_aware"], "invalid choice"),
        (["reproduce", "--set", "sensor.nonsense=1"], "sensor has no field 'nonsense'"),
        (["reproduce", "--set", "dt_s=-1"], "dt_s must be > 0"),
        (["reproduce", "--set", "dt_s"], "expects PART.FIELD=VALUE"),
        (["reproduce", "--set", "timing.latency_s=-0.1"], "latency_s must be a finite number"),
        (["reproduce", "--set", "timing.frame_rate_hz=0"], "frame_rate_hz must be None or"),
        (["reproduce", "--set", "follower_limits.accel_max_mps2=0"], "accel_max_mps2 must be"),
        (["reproduce", "--render", "scene.style=primitive"], "apply to --estimator camera only"),
        (["reproduce", "--estimator", "camera", "--pipeline", "yolo"], "--pipeline 'yolo'"),
        (["reproduce", "--estimator", "camera", "--render", "scene.colour=1"], "--render: "),
        (["suite", "--estimator", "camera", "--render", "scene"], "--render expects PART.FIELD"),
    ],
)
def test_cli_errors_exit_2_with_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any(__import__("re").search(message, line) for line in err)
    assert err[-1].startswith("lf-bench") or "usage" in err[0]


def test_cli_reproduce_runs(tmp_path):
    out = tmp_path / "r"
    proc = subprocess.run(
        [sys.executable, "-m", "lf_bench.cli", "reproduce", "--trials", "2",
         "--calibration-runs", "10", "--methods", "nominal,risk_aware", "--no-figures",
         "--quiet", "--out", str(out)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "| risk_aware |" in proc.stdout
    assert json.loads((out / "summary.json").read_text())["complete"]


def test_import_lf_env_pulls_in_neither_cvxpy_nor_torch_nor_safety_filters():
    code = (
        "import sys, lf_env, gymnasium as gym; gym.make('lf_env:LeaderFollower-v0'); "
        "bad = [m for m in ('cvxpy', 'torch', 'safety_filters', 'pybullet') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_safety_filters_does_not_import_lf_env():
    code = "import sys, safety_filters; sys.exit(1 if 'lf_env' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_cli_set_overrides_reach_the_world():
    world = cli._world(["sensor.misclass_prob=0.2", "scenario.alpha_d_high_rad=1.1", "dt_s=0.1"])
    assert world.sensor.misclass_prob == 0.2
    assert world.scenario.alpha_d_high_rad == 1.1 and world.dt_s == 0.1
    world = cli._world(
        ["timing.latency_s=0.1", "timing.frame_rate_hz=15", "follower_limits.accel_max_mps2=2"]
    )
    assert world.timing.latency_s == 0.1 and world.timing.frame_rate_hz == 15
    assert world.follower_limits.accel_max_mps2 == 2


def test_cli_with_latency_and_limits_changes_the_results(tmp_path):
    base = ["reproduce", "--trials", "2", "--calibration-runs", "10", "--methods", "risk_aware",
            "--no-figures", "--quiet"]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main([*base, "--out", str(tmp_path / "a")]) == 0
        late = ["--set", "timing.latency_s=0.1", "--set", "follower_limits.accel_max_mps2=2"]
        assert cli.main([*base, *late, "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert b["config"]["world"]["timing"]["latency_s"] == 0.1
    assert b["config"]["world"]["follower_limits"]["accel_max_mps2"] == 2
    assert a["calibration"] != b["calibration"]


def test_calibration_refinement_pools_runs_under_each_shield():
    base = dict(trials=2, calibration_runs=12, methods=("risk_aware", "global_low"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        once = run_reproduction(ProtocolConfig(**base), progress=False)
        twice = run_reproduction(ProtocolConfig(**base, calibration_iterations=1), progress=False)
    c0 = once.calibrations.by_method["risk_aware"][0]
    c1 = twice.calibrations.by_method["risk_aware"][0]
    # The low-risk group is visited by every run: pooled counts double.
    assert c1.counts_[2] == 2 * c0.counts_[2]
    assert c1.source_["iteration"] == 1 and "risk_aware" in c1.source_["collector"]
    with pytest.raises(ValueError, match="calibration_iterations must be a non-negative"):
        ProtocolConfig(calibration_iterations=-1)


def test_barrier_score_quantiles_never_exceed_the_norm_scores_on_the_same_runs():
    methods = ("risk_aware", "risk_aware_barrier", "risk_aware_per_barrier")
    config = ProtocolConfig(trials=2, calibration_runs=40, seed=4, methods=methods)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_reproduction(config, progress=False)
    norm = run.calibrations.by_method["risk_aware"][0]
    barrier = run.calibrations.by_method["risk_aware_barrier"][0]
    assert norm.score_ == "norm" and barrier.score_ == "barrier"
    finite = np.isfinite(norm.quantiles_)
    assert np.all(barrier.quantiles_[finite] <= norm.quantiles_[finite])
    assert np.any(barrier.quantiles_[finite] < norm.quantiles_[finite])  # alpha's error drops out
    per = run.calibrations.by_method["risk_aware_per_barrier"][0]
    assert per.barrier_quantiles_.shape == (3, 4)
    assert run.summary["risk_aware_per_barrier"]["coverage_by_group"][0]["visits"][2] == 2


def test_a_second_run_into_the_same_folder_removes_the_first_runs_stale_files(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = run_reproduction(ProtocolConfig(trials=2, calibration_runs=8,
                                                methods=("nominal", "global_low", "mondrian")),
                                 progress=False)  # fmt: skip
        second = run_reproduction(ProtocolConfig(trials=2, calibration_runs=8,
                                                 methods=("nominal", "global_low")),
                                  progress=False)  # fmt: skip
    (tmp_path / "notes.txt").write_text("mine")
    write_outputs(first, tmp_path, figures=False)
    assert (tmp_path / "calibration_mondrian_follower1.json").exists()
    write_outputs(second, tmp_path, figures=False)
    assert not (tmp_path / "calibration_mondrian_follower1.json").exists()
    assert (tmp_path / "calibration_global_low_follower1.json").exists()
    assert (tmp_path / "notes.txt").read_text() == "mine"  # not ours: untouched
    assert json.loads((tmp_path / "summary.json").read_text())["complete"]


def test_cli_out_is_checked_before_any_work(tmp_path, capsys):
    afile = tmp_path / "a_file"
    afile.write_text("x")
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--out", str(afile)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"lf-bench: error: --out {afile} exists and is not a folder"]
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        import os

        if os.access(locked, os.W_OK):  # root ignores permissions: nothing to check here
            pytest.skip("this user can write any folder")
        with pytest.raises(SystemExit) as exc:
            cli.main(["suite", "--out", str(locked / "sub")])
        assert exc.value.code == 2 and "cannot be written" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_cli_ctrl_c_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    import lf_bench.report as report

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "run_reproduction", interrupted)
    assert cli.main(["reproduce", "--quiet", "--out", str(tmp_path / "o")]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [cli.INTERRUPTED]
    assert not (tmp_path / "o" / "summary.json").exists()


def test_cli_runtime_failure_is_one_line_exit_1_and_debug_shows_it(tmp_path, capsys, monkeypatch):
    import lf_bench.report as report

    def broken(*args, **kwargs):
        raise RuntimeError("render worker failed: out of memory")

    monkeypatch.setattr(report, "run_reproduction", broken)
    assert cli.main(["reproduce", "--quiet", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lf-bench: failed: RuntimeError: render worker failed: out of memory"]
    with pytest.raises(RuntimeError, match="out of memory"):
        cli.main(["reproduce", "--quiet", "--debug", "--out", str(tmp_path / "o")])


def test_cli_duplicate_seeds_are_an_error(tmp_path, capsys):
    for argv in (["sweep", "--seeds", "1", "1"], ["suite", "--seeds", "0", "0"]):
        with pytest.raises(SystemExit) as exc:
            cli.main([*argv, "--out", str(tmp_path)])
        assert exc.value.code == 2 and "must not repeat" in capsys.readouterr().err


def test_cli_help_shows_every_default(capsys):
    for command in ("reproduce", "sweep", "suite"):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        out = capsys.readouterr().out
        for option in ("--trials", "--calibration-runs", "--methods", "--estimator", "--out"):
            assert option in out
        assert out.count("(default:") >= 15, command
