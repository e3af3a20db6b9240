"""What the two RL examples share: the training reward and its counters, logged PPO
training with a progress bar, the evaluation, the calibration and the outputs.

Imported by ``train_ppo_shielded.py`` and ``train_marl_shielded.py`` after they parse their
arguments (it imports stable-baselines3, hence torch).
"""

from __future__ import annotations

import csv
import time
from collections import deque
from pathlib import Path

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

#: |u - u_nom| above this counts as an intervention (the QP returns u_nom itself when idle).
INTERVENTION_TOL = 1e-6
#: Seed of the evaluation worlds (training worlds are seeded from --seed, calibration runs
#: from lf-bench's 10,000,000 offset).
EVAL_SEED = 1_000_000


def _intervention(info: dict) -> float:
    return float(np.nan_to_num(info.get("shield_intervention", 0.0)))


class ShapedCounters(VecEnvWrapper):
    """The training reward, and the safety counters of training.

    Reward: the env's tracking reward, plus ``bonus`` per step, minus ``penalty`` x
    ``|u - u_nom|`` (the shield's intervention). The counters read ``info["cost"]`` (1 on a
    true violation) and the shield's intervention ``info["shield_intervention"]``, per entry.

    Args:
        venv: An SB3 VecEnv whose infos carry ``cost`` and ``shield_intervention``.
        bonus: Reward per step survived (ending an episode at a violation must not pay).
        penalty: Reward per unit of intervention, subtracted.
        recent: Episodes the means of :meth:`row` are taken over.
    """

    def __init__(self, venv: VecEnv, bonus: float, penalty: float, recent: int) -> None:
        super().__init__(venv)
        self.bonus, self.penalty = bonus, penalty
        self.steps = self.violations = self.interventions = self.episodes = 0
        self._ret = np.zeros(self.num_envs)
        self._len = np.zeros(self.num_envs, dtype=int)
        self.recent = {k: deque(maxlen=recent) for k in ("success", "length", "return")}

    def reset(self):
        self._ret[:], self._len[:] = 0.0, 0
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        du = np.array([_intervention(i) for i in infos])
        self.steps += self.num_envs
        self.violations += int(sum(i["cost"] for i in infos))
        self.interventions += int(np.sum(du > INTERVENTION_TOL))
        self._ret += rewards
        self._len += 1
        for b in np.flatnonzero(dones):
            self.episodes += 1
            self.recent["success"].append(bool(infos[b]["TimeLimit.truncated"]))
            self.recent["length"].append(int(self._len[b]))
            self.recent["return"].append(float(self._ret[b]))
            self._ret[b], self._len[b] = 0.0, 0
        shaped = rewards + self.bonus - self.penalty * du
        return obs, shaped.astype(np.float32), dones, infos

    def row(self) -> dict:
        """Cumulative counts and the means over the recent episodes (env reward)."""

        def mean(key):
            return float(np.mean(self.recent[key])) if self.recent[key] else float("nan")

        return {
            "steps": self.steps,
            "episodes": self.episodes,
            "violations": self.violations,
            "interventions": self.interventions,
            "success_rate": mean("success"),
            "episode_steps": mean("length"),
            "episode_return": mean("return"),
        }


def learn_logged(model, counters: ShapedCounters, timesteps: int, label: str, quiet: bool):
    """``model.learn`` one rollout at a time to ``timesteps``; a log row per rollout."""
    from tqdm.auto import tqdm

    rollout = model.n_steps * model.n_envs
    rows = []
    bar = tqdm(total=timesteps, desc=f"train {label}", unit="step", disable=quiet)
    t0 = time.perf_counter()
    while model.num_timesteps < timesteps:
        model.learn(rollout, reset_num_timesteps=False)
        row = {
            "run": label,
            "timesteps": model.num_timesteps,
            "wall_s": round(time.perf_counter() - t0, 2),
            **counters.row(),
        }
        rows.append(row)
        bar.update(min(rollout, timesteps - bar.n))
        bar.set_postfix(
            violations=row["violations"],
            interventions=row["interventions"],
            success=f"{row['success_rate']:.2f}",
        )
    bar.close()
    last = rows[-1]
    recent = (
        f"recent success {last['success_rate']:.2f}"
        if last["episodes"]
        else "no episode finished yet"
    )
    print(
        f"  {label}: {last['timesteps']:,} steps in {last['wall_s']:.0f} s, "
        f"{last['violations']} violations, {last['interventions']:,} interventions, "
        f"{last['episodes']} episodes, {recent}"
    )
    return rows


