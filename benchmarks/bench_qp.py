"""Per-solve cost of the CBF-QP backends: the exact batched kernel vs OSQP and cvxpy loops.

Run as ``python benchmarks/bench_qp.py [--quick]`` for a table, or import and call
:func:`run`, which returns the numbers as a dict for a top-level benchmark runner.

What is timed (medians of repeats, wall clock, one process):

* ``exact``: one :func:`safety_filters.qp.solve_qp` call on the whole batch, divided by the
  batch size; at batch 1, single-instance calls.
* ``osqp`` / ``cvxpy``: the same call with an :class:`~safety_filters.qp.OSQPBackend` /
  :class:`~safety_filters.qp.CvxpyBackend` built (and warmed up) beforehand. Their cost is
  linear in the batch (a Python loop), so at batch 10,000 a subset of the batch is timed
  and reported per solve.

Every timing includes input validation and row normalisation (:func:`prepare_qp`), which
all backends share. Instances come from :func:`make_instances`: m = 4 CBF-like rows whose
margin at the nominal input is random, so that the batch mixes untouched nominal inputs,
one or two active rows and a few infeasible instances (the fractions are reported). The
exact backend skips the enumeration for instances whose box-clipped nominal input is
already feasible, so it is also timed on a worst-case batch in which every instance has an
active row.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from safety_filters import qp
from safety_filters.qp.exact import solve_prepared
from safety_filters.qp.prepare import finish

U_MIN = np.array([-0.2, -2.0])  # [v m/s, omega rad/s]
U_MAX = np.array([1.2, 2.0])


def make_instances(
    rng: np.random.Generator, batch: int, m: int = 4, *, worst_case: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random CBF-QP instances for a unicycle-like input box.

    Rows are ``L_g h_ℓ`` (random directions, log-normal magnitudes) and the bound is set from
    a margin at the nominal input: ``b_ℓ = a_ℓ · u_nom − margin_ℓ ‖a_ℓ‖`` with
    ``margin ~ N(0.6, 0.5)``, and 2 % of the instances get a row pushed off the box. The
    resulting mix is about 60 % of instances whose box-clipped nominal input is feasible,
    30 % with an active row and 10 % infeasible (random rows often leave no feasible point).

    Args:
        rng: Random generator.
        batch: Number of instances ``B``.
        m: Rows per instance.
        worst_case: Make every instance need the full enumeration (row 0 violated at the
            box-clipped nominal input).

    Returns:
        ``u_nom [B, 2]``, ``A [B, m, 2]``, ``b [B, m]``.
    """
    u_nom = np.column_stack((rng.uniform(-0.1, 1.4, batch), rng.normal(0.0, 1.2, batch)))
    direction = rng.normal(size=(batch, m, 2))
    direction /= np.linalg.norm(direction, axis=2, keepdims=True)
    A = direction * rng.lognormal(0.0, 1.0, (batch, m, 1))
    norm = np.linalg.norm(A, axis=2)
    margin = rng.normal(0.6, 0.5, (batch, m))
    if worst_case:
        margin[:, 0] = -np.abs(margin[:, 0]) - 0.05
    u_ref = np.clip(u_nom, U_MIN, U_MAX) if worst_case else u_nom
    b = np.einsum("bmk,bk->bm", A, u_ref) - margin * norm
    off_box = rng.random(batch) < (0.0 if worst_case else 0.02)
    b[off_box, -1] += 5.0 * norm[off_box, -1]
    return u_nom, A, b


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _per_solve_single(
    backend: Any, data: tuple[np.ndarray, ...], calls: int, repeats: int
) -> float:
    """Median over repeats of the mean cost of ``calls`` single-instance solves, seconds."""
    u_nom, A, b = data

    def loop() -> None:
        for k in range(calls):
            qp.solve_qp(u_nom[k : k + 1], A[k : k + 1], b[k : k + 1], U_MIN, U_MAX, backend)

    return _median_time(loop, repeats) / calls


