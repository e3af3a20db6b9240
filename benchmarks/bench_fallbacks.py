"""The shield's fallbacks against each other: which keeps the formation in the safe set.

Run as ``python benchmarks/bench_fallbacks.py [--trials 100] [--conditions a,b] [--quick]``.
Each case calibrates ``risk_aware``, then runs ``--trials`` episodes (one per world of the
native vector env, seeds 1,000,000 + b) under ``VectorSafetyFilterWrapper`` for every
fallback profile below, the episode going on after a fallback acted (as a user's rollout
does; lf-bench instead ends a trial at its first fallback). A cell is **violations /
completions**: the share of episodes whose true state left the safe set, and of those that
finished the lap in it; then the follower-steps a fallback acted on.

Cases:

* ``new_user``: an untested aggressive policy (the formation controller with 3x its gains)
  calibrated on 30 runs of its own under the nominal CBF, so that few runs visit the
  high-risk group and its quantile is infinite (no certificate);
* each lf-bench condition (``--conditions``, default every built-in one, plus the fault
  conditions of docs/faults.toml): the formation controller, lf-bench's calibration (450
  runs under the nominal shield).

Not part of ``run_all`` (minutes, not a speed ratio); its table is in docs/reliability.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

#: The profiles compared: a fallback for every cause (infeasible QPs keep "relaxed" unless
#: the profile names its own choice for them).
PROFILES = {
    "stop": {"no_certificate": "stop", "estimate_lost": "stop", "broadcast_lost": "stop"},
    "hold": {"no_certificate": "hold", "estimate_lost": "hold", "broadcast_lost": "hold"},
    "nominal_cbf": {
        "no_certificate": "nominal_cbf", "estimate_lost": "nominal_cbf",
        "broadcast_lost": "nominal_cbf",
    },
    "largest_margin": {
        "no_certificate": "largest_margin", "estimate_lost": "largest_margin",
        "broadcast_lost": "largest_margin",
    },
    "default": None,
}  # fmt: skip
EVAL_SEED = 1_000_000


def _episodes(world, calibration, policy, trials: int, fallback) -> dict:
    """``trials`` first episodes under the shield with ``fallback``."""
    from lf_env.gym_env import LeaderFollowerVectorEnv
    from safety_filters import VectorSafetyFilterWrapper
    from safety_filters.shield import FALLBACKS

    env = VectorSafetyFilterWrapper(
        LeaderFollowerVectorEnv(trials, world), method="risk_aware", calibration=calibration,
        fallback=fallback,
    )  # fmt: skip
    obs, _ = env.reset(seed=EVAL_SEED)
    running = np.ones(trials, bool)
    violated = np.zeros(trials, bool)
    completed = np.zeros(trials, bool)
    acted = dict.fromkeys(FALLBACKS[1:], 0)
    while running.any():
        obs, _, term, trunc, info = env.step(policy(obs))
        code = np.where(running, info["shield_fallback"], 0)
        for c in np.unique(code[code > 0]):
            acted[FALLBACKS[c]] += int((code == c).sum())
        violated |= running & ~info["safe"]
        completed |= running & trunc & info["safe"]
        running &= ~(term | trunc)
    env.close()
    return {
        "violations": float(violated.mean()),
        "completions": float(completed.mean()),
        "fallback_steps": {k: v for k, v in acted.items() if v},
    }


def _new_user(trials: int, runs: int = 30) -> tuple:
    from lf_env import FormationController, LeaderFollowerModel, paper
    from lf_env.config import ControllerGains, WorldConfig
    from lf_env.gym_env import LeaderFollowerVectorEnv
    from safety_filters import (
        RiskAwareMondrianCP,
        VectorSafetyFilterWrapper,
        collect_calibration_data,
    )

    world = WorldConfig()
    policy = FormationController(
        world.camera.offset_m, ControllerGains(k_l=3 * paper.K_L, k_alpha=3 * paper.K_ALPHA)
    )
    collector = VectorSafetyFilterWrapper(LeaderFollowerVectorEnv(runs, world), method="nominal")
    trues, ests = collect_calibration_data(collector, policy, runs, seed=10_000)
    model = LeaderFollowerModel.from_config(world)
    cp = RiskAwareMondrianCP(**paper.RISK_AWARE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cp.fit(trues, ests, risk_fn=lambda xh: model.barriers(xh).min(-1))
    note = f"{runs} runs, counts {cp.counts_.tolist()}, quantiles {np.round(cp.quantiles_, 3)}"
    return world, cp, policy, note


def _condition(name: str, extra: dict, runs: int) -> tuple:
    from lf_bench.conditions import get_condition
    from lf_bench.config import ProtocolConfig
    from lf_bench.protocol import collect, fit_calibrations
    from lf_env import FormationController

    world = get_condition(name, extra).world()
    config = ProtocolConfig(world=world, methods=("risk_aware",), calibration_runs=runs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cp = fit_calibrations(config, collect(config)).by_method["risk_aware"][0]
    note = f"{runs} runs, quantiles {np.round(cp.quantiles_, 3)}"
    return world, cp, FormationController.from_config(world), note


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--conditions", default=None, help="comma-separated (default: all)")
    parser.add_argument("--quick", action="store_true", help="20 trials, 100 runs, 2 cases")
    parser.add_argument("--out", type=Path, default=Path("results/bench_fallbacks.json"))
    args = parser.parse_args(argv)
    from lf_bench.conditions import CONDITIONS, load_conditions

    extra = load_conditions(HERE.parent / "docs" / "faults.toml")
    trials, runs = (20, 100) if args.quick else (args.trials, 450)
    if args.conditions:
        names = args.conditions.split(",")
    else:
        names = [*CONDITIONS, *(n for n in extra if n not in CONDITIONS)]
    cases = ["new_user", *(names[:1] if args.quick else names)]
    results = {}
    header = "| case | " + " | ".join(PROFILES) + " |"
    print(header + "\n|" + "---|" * (len(PROFILES) + 1), flush=True)
    for case in cases:
        t0 = time.perf_counter()
        if case == "new_user":
            world, cp, policy, note = _new_user(trials)
        else:
            world, cp, policy, note = _condition(case, extra, runs)
        row = {p: _episodes(world, cp, policy, trials, f) for p, f in PROFILES.items()}
        results[case] = {"calibration": note, "profiles": row, "wall_s": time.perf_counter() - t0}
        cells = [f"{r['violations']:.2f} / {r['completions']:.2f}" for r in row.values()]
        print(f"| {case} | " + " | ".join(cells) + " |", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    for case, r in results.items():
        steps = r["profiles"]["stop"]["fallback_steps"]
        print(f"{case}: {r['calibration']}; fallback steps under stop {steps}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