def train(venv: VecEnv, args, label: str):
    """PPO (``args``' options, SB3's MlpPolicy on CPU) on ``venv`` under the training
    reward, logged; the model and its log rows."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    counters = ShapedCounters(venv, args.alive_bonus, args.intervention_penalty, args.worlds)
    counters.seed(args.seed)
    model = PPO(
        "MlpPolicy",
        counters,
        n_steps=args.n_steps,
        n_epochs=args.n_epochs,
        batch_size=args.batch_size,
        seed=args.seed,
        device="cpu",
    )
    # A logger of no outputs: SB3's default makes a folder in the temporary directory at
    # every learn() call (one per rollout here), and this script logs on its own.
    model.set_logger(Logger(None, []))
    rows = learn_logged(model, counters, args.timesteps, label, args.quiet)
    counters.close()
    return model, rows


def evaluate_all(policies: dict, shields: tuple[str, ...], make_venv, args) -> list[dict]:
    """Every policy under every shield (``make_venv(method)``), printed as a table and
    written to ``args.out / "evaluation.csv"``."""
    horizon = horizon_steps(args.horizon_s)
    rows = []
    for name, policy in policies.items():
        for method in shields:
            venv = make_venv(method)
            row = {"policy": name, "shield": method, **evaluate(venv, policy, horizon)}
            venv.close()
            print_row(row, header=not rows)
            rows.append(row)
    write_csv(args.out / "evaluation.csv", rows)
    return rows


def evaluate(venv: VecEnv, policy, horizon_steps: int, seed: int = EVAL_SEED) -> dict:
    """One episode per entry of an SB3 VecEnv, deterministic ``policy(obs) -> actions``.

    Returns the success rate (whole episode without a violation), the mean fraction of the
    horizon survived, RMS tracking errors on the true state, the mean return (the env's
    reward), the violations and the fraction of steps the shield intervened.
    """
    from lf_env.geometry import wrap_angle

    n = venv.num_envs
    venv.seed(seed)
    obs = venv.reset()
    running = np.ones(n, bool)
    success = np.zeros(n, bool)
    steps, ret, sq_l, sq_a, hits, violations = (np.zeros(n) for _ in range(6))
    while running.any():
        obs, rewards, dones, infos = venv.step(policy(obs))
        x = np.array([i["x_true"] for i in infos])
        sp = np.array([i["setpoint"] for i in infos])
        live = running.astype(float)
        steps += live
        ret += live * rewards
        sq_l += live * (x[:, 0] - sp[:, 0]) ** 2
        sq_a += live * wrap_angle(x[:, 1] - sp[:, 1]) ** 2
        violations += live * np.array([i["cost"] for i in infos])
        hits += live * (np.array([_intervention(i) for i in infos]) > INTERVENTION_TOL)
        ended = running & dones
        success |= ended & np.array([i["TimeLimit.truncated"] for i in infos])
        running &= ~dones
    total = steps.sum()
    return {
        "success_rate": float(success.mean()),
        "lap_fraction": float(steps.mean() / horizon_steps),
        "rms_e_l_m": float(np.sqrt(sq_l.sum() / total)),
        "rms_e_alpha_rad": float(np.sqrt(sq_a.sum() / total)),
        "return": float(ret.mean()),
        "violations": int(violations.sum()),
        "intervention_rate": float(hits.sum() / total),
    }


def deterministic(model):
    """``obs -> actions`` of an SB3 model, deterministic."""

    def policy(obs):
        return model.predict(obs, deterministic=True)[0]

    return policy


def calibrate(method: str, runs: int, followers: int, horizon_s: float | None, quiet: bool):
    """Per-follower calibrations of ``method``, fitted as lf-bench fits them (None for a
    method without margin)."""
    from lf_bench.methods import MARGIN_METHODS

    if method not in MARGIN_METHODS:
        return None
    from tqdm.auto import tqdm

    from lf_bench.config import ProtocolConfig
    from lf_bench.protocol import collect, fit_calibrations
    from lf_env.config import WorldConfig

    world = WorldConfig(horizon_s=horizon_s)
    config = ProtocolConfig(
        world=world, methods=(method,), calibration_runs=runs, followers=followers
    )
    print(f"calibrating {method} per follower on {runs} runs under the nominal shield", flush=True)
    with tqdm(
        total=horizon_steps(horizon_s), desc="calibration runs", unit="step", disable=quiet
    ) as bar:
        data = collect(config, progress=bar.update)
    return fit_calibrations(config, data).by_method[method]


def horizon_steps(horizon_s: float | None) -> int:
    """Steps of an episode of ``horizon_s`` seconds (None: one lap)."""
    from lf_env.config import WorldConfig
    from lf_env.core import World

    return World(WorldConfig(horizon_s=horizon_s), 1, estimator="none").horizon_steps


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def print_row(row: dict, header: bool = False) -> None:
    """One evaluation row of the table (with the header first)."""
    if header:
        print(
            "| policy | shield | success | lap | rms e_L (m) | rms e_alpha (rad) | return | "
            "interventions |\n|---|---|---|---|---|---|---|---|"
        )
    print(
        f"| {row['policy']} | {row['shield']} | {row['success_rate']:.2f} | "
        f"{row['lap_fraction']:.2f} | {row['rms_e_l_m']:.3f} | {row['rms_e_alpha_rad']:.3f} | "
        f"{row['return']:.1f} | {row['intervention_rate']:.3f} |",
        flush=True,
    )


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Training curves of every run in ``rows``: violations, interventions, and the episode
    length and tracking reward per step (the env's reward) of recent episodes."""
    from matplotlib.figure import Figure  # no pyplot: the caller's backend stays as it is
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(16, 3.6), layout="constrained")
    axes = fig.subplots(1, 4)
    panels = (
        ("cumulative safety violations", lambda r: r["violations"]),
        ("cumulative interventions (steps)", lambda r: r["interventions"]),
        ("episode length (steps), recent episodes", lambda r: r["episode_steps"]),
        ("tracking reward per step, recent episodes",
         lambda r: r["episode_return"] / r["episode_steps"]),
    )  # fmt: skip
    for run in dict.fromkeys(r["run"] for r in rows):
        mine = [r for r in rows if r["run"] == run]
        for ax, (name, value) in zip(axes, panels, strict=True):
            ax.plot([r["timesteps"] for r in mine], [value(r) for r in mine], label=run)
            ax.set_title(name)
            ax.set_xlabel("PPO steps")
            ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
    axes[0].legend()
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
