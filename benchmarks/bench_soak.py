"""Soak and fuzz: a long shielded run with every fault on, and the QP backends
against each other on random and adversarial instances.

Run as ``python benchmarks/bench_soak.py [--quick]``.

* **Soak**: 10^6 shielded follower-steps (the native vector env, 1,000 worlds x 1,000 steps,
  under ``VectorSafetyFilterWrapper(method="risk_aware")``, every fault of
  :class:`lf_env.config.FaultConfig` on, autoresets included). The resident set size after a
  warm-up of 100 steps and at the end: it must grow by less than 5 MiB; no observation,
  reward, info entry or shield report may hold a NaN.
* **Fuzz**: 10^5 QP instances, half random around the box, half adversarial (the CBF
  constraints of random estimates, nearly parallel and nearly touching rows, rows through a
  box corner, huge and tiny scales), solved by the exact backend, OSQP and Clarabel (through
  cvxpy). A feasibility-verdict disagreement counts unless the instance is on the knife's
  edge (its Chebyshev margin, by an LP, within 1e-6 of 0, where the verdict depends on the
  tolerance); the largest |u_exact - u_other| over the instances all three call feasible is
  reported. An instance a reference solver could not decide (``info["verdict"]`` False:
  CLARABEL's iteration limit or failure after a retry) is counted apart, not as a verdict,
  and must itself lie on the knife's edge.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

LO, HI = np.array([-0.5, -2.5]), np.array([2.0, 2.5])


def _rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def _nan_in(tree) -> list[str]:
    """Keys of a nested info/report dict whose numeric values hold NaN."""
    bad = []
    for key, value in tree.items():
        if isinstance(value, dict):
            bad += [f"{key}.{k}" for k in _nan_in(value)]
            continue
        arr = np.asarray(value)
        if arr.dtype.kind == "f" and np.isnan(arr).any():
            bad.append(key)
    return bad


def soak(worlds: int = 1000, steps: int = 1000) -> dict:
    from lf_env import FormationController
    from lf_env.config import FaultConfig, WorldConfig
    from lf_env.gym_env import LeaderFollowerVectorEnv
    from safety_filters import RiskAwareMondrianCP, VectorSafetyFilterWrapper
    from safety_filters.shield import FALLBACKS

    faults = FaultConfig(
        dropout_rate=0.05, dropout_mean_frames=3.0, nan_rate=0.05, imu_drift_radps=0.002,
        broadcast_delay_s=0.1, broadcast_loss_rate=0.05, broadcast_loss_mean_steps=4.0,
    )  # fmt: skip
    cp = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.2, 0.15, 0.1],
                                            0.12)  # fmt: skip
    env = VectorSafetyFilterWrapper(
        LeaderFollowerVectorEnv(worlds, WorldConfig(faults=faults)), "risk_aware", cp
    )
    policy = FormationController()
    obs, info = env.reset(seed=0)
    nan = set()
    fallbacks: dict[str, int] = {}
    t0 = time.perf_counter()
    warm = None
    for t in range(steps):
        obs, reward, term, trunc, info = env.step(policy(obs))
        if t == 100:
            gc.collect()
            warm = _rss_mib()
        if np.isnan(obs).any() or np.isnan(reward).any():
            nan.add("obs/reward")
        nan |= set(_nan_in(info))
        codes, counts = np.unique(info["shield_fallback"], return_counts=True)
        for code, c in zip(codes.tolist(), counts.tolist(), strict=True):
            fallbacks[FALLBACKS[code]] = fallbacks.get(FALLBACKS[code], 0) + c
    gc.collect()
    end = _rss_mib()
    return {
        "follower_steps": worlds * steps,
        "wall_s": time.perf_counter() - t0,
        "rss_after_warmup_mib": warm,
        "rss_end_mib": end,
        "rss_growth_mib": end - warm,
        "nan_outputs": sorted(nan),
        "fallback_steps": fallbacks,
    }


def _random(rng, n: int, m: int = 4):
    u_nom = rng.normal(0.0, 1.5, (n, 2))
    A = rng.normal(size=(n, m, 2)) * rng.lognormal(0.0, 1.0, (n, m, 1))
    anchor = rng.uniform(LO, HI, (n, 2))
    b = np.einsum("bmk,bk->bm", A, anchor) - rng.exponential(0.3, (n, m))
    bad = rng.random(n) < 0.2
    b[bad] += 4.0 * np.linalg.norm(A[bad], axis=2)
    return u_nom, A, b


def _adversarial(rng, n: int):
    """CBF constraints of random estimates, and rows built to sit on the edge."""
    from lf_env import LeaderFollowerModel
    from safety_filters import RiskAwareMondrianCP
    from safety_filters.cbf import cbf_constraints

    model = LeaderFollowerModel()
    k = n // 2
    x = np.column_stack([rng.uniform(0.25, 3.2, k), rng.uniform(-np.pi, np.pi, k),
                         rng.uniform(-0.9, 0.9, k)])  # fmt: skip
    lead = np.column_stack([rng.uniform(-0.5, 1.5, k), rng.uniform(-2, 2, k)])
    cp = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.4, 0.2, 0.1],
                                            0.12)  # fmt: skip
    con = cbf_constraints(model, x, lead, cp, 3.0)
    keep = np.isfinite(con.b).all(1)
    A1, b1 = con.A[keep], con.b[keep]
    u1 = rng.uniform(LO, HI, (len(b1), 2)) * rng.choice([1.0, 3.0], (len(b1), 1))
    m = n - len(b1)
    # Nearly parallel pairs, rows through a box corner, huge and tiny scales.
    angle = rng.uniform(0, 2 * np.pi, m)
    tilt = angle + rng.choice([1e-9, 1e-6, 1e-3, np.pi - 1e-7], m)
    corner = np.where(rng.random((m, 2)) < 0.5, LO, HI)
    a = np.stack([np.cos(angle), np.sin(angle)], -1)
    c = np.stack([np.cos(tilt), np.sin(tilt)], -1)
    off = rng.choice([0.0, 1e-12, 1e-7, -1e-7, 0.3], (m, 2))
    A2 = np.stack([a, c, -a, np.stack([-np.sin(angle), np.cos(angle)], -1)], 1)
    b2 = np.stack([(a * corner).sum(-1) + off[:, 0], (c * corner).sum(-1) + off[:, 1],
                   -(a * corner).sum(-1) - 10.0, np.full(m, -50.0)], 1)  # fmt: skip
    scale = rng.choice([1e-6, 1.0, 1e6], (m, 1))
    A2, b2 = A2 * scale[..., None], b2 * scale
    u2 = rng.normal(0.0, 2.0, (m, 2))
    return np.concatenate([u1, u2]), np.concatenate([A1, A2]), np.concatenate([b1, b2])


def _chebyshev(A: np.ndarray, b: np.ndarray) -> float:
    from scipy.optimize import linprog

    norm = np.hypot(A[:, 0], A[:, 1])
    keep = norm > 0
    if np.any(~keep & (b > 0)):
        return -float(b[~keep].max())
    An, bn = A[keep] / norm[keep, None], np.clip(b[keep] / norm[keep], -1e6, 1e6)
    rows = np.hstack((-An, np.ones((len(bn), 1))))
    bounds = [(LO[0], HI[0]), (LO[1], HI[1]), (None, 10.0)]
    res = linprog([0.0, 0.0, -1.0], A_ub=rows, b_ub=-bn, bounds=bounds, method="highs")
    return -res.fun


def fuzz(n: int = 100_000, seed: int = 0) -> dict:
    from safety_filters.qp import make_backend, solve_qp

    rng = np.random.default_rng(seed)
    u_a, A_a, b_a = _random(rng, n // 2)
    u_b, A_b, b_b = _adversarial(rng, n - n // 2)
    u_nom, A, b = (np.concatenate(p) for p in ((u_a, u_b), (A_a, A_b), (b_a, b_b)))
    out: dict = {"instances": int(len(b))}
    results = {}
    t0 = time.perf_counter()
    for name in ("exact", "osqp", "cvxpy"):
        backend = "exact" if name == "exact" else make_backend(name)
        chunks = []
        for s in range(0, len(b), 5000):
            chunks.append(solve_qp(u_nom[s:s + 5000], A[s:s + 5000], b[s:s + 5000], LO, HI,
                                   backend))  # fmt: skip
        results[name] = (
            np.concatenate([c.u for c in chunks]),
            np.concatenate([c.feasible for c in chunks]),
            np.concatenate([c.info.get("verdict", np.ones(len(c.feasible), bool))
                            for c in chunks]),
        )  # fmt: skip
        out[f"{name}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
    ref_u, ref_f, _ = results["exact"]
    for name in ("osqp", "cvxpy"):
        u, f, verdict = results[name]
        out[f"{name}_no_verdict"] = int((~verdict).sum())  # the solver could not decide
        # An undecided instance off the knife's edge would be a reference failure to report.
        out[f"{name}_no_verdict_off_knife_edge"] = sum(
            abs(_chebyshev(A[i], b[i])) > 1e-6 for i in np.flatnonzero(~verdict)
        )
        differ = np.flatnonzero((f != ref_f) & verdict)
        real = [i for i in differ if abs(_chebyshev(A[i], b[i])) > 1e-6]
        both = ref_f & f
        du = np.abs(u - ref_u).max(axis=1)
        # How far the backend's own answer leaves its rows (normalised): an iterative
        # solver stops within its tolerance, and on a sliver of a feasible set (two nearly
        # parallel rows 1e-7 apart) a point 1e-6 outside can lie far from the optimum.
        norm = np.maximum(np.hypot(A[..., 0], A[..., 1]), 1e-300)
        leave = np.max((b - np.einsum("bmk,bk->bm", A, u)) / norm, axis=1)
        exact_answer = both & (leave <= 1e-8)
        out[f"{name}_verdict_disagreements"] = len(real)
        out[f"{name}_knife_edge_disagreements"] = int(len(differ) - len(real))
        out[f"{name}_max_abs_du"] = float(du[both].max()) if both.any() else 0.0
        out[f"{name}_max_abs_du_where_its_answer_is_feasible_to_1e-8"] = (
            float(du[exact_answer].max()) if exact_answer.any() else 0.0
        )
        out[f"{name}_answers_outside_by_more_than_1e-8"] = int((both & (leave > 1e-8)).sum())
    out["feasible_fraction"] = float(ref_f.mean())
    return out


def run(quick: bool = False) -> dict:
    import warnings

    warnings.filterwarnings("ignore", category=RuntimeWarning, module="cvxpy")  # 1e6 rows
    return {
        "soak": soak(*((200, 300) if quick else (1000, 1000))),
        "fuzz": fuzz(5_000 if quick else 100_000),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    res = run(parser.parse_args().quick)
    for part, values in res.items():
        print(f"== {part}")
        for key, value in values.items():
            print(f"  {key:36s} {value}")
    s, f = res["soak"], res["fuzz"]
    ok = s["rss_growth_mib"] < 5 and not s["nan_outputs"]
    print(f"\nsoak: RSS growth < 5 MiB and no NaN: {'met' if ok else 'NOT met'}")
    ok = all(
        f[f"{name}_verdict_disagreements"] == 0 and f[f"{name}_no_verdict_off_knife_edge"] == 0
        for name in ("osqp", "cvxpy")
    )
    print(f"fuzz: zero feasibility-verdict disagreements: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
