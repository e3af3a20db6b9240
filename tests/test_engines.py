"""The Ray engine and reproduce's second process give the local engine's numbers (a local
Ray on this machine)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import pytest

from lf_bench.conditions import CONDITIONS
from lf_bench.config import ProtocolConfig
from lf_bench.report import assemble, calibrate, run_reproduction, run_trials
from lf_bench.suite import run_suite
from lf_env.config import WorldConfig

TINY = dict(trials=3, calibration_runs=10, methods=("nominal", "risk_aware", "global_low"),
            world=WorldConfig(horizon_s=6.0))  # fmt: skip


def _same(a, b) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_per_method_pieces_give_the_whole_batchs_numbers():
    """What the Ray engine relies on: a method's trials alone equal its rows in the batch."""
    config = ProtocolConfig(**TINY, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        whole = run_reproduction(config, progress=False)
        cal = calibrate(config)
        parts = [run_trials(config, cal, [m]) for m in config.methods]
    pieced = assemble(config, cal, parts)
    assert _same(pieced.summary, whole.summary)


#: reproduce with one and two processes in a fresh interpreter (no torch loaded, so the
#: second process is forked), counting the second processes started.
_TWO_PROCESSES = """
import json, os, sys, time, warnings
from lf_bench import report
from lf_bench.config import ProtocolConfig
from lf_env.config import WorldConfig
started = []
class Spy(report._TrialsAside):
    def __init__(self, *args):
        started.append(args[2])
        super().__init__(*args)
report._TrialsAside = Spy
if sys.argv[1] == "pipe":  # no room in /dev/shm: the rollout comes through the pipe
    def full(self, folder):
        raise OSError(28, "No space left on device")
    report.Rollout.to_files = full
made_here = []  # the aside group's certificates made in this process
parent = os.getpid()
row_certificates = report._row_certificates
def spied(config, cal, full, row_methods, is_trial, method):
    if os.getpid() != parent and sys.argv[1] == "slow":  # the second process lags
        time.sleep(600)
    if os.getpid() == parent and method == "global_low":
        made_here.append(method)
    return row_certificates(config, cal, full, row_methods, is_trial, method)
report._row_certificates = spied
if sys.argv[1] == "broken_certificates":
    certificates = report._row_certificates
    def broken(config, cal, full, row_methods, is_trial, method):
        if method == "global_low":  # of the forked process's group
            raise RuntimeError("certificates broke")
        return certificates(config, cal, full, row_methods, is_trial, method)
    report._row_certificates = broken
if sys.argv[1] == "broken":
    run_trials = report.run_trials
    def broken(config, cal, methods, progress=None):
        if "global_low" in methods:  # the forked process's group
            raise RuntimeError("trials broke")
        return run_trials(config, cal, methods, progress)
    report.run_trials = broken
methods = ("nominal", "global_low", "risk_aware_closed_loop", "risk_aware_certified")
config = ProtocolConfig(trials=3, calibration_runs=10, methods=methods, seed=4, certify_runs=8,
                        world=WorldConfig(horizon_s=6.0))
warnings.simplefilter("ignore")
jobs = (2,) if sys.argv[1].startswith("broken") else (1, 2)
runs = [report.run_reproduction(config, progress=False, jobs=j) for j in jobs]
print(json.dumps({"started": started, "summaries": [r.summary for r in runs],
                  "tables": [r.table.rows() for r in runs], "made_here": made_here},
                 default=str))
"""


def _two_processes(case: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", _TWO_PROCESSES, case], capture_output=True, text=True, timeout=600
    )


@pytest.mark.parametrize("case", ["same", "pipe", "slow"])
def test_two_processes_give_the_numbers_of_one(case):
    """reproduce --jobs 2 runs the trials of the methods calibrated offline in a forked
    process beside the in-loop calibration (a certified and a closed-loop method here); its
    rollout comes back through /dev/shm, or through the pipe when that is full; their
    certificates are made there, or here when that process lags ("slow")."""
    done = _two_processes(case)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["started"] == [["nominal", "global_low"]]  # jobs=2 only, the offline group
    assert _same(out["summaries"][1], out["summaries"][0])
    assert _same(out["tables"][1], out["tables"][0])
    if case == "slow":  # once with one process, once because the second one lagged
        assert out["made_here"] == ["global_low", "global_low"]


@pytest.mark.parametrize("stage", ["trials", "certificates"])
def test_an_error_in_the_second_process_reaches_the_caller(stage):
    """In its trials or in its certificates (made while this process reads the trials)."""
    done = _two_processes("broken" if stage == "trials" else "broken_certificates")
    assert done.returncode != 0
    assert f"RuntimeError: {stage} broke" in done.stderr
    assert "_trials_aside" not in done.stderr  # re-raised here, not a child's traceback


def test_ray_suite_equals_the_local_suite(local_ray):
    conds = [CONDITIONS["paper"], CONDITIONS["latency_50ms"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        local = run_suite(conds, [1, 2], ProtocolConfig(**TINY), jobs=1, progress=False)
        remote = run_suite(conds, [1, 2], ProtocolConfig(**TINY), progress=False, engine="ray")
    assert _same(remote["conditions"], local["conditions"])


def test_without_ray_the_engine_names_the_extra(tmp_path):
    argv = ["sweep", "--engine", "ray", "--seeds", "0", "--out", str(tmp_path), "--quiet"]
    code = (
        "import sys; sys.modules['ray'] = None\n"
        f"from lf_bench import cli\nsys.exit(cli.main({argv!r}))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 1
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "pip install 'lf-env[distributed]'" in err[0]


def test_cli_sweep_on_ray_writes_the_local_sweeps_files(local_ray, tmp_path):
    from lf_bench import cli

    argv = ["sweep", "--seeds", "0", "1", "--trials", "2", "--calibration-runs", "6",
            "--methods", "nominal,risk_aware", "--set", "horizon_s=5.0", "--quiet",
            "--no-figures"]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main([*argv, "--out", str(tmp_path / "s")]) == 0
        assert cli.main([*argv, "--engine", "ray", "--out", str(tmp_path / "r")]) == 0
    for seed in (0, 1):
        a = json.loads((tmp_path / "s" / f"seed{seed}" / "summary.json").read_text())
        b = json.loads((tmp_path / "r" / f"seed{seed}" / "summary.json").read_text())
        assert _same(a["methods"], b["methods"]) and _same(a["calibration"], b["calibration"])
    assert (tmp_path / "r" / "sweep.json").exists()


def test_methods_sharing_a_recipe_start_from_copies_of_one_fit():
    """risk_aware, risk_aware_closed_loop and risk_aware_certified start from the same
    recipe on the same data: one fit, copied (distinct objects, equal to a fit of their
    own)."""
    import numpy as np

    from lf_bench.methods import fit_margin
    from lf_bench.protocol import collect, fit_calibrations
    from lf_env.model import LeaderFollowerModel

    methods = ("risk_aware", "risk_aware_closed_loop", "risk_aware_certified")
    config = ProtocolConfig(**{**TINY, "methods": methods}, seed=5, certify_runs=8)
    offline: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = collect(config)
        fit_calibrations(config, data, offline_done=offline.update)
        model = LeaderFollowerModel.from_config(config.world_config())
        own = fit_margin("risk_aware", config, *data.cut_pairs(range(data.num_rows), 0), model,
                         {"collector": config.collector, "runs": config.calibration_runs,
                          "seed": config.seed, "iteration": 0, "follower": 1})  # fmt: skip
    (a,), (b,), (c,) = (offline[m] for m in methods)
    assert a is not b and b is not c and a is not c
    for cal in (a, b, c):
        np.testing.assert_array_equal(cal.quantiles_, own.quantiles_)
        np.testing.assert_array_equal(cal.counts_, own.counts_)
        for s, t in zip(cal.scores_, own.scores_, strict=True):
            np.testing.assert_array_equal(s, t)
        assert (cal.source_, cal.world_, cal.report_) == (own.source_, own.world_, own.report_)
