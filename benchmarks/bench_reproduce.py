"""Wall and CPU time of the default ``lf-bench reproduce`` as one process, with certification
and without.

Run as ``python benchmarks/bench_reproduce.py [--quick]``; :func:`run` returns the numbers.
Each variant is a fresh process (interpreter start, imports and the kernels' cache load
included), best of ``repeats`` by wall time, measured in the same run:

* ``certified``: ``lf-bench reproduce --quiet --no-figures`` (the default protocol: every
  calibrated method certified on its own fresh runs, the certified methods' find and
  certify iterations; ``--jobs`` at its default, 2 processes on a machine of 2 cores or
  more); the target is at most 5 s;
* ``one_process``: the same with ``--jobs 1``, so ``jobs_ratio`` is what running the
  offline methods' trials beside the in-loop calibration saves;
* ``no_certify``: the same with ``--no-certify`` (the certified methods still find and
  certify their own calibrations), so ``certify_ratio`` is what the certification runs cost;
* ``figures``: the default with its figures;
* ``uncompacted``: the default with the rollouts' compaction off (``rollout(...,
  compact=False)``: rows that are done keep being stepped to the end), so
  ``compact_ratio`` is what dropping them saves (the outputs are the same).

The variants run in turn, ``repeats`` rounds, so that a drift of the machine's load falls on
all of them alike.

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
    "one_process": ["--no-figures", "--jobs", "1"],
    "no_certify": ["--no-figures", "--no-certify"],
    "figures": [],
    "uncompacted": ["--no-figures"],
}

#: ``lf-bench`` with the rollouts' compaction off (the keyword's default set to False).
_UNCOMPACTED = (
    "import sys; import lf_bench.rollout as r; r.rollout.__kwdefaults__['compact'] = False; "
    "from lf_bench.cli import main; sys.exit(main(sys.argv[1:]))"
)


def _child_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _once(args: list[str], compact: bool = True) -> dict:
    command = ["-m", "lf_bench.cli"] if compact else ["-c", _UNCOMPACTED]
    with tempfile.TemporaryDirectory() as tmp:
        cpu0, t0 = _child_cpu_s(), time.perf_counter()
        subprocess.run(
            [sys.executable, *command, "reproduce", "--quiet", "--out", tmp, *args],
            check=True, capture_output=True,
        )  # fmt: skip
        wall, cpu = time.perf_counter() - t0, _child_cpu_s() - cpu0
        stages = json.loads((Path(tmp) / "summary.json").read_text())["timings_s"]
    return {"wall_s": wall, "cpu_s": cpu, "stages_s": stages}


def run(quick: bool = False, repeats: int = 2) -> dict:
    """Measure and return the times (s) of every variant and the certification's ratio."""
    size = ["--calibration-runs", "60", "--trials", "10"] if quick else []
    times: dict[str, list[dict]] = {name: [] for name in VARIANTS}
    for _ in range(repeats):
        for name, args in VARIANTS.items():
            times[name].append(_once(args + size, compact=name != "uncompacted"))
    out: dict = {name: min(runs, key=lambda r: r["wall_s"]) for name, runs in times.items()}
    for ratio, (a, b) in {"certify": ("certified", "no_certify"),
                          "compact": ("certified", "uncompacted"),
                          "jobs": ("certified", "one_process")}.items():  # fmt: skip
        out[f"{ratio}_ratio_wall"] = out[a]["wall_s"] / out[b]["wall_s"]
        out[f"{ratio}_ratio_cpu"] = out[a]["cpu_s"] / out[b]["cpu_s"]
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
    for ratio, what in (("certify", "certification"), ("compact", "compaction"),
                        ("jobs", "2 processes against 1")):  # fmt: skip
        print(f"{what} ratio: wall {res[f'{ratio}_ratio_wall']:.2f}, "
              f"cpu {res[f'{ratio}_ratio_cpu']:.2f}")  # fmt: skip
    verdict = "met" if res["certified"]["wall_s"] <= 5 else "NOT met"
    print(f"\nlf-bench reproduce (default, certification on) at most 5 s: {verdict}")


if __name__ == "__main__":
    main()
