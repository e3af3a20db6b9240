"""Follower-steps per second of the batched world, unshielded and shielded, and of lf-bench.

Run as ``python benchmarks/bench_env.py [--quick]``; :func:`run` returns the numbers.

* ``env``: the native vector env (``LeaderFollowerVectorEnv``) stepping the formation
  controller at batch 1 and 10,000 worlds;
* ``shielded``: the same under ``VectorSafetyFilterWrapper(method="risk_aware")``, so the
  ratio shielded / unshielded (measured in the same run) shows the shield's cost;
* ``floor``: the irreducible numpy work of one step at 10,000 worlds, written plainly
  (two exact unicycle arcs, the relative state, four normal draws of estimate noise per
  follower and the barrier min), so ``env_over_floor`` says how close the env comes to it;
* rates are follower-steps per CPU second of this process (best of three): the machine is
  shared, and the env and the shield run on one core either way.

``benchmarks/bench_reproduce.py`` times the whole default protocol as one process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lf_env import FormationController
from lf_env.gym_env import LeaderFollowerVectorEnv
from safety_filters import RiskAwareMondrianCP, VectorSafetyFilterWrapper

CP = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.2, 0.1, 0.05], 0.12)


def _rate(env, steps: int, batch: int) -> float:
    policy = FormationController.from_config(env.unwrapped.config)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(policy(obs))
    best = 0.0
    for _ in range(3):  # best of three: the machine is shared
        t0 = time.process_time()
        for _ in range(steps):
            obs, *_ = env.step(policy(obs))
        best = max(best, steps * batch / (time.process_time() - t0))
    return best


def _floor_rate(batch: int, steps: int) -> float:
    """Follower-steps/s of the irreducible numpy work of a step (see the module docstring)."""
    rng = np.random.default_rng(0)
    poses = np.zeros((batch, 2, 3))
    poses[:, 1, 0] = -1.2
    u = np.broadcast_to([0.5, 0.2], (batch, 2, 2)).copy()
    dt, d, psi, d_min, d_max = 0.05, 0.254, 0.76, 0.3, 3.0
    two_pi = 2.0 * np.pi

    def step() -> np.ndarray:
        th, v, dth = poses[..., 2], u[..., 0], u[..., 1] * dt
        big_s = np.sin(dth) / dth
        big_c = -2.0 * np.sin(0.5 * dth) ** 2 / dth
        sin_t, cos_t, arc = np.sin(th), np.cos(th), v * dt
        poses[..., 0] += arc * (cos_t * big_s + sin_t * big_c)
        poses[..., 1] += arc * (sin_t * big_s - cos_t * big_c)
        poses[..., 2] = th + dth - two_pi * np.floor((th + dth + np.pi) / two_pi)
        lead, fol = poses[:, 0], poses[:, 1]
        dx = lead[:, 0] - fol[:, 0] - d * np.cos(fol[:, 2])
        dy = lead[:, 1] - fol[:, 1] - d * np.sin(fol[:, 2])
        beta = np.arctan2(dy, dx)
        dist = np.hypot(dx, dy)
        alpha = lead[:, 2] - beta
        alpha -= two_pi * np.floor((alpha + np.pi) / two_pi)
        phi = beta - fol[:, 2]
        phi -= two_pi * np.floor((phi + np.pi) / two_pi)
        noise = rng.standard_normal((4, batch))
        dist_hat, phi_hat = dist + 0.05 * noise[0], phi + 0.02 * noise[1]
        alpha_hat = alpha + 0.01 * (noise[2] - noise[3])
        h = np.minimum(np.minimum(dist - d_min, d_max - dist), psi - np.abs(phi))
        return h + 0.0 * (dist_hat + phi_hat + alpha_hat)

    for _ in range(3):
        step()
    best = 0.0
    for _ in range(3):
        t0 = time.process_time()
        for _ in range(steps):
            step()
        best = max(best, steps * batch / (time.process_time() - t0))
    return best


def run(quick: bool = False) -> dict:
    """Measure and return the rates (follower-steps/s) and ratios."""
    out: dict = {}
    for batch in (1, 10_000):
        steps = (200 if batch == 1 else 20) if quick else (1000 if batch == 1 else 60)
        plain = _rate(LeaderFollowerVectorEnv(num_envs=batch), steps, batch)
        shielded = _rate(
            VectorSafetyFilterWrapper(
                LeaderFollowerVectorEnv(num_envs=batch), method="risk_aware", calibration=CP
            ),
            steps,
            batch,
        )
        out[f"env_steps_per_s_b{batch}"] = plain
        out[f"shielded_steps_per_s_b{batch}"] = shielded
        out[f"shield_overhead_ratio_b{batch}"] = plain / shielded
    out["floor_steps_per_s_b10000"] = _floor_rate(10_000, 20 if quick else 60)
    out["env_over_floor_b10000"] = out["env_steps_per_s_b10000"] / out["floor_steps_per_s_b10000"]
    out["batching_speedup_shielded"] = (
        out["shielded_steps_per_s_b10000"] / out["shielded_steps_per_s_b1"]
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    res = run(quick=args.quick)
    for key, value in res.items():
        print(f"{key:40s} {value:14.2f}")
    verdicts = {
        "unshielded env at 10k worlds >= 0.30 of the floor": res["env_over_floor_b10000"] >= 0.3,
        "shielded env at 10k worlds >= 2e6 follower-steps/s or shield overhead <= 1.3x": (
            res["shielded_steps_per_s_b10000"] >= 2e6 or res["shield_overhead_ratio_b10000"] <= 1.3
        ),
    }
    print()
    for goal, met in verdicts.items():
        print(f"{goal}: {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
