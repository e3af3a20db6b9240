"""Render one shielded episode as a GIF: what the risk-aware shield sees and does.

    python examples/render_episode.py [--out docs/figures/shielded_episode.gif]

The formation controller drives one follower through the oval track's high-risk segment
under ``SafetyFilterWrapper(method="risk_aware")`` (calibrated first on 120 runs under the
nominal shield). Each frame is the env's ``rgb_array`` top view: the robots, the camera's FOV
and range (green while the true state is safe), the leader where the estimate puts it (cyan
outline), the FOV and range tightened by the current margin (purple, dashed), and, where the
shield changed the action, the nominal and the executed action as their 1 s paths (dotted and
solid). The README's GIF is made by this command with its defaults.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _cli  # noqa: E402


def _steps(parser, option: str, seconds: float, dt: float) -> int:
    """``seconds`` as whole control steps of ``dt`` (a usage error otherwise, never a
    silent rounding)."""
    steps = round(seconds / dt)
    if abs(steps * dt - seconds) > 1e-9 * max(1.0, seconds):
        parser.error(
            f"{option} {seconds:g} is not a whole number of control steps of {dt:g} s; use "
            f"{int(seconds // dt) * dt:g} or {(int(seconds // dt) + 1) * dt:g}"
        )
    return steps


def main(argv=None) -> int:
    p = _cli.parser(__doc__)
    p.add_argument("--out", type=Path, default=Path("docs/figures/shielded_episode.gif"),
                   help="the GIF to write")  # fmt: skip
    p.add_argument("--seed", type=_cli.non_negative_int, default=3, help="the episode's seed")
    p.add_argument("--start-s", type=_cli.non_negative_float, default=28.0,
                   help="first second shown (the high-risk segment starts near 30 s)")  # fmt: skip
    p.add_argument("--seconds", type=_cli.positive_float, default=12.0, help="seconds shown")
    p.add_argument("--every", type=_cli.positive_int, default=4,
                   help="keep one step in this many (20 Hz control)")  # fmt: skip
    p.add_argument("--size", type=_cli.positive_int, default=320, help="frame size, pixels")
    p.add_argument("--episodes", type=_cli.positive_int, default=120,
                   help="calibration runs under the nominal shield")  # fmt: skip
    args = p.parse_args(argv)
    from lf_env.config import WorldConfig

    dt = WorldConfig().dt_s  # the control period of the env below
    first = _steps(p, "--start-s", args.start_s, dt)
    last = first + _steps(p, "--seconds", args.seconds, dt)
    partial = args.out.with_name(f".{args.out.name}.partial")  # written, then moved in
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        partial.write_bytes(b"")
        partial.unlink()
    except OSError as exc:
        p.error(f"--out {args.out}: {exc.strerror or exc}")
    _cli.one_line_warnings("render_episode")

    import gymnasium as gym
    from PIL import Image

    import lf_env  # noqa: F401
    from lf_env import FormationController, LeaderFollowerModel, paper
    from safety_filters import (
        RiskAwareMondrianCP,
        SafetyFilterWrapper,
        VectorSafetyFilterWrapper,
        collect_calibration_data,
    )

    venv = gym.make_vec("lf_env:LeaderFollower-v0", num_envs=args.episodes,
                        vectorization_mode="vector_entry_point")  # fmt: skip
    policy = FormationController()
    trues, ests = collect_calibration_data(
        VectorSafetyFilterWrapper(venv, method="nominal"), policy, args.episodes, seed=10_000
    )
    venv.close()
    model = LeaderFollowerModel()
    cp = RiskAwareMondrianCP(**paper.RISK_AWARE)
    cp.fit(trues, ests, risk_fn=lambda xh: model.barriers(xh).min(-1))
    env = SafetyFilterWrapper(
        gym.make("lf_env:LeaderFollower-v0", render_mode="rgb_array"), method="risk_aware",
        calibration=cp,
    )  # fmt: skip
    obs, info = env.reset(seed=args.seed)
    frames, changed = [], 0
    for t in range(last):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if t >= first:
            changed += int(info["shield_intervention"] > 1e-6)
            if (t - first) % args.every == 0:
                image = Image.fromarray(env.render()).resize((args.size, args.size))
                frames.append(image.quantize(colors=64, method=Image.Quantize.MEDIANCUT))
        if terminated or truncated:
            break
    env.close()
    if not frames:
        p.exit(1, f"render_episode: the episode ended at {(t + 1) * dt:g} s, before --start-s "
               f"{args.start_s:g}: no frame to show\n")  # fmt: skip
    frames[0].save(
        partial, format="GIF", save_all=True, append_images=frames[1:],
        duration=round(1000 * dt * args.every), loop=0, optimize=True,
    )  # fmt: skip
    partial.replace(args.out)  # a complete GIF or none
    size_kb = args.out.stat().st_size / 1000
    print(
        f"{args.out}: {len(frames)} frames, {size_kb:.0f} kB; the shield changed {changed} of "
        f"the {min(last, t + 1) - first} actions shown"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
