"""The full-size camera protocol, timed: where its wall time goes.

``python benchmarks/bench_camera_protocol.py --out results/camera_protocol [--condition C]``

runs exactly what

``lf-bench reproduce --estimator camera --condition C --no-certify --methods no_filter,
nominal,global_low,global_high,mondrian,risk_aware,oracle --out OUT``

runs (450 calibration runs, 7 methods x 100 trials, the paper's defaults, on the CLI's
default condition ``paper`` unless ``--condition`` says otherwise; no certification runs,
since the camera protocol's 20-minute target is defined without them, while lf-bench
certifies every calibrated method on 400 fresh runs by default: ``--certify-runs N`` adds
N of them, as the CLI's option does; the same
:func:`protocol_config` as the CLI's, ``tests/test_bench_pybullet.py`` checks it, and the
same :func:`lf_bench.report.run_reproduction` and outputs), with the camera estimator's
counters read before each rollout closes it, and writes ``OUT/camera_timing.json``: the
wall time of the calibration and of the trials, the simulated row-steps (every world of a
batch steps, also the frozen ones), the frames rendered and perceived (frozen rows that
are already cut are not rendered; ``shared_frames``: frames a twin world's rendering served,
see :mod:`perception.estimator`), the seconds the render workers spent rendering and
perceiving, the CPU seconds (user, system) of this process and its workers, and the load
of the machine. Not part of ``make bench`` (it takes about half
an hour on two cores); ``--calibration-runs`` and ``--trials`` make it smaller to try.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

METHODS = ("no_filter", "nominal", "global_low", "global_high", "mondrian", "risk_aware", "oracle")


def protocol_config(
    calibration_runs: int = 450,
    trials: int = 100,
    followers: int = 1,
    render_workers: int | None = None,
    render: dict | None = None,
    pipeline: str | None = None,
    condition: str | None = None,
    certify_runs: int = 0,
):
    """The :class:`lf_bench.config.ProtocolConfig` of ``lf-bench reproduce --estimator
    camera --methods`` :data:`METHODS` with these options (``certify_runs`` 0:
    ``--no-certify``, else ``--certify-runs``): the condition's world, render overrides and
    pipeline (``condition`` None: the CLI's default), then ``render`` and ``pipeline`` over
    them."""
    from lf_bench.conditions import DEFAULT_CONDITION, get_condition
    from lf_bench.config import ProtocolConfig

    cond = get_condition(condition or DEFAULT_CONDITION)
    return ProtocolConfig(
        world=cond.world(),
        estimator="camera",
        condition=cond.name,
        calibration_runs=calibration_runs,
        trials=trials,
        followers=followers,
        methods=METHODS,
        render_workers=render_workers,
        render={**cond.render, **(render or {})},
        pipeline=pipeline if pipeline is not None else cond.pipeline_spec(),
        certify_runs=certify_runs,
    )


def run(out: str | Path, config, progress: bool = True) -> dict:
    """Run the protocol of ``config`` (:func:`protocol_config`) and return (and write) the
    timing record."""
    from lf_bench.methods import MARGIN_METHODS
    from lf_bench.report import format_table, run_reproduction, write_outputs
    from lf_env.estimation import register_estimator
    from perception.estimator import CameraEstimator

    rollouts: list[dict] = []

    class CountingCameraEstimator(CameraEstimator):
        """The camera estimator, reporting its counters when the rollout closes it."""

        def __init__(self, *args, **kwargs) -> None:
            self._t_created = time.perf_counter()
            super().__init__(*args, **kwargs)

        def close(self) -> None:
            if self._local is not None or self._conns:
                record = self.stats()
                record["worlds"] = self.num_worlds
                record["wall_s"] = time.perf_counter() - self._t_created
                rollouts.append(record)
            super().close()

    # Registered names win over entry points: lf-bench's "camera" is this one here.
    register_estimator("camera", CountingCameraEstimator)
    load0 = os.getloadavg()
    cpu0 = os.times()
    t0 = time.perf_counter()
    result = run_reproduction(config, progress=progress)
    wall = time.perf_counter() - t0
    cpu1 = os.times()  # the workers have exited: their CPU time is the children's
    cpu = {
        "user": cpu1.user + cpu1.children_user - cpu0.user - cpu0.children_user,
        "system": cpu1.system + cpu1.children_system - cpu0.system - cpu0.children_system,
    }
    out = Path(out)
    write_outputs(result, out)
    steps = result.trials.x_true.shape[0] - 1
    certified = sum(m in MARGIN_METHODS for m in config.methods)
    row_steps = steps * (
        config.calibration_runs
        + config.trials * len(config.methods)
        + config.certify_runs * certified
    )
    frames = sum(r["frames"] for r in rollouts)
    record = {
        "command": f"lf-bench reproduce --estimator camera --condition {config.condition} "
        + (f"--certify-runs {config.certify_runs}" if config.certify_runs else "--no-certify")
        + " --methods "
        + ",".join(config.methods),
        "condition": config.condition,
        "calibration_runs": config.calibration_runs,
        "trials": config.trials,
        "certify_runs": config.certify_runs,
        "followers": config.followers,
        "render": config.render,
        "pipeline": config.pipeline,
        "cpus": len(os.sched_getaffinity(0)),
        "render_workers": len(rollouts[0]["workers"]) if rollouts else None,
        "load_average_before": load0,
        "load_average_after": os.getloadavg(),
        "wall_s": wall,
        "timings_s": result.timings_s,
        "steps_per_episode": steps,
        "row_steps": row_steps,
        "row_steps_per_s": row_steps / wall,
        "frames": frames,
        "frames_per_s": frames / wall,
        "shared_frames": sum(r["shared_frames"] for r in rollouts),
        "cpu_s": cpu,
        "cores_busy": (cpu["user"] + cpu["system"]) / wall,
        "render_s": sum(r["render_s"] for r in rollouts),
        "perceive_s": sum(r["perceive_s"] for r in rollouts),
        "rollouts": rollouts,
    }
    (out / "camera_timing.json").write_text(json.dumps(record, indent=1) + "\n")
    print(format_table(result.summary))
    return record


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--calibration-runs", type=int, default=450)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument(
        "--certify-runs",
        type=int,
        default=0,
        help="certification runs per calibrated method (default 0: none)",
    )
    parser.add_argument("--followers", type=int, default=1)
    parser.add_argument("--render-workers", type=int, default=None)
    parser.add_argument(
        "--condition", default=None, help="an lf-bench condition (default: the CLI's, paper)"
    )
    parser.add_argument("--pipeline", default=None, help="a PIPELINE_PRESETS name")
    parser.add_argument(
        "--render",
        action="append",
        default=[],
        help="RenderConfig override, e.g. scene.style=primitive",
    )
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()
    render = dict(item.split("=", 1) for item in args.render)
    config = protocol_config(
        args.calibration_runs, args.trials, args.followers, args.render_workers, render,
        args.pipeline, args.condition, args.certify_runs,
    )  # fmt: skip
    try:
        rec = run(args.out, config, progress=not args.quiet)
    except KeyboardInterrupt:
        print("interrupted: no timing record written", file=sys.stderr)
        return 130
    keys = (
        "wall_s", "row_steps_per_s", "frames", "shared_frames", "frames_per_s", "render_s",
        "perceive_s", "cores_busy",
    )  # fmt: skip
    for key in keys:
        print(f"  {key:20s} {rec[key]:12.1f}")
    print(f"  timings_s            {rec['timings_s']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
