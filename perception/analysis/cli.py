"""``python -m perception.analysis``: the command line of :func:`analyse`."""

from __future__ import annotations

import argparse
import json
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
        help="scene style (default: SceneConfig's; the surrogate presets were fitted on "
        "the primitive scene)",
    )
    parser.add_argument(
        "--detector",
        choices=("net", "hsv"),
        default=None,
        help="override the pipeline's detector (the presets were fitted with hsv)",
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
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    from perception.pipeline import PIPELINE_PRESETS

    if args.pipeline not in PIPELINE_PRESETS:
        parser.error(
            f"--pipeline: expected one of {sorted(PIPELINE_PRESETS)}, got {args.pipeline!r}"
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
    )
    print((Path(args.out) / "comparison.md").read_text())
    print("fitted SensorConfig fields:")
    for key, val in res["result"]["sensor_config"].items():
        print(f"  {key} = {val}   (default {res['result']['default_sensor_config'][key]})")
    print("diagnostics:", json.dumps(json_ready(res["result"]["diagnostics"]), indent=1))
    return 0
