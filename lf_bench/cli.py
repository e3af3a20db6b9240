"""``lf-bench``: the paper's comparison, and the benchmark of conditions, from the command line.

Commands and examples: the README ("Usage") and ``lf-bench --help``. Bad options, and an
output folder that cannot be created or written, give a one-line error and exit code 2
before any work; a failure while running one line and exit code 1 (``--debug`` shows the
traceback); results that cannot be written at the end go to a temporary folder that the
error names (exit code 1, the table printed); Ctrl-C stops within a moment, says so in one
line and exits with code 130, with no half-written results. Warnings are summarised once
per method and kind after the table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import warnings
from pathlib import Path
from typing import Any

__all__ = ["main"]


def _int_at_least(minimum: int, label: str):
    """An argparse type: an integer >= minimum, with a one-line error otherwise."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {label} integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a {label} integer, got {value}")
        return value

    return parse


_positive_int = _int_at_least(1, "positive")
_non_negative_int = _int_at_least(0, "non-negative")


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def _shown(value: Any) -> str:
    """A default as the option takes it: ``0.1,0.45`` for a tuple, ``0 1 2`` for a list."""
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    if isinstance(value, list):
        return " ".join(str(v) for v in value)
    return str(value)


class _HelpFormatter(argparse.HelpFormatter):
    """Each option's default once, as the option takes it, unless its help already says what
    the default is; none for flags and for options without a value by default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or default is None
            or default is False
            or default == []
            or default is argparse.SUPPRESS
        ):
            return text
        return f"{text} (default: {_shown(default).replace('%', '%%')})"


def _version() -> str:
    from lf_bench import __version__

    return f"lf-bench (lf-env) {__version__}"


_CONDITIONS_FILE_HELP = "TOML or JSON file of extra conditions (default: the built-in ones only)"


def _parser() -> argparse.ArgumentParser:
    from lf_bench.conditions import DEFAULT_CONDITION
    from lf_bench.config import COLLECTORS, ProtocolConfig
    from lf_bench.methods import ALL_METHODS

    d = ProtocolConfig()
    fmt = _HelpFormatter
    parser = argparse.ArgumentParser(
        prog="lf-bench",
        description="The paper's comparison of safety filters, and the benchmark of "
        "conditions, from the command line.",
        epilog="Each command's options: lf-bench COMMAND --help. Exit codes: 0 done, 1 failed "
        "while running, 2 bad options, 130 interrupted.",
        formatter_class=fmt,
    )
    parser.add_argument(
        "--version", action="version", version=_version(), help="print the version and exit"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p):
        add = p.add_argument
        add("--trials", type=_positive_int, default=d.trials, help="test trials per method")
        add(
            "--calibration-runs",
            type=_positive_int,
            default=d.calibration_runs,
            help="calibration runs under the collector",
        )
        add("--followers", type=_positive_int, default=d.followers, help="followers in the chain")
        add("--methods", default=",".join(ALL_METHODS), help="comma-separated methods to test")
        add(
            "--thresholds",
            type=_floats,
            default=d.thresholds,
            help="Mondrian thresholds tau, e.g. 0.1,0.45",
        )
        add(
            "--miscoverage",
            type=_floats,
            default=d.miscoverage,
            help="risk-aware delta per group, high to low risk",
        )
        add("--buffer", type=float, default=d.buffer, help="smooth-margin buffer epsilon")
        add(
            "--collector",
            choices=COLLECTORS,
            default=d.collector,
            help="method that collects the calibration runs",
        )
        add(
            "--calibration-iterations",
            type=_non_negative_int,
            default=d.calibration_iterations,
            help="refine every margin method's calibration on runs under its own "
            "shield (risk_aware_closed_loop is always refined once)",
        )
        add(
            "--estimator",
            choices=("surrogate", "camera"),
            default=d.estimator,
            help="where the estimates come from: the surrogate or the camera "
            "pipeline on rendered frames",
        )
        add(
            "--render-workers",
            type=_non_negative_int,
            default=None,
            help="render workers of --estimator camera: processes, or Ray actors per task with "
            "--engine ray (default: one per core, at most one per world; 0: in process)",
        )
        add(
            "--safety-tol",
            type=float,
            default=d.safety_tol,
            help="a true state with h >= -tol counts as safe",
        )
        add(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="PART.FIELD=VALUE",
            help="override a world setting after the condition's, e.g. "
            "timing.latency_s=0.1, sensor=paper (repeatable)",
        )
        add(
            "--pipeline",
            default=None,
            metavar="NAME",
            help="perception pipeline of --estimator camera, replacing the condition's: a "
            "name in perception.pipeline.PIPELINE_PRESETS, one of: default, improved_range, "
            "paper, edge_bias, hsv (default: the condition's)",
        )
        add(
            "--render",
            dest="render",
            action="append",
            default=[],
            metavar="PART.FIELD=VALUE",
            help="override the RenderConfig of --estimator camera after the condition's, e.g. "
            "scene.style=primitive (repeatable)",
        )
        add(
            "--conditions-file",
            type=Path,
            default=None,
            help=_CONDITIONS_FILE_HELP,
        )
        add(
            "--policy",
            default=None,
            metavar="PATH.zip",
            help="a stable-baselines3 model as every method's nominal controller (default: "
            "the scripted formation controller); it must act on the envs' raw observations "
            "Box(10,) and actions Box(2,) [v, omega] (lf_bench/policy.py)",
        )
        add(
            "--certify-runs",
            type=_positive_int,
            default=None,
            help=f"fresh runs certifying every calibrated method in its own closed loop, in "
            f"the batch of the trials (default {d.certify_runs}: at confidence 0.95 a delta = "
            "0.01 group needs at least 368)",
        )
        add(
            "--no-certify",
            action="store_true",
            help="no certification runs (the certified methods keep their own certificates)",
        )
        add("--no-figures", action="store_true", help="write no figures")
        add("--quiet", action="store_true", help="no progress bar")
        add("--debug", action="store_true", help="show tracebacks of failures")

    rep = sub.add_parser("reproduce", help="run the paper's protocol once", formatter_class=fmt)
    common(rep)
    rep.add_argument(
        "--condition",
        default=DEFAULT_CONDITION,
        help="the condition of the world (lf-bench conditions lists them)",
    )
    rep.add_argument("--seed", type=_non_negative_int, default=d.seed, help="base seed")
    rep.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    rep.add_argument("--jobs", type=_positive_int, default=min(2, os.cpu_count() or 1),
                     help="processes: with 2, the trials of the methods calibrated offline run "
                     "beside the in-loop calibration (results do not depend on it)")  # fmt: skip
    sw = sub.add_parser(
        "sweep", help="the protocol over several seeds, with the spread", formatter_class=fmt
    )
    common(sw)
    sw.add_argument("--condition", default=DEFAULT_CONDITION, help="the condition of the world")
    sw.add_argument(
        "--seeds", type=_non_negative_int, nargs="+", default=[0, 1, 2, 3, 4], help="base seeds"
    )
    sw.add_argument("--out", type=Path, default=Path("results/seeds"), help="output folder")
    engine_options(sw, jobs_help="Ray CPUs of a local cluster (--engine ray)")
    su = sub.add_parser(
        "suite", help="every method on every condition and seed", formatter_class=fmt
    )
    common(su)
    su.add_argument(
        "--conditions",
        default=None,
        help="comma-separated conditions (default: all, with the file's)",
    )
    su.add_argument("--seeds", type=_non_negative_int, nargs="+", default=[0], help="base seeds")
    su.add_argument("--out", type=Path, default=Path("results/suite"), help="output folder")
    engine_options(su, jobs_help="processes running cells at once, or Ray CPUs of a local "
                   "cluster (results do not depend on it)")  # fmt: skip
    ce = sub.add_parser(
        "certify",
        help="certify a saved calibration in the closed loop that uses it",
        formatter_class=fmt,
    )
    ce.add_argument(
        "--calibration", type=Path, required=True,
        help="the calibration file (one that records its world must be of this world: the "
        "condition with --set, --estimator and the camera options)",
    )  # fmt: skip
    ce.add_argument("--method", required=True, help="the method whose shield uses it")
    ce.add_argument("--condition", default=DEFAULT_CONDITION, help="the condition of the world")
    ce.add_argument(
        "--runs", type=_positive_int, default=d.certify_runs, help="fresh runs of the loop"
    )
    ce.add_argument(
        "--confidence", type=float, default=d.certification_confidence, help="1 - alpha"
    )
    ce.add_argument(
        "--seed",
        type=_non_negative_int,
        default=d.seed,
        help="base seed: the runs use its certification seeds, never a calibration's or a "
        "trial's seed of lf-bench's protocol with this seed",
    )
    ce.add_argument(
        "--out", type=Path, default=Path("results/certificate"),
        help="output folder: certificate.json and calibration.json (the calibration "
        "carrying its certificate)",
    )  # fmt: skip
    ce.add_argument(
        "--estimator", choices=("surrogate", "camera"), default=d.estimator,
        help="where the estimates come from",
    )  # fmt: skip
    ce.add_argument(
        "--render-workers", type=_non_negative_int, default=None,
        help="render workers of --estimator camera (default: one per core, at most one per "
        "world; 0: in process)",
    )  # fmt: skip
    ce.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="PART.FIELD=VALUE", help="override a world setting")  # fmt: skip
    ce.add_argument("--pipeline", default=None, metavar="NAME",
                    help="perception pipeline of --estimator camera (default: the "
                    "condition's)")  # fmt: skip
    ce.add_argument("--render", dest="render", action="append", default=[],
                    metavar="PART.FIELD=VALUE", help="RenderConfig overrides (camera)")  # fmt: skip
    ce.add_argument("--conditions-file", type=Path, default=None,
                    help=_CONDITIONS_FILE_HELP)  # fmt: skip
    ce.add_argument("--policy", default=None, metavar="PATH.zip",
                    help="a stable-baselines3 model as the nominal controller (default: the "
                    "scripted formation controller)")  # fmt: skip
    ce.add_argument("--quiet", action="store_true", help="no progress bar")
    ce.add_argument("--debug", action="store_true", help="show tracebacks of failures")
    _fidelity_parser(sub, fmt)
    co = sub.add_parser("conditions", help="list the conditions", formatter_class=fmt)
    co.add_argument("--conditions-file", type=Path, default=None, help=_CONDITIONS_FILE_HELP)
    co.add_argument("--debug", action="store_true", help="show tracebacks of failures")
    return parser


def _fidelity_parser(sub, fmt) -> None:
    """``lf-bench fidelity``: one condition on the surrogate and the camera estimator."""
    from lf_bench.conditions import DEFAULT_CONDITION
    from lf_bench.fidelity import DEFAULT_METHODS

    fi = sub.add_parser(
        "fidelity",
        help="one condition on the surrogate and on the camera estimator, compared",
        formatter_class=fmt,
    )
    add = fi.add_argument
    add("--condition", default=DEFAULT_CONDITION, help="the condition of both worlds")
    add("--calibration-runs", type=_positive_int, default=30, help="calibration runs")
    add("--trials", type=_positive_int, default=10, help="test trials per method")
    add("--methods", default=",".join(DEFAULT_METHODS), help="comma-separated methods")
    add("--certify-runs", type=_non_negative_int, default=0,
        help="certification runs per calibrated method (0: verdicts from the trials' "
        "coverage tests only)")  # fmt: skip
    add("--seed", type=_non_negative_int, default=0, help="base seed")
    add("--render-workers", type=_non_negative_int, default=None,
        help="render workers of the camera run (default: one per core; 0: in process)")  # fmt: skip
    add("--set", dest="overrides", action="append", default=[], metavar="PART.FIELD=VALUE",
        help="override a world setting of both runs after the condition's")  # fmt: skip
    add("--conditions-file", type=Path, default=None, help=_CONDITIONS_FILE_HELP)
    add("--out", type=Path, default=Path("results/fidelity"), help="output folder")
    add("--quiet", action="store_true", help="no progress bar")
    add("--debug", action="store_true", help="show tracebacks of failures")


def _fidelity(args, condition, dest) -> None:
    """``lf-bench fidelity``: one condition on both estimators, compared."""
    from lf_bench.fidelity import fidelity_config, fidelity_markdown, run_fidelity, write_fidelity

    config = fidelity_config(
        condition, args.calibration_runs, args.trials,
        tuple(m for m in args.methods.split(",") if m), args.certify_runs, args.seed,
        args.render_workers, _world(args.overrides, condition.world()),
    )  # fmt: skip
    _check_out(args.out)
    result, runs = run_fidelity(config, progress=not args.quiet)
    print(fidelity_markdown(result), flush=True)
    dest.write(lambda folder: write_fidelity(result, runs, folder))
    print(f"written to {dest.folder}/ (fidelity.json, fidelity.md, surrogate/, camera/)")


def engine_options(p, jobs_help: str) -> None:
    """``--engine``, ``--address`` and ``--jobs`` of the commands that run many protocols."""
    from perception.estimator import ENGINES

    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="where the protocols run: this machine, or a Ray cluster (one task "
                   "per calibration and per method's trials)")  # fmt: skip
    p.add_argument("--address", default=None,
                   help="the Ray cluster to join (auto, ray://host:port); default: start a "
                   "local one")  # fmt: skip
    p.add_argument("--jobs", type=_positive_int, default=min(2, os.cpu_count() or 1),
                   help=jobs_help)  # fmt: skip


def _parse_sets(items: list[str], option: str = "--set") -> dict:
    """``--set part.field=value`` options as overrides (values parsed as Python literals,
    else taken as strings: ``sensor=paper`` names a sensor preset)."""
    import ast

    parsed = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{option} expects PART.FIELD=VALUE, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        parsed[key.strip()] = value
    return parsed


def _world(items: list[str], base=None):
    """``base`` (default: the default world) with the ``--set`` overrides applied."""
    from lf_env.config import WorldConfig, override

    try:
        return override(base or WorldConfig(), _parse_sets(items))
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from None


def _extra_conditions(args) -> dict:
    from lf_bench.conditions import load_conditions

    return load_conditions(args.conditions_file) if args.conditions_file else {}


def _config(args, seed: int, condition=None, sets: bool = True):
    """The protocol of the options: on ``condition``'s world when given, then the ``--set``
    overrides (unless ``sets`` is False)."""
    from lf_bench.config import ProtocolConfig

    world = condition.world() if condition is not None else None
    if sets:
        world = _world(args.overrides, world)
    methods = tuple(m for m in args.methods.split(",") if m)
    if args.no_certify and args.certify_runs is not None:
        raise ValueError("--no-certify and --certify-runs contradict each other: give one")
    certify_runs = 0 if args.no_certify else args.certify_runs
    return ProtocolConfig(
        world=world or _world([]),
        trials=args.trials,
        calibration_runs=args.calibration_runs,
        followers=args.followers,
        seed=seed,
        methods=methods,
        thresholds=args.thresholds,
        miscoverage=args.miscoverage,
        buffer=args.buffer,
        collector=args.collector,
        calibration_iterations=args.calibration_iterations,
        safety_tol=args.safety_tol,
        **_loop_options(args, condition),
        **({} if certify_runs is None else {"certify_runs": certify_runs}),
    )


def _certify(args, condition, dest) -> int:
    """``lf-bench certify``: one calibration file, one method, N fresh runs."""
    from tqdm.auto import tqdm

    from lf_bench.certification import certify_calibration, check_certifiable
    from lf_bench.config import ProtocolConfig
    from lf_bench.outputs import publish
    from lf_env.core import World
    from safety_filters import load_calibration

    if not 0.0 < args.confidence < 1.0:
        raise ValueError(f"--confidence must be in (0, 1), got {args.confidence}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        calibration = load_calibration(args.calibration)
    follower = (calibration.source_ or {}).get("follower")
    for w in caught:  # the file's warnings, naming the method (and follower) it is for
        where = args.method + ("" if follower is None else f", follower {follower}")
        warnings.warn(f"{where}: {w.message}", w.category, stacklevel=1)
    config = ProtocolConfig(
        world=_world(args.overrides, condition.world()),
        methods=(args.method,),
        seed=args.seed,
        certify_runs=args.runs,
        certification_confidence=args.confidence,
        **_loop_options(args, condition),
    )
    check_certifiable(config, args.method, calibration)  # before --out: a usage error
    _check_out(args.out)
    steps = World(config.world_config()).horizon_steps
    with tqdm(total=steps, desc="lf-bench certify", unit="step", disable=args.quiet,
              leave=False) as bar:  # fmt: skip
        cert = certify_calibration(
            config, args.method, calibration, bar.update,
            {"calibration_file": str(args.calibration)},
        )  # fmt: skip
    calibration.set_certificate(cert)
    print(cert.summary())

    def files(tmp: Path) -> list[Path]:
        cert.save(tmp / "certificate.json")
        calibration.save(tmp / "calibration.json")
        return [tmp / "calibration.json", tmp / "certificate.json"]

    names = ("certificate.json", "calibration.json")
    dest.write(lambda folder: publish(folder, files, "certificate.json", names))
    print(f"\nwritten to {dest.folder}/ (certificate.json, calibration.json)")
    return 0


def _loop_options(args, condition) -> dict[str, Any]:
    """The :class:`~lf_bench.config.ProtocolConfig` fields that set the closed loop beside
    its world: the estimator and its render workers, the condition's name, the nominal
    policy, and the camera's render overrides and pipeline (the condition's, then
    ``--render`` and ``--pipeline``, checked here, so a bad one fails before any work)."""
    render, pipeline = _camera_options(args, condition)
    return {
        "estimator": args.estimator,
        "render_workers": args.render_workers,
        "condition": None if condition is None else condition.name,
        "pipeline": pipeline,
        "render": render,
        "policy": args.policy,
    }


def _camera_options(args, condition) -> tuple[dict, Any]:
    render = {} if condition is None else dict(condition.render)
    pipeline = None if condition is None else condition.pipeline_spec()
    if not (args.render or args.pipeline):
        return render, pipeline
    if args.estimator != "camera":
        raise ValueError("--render and --pipeline apply to --estimator camera only")
    from lf_env.bullet import RenderConfig
    from lf_env.config import override
    from perception.pipeline import PIPELINE_PRESETS

    if args.pipeline is not None:
        if args.pipeline not in PIPELINE_PRESETS:
            raise ValueError(
                f"--pipeline {args.pipeline!r}: expected one of {sorted(PIPELINE_PRESETS)}"
            )
        pipeline = args.pipeline
    render.update(_parse_sets(args.render, "--render"))
    try:
        override(RenderConfig(), render)
    except ValueError as exc:
        raise ValueError(f"--render: {exc}") from None
    return render, pipeline


def _check_out(out: Path) -> None:
    """Create ``--out`` and write a test file in it, before any work (a usage error if it
    cannot be created or written)."""
    from lf_bench.outputs import check_writable

    try:
        check_writable(out)
    except ValueError as exc:
        raise ValueError(f"--out {exc}") from None


def _run_one(args, seed: int, dest, sub: str, condition) -> dict:
    from lf_bench.report import run_reproduction

    jobs = args.jobs if args.command == "reproduce" else 1
    run = run_reproduction(_config(args, seed, condition), progress=not args.quiet, jobs=jobs)
    return _report(args, run, dest, sub)


def _report(args, run, dest, sub: str = "") -> dict:
    """Print a finished run's table, then write its outputs (into ``dest``'s ``sub``)."""
    from lf_bench.report import format_table, write_outputs

    print(format_table(run.summary), flush=True)
    paths = dest.write(lambda folder: write_outputs(run, folder, figures=not args.no_figures), sub)
    names = ", ".join(sorted({p.name for p in paths if p.suffix in (".json", ".md", ".csv")}))
    figs = [p for p in paths if p.suffix == ".png"]
    print(
        f"\nwritten to {dest.folder / sub}/ ({names}" + (f", {len(figs)} figures)" if figs else ")")
    )
    return run.summary


def _run(args) -> int:
    from lf_bench.conditions import CONDITIONS, get_condition
    from lf_bench.outputs import Destination

    extra = _extra_conditions(args)
    if args.command == "conditions":
        for c in {**CONDITIONS, **extra}.values():
            print(
                f"{c.name}\n    {c.description}\n    source: {c.source}\n"
                f"    overrides: {json.dumps(dict(c.overrides))}"
            )
        return 0
    dest = Destination(args.out)
    if args.command == "certify":
        from lf_bench.methods import MARGIN_METHODS

        if args.method not in MARGIN_METHODS:
            raise ValueError(
                f"--method {args.method!r}: expected a method with a calibration, one of "
                f"{list(MARGIN_METHODS)}"
            )
        _certify(args, get_condition(args.condition, extra), dest)
    elif args.command == "fidelity":
        _fidelity(args, get_condition(args.condition, extra), dest)
    elif args.command == "suite":
        _suite(args, extra, dest)
    else:
        _reproduce_or_sweep(args, get_condition(args.condition, extra), dest)
    dest.check()
    return 0


def _suite(args, extra: dict, dest) -> None:
    from lf_bench.conditions import CONDITIONS, get_condition
    from lf_bench.suite import cell_config, format_matrix, run_suite, write_suite

    names = (
        [n for n in args.conditions.split(",") if n] if args.conditions else [*CONDITIONS, *extra]
    )
    conds = [get_condition(n, extra) for n in names]
    if len(set(names)) != len(names):
        raise ValueError(f"--conditions must not repeat, got {names}")
    if len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds must not repeat, got {args.seeds}")
    base = _config(args, 0, None, sets=False)
    sets = _parse_sets(args.overrides)
    for c in conds:  # validates every cell's options before any work
        try:
            cell_config(base, c, 0, sets)
        except ValueError as exc:
            raise ValueError(f"--set on condition {c.name!r}: {exc}") from None
    _check_out(args.out)
    result = run_suite(
        conds, args.seeds, base, jobs=args.jobs, progress=not args.quiet, overrides=sets,
        engine=args.engine, address=args.address,
    )  # fmt: skip
    print(format_matrix(result), flush=True)
    paths = dest.write(lambda folder: write_suite(result, folder, figures=not args.no_figures))
    print(f"\nwritten to {dest.folder}/ ({', '.join(p.name for p in paths)})")


def _reproduce_or_sweep(args, condition, dest) -> None:
    seeds = args.seeds if args.command == "sweep" else [args.seed]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must not repeat, got {seeds}")
    for s in seeds:
        _config(args, s, condition)  # validates every run's options before any work
    _check_out(args.out)
    if args.command == "reproduce":
        _run_one(args, args.seed, dest, "", condition)
        return
    summaries = {}
    if args.engine == "ray":
        from lf_bench.engines import ray_protocols

        configs = [_config(args, s, condition) for s in seeds]
        for cfg, run, notes in ray_protocols(configs, args.address, args.jobs, not args.quiet):
            for message in notes:
                warnings.warn(f"seed {cfg.seed}: {message}", stacklevel=1)
            print(f"\n## seed {cfg.seed}")
            summaries[cfg.seed] = _report(args, run, dest, f"seed{cfg.seed}")
    else:
        for seed in seeds:
            print(f"\n## seed {seed}")
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                summaries[seed] = _run_one(args, seed, dest, f"seed{seed}", condition)
            for w in caught:  # each seed's warnings, naming it
                warnings.warn(f"seed {seed}: {w.message}", w.category, stacklevel=1)
    _write_sweep(summaries, dest)


#: The one line Ctrl-C prints on arrival.
INTERRUPTED = "lf-bench: interrupted, stopping; no results are half-written"


class _Interrupt:
    """Ctrl-C while a command runs: one line on arrival, then KeyboardInterrupt (which stops
    the work, its worker processes included, in the handlers on the way out)."""

    def __init__(self) -> None:
        self.arrived = False
        self._previous = None
        self._pid = os.getpid()

    def __enter__(self) -> _Interrupt:
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        # A forked worker inherits this handler: it stops as Python's default handler would,
        # the parent says so.
        if not self.arrived and os.getpid() == self._pid:
            self.arrived = True
            # Below a progress bar's line, when there is one.
            print(("\n" if sys.stderr.isatty() else "") + INTERRUPTED, file=sys.stderr, flush=True)
        raise KeyboardInterrupt

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


#: A warning attributed to a method and follower, optionally after its cell or seed.
_ATTRIBUTED = re.compile(
    r"(?:(?P<where>[^:]*?seed \d+): )?(?P<method>[a-z][a-z0-9_]*), follower (?P<follower>\d+): "
    r"(?P<text>.*)",
    re.S,
)


def _kind(text: str) -> str:
    """What a calibration warning is about, without its numbers."""
    if text.startswith("non-monotone quantiles"):
        return "non-monotone quantiles"
    if "q_hat = +inf" in text:
        return "infinite quantile in " + re.split(r" has | was ", text, maxsplit=1)[0]
    return text


def _warning_summary(caught: list) -> list[str]:
    """Warnings once per method and kind, each with how often and where it arose."""
    groups: dict[tuple[str, str, str], dict] = {}
    for w in caught:
        message = str(w.message)
        match = _ATTRIBUTED.fullmatch(message)
        method = match["method"] if match else ""
        kind = _kind(match["text"]) if match else message
        entry = groups.setdefault((method, w.category.__name__, kind), {"n": 0, "where": {}})
        entry["n"] += 1
        if match:
            where = ", ".join(v for v in (match["where"], f"follower {match['follower']}") if v)
            entry["where"][where] = None
    lines = []
    for (method, category, kind), entry in groups.items():
        where = list(entry["where"])
        shown = "; ".join(where[:4]) + (f"; {len(where) - 4} more" if len(where) > 4 else "")
        times = "once" if entry["n"] == 1 else f"{entry['n']} times"
        lines.append(
            f"  {method + ': ' if method else ''}{category}: {kind} ({times}"
            + (f": {shown})" if shown else ")")
        )
    return lines


def _print_warnings(caught: list, debug: bool) -> None:
    if not caught:
        return
    sys.stdout.flush()
    head = f"lf-bench: {len(caught)} warning{'s' if len(caught) > 1 else ''}, by method and kind"
    if debug:
        lines = [f"  {w.category.__name__}: {w.message}" for w in caught]
    else:
        lines = _warning_summary(caught)
        head += " (what they mean: the README, 'Warnings'; each in full: --debug)"
    print("\n".join([head + ":", *lines]), file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    from lf_bench.outputs import WriteError

    parser = _parser()
    args = parser.parse_args(argv)
    debug = getattr(args, "debug", False)
    with warnings.catch_warnings(record=True) as caught, _Interrupt() as interrupt:
        warnings.simplefilter("always")
        try:
            code = _run(args)
        except (ValueError, TypeError) as exc:
            if debug:
                raise
            _print_warnings(caught, debug)
            parser.exit(2, f"lf-bench: error: {exc}\n")
        except KeyboardInterrupt:
            if not interrupt.arrived:
                print(INTERRUPTED, file=sys.stderr)
            return 130
        except BrokenPipeError:  # the output's reader left (e.g. `| head`)
            sys.stderr.close()
            return 0
        except WriteError as exc:
            _print_warnings(caught, debug)
            print(f"lf-bench: failed: {exc}", file=sys.stderr)
            return 1
        except Exception as exc:  # noqa: BLE001 - one line for the user, --debug for more
            if debug:
                raise
            _print_warnings(caught, debug)
            print(f"lf-bench: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        _print_warnings(caught, debug)
    return code


def _write_sweep(summaries: dict, dest) -> None:
    """sweep.json and sweep.md: the spread over seeds per method, with each seed's validity;
    the table printed."""
    import numpy as np

    from lf_bench.metrics import validity_mark
    from lf_bench.outputs import publish

    seeds = list(summaries)
    methods = list(next(iter(summaries.values())))
    rows = {}
    for m in methods:
        per = [summaries[s][m] for s in seeds]
        rates = np.array([e["success_rate"] for e in per])
        margins = [e["mean_margin"] for e in per if e["mean_margin"] is not None]
        rows[m] = {
            "success_rates": rates.tolist(),
            "success_mean": float(rates.mean()),
            "success_min": float(rates.min()),
            "success_max": float(rates.max()),
            "mean_margin_mean": float(np.mean(margins)) if margins else None,
            "validity": [e.get("validity") for e in per],
            "marks": [validity_mark(e) for e in per],
        }
    text = _sweep_markdown(seeds, rows)
    print("\n" + text.split("\n\n", 2)[2], flush=True)

    def files(tmp: Path) -> list[Path]:
        (tmp / "sweep.md").write_text(text)
        (tmp / "sweep.json").write_text(json.dumps({"seeds": seeds, "methods": rows}, indent=2))
        return [tmp / "sweep.md", tmp / "sweep.json"]

    dest.write(lambda folder: publish(folder, files, "sweep.json", ("sweep.json", "sweep.md")))
    print(f"\nwritten to {dest.folder}/ (sweep.json, sweep.md, seed*/)")


def _sweep_markdown(seeds: list[int], rows: dict) -> str:
    """sweep.md: per method the success rate of each seed with its validity mark (as the
    suite prints them), the mean, min and max, then each calibrated method's verdicts."""
    lines = [
        "# lf-bench sweep",
        "",
        f"Seeds {', '.join(map(str, seeds))}: each a whole protocol (its own calibration runs, "
        "trials and certification runs; the seed's folder holds its summary). Beside each "
        "rate, the method's validity in that seed: ✓ certified in its own closed loop, ✗ not "
        "certified, ↓ its test-trial coverage significantly below target in some group "
        "(one-sided binomial test, p < 0.01).",
        "",
        "| method | success per seed | mean | min | max |",
        "|---|---|---|---|---|",
    ]
    for m, r in rows.items():
        per = ", ".join(
            f"{v:.2f}{' ' + mark if mark else ''}"
            for v, mark in zip(r["success_rates"], r["marks"], strict=True)
        )
        stats = f"{r['success_mean']:.2f} | {r['success_min']:.2f} | {r['success_max']:.2f}"
        lines.append(f"| {m} | {per} | {stats} |")
    verdicts = []
    for m, r in rows.items():
        if all(v is None for v in r["validity"]):
            continue
        by: dict[str, list[str]] = {}
        for seed, verdict in zip(seeds, r["validity"], strict=True):
            by.setdefault(verdict or "no calibration", []).append(str(seed))
        verdicts.append(
            f"- `{m}`: "
            + "; ".join(
                f"**{v}** (seed{'s' if len(s) > 1 else ''} {', '.join(s)})" for v, s in by.items()
            )
        )
    if verdicts:
        lines += ["", "Validity per seed:", "", *verdicts]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
