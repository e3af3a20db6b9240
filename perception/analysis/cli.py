"""``python -m perception.analysis``: the command line of :func:`analyse`."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from perception.analysis.analyse import analyse
from perception.analysis.tables import json_ready

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run :func:`analyse` and print its tables and fit."""
    from perception import analysis

    parser = argparse.ArgumentParser(
        prog="python -m perception.analysis", description=analysis.__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--static",
        type=int,
        default=4000,
        help="extra independent renders around the FOV edges (0: none)",
    )
    parser.add_argument(
        "--no-terminate",
        action="store_true",
        help="keep episodes running after the first true violation",
    )
    parser.add_argument("--weights", default=None)
    parser.add_argument(
        "--pipeline",
        default="improved_range",
        help="named pipeline (perception.pipeline.PIPELINE_PRESETS): improved_range (the "
        "surrogate's fit), paper, edge_bias, default (lf-env's mask range), hsv",
    )
    parser.add_argument(
        "--bearing",
        choices=("net", "box"),
        default=None,
        help="override the pipeline's bearing estimator",
    )
    parser.add_argument(
        "--scene",
        choices=("realistic", "primitive"),
        default=None,
        help="scene style (default: SceneConfig's, as the surrogate presets' fits)",
    )
    parser.add_argument(
        "--detector",
        choices=("net", "hsv"),
        default=None,
        help="override the pipeline's detector",
    )
    parser.add_argument("--surrogate-episodes", type=int, default=200)
    parser.add_argument(
        "--range-study",
        type=int,
        default=2000,
        help="renders for the comparison of range estimators (0: skip)",
    )
    parser.add_argument(
        "--control-on",
        choices=("estimate", "truth"),
        default="estimate",
        help="what the controller sees (truth: a diagnostic)",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="refit and replot from OUT/records.npz (and static.npz) instead of rendering",
    )
    parser.add_argument(
        "--preset",
        default=None,
        metavar="NAME",
        help="record the fit as lf-env's surrogate preset NAME (lf_env/config/"
        "sensor_presets.json, with what it was fitted to): the fit of --pipeline NAME on the "
        "default camera world, so without the options that change that world",
    )
    parser.add_argument("--quiet", action="store_true")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    from perception.pipeline import PIPELINE_PRESETS

    if args.pipeline not in PIPELINE_PRESETS:
        parser.error(
            f"--pipeline: expected one of {sorted(PIPELINE_PRESETS)}, got {args.pipeline!r}"
        )
    if args.preset is not None:
        changed = [
            f"--{name.replace('_', '-')}"
            for name in ("bearing", "scene", "detector", "weights", "reuse", "no_terminate")
            if getattr(args, name) not in (None, False)
        ]
        if args.control_on != "estimate":
            changed.append("--control-on")
        if args.preset != args.pipeline or changed:
            parser.error(
                f"--preset {args.preset} records the fit of --pipeline {args.preset} on the "
                f"default camera world; got --pipeline {args.pipeline}"
                + (f" and {', '.join(changed)}" if changed else "")
            )
    bearing = args.bearing or PIPELINE_PRESETS[args.pipeline].bearing
    res = analyse(
        args.out,
        args.episodes,
        args.seed,
        args.static,
        not args.no_terminate,
        args.weights,
        bearing,
        args.surrogate_episodes,
        progress=not args.quiet,
        range_renders=args.range_study,
        control_on=args.control_on,
        reuse=args.reuse,
        pipeline_preset=args.pipeline,
        scene=args.scene,
        detector=args.detector,
        command=shlex.join(["python", "-m", "perception.analysis", *argv]),
    )
    print((Path(args.out) / "comparison.md").read_text())
    print("fitted SensorConfig fields:")
    for key, val in res["result"]["sensor_config"].items():
        print(f"  {key} = {val}   (default {res['result']['default_sensor_config'][key]})")
    print("diagnostics:", json.dumps(json_ready(res["result"]["diagnostics"]), indent=1))
    if args.preset is not None:
        from perception.analysis.provenance import record_preset

        path = record_preset(args.preset, res["sensor"], res["result"]["fitted_to"])
        print(f"recorded as the surrogate preset {args.preset!r} in {path}")
    return 0
