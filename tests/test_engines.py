"""The Ray engine gives the local engine's numbers (a local Ray on this machine)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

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
