"""The marginal against the PAC conformal rank in the find-certify-inflate procedure.

Run as ``python benchmarks/bench_certify.py [--quick] [--reps N] [--skip-backend]``. Two
loops, each through :func:`safety_filters.in_loop.certified_calibration` (four find iterations,
five inflation steps ``DEFAULT_INFLATIONS`` at confidence 0.95, alpha spent uniformly):

* ``synthetic``: the oscillating loop of ``tests/test_certify.py`` (its group 0 is kept
  out by a large margin; groups 1 and 2 have exponential errors of a fixed scale), whose
  true exceedance rate of every calibration is known: it reports the step each rank is
  certified at and the true exceedance rates of the certified shield;
* ``fast``: the paper's condition on lf_env's native vector env (surrogate estimator,
  formation controller, ``risk_aware``), started from a calibration fitted on the nominal
  collector's runs: the step certified, the margins and the wall time.

Not part of ``run_all`` (minutes, not a speed ratio); its figures are quoted in
docs/conventions.md §11.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

RANKS = (("marginal", None), ("pac", 0.9), ("pac", 0.95))


def _summary(out, truth=None) -> dict:
    search = out.search
    entry = {
        "find_iterations": out.found.iterations,
        "find_converged": out.found.converged,
        "found_margins": out.found.calibration.quantiles_.tolist(),
        "step": search.step,
        "factor": search.factor,
        "certified_margins": None
        if search.calibration is None
        else search.calibration.quantiles_.tolist(),
        "groups": [
            [[g.visits, g.exceedances] for g in cert.groups] for cert in search.certificates
        ],
    }
    if truth is not None and search.calibration is not None:
        entry["true_exceedance"] = truth(search.calibration.quantiles_).tolist()
    return entry


def synthetic(reps: int, find_runs: int, cert_runs: int) -> dict:
    """The procedure on the synthetic oscillating loop, ``reps`` times per rank."""
    import test_certify as t

    from safety_filters.in_loop import certified_calibration

    law = t.oscillating_law()
    out: dict = {}
    for rank, pac_conf in RANKS:
        name = rank if pac_conf is None else f"{rank}_{pac_conf}"
        runs = []
        for rep in range(reps):
            base = 1_000_000 * (rep + 1)
            find = [range(base + k * find_runs, base + (k + 1) * find_runs) for k in range(4)]
            first = base + 4 * find_runs
            cert = [range(first + j * cert_runs, first + (j + 1) * cert_runs) for j in range(5)]
            res = certified_calibration(
                functools.partial(t.synthetic_run, law), t.fit_synthetic,
                t.quantiles([0.05, 0.1, 0.1]), find, cert, rank=rank,
                pac_confidence=pac_conf or 0.9, confidence=0.95,
            )  # fmt: skip
            runs.append(_summary(res, law.exceedance))
        steps = [r["step"] for r in runs]
        out[name] = {
            "certified_share": float(np.mean([s is not None for s in steps])),
            "step_counts": {str(s): steps.count(s) for s in sorted(set(steps), key=str)},
            "mean_certified_margin": np.mean(
                [r["certified_margins"] for r in runs if r["certified_margins"]], axis=0
            ).tolist(),
            "mean_true_exceedance": np.mean(
                [r["true_exceedance"] for r in runs if "true_exceedance" in r], axis=0
            ).tolist(),
        }
    return out


def fast_backend(reps: int, find_runs: int, cert_runs: int, worlds: int) -> dict:
    """The procedure with the surrogate estimator in the paper's condition, ``reps`` per rank."""
    import gymnasium as gym

    import lf_env  # noqa: F401
    from lf_env import FormationController, paper
    from safety_filters import (
        ConformalWarning,
        RiskAwareMondrianCP,
        VectorSafetyFilterWrapper,
        collect_calibration_data,
    )
    from safety_filters.closed_loop import run_closed_loop
    from safety_filters.conformal.certificate import calibration_data
    from safety_filters.in_loop import certified_calibration

    venv = gym.make_vec(
        "lf_env:LeaderFollower-v0", num_envs=worlds, vectorization_mode="vector_entry_point"
    )
    model = venv.unwrapped.control_affine_model
    policy = FormationController()

    def risk(x_hat):
        return model.barriers(x_hat).min(-1)

    def fit(runs):
        return RiskAwareMondrianCP(**paper.RISK_AWARE).fit(*calibration_data(runs), risk)

    out: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        trues, ests = collect_calibration_data(
            VectorSafetyFilterWrapper(venv, "nominal"), policy, paper.CALIBRATION_RUNS,
            seed=10_000_000,
        )  # fmt: skip
        initial = RiskAwareMondrianCP(**paper.RISK_AWARE).fit(trues, ests, risk)
        out["initial_margins"] = initial.quantiles_.tolist()
        run = functools.partial(run_closed_loop, venv, policy, "risk_aware")
        for rank, pac_conf in RANKS:
            name = rank if pac_conf is None else f"{rank}_{pac_conf}"
            results = []
            for rep in range(reps):
                base = 20_000_000 + 1_000_000 * rep
                find = [range(base + k * 10_000, base + k * 10_000 + find_runs) for k in range(4)]
                first = base + 500_000
                cert = [range(first + j * 10_000, first + j * 10_000 + cert_runs)
                        for j in range(5)]  # fmt: skip
                t0 = time.perf_counter()
                res = certified_calibration(
                    run, fit, initial, find, cert, rank=rank, pac_confidence=pac_conf or 0.9,
                    confidence=0.95, method="risk_aware",
                )  # fmt: skip
                entry = _summary(res)
                entry["wall_s"] = time.perf_counter() - t0
                entry["runs"] = res.found.iterations * find_runs + len(res.search.certificates) * (
                    cert_runs
                )
                results.append(entry)
            out[name] = results
    venv.close()
    return out


def run(quick: bool = False, reps: int | None = None, backend: bool = True) -> dict:
    """Both loops; quick: one repetition each, smaller synthetic sizes."""
    out = {"synthetic": synthetic(reps or (5 if quick else 40), 300, 600)}
    if backend:
        out["fast"] = fast_backend(reps or 1, 450, 600, 64)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (default: off)")
    parser.add_argument("--reps", type=int, default=None, help="repetitions (default: by size)")
    parser.add_argument(
        "--skip-backend", action="store_true", help="only the synthetic loop (default: off)"
    )
    args = parser.parse_args()
    t0 = time.perf_counter()
    res = run(args.quick, args.reps, not args.skip_backend)
    res["wall_s"] = time.perf_counter() - t0
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