def run(quick: bool = False, *, batch: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Time every backend at batch 1 and at ``batch``; print nothing.

    Args:
        quick: Fewer repeats and smaller subsets (about 2 s instead of about 10 s).
        batch: The large batch size.
        seed: Seed of the instance generator.

    Returns:
        Per-solve times in microseconds (``*_us``), speed-up ratios, the instance mix and
        the agreement of the reference backends with the exact one on the timed subsets.
    """
    rng = np.random.default_rng(seed)
    u_nom, A, b = make_instances(rng, batch)
    worst = make_instances(rng, batch, worst_case=True)
    osqp_backend = qp.OSQPBackend()
    cvxpy_backend = qp.CvxpyBackend()
    repeats = 5 if quick else 15
    subset_osqp = 300 if quick else 1000
    subset_cvxpy = 60 if quick else 300
    singles = {"exact": 200 if quick else 1000, "osqp": 200 if quick else 1000}
    singles["cvxpy"] = 30 if quick else 100

    exact = qp.solve_qp(u_nom, A, b, U_MIN, U_MAX)
    t_exact = _median_time(lambda: qp.solve_qp(u_nom, A, b, U_MIN, U_MAX), repeats) / batch
    t_worst = _median_time(lambda: qp.solve_qp(*worst, U_MIN, U_MAX), repeats) / batch

    # Where the exact backend's time goes (same batch).
    data = qp.prepare_qp(u_nom, A, b, U_MIN, U_MAX)
    u, feasible, info = solve_prepared(data)
    t_prepare = _median_time(lambda: qp.prepare_qp(u_nom, A, b, U_MIN, U_MAX), repeats)
    t_solve = _median_time(lambda: solve_prepared(data), repeats)
    t_finish = _median_time(lambda: finish(data, u, feasible, info, 1e-6), repeats)

    def subset(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return u_nom[:n], A[:n], b[:n]

    ref_reps = 3 if quick else 5
    res_osqp = qp.solve_qp(*subset(subset_osqp), U_MIN, U_MAX, osqp_backend)
    t_osqp = (
        _median_time(
            lambda: qp.solve_qp(*subset(subset_osqp), U_MIN, U_MAX, osqp_backend), ref_reps
        )
        / subset_osqp
    )
    res_cvxpy = qp.solve_qp(*subset(subset_cvxpy), U_MIN, U_MAX, cvxpy_backend)
    t_cvxpy = (
        _median_time(
            lambda: qp.solve_qp(*subset(subset_cvxpy), U_MIN, U_MAX, cvxpy_backend), ref_reps
        )
        / subset_cvxpy
    )

    single_data = (u_nom, A, b)
    t1 = {
        "exact": _per_solve_single("exact", single_data, singles["exact"], repeats),
        "osqp": _per_solve_single(osqp_backend, single_data, singles["osqp"], ref_reps),
        "cvxpy": _per_solve_single(cvxpy_backend, single_data, singles["cvxpy"], ref_reps),
    }

    def agreement(ref: qp.QPResult, n: int) -> dict[str, float]:
        both = ref.feasible & exact.feasible[:n]
        return {
            "max_abs_du": float(np.abs(ref.u[both] - exact.u[:n][both]).max(initial=0.0)),
            "verdict_mismatches": int((ref.feasible != exact.feasible[:n]).sum()),
        }

    us = 1e6
    return {
        "machine": f"{platform.processor() or platform.machine()}, numpy {np.__version__}",
        "batch": batch,
        "m": A.shape[1],
        "quick": quick,
        "mix": {
            "nominal_feasible": float(np.mean(exact.info["candidate"] == 0)),
            "active_row": float(np.mean(exact.info["candidate"] > 0)),
            "infeasible": float(np.mean(~exact.feasible)),
        },
        "us_per_solve": {
            "exact_b1": t1["exact"] * us,
            "exact_batched": t_exact * us,
            "exact_batched_worst_case": t_worst * us,
            "osqp_b1": t1["osqp"] * us,
            "osqp_batched": t_osqp * us,
            "cvxpy_b1": t1["cvxpy"] * us,
            "cvxpy_batched": t_cvxpy * us,
        },
        "exact_stages_us_per_solve": {
            "prepare": t_prepare / batch * us,
            "solve": t_solve / batch * us,
            "finish": t_finish / batch * us,
        },
        "speedup": {
            "exact_batched_vs_cvxpy": t_cvxpy / t_exact,
            "exact_batched_vs_osqp": t_osqp / t_exact,
            "exact_worst_case_vs_cvxpy": t_cvxpy / t_worst,
            "exact_worst_case_vs_osqp": t_osqp / t_worst,
        },
        "subsets": {"osqp": subset_osqp, "cvxpy": subset_cvxpy},
        "agreement": {
            "osqp": agreement(res_osqp, subset_osqp),
            "cvxpy": agreement(res_cvxpy, subset_cvxpy),
        },
    }


def format_report(result: dict[str, Any]) -> str:
    """The table printed by the script."""
    t = result["us_per_solve"]
    batch = result["batch"]
    sub = result["subsets"]
    lines = [
        f"CBF-QP per-solve cost, m = {result['m']} rows + box ({result['machine']})",
        "instance mix: {nominal_feasible:.0%} nominal input feasible, {active_row:.0%} with an "
        "active row, {infeasible:.1%} infeasible".format(**result["mix"]),
        "",
        f"{'backend':<24}{'batch 1 [us]':>14}{f'batch {batch:,} [us]':>20}",
        f"{'exact (numba)':<24}{t['exact_b1']:>14.1f}{t['exact_batched']:>20.2f}",
        f"{'exact, worst-case mix':<24}{'':>14}{t['exact_batched_worst_case']:>20.2f}",
        f"{'osqp (loop)':<24}{t['osqp_b1']:>14.1f}{t['osqp_batched']:>20.1f}"
        f"   ({sub['osqp']} of the batch timed)",
        f"{'cvxpy (loop)':<24}{t['cvxpy_b1']:>14.1f}{t['cvxpy_batched']:>20.1f}"
        f"   ({sub['cvxpy']} of the batch timed)",
        "",
        "exact batched, per solve: prepare {prepare:.2f} us, solve {solve:.2f} us, "
        "finish {finish:.2f} us".format(**result["exact_stages_us_per_solve"]),
    ]
    s = result["speedup"]
    lines += [
        f"speed-up exact batched vs cvxpy: {s['exact_batched_vs_cvxpy']:,.0f}x (goal >= 500x); "
        f"worst-case mix {s['exact_worst_case_vs_cvxpy']:,.0f}x",
        f"speed-up exact batched vs OSQP loop: {s['exact_batched_vs_osqp']:,.0f}x (goal >= 20x); "
        f"worst-case mix {s['exact_worst_case_vs_osqp']:,.0f}x",
    ]
    for name, agree in result["agreement"].items():
        lines.append(
            f"agreement with {name} on the timed subset: max |du| = {agree['max_abs_du']:.1e}, "
            f"{agree['verdict_mismatches']} feasibility verdicts differ"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller subsets")
    parser.add_argument("--batch", type=int, default=10_000, help="large batch size")
    args = parser.parse_args()
    print(format_report(run(quick=args.quick, batch=args.batch)))


if __name__ == "__main__":
    main()
