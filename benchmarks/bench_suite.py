"""Wall time of the default ``lf-bench suite`` with the surrogate estimator (goal: at most 90 s).

Run as ``python benchmarks/bench_suite.py [--quick]``. The default suite is every built-in
condition x every method, 1 seed, 450 calibration runs and 100 trials per method, in
``min(2, cpus)`` processes; the same suite in one process is the baseline of the same run
(``--quick``: 60 calibration runs and 10 trials, both ways). The ratio of simulated time
(the paper's runs were real-time Gazebo simulations) to wall time is reported too.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings


def run(quick: bool = False) -> dict:
    from lf_bench.conditions import CONDITIONS
    from lf_bench.config import ProtocolConfig
    from lf_bench.methods import CLOSED_LOOP
    from lf_bench.suite import run_suite
    from lf_env.core import World

    base = ProtocolConfig(calibration_runs=60, trials=10) if quick else ProtocolConfig()
    conds = list(CONDITIONS.values())
    jobs = min(2, os.cpu_count() or 1)
    out: dict = {"conditions": len(conds), "methods": len(base.methods), "jobs": jobs}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for label, j in (("parallel", jobs), ("serial", 1)):
            t0 = time.perf_counter()
            run_suite(conds, [0], base, jobs=j, progress=False)
            out[f"{label}_wall_s"] = time.perf_counter() - t0
    # Simulated robot-time: every row (collector runs, closed-loop refinement runs, trials)
    # is one lap of the horizon.
    refine = base.calibration_runs * sum(m in CLOSED_LOOP for m in base.methods)
    rows = base.calibration_runs + refine + base.trials * len(base.methods)
    world = World(base.world_config())
    simulated_s = len(conds) * rows * world.horizon_steps * world.config.dt_s
    out["parallel_speedup_vs_serial"] = out["serial_wall_s"] / out["parallel_wall_s"]
    out["speedup_vs_real_time"] = simulated_s / out["parallel_wall_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    res = run(parser.parse_args().quick)
    for key, value in res.items():
        print(f"{key:32s} {value:12.2f}")
    verdict = "met" if res["parallel_wall_s"] <= 90 else "NOT met"
    print(f"\ndefault suite with the surrogate estimator in <= 90 s: {verdict}")


if __name__ == "__main__":
    main()
