"""Wall time of the default ``lf-bench suite`` with the surrogate estimator, and what its
validity costs.

Run as ``python benchmarks/bench_suite.py [--quick]``. The default suite is every built-in
condition x every method, 1 seed, 450 calibration runs and 100 trials per method, every
calibrated method certified on 400 fresh runs, in ``min(2, cpus)`` processes. Measured in
the same run, as baselines:

* ``no_certify``: the same suite without the certification runs (``--no-certify``; the
  certified methods still find and certify their own calibrations): the certification's
  cost, target ``certify_ratio`` <= 2;
* ``uncertified``: without certification runs and without the certified methods (the
  suite's methods before validity came first): what validity costs altogether;
* ``serial``: the default suite in one process (the processes' speed-up).

``--quick``: 60 calibration runs and 10 trials, every way; ``--out DIR`` also writes the
default suite's files (``lf-bench suite``'s) there. The ratio of simulated time (the paper's
runs were real-time Gazebo simulations) to wall time is reported too.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from dataclasses import replace


def _rows(result: dict) -> int:
    """World rows the suite ran: the collector's, the refinements', the certified methods'
    find and certify runs, the trials and the certification runs."""
    from lf_bench.methods import CLOSED_LOOP

    cfg = result["config"]
    rows = 0
    for cell in result["_cells"]:
        methods = cell["summary"]
        rows += cfg["calibration_runs"] * (1 + any(m in CLOSED_LOOP for m in methods))
        for entry in methods.values():
            rows += entry["trials"]
            if entry["certification"]:
                rows += entry["certification"]["runs"]
            elif entry["certificate"]:
                rows += entry["certificate"][0]["runs"]
    return rows


def run(quick: bool = False, out_dir: str | None = None) -> dict:
    from lf_bench.conditions import CONDITIONS
    from lf_bench.config import ProtocolConfig
    from lf_bench.methods import CERTIFIED
    from lf_bench.suite import run_suite
    from lf_env.core import World

    base = ProtocolConfig(calibration_runs=60, trials=10) if quick else ProtocolConfig()
    variants = {
        "parallel": (base, None),
        "no_certify": (replace(base, certify_runs=0), None),
        "uncertified": (
            replace(
                base, certify_runs=0, methods=tuple(m for m in base.methods if m not in CERTIFIED)
            ),
            None,
        ),
        "serial": (base, 1),
    }
    conds = list(CONDITIONS.values())
    jobs = min(2, os.cpu_count() or 1)
    out: dict = {"conditions": len(conds), "methods": len(base.methods), "jobs": jobs}
    world = World(base.world_config())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for label, (config, j) in variants.items():
            t0 = time.perf_counter()
            result = run_suite(conds, [0], config, jobs=j or jobs, progress=False)
            out[f"{label}_wall_s"] = time.perf_counter() - t0
            out[f"{label}_rows"] = _rows(result)
            if label == "parallel" and out_dir:
                from lf_bench.suite import write_suite

                write_suite(result, out_dir)
    out["certify_ratio"] = out["parallel_wall_s"] / out["no_certify_wall_s"]
    out["validity_ratio"] = out["parallel_wall_s"] / out["uncertified_wall_s"]
    out["parallel_speedup_vs_serial"] = out["serial_wall_s"] / out["parallel_wall_s"]
    # Simulated robot-time: every row is one lap of the horizon.
    simulated_s = out["parallel_rows"] * world.horizon_steps * world.config.dt_s
    out["speedup_vs_real_time"] = simulated_s / out["parallel_wall_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None, help="write the default suite's files here")
    args = parser.parse_args()
    res = run(args.quick, args.out)
    for key, value in res.items():
        print(f"{key:32s} {value:12.2f}")
    verdict = "met" if res["certify_ratio"] <= 2 else "NOT met"
    print(f"\ncertification at most 2x the suite without it: {verdict}")
    verdict = "met" if res["parallel_wall_s"] <= 60 else "NOT met"
    print(f"default suite (certification on, {res['jobs']} jobs) at most 60 s: {verdict}")


if __name__ == "__main__":
    main()
