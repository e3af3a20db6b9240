"""What the example scripts share: a parser whose --help shows every default, argument types
that say what they expected, one-line warnings and a check of the output folder.

A script imports it as ``_cli`` (its folder is on ``sys.path`` when it runs).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

__all__ = [
    "add_rl_options",
    "check_batch_size",
    "check_out",
    "check_rollouts",
    "non_negative_float",
    "non_negative_int",
    "one_line_warnings",
    "parser",
    "positive_float",
    "positive_int",
]


class _Defaults(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, unless its help already says what the default is."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        quiet = action.default is None or action.default is False
        if "default" in text or quiet or action.default == argparse.SUPPRESS:
            return text
        return super()._get_help_string(action)


def parser(doc: str) -> argparse.ArgumentParser:
    """A parser described by the first paragraph of ``doc``, defaults shown in --help."""
    return argparse.ArgumentParser(description=doc.split("\n\n")[0], formatter_class=_Defaults)


def _number(cast, label: str, ok):
    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {label}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected a {label}, got {value}")
        return value

    return parse


positive_int = _number(int, "positive integer", lambda v: v >= 1)
non_negative_int = _number(int, "non-negative integer", lambda v: v >= 0)
positive_float = _number(float, "positive number", lambda v: v > 0 and v < float("inf"))
non_negative_float = _number(float, "non-negative number", lambda v: 0 <= v < float("inf"))


def add_rl_options(p, *, timesteps: int, worlds: int, episodes: int, what: str, out: str) -> None:
    """The options of the RL examples: PPO, the shield, the reward, evaluation, output.

    ``what`` names an evaluation episode (a lap, a chain); the others are defaults.
    """
    from lf_bench.methods import ALL_METHODS

    p.add_argument(
        "--timesteps",
        type=positive_int,
        default=timesteps,
        help="PPO steps, summed over the worlds (and agents)",
    )
    p.add_argument("--worlds", type=positive_int, default=worlds, help="worlds stepped together")
    p.add_argument(
        "--n-steps", type=positive_int, default=128, help="PPO rollout length per world and agent"
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=None,
        help="PPO minibatch size, at most one rollout (default: 1024, or one rollout if that "
        "is shorter)",
    )
    p.add_argument("--n-epochs", type=positive_int, default=5, help="PPO epochs per rollout")
    p.add_argument(
        "--method",
        choices=[m for m in ALL_METHODS if m != "no_filter"],
        default="risk_aware",
        help="the shield in training and evaluation",
    )
    p.add_argument(
        "--calibration-runs",
        type=positive_int,
        default=450,
        help="runs the calibration is fitted on (per follower)",
    )
    p.add_argument(
        "--alive-bonus",
        type=non_negative_float,
        default=1.0,
        help="training reward per step survived, added to the tracking reward",
    )
    p.add_argument(
        "--intervention-penalty",
        type=non_negative_float,
        default=1.0,
        help="training reward per unit of |u - u_nom| (m/s, rad/s), subtracted",
    )
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=episodes,
        help=f"evaluation {what}s per policy and shield setting",
    )
    p.add_argument(
        "--horizon-s",
        type=positive_float,
        default=None,
        help="episode length in seconds (default: one lap, about 58 s)",
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of PPO and of the training worlds"
    )
    p.add_argument(
        "--torch-threads",
        type=positive_int,
        default=1,
        help="torch threads (the worlds are numpy; a small MLP gains little from more)",
    )
    p.add_argument("--out", type=Path, default=Path(out), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def check_rollouts(parser: argparse.ArgumentParser, timesteps: int, rollout: int) -> None:
    """PPO learns in whole rollouts of ``rollout`` steps: ``--timesteps`` must be a multiple
    (a usage error naming the nearest ones, never a silent rounding)."""
    if timesteps % rollout:
        near = sorted(
            {max(rollout, timesteps // rollout * rollout), -(-timesteps // rollout) * rollout}
        )
        parser.error(
            f"--timesteps {timesteps:,} is not a whole number of PPO rollouts of {rollout:,} "
            f"steps (--worlds x --n-steps, x the agents); use {' or '.join(f'{n:,}' for n in near)}"
            ", or change --worlds / --n-steps"
        )


def check_batch_size(parser: argparse.ArgumentParser, args, rollout: int) -> None:
    """``--batch-size`` at most one rollout of ``rollout`` steps (a usage error otherwise,
    never a silent cut); without it, 1024 or one rollout if that is shorter."""
    if args.batch_size is None:
        args.batch_size = min(1024, rollout)
    elif args.batch_size > rollout:
        parser.error(
            f"--batch-size {args.batch_size:,} is larger than one PPO rollout of {rollout:,} "
            "steps (--worlds x --n-steps, x the agents); use at most that, or more worlds"
        )


def check_out(parser: argparse.ArgumentParser, out: Path) -> None:
    """Create the output folder ``out`` now, before any work (a usage error if it can't be)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out {out}: {exc.strerror or exc}")


def one_line_warnings(prog: str) -> None:
    """Show warnings as ``prog: Category: message`` on one line of stderr."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"{prog}: {category.__name__}: {message}", file=sys.stderr)

    warnings.showwarning = show
