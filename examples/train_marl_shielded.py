"""Parameter-shared PPO over the PettingZoo chain: every follower an agent, each shielded
with its own calibration.

    python examples/train_marl_shielded.py [--followers 2] [--worlds 16] [--timesteps 150000]

The chain is ``leader_follower_v0.parallel_env(num_followers=N)``: follower i sees follower
i-1 through its camera (follower 1 sees the scripted leader). Each follower is shielded by
``safety_filters.ParallelSafetyFilterWrapper(method="risk_aware", calibration={agent: cal})``
with the calibration fitted on its own position in the chain (lf-bench's per-follower fit,
450 runs under the nominal shield), ``lf_env.marl.FollowersOnly`` hides the scripted leader,
and ``lf_env.sb3.pettingzoo_vec_env`` (SuperSuit's conversion) makes an SB3 VecEnv of
worlds x followers, so one PPO policy acts for every follower (parameter sharing: each
follower's observation has the same layout, its own predecessor's estimate and setpoint).

Why SuperSuit and not the native batched world: the per-follower calibrations are what the
PettingZoo wrapper offers (the batched VectorSafetyFilterWrapper takes one calibration for
all its rows, and the native vector env has one follower), so the worlds are stepped in a
Python loop: about 1,200 follower-steps per second here, 20 times fewer than the
single-follower adapter.

The reward is each follower's tracking reward plus ``--alive-bonus`` per step minus
``--intervention-penalty`` x |u - u_nom|, as in ``train_ppo_shielded.py``. Training reports
the cumulative violations and interventions (a progress bar, ``training.csv``,
``training_curves.png``); the shared policy, and the scripted controller for reference, are
then evaluated with and without the shields on ``--episodes`` fresh chains
(``evaluation.csv``; rates are per follower). The policy is saved as ``ppo_shared.zip``
(``lf-bench reproduce --followers N --policy`` takes it).

What it learns with the defaults (2 followers, 16 worlds, 151,552 follower-steps = 37 PPO
rollouts, seed 0; training took 401 s of wall time here, on 2 cores shared with other jobs):
no safety violation in training, counted from every step's ``info["cost"]``, the last step
of each episode included (0 in 151,552 follower-steps; ``tests/test_clients.py`` checks that
a violation of an episode's last step arrives through this route; the shields changed
41,041 of the actions, 27 %). Evaluated on 8 fresh chains (rates per follower), the shared
policy alone completes 10 of the 16 follower-laps (0.62; 78 % of the lap survived on
average) and all 16 under the shields, which then change 2.6 % of its actions. The
scripted controller fails every lap alone (23 % survived) and completes every one under
the shields, tracking far closer (RMS e_L 0.052 m against the policy's 0.31 m).
``lf-bench reproduce --followers 2 --policy ppo_shared.zip --trials 10`` agrees: risk_aware
succeeds in 10 of 10 trials; global_high and risk_aware_per_barrier fail all 10 on
``no_certificate``, the policy's calibration runs never visiting the high-risk group.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402


def parse_args(argv=None):
    p = _cli.parser(__doc__)
    _cli.add_rl_options(p, timesteps=151_552, worlds=16, episodes=8, what="chain",
                        out="results/marl_shielded")  # fmt: skip
    p.add_argument("--followers", type=_cli.positive_int, default=2,
                   help="followers in each chain (the agents)")  # fmt: skip
    args = p.parse_args(argv)
    _cli.check_rollouts(p, args.timesteps, args.worlds * args.n_steps * args.followers)
    _cli.check_batch_size(p, args, args.worlds * args.n_steps * args.followers)
    _cli.check_out(p, args.out)
    return p, args


def make_venv(args, worlds: int, method: str, calibrations):
    """SB3 VecEnv of ``worlds`` chains x followers, each follower under its own shield."""
    from lf_env import leader_follower_v0
    from lf_env.marl import FollowersOnly
    from lf_env.sb3 import pettingzoo_vec_env
    from safety_filters import ParallelSafetyFilterWrapper

    penv = leader_follower_v0.parallel_env(num_followers=args.followers, horizon_s=args.horizon_s)
    cal = None
    if calibrations is not None and method not in ("no_filter", "nominal", "oracle"):
        cal = {f"follower_{i + 1}": c for i, c in enumerate(calibrations)}
    shielded = ParallelSafetyFilterWrapper(penv, method=method, calibration=cal)
    return pettingzoo_vec_env(FollowersOnly(shielded), worlds)


def main(argv=None) -> int:
    parser, args = parse_args(argv)
    _cli.one_line_warnings("train_marl_shielded")
    print(
        f"parameter-shared PPO on {args.worlds} chains of {args.followers} followers, "
        f"{args.timesteps:,} follower-steps, each follower shielded ({args.method}); "
        f"results to {args.out}/",
        flush=True,
    )
    import _rl
    import torch

    from lf_env import FormationController

    torch.set_num_threads(args.torch_threads)
    try:
        cals = _rl.calibrate(
            args.method, args.calibration_runs, args.followers, args.horizon_s, args.quiet
        )
        make_venv(args, 1, args.method, cals).close()  # the calibrations fit the method
    except ValueError as exc:
        parser.error(str(exc))
    venv = make_venv(args, args.worlds, args.method, cals)
    model, log = _rl.train(venv, args, f"shared ({args.method})")
    model.save(args.out / "ppo_shared.zip")
    _rl.write_csv(args.out / "training.csv", log)
    _rl.plot(
        log,
        args.out / "training_curves.png",
        f"parameter-shared PPO, {args.followers} followers, each under {args.method}",
    )

    policies = {"scripted": FormationController(), "ppo_shared": _rl.deterministic(model)}
    print(
        f"\nevaluation on {args.episodes} fresh chain(s) per row, deterministic actions, "
        "rates per follower"
    )
    _rl.evaluate_all(
        policies,
        ("no_filter", args.method),
        lambda method: make_venv(args, args.episodes, method, cals),
        args,
    )
    print(
        f"\nwritten to {args.out}/ (training.csv, evaluation.csv, training_curves.png, "
        "ppo_shared.zip)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
