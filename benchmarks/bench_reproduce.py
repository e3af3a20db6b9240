"""Wall and CPU time of the default ``lf-bench reproduce`` as one process, with certification
and without.

Run as ``python benchmarks/bench_reproduce.py [--quick]``; :func:`run` returns the numbers.
Each variant is a fresh process (interpreter start, imports and the kernels' cache load
included), best of ``repeats`` by wall time, measured in the same run:

* ``certified``: ``lf-bench reproduce --quiet --no-figures`` (the default protocol: every
  calibrated method certified on its own fresh runs, the certified methods' find and
  certify iterations); the target is at most 5 s;
* ``no_certify``: the same with ``--no-certify`` (the certified methods still find and
  certify their own calibrations), so ``certify_ratio`` is what the certification runs cost;
* ``figures``: the default with its figures.

``cpu_s`` is the process's user + system time (the machine is shared; the wall time includes
waiting for a core). The protocol's own stage timings (``summary.json``'s ``timings_s``) are
reported beside. ``--quick``: 60 calibration runs and 10 trials.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = {
    "certified": ["--no-figures"],
    "no_certify": ["--no-figures", "--no-certify"],
    "figures": [],
}


def _child_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _once(args: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cpu0, t0 = _child_cpu_s(), time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "lf_bench.cli", "reproduce", "--quiet", "--out", tmp, *args],
            check=True, capture_output=True,
        )  # fmt: skip
        wall, cpu = time.perf_counter() - t0, _child_cpu_s() - cpu0
        stages = json.loads((Path(tmp) / "summary.json").read_text())["timings_s"]
    return {"wall_s": wall, "cpu_s": cpu, "stages_s": stages}


def run(quick: bool = False, repeats: int = 2) -> dict:
    """Measure and return the times (s) of every variant and the certification's ratio."""
    size = ["--calibration-runs", "60", "--trials", "10"] if quick else []
    out: dict = {}
    for name, args in VARIANTS.items():
        best = min((_once(args + size) for _ in range(repeats)), key=lambda r: r["wall_s"])
        out[name] = best
    out["certify_ratio_wall"] = out["certified"]["wall_s"] / out["no_certify"]["wall_s"]
    out["certify_ratio_cpu"] = out["certified"]["cpu_s"] / out["no_certify"]["cpu_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    res = run(args.quick, args.repeats)
    for name in VARIANTS:
        r = res[name]
        stages = ", ".join(f"{k} {v:.2f}" for k, v in r["stages_s"].items())
        print(f"{name:12s} wall {r['wall_s']:6.2f} s  cpu {r['cpu_s']:6.2f} s  ({stages})")
    print(f"certification ratio: wall {res['certify_ratio_wall']:.2f}, "
          f"cpu {res['certify_ratio_cpu']:.2f}")  # fmt: skip
    verdict = "met" if res["certified"]["wall_s"] <= 5 else "NOT met"
    print(f"\nlf-bench reproduce (default, certification on) at most 5 s: {verdict}")


if __name__ == "__main__":
    main()
