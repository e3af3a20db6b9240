"""Local against Ray with the camera estimator: the wall time of the same protocols.

Run as ``python benchmarks/bench_ray.py [--quick]``. Two protocols (seeds 0 and 1) on the
camera estimator at a small size, the paper's four methods, run four ways on this machine:

* ``serial_in_process``: the local engine, one protocol after the other, rendering in the
  caller's process (the baseline);
* ``serial_2_processes``: the local engine with 2 render worker processes (its default);
* ``ray_2x1_actors``: ``--engine ray`` on a local cluster of 2 CPUs, every task (a
  protocol's calibration, each method's trials) rendering through 1 Ray actor, so two
  tasks run at once;
* ``ray_1x2_actors``: the same with 2 actors per task, one task at a time.

Each is reported as the wall-time ratio baseline / way (> 1: faster), and the success rates
must match the baseline's. On a cluster the same split spreads a suite of C conditions x S
seeds as C S calibration tasks, then C S M trial tasks, each a gang of ``--render-workers``
one-CPU render actors placed together.
"""

from __future__ import annotations

import argparse
import time
import warnings


def run(quick: bool = False) -> dict:
    from dataclasses import replace

    from lf_bench.config import ProtocolConfig
    from lf_bench.engines import init_ray, ray_protocols
    from lf_bench.report import run_reproduction
    from lf_env.config import WorldConfig

    size = dict(calibration_runs=4, trials=2) if quick else dict(calibration_runs=12, trials=4)
    methods = ("nominal", "global_low", "global_high", "risk_aware")
    world = WorldConfig(horizon_s=10.0 if quick else 30.0)
    configs = [
        ProtocolConfig(**size, seed=s, methods=methods, world=world, estimator="camera")
        for s in (0, 1)
    ]
    out: dict = {"protocols": len(configs), "methods": len(methods), **size}
    rates = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, workers in (("serial_in_process", 0), ("serial_2_processes", 2)):
            t0 = time.perf_counter()
            runs = [
                run_reproduction(replace(c, render_workers=workers), progress=False)
                for c in configs
            ]
            out[f"{name}_wall_s"] = time.perf_counter() - t0
            rates[name] = [r.summary for r in runs]
        ray = init_ray(None, 2)
        try:
            for name, workers in (("ray_2x1_actors", 1), ("ray_1x2_actors", 2)):
                mine = [replace(c, render_workers=workers) for c in configs]
                t0 = time.perf_counter()
                rates[name] = [run.summary for _, run, _ in ray_protocols(mine, None, 2, False)]
                out[f"{name}_wall_s"] = time.perf_counter() - t0
        finally:
            ray.shutdown()
    base = out["serial_in_process_wall_s"]
    for name in rates:
        out[f"{name}_speedup"] = base / out[f"{name}_wall_s"]
    out["same_success_rates"] = float(
        all(
            a[m]["success_rate"] == b[m]["success_rate"]
            for other in rates.values()
            for a, b in zip(rates["serial_in_process"], other, strict=True)
            for m in methods
        )
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    for key, value in run(parser.parse_args().quick).items():
        print(f"{key:28s} {value:10.3f}")


if __name__ == "__main__":
    main()
