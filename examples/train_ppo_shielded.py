"""Train PPO with and without the conformal CBF shield, and show what the shield does.

    python examples/train_ppo_shielded.py [--timesteps 300000] [--worlds 64] [--method risk_aware]

Two stable-baselines3 PPO agents learn formation keeping on the native batched world
(``lf_env.sb3.SB3VecEnv`` over ``LeaderFollowerVectorEnv``: 64 worlds in one batched step),
one unshielded and one through ``VectorSafetyFilterWrapper(method="risk_aware")``. The
risk-aware calibration is fitted first, as lf-bench fits it (450 runs under the nominal
shield, a few seconds), unless ``--calibration`` names a file (``lf-bench reproduce`` writes
one). The training reward is the env's tracking reward -(e_L^2 + e_alpha^2), plus
``--alive-bonus`` 1.0 per step (the first true violation ends an episode, and ending early
must not pay), minus ``--intervention-penalty`` 1.0 x |u - u_nom| (so the shielded agent
learns to need the shield less).

Training reports, per rollout: the cumulative safety violations (``info["cost"]``), the
interventions (steps where the shield changed the action), the episodes and the success
rate (a whole lap without a violation) of recent episodes. Then each agent, and the scripted
formation controller for reference, is evaluated with deterministic actions on ``--episodes``
fresh laps, without and with the shield: success rate, fraction of the lap survived, RMS
tracking errors, return (the env's reward), intervention rate. ``--out`` gets
``training.csv``, ``evaluation.csv``, ``training_curves.png`` and the two policies
(``ppo_unshielded.zip``, ``ppo_shielded.zip``: ``lf-bench reproduce --policy`` takes them).

What it learns with the defaults (seed 0; 1 min 45 s here on 2 shared cores, seed 1 gives
the same picture). A policy that cannot act yet loses the leader within seconds: the
unshielded agent's first episodes last 65 of the lap's 1,162 steps. It learns by failing,
with 1,090 safety violations in its 303,104 training steps (984 for seed 1), and its
deterministic policy then completes all 64 evaluation laps on its own. The shielded agent
(risk-aware CBF) learns the same without a single violation (0 in 303,104 steps; the shield
changed 71,506 of its actions, 24 %), and its policy too completes 64 of 64 laps without the
shield, which no longer needs to intervene under it. Neither tracks the formation as closely
as the scripted controller under the shield (RMS e_L 0.08 to 0.12 m against 0.056 m; the
scripted controller alone fails every lap, its high-risk setpoint lying beyond the camera's
field of view). With ``--intervention-penalty 0`` the shielded agent leans on the shield
instead: 64 of 64 laps with it (changing 47 % of its actions), none without.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402

RUNS = ("unshielded", "shielded")


def parse_args(argv=None):
    p = _cli.parser(__doc__)
    _cli.add_rl_options(p, timesteps=303_104, worlds=64, episodes=64, what="lap",
                        out="results/ppo_shielded")  # fmt: skip
    p.add_argument("--calibration", type=Path, default=None,
                   help="calibration file for --method (default: fitted here)")  # fmt: skip
    args = p.parse_args(argv)
    if args.calibration is not None and not args.calibration.is_file():
        p.error(f"--calibration {args.calibration}: no such file")
    _cli.check_rollouts(p, args.timesteps, args.worlds * args.n_steps)
    _cli.check_batch_size(p, args, args.worlds * args.n_steps)
    _cli.check_out(p, args.out)
    return p, args


def make_venv(args, worlds: int, method: str, calibration):
    """SB3 VecEnv of ``worlds`` batched worlds under ``method``'s shield (``no_filter``:
    the report only)."""
    from lf_env.gym_env import LeaderFollowerVectorEnv
    from lf_env.sb3 import SB3VecEnv
    from safety_filters import VectorSafetyFilterWrapper

    venv = LeaderFollowerVectorEnv(num_envs=worlds, horizon_s=args.horizon_s)
    cal = calibration if method not in ("no_filter", "nominal", "oracle") else None
    shielded = VectorSafetyFilterWrapper(venv, method=method, calibration=cal)
    return SB3VecEnv(shielded, info_keys=("cost", "shield_intervention", "x_true", "setpoint"))


def main(argv=None) -> int:
    parser, args = parse_args(argv)
    _cli.one_line_warnings("train_ppo_shielded")
    print(
        f"PPO on {args.worlds} batched worlds, {args.timesteps:,} steps per agent, "
        f"unshielded and shielded ({args.method}); results to {args.out}/",
        flush=True,
    )
    import _rl
    import torch

    from lf_env import FormationController
    from safety_filters import load_calibration

    torch.set_num_threads(args.torch_threads)
    try:
        if args.calibration is not None:
            calibration = load_calibration(args.calibration)
        else:
            cals = _rl.calibrate(args.method, args.calibration_runs, 1, args.horizon_s, args.quiet)
            calibration = None if cals is None else cals[0]
        make_venv(args, 1, args.method, calibration).close()  # the calibration fits the method
    except ValueError as exc:
        parser.error(str(exc))
    log, models = [], {}
    for run in RUNS:
        method = args.method if run == "shielded" else "no_filter"
        venv = make_venv(args, args.worlds, method, calibration)
        models[run], rows = _rl.train(venv, args, f"{run} ({method})")
        models[run].save(args.out / f"ppo_{run}.zip")
        log += rows
    _rl.write_csv(args.out / "training.csv", log)
    _rl.plot(
        log, args.out / "training_curves.png", f"PPO with and without the {args.method} shield"
    )

    policies = {"scripted": FormationController()}
    policies.update({f"ppo_{run}": _rl.deterministic(m) for run, m in models.items()})
    print(f"\nevaluation on {args.episodes} fresh lap(s) per row, deterministic actions")
    _rl.evaluate_all(
        policies,
        ("no_filter", args.method),
        lambda method: make_venv(args, args.episodes, method, calibration),
        args,
    )
    print(
        f"\nwritten to {args.out}/ (training.csv, evaluation.csv, training_curves.png, "
        "ppo_unshielded.zip, ppo_shielded.zip)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
