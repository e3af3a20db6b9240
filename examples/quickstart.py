"""Quickstart: calibrate risk-aware Mondrian CP on logged rollouts, then shield the nominal
formation controller and compare it with the unshielded one.

    python examples/quickstart.py [--runs 120] [--episodes 20]

One Gymnasium env, one episode at a time: about 3 minutes here with the defaults (2 for the
calibration runs, 1 for the test episodes; progress bars show both). lf-bench does the same
on the batched world in seconds.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import lf_env  # noqa: F401  (registers LeaderFollower-v0)
from lf_env import FormationController, LeaderFollowerModel, paper
from safety_filters import RiskAwareMondrianCP, SafetyFilterWrapper, collect_calibration_data

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402


def evaluate(env, policy, episodes, seed, label="", quiet=False):
    """Fraction of ``episodes`` laps that stay safe to the horizon."""
    safe = 0
    for k in tqdm(range(episodes), desc=label, unit="lap", disable=quiet, leave=False):
        obs, _ = env.reset(seed=seed + k)
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs))
            if terminated or truncated:
                break
        safe += bool(truncated and info["safe"])
    return safe / episodes


def main(argv=None):
    parser = _cli.parser(__doc__)
    parser.add_argument(
        "--runs",
        type=_cli.positive_int,
        default=120,
        help="calibration runs (>= 99 for a finite high-risk quantile at delta = 0.01)",
    )
    parser.add_argument(
        "--episodes", type=_cli.positive_int, default=20, help="test episodes per method"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    _cli.one_line_warnings("quickstart")
    print(
        f"logging {args.runs} calibration runs of the formation controller under the "
        "nominal CBF shield",
        flush=True,
    )

    collector = SafetyFilterWrapper(gym.make("lf_env:LeaderFollower-v0"), method="nominal")
    config = collector.unwrapped.config
    policy = FormationController.from_config(config)  # the world's camera offset and gains
    model = LeaderFollowerModel.from_config(config)
    trues, ests = collect_calibration_data(
        collector, policy, args.runs, seed=10_000, progress=not args.quiet
    )
    collector.close()
    cp = RiskAwareMondrianCP(**paper.RISK_AWARE)  # tau, delta, epsilon of the paper
    cp.fit(trues, ests, risk_fn=lambda xh: model.barriers(xh).min(-1))
    print("risk-aware quantiles (high, medium, low risk):", np.round(cp.quantiles_, 3))
    for method, cal in (("no_filter", None), ("nominal", None), ("risk_aware", cp)):
        env = SafetyFilterWrapper(
            gym.make("lf_env:LeaderFollower-v0"), method=method, calibration=cal
        )
        rate = evaluate(env, policy, args.episodes, seed=0, label=method, quiet=args.quiet)
        env.close()
        print(f"{method:10s} safe episodes: {rate:.2f}", flush=True)


if __name__ == "__main__":
    main()
