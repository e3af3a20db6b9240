"""Per-trial and per-method metrics of a reproduction run (docs/conventions.md §7 and §8)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lf_env.geometry import wrap_angle
from lf_env.safe_set import barriers_and_min, risk_group
from safety_filters import GlobalCP, RiskAwareMondrianCP
from safety_filters.conformal import MarginSource
from safety_filters.conformal.ranks import binomial_cdf
from safety_filters.shield import FALLBACKS

__all__ = [
    "CAUSES",
    "COVERAGE_TEST_LEVEL",
    "TrialTable",
    "coverage_test",
    "group_labels",
    "guarantee_line",
    "summarise",
    "trial_table",
    "validity_mark",
    "validity_verdict",
    "wilson_interval",
]

#: Why a trial failed (its first failure), in table order.
CAUSES = (
    "violation", "infeasible", "no_certificate", "estimate_lost", "broadcast_lost", "bad_input"
)  # fmt: skip
#: A group's coverage on the test trials is "significantly below target" at this p-value of
#: the one-sided binomial test.
COVERAGE_TEST_LEVEL = 0.01
#: The shield's fallback causes are failure causes of the same names.
_FALLBACK_CAUSE = {i: name for i, name in enumerate(FALLBACKS) if i}


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score 95 % interval of a binomial proportion (well behaved at 0 and 1)."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 (k = n) the lower (upper) end is exactly 0 (1); rounding must not move it.
    lo = 0.0 if successes == 0 else min(p, centre - half)
    hi = 1.0 if successes == n else max(p, centre + half)
    return (lo, hi)


@dataclass
class TrialTable:
    """One row per trial (and follower-aggregated).

    Attributes:
        method: ``[K]`` method of each trial.
        seed: ``[K]`` world seed.
        success: ``[K]`` no true violation and a feasible QP at every step.
        cause: ``[K]`` first failure cause (``"none"`` on success).
        fail_time_s: ``[K]`` time of the failure (NaN on success).
        e_l: ``[K]`` mean |L - L_d| over the horizon (all followers).
        e_alpha: ``[K]`` mean |wrap(alpha - alpha_d)|.
        mean_margin: ``[K]`` mean q~ over the steps filtered (NaN without a filter).
        min_h: ``[K]`` smallest true h over the trial (up to its failure).
        mean_intervention: ``[K]`` mean |u - u_nom| over the steps filtered (NaN without a
            filter).
    """

    method: np.ndarray
    seed: np.ndarray
    success: np.ndarray
    cause: np.ndarray
    fail_time_s: np.ndarray
    e_l: np.ndarray
    e_alpha: np.ndarray
    mean_margin: np.ndarray
    min_h: np.ndarray
    mean_intervention: np.ndarray

    def rows(self) -> list[dict]:
        """The table as a list of dicts (for CSV)."""
        names = list(self.__dataclass_fields__)
        return [{k: _py(getattr(self, k)[i]) for k in names} for i in range(len(self.method))]


def _py(value):
    if isinstance(value, np.generic):
        return value.item()
    return value


def trial_table(rollout, row_methods, seeds) -> TrialTable:
    """Per-trial metrics from a test rollout.

    A trial's metrics are reductions over its own steps alone, each a sum along one
    contiguous row of time, so they are the same bit for bit whatever else is in the batch.
    The trials are read :data:`_BLOCK_ROWS` at a time, so the temporaries stay small.
    """
    r = rollout
    bsz = r.num_rows
    names = ("e_l", "e_alpha", "mean_margin", "min_h", "mean_intervention")
    columns = {name: np.empty(bsz) for name in names}
    causes = []
    for start in range(0, bsz, _BLOCK_ROWS):
        block = r.take(range(start, min(start + _BLOCK_ROWS, bsz)))
        for name, values in zip(names, _trial_metrics(block), strict=True):
            columns[name][start : start + block.num_rows] = values
        causes += _causes(block)
    success = ~(r.violated | r.infeasible)
    fail_t = np.where(success, np.nan, r.fail_step * r.dt_s)
    return TrialTable(
        np.asarray(row_methods), np.asarray(seeds), success, np.asarray(causes), fail_t,
        *columns.values(),
    )  # fmt: skip


#: Trials per block of :func:`trial_table`.
_BLOCK_ROWS = 256


def _trial_metrics(r) -> tuple[np.ndarray, ...]:
    """``(e_l, e_alpha, mean_margin, min_h, mean_intervention)`` ``[k]`` of the trials of a
    rollout (see :class:`TrialTable`), each trial's from its own steps up to its failure."""
    x = np.moveaxis(r.x_true, 0, 1)  # [k, T+1, N, 3]
    setpoint = np.moveaxis(r.setpoint, 0, 1)[:, :, None, :]  # [k, T+1, 1, 2]
    steps = x.shape[1]
    upto = np.arange(steps)[None, :] <= np.minimum(r.fail_step, steps - 1)[:, None]
    e_l = np.abs(x[..., 0] - setpoint[..., 0]).mean(-1)  # [k, T+1]
    e_a = np.abs(wrap_angle(x[..., 1] - setpoint[..., 1])).mean(-1)
    h = barriers_and_min(x, r.safe_set, check_values=False)[1].min(-1)
    margin = np.moveaxis(r.margin, 0, 1)  # [k, T+1, N]
    with np.errstate(invalid="ignore"):
        margin = np.where(np.isfinite(margin), margin, np.nan).mean(-1)
    filtered = (np.moveaxis(r.fallback, 0, 1) >= 0) & upto[..., None]  # [k, T+1, N]
    intervention = np.where(filtered, np.moveaxis(r.intervention, 0, 1), 0.0)
    n_filtered = filtered.sum(axis=(1, 2))
    mean_intervention = np.where(
        n_filtered > 0, _row_sums(intervention) / np.maximum(n_filtered, 1), np.nan
    )
    return (
        _row_nanmean(np.where(upto, e_l, np.nan)),
        _row_nanmean(np.where(upto, e_a, np.nan)),
        _row_nanmean(np.where(upto, margin, np.nan)),
        np.nanmin(np.where(upto, h, np.nan), axis=1),
        mean_intervention,
    )


def _causes(r) -> list[str]:
    """Each trial's first failure cause (``"none"`` on success): a true violation, else the
    shield's fallback at the failing step (``"infeasible"`` when it names none)."""
    steps = r.num_steps
    causes = []
    for b in range(r.num_rows):
        if not (r.violated[b] or r.infeasible[b]):
            causes.append("none")
            continue
        cause = "violation" if r.violated[b] else "infeasible"
        if not r.violated[b]:
            for code in r.fallback[min(int(r.fail_step[b]), steps - 1), b]:
                cause = _FALLBACK_CAUSE.get(int(code), cause)
        causes.append(cause)
    return causes


def _row_sums(values: np.ndarray) -> np.ndarray:
    """``[k]`` each row's sum over its other axes, along one contiguous row (numpy's
    pairwise summation, the same for a row whatever the other rows)."""
    return np.ascontiguousarray(values).reshape(values.shape[0], -1).sum(axis=1)


def _row_nanmean(values: np.ndarray) -> np.ndarray:
    """``[k]`` each row's mean over its values that are not NaN (NaN where there are none)."""
    counted = ~np.isnan(values)
    n = counted.reshape(values.shape[0], -1).sum(axis=1)
    return np.where(n > 0, _row_sums(np.where(counted, values, 0.0)) / np.maximum(n, 1), np.nan)


def summarise(
    table: TrialTable,
    rollout,
    row_methods,
    margins: dict[str, list[MarginSource]],
    thresholds: tuple[float, ...],
    miscoverage: dict[str, tuple[float, ...]],
) -> dict[str, dict]:
    """Per-method summary (the ``methods`` part of summary.json).

    Tracking errors are over the SUCCESSFUL trials only (survivorship bias, as the paper).
    Coverage: per risk group of h(x_hat), the share of the method's test trajectories (cut at
    their first true violation, like the calibration data) visiting the group whose
    trajectory-level score stays within the method's bound for that group.
    """
    out: dict[str, dict] = {}
    methods = list(dict.fromkeys(row_methods))
    row_methods = np.asarray(row_methods)
    n_groups = len(thresholds) + 1
    for method in methods:
        rows = np.flatnonzero(row_methods == method)
        sel = table.method == method
        n = int(sel.sum())
        succ = table.success[sel]
        k = int(succ.sum())
        causes = {c: int((table.cause[sel] == c).sum()) for c in CAUSES}
        ok = sel & table.success
        entry = {
            "trials": n,
            "success_rate": k / n,
            "success_ci95": list(wilson_interval(k, n)),
            "violation_rate": causes["violation"] / n,
            "infeasible_rate": causes["infeasible"] / n,
            "failure_causes": causes,
            "e_L_mean": _stat(np.mean, table.e_l[ok]),
            "e_L_std": _stat(np.std, table.e_l[ok]),
            "e_alpha_mean": _stat(np.mean, table.e_alpha[ok]),
            "e_alpha_std": _stat(np.std, table.e_alpha[ok]),
            "mean_margin": _stat(np.nanmean, table.mean_margin[sel]),
            "mean_intervention": _stat(np.nanmean, table.mean_intervention[sel]),
            "coverage_by_group": None,
            "union_bound": None,
            "fallback_steps": _fallback_steps(rollout, rows),
        }
        srcs = margins.get(method)
        if srcs is not None:
            entry["coverage_by_group"] = _coverage(rollout, rows, srcs, thresholds, n_groups)
        if method in miscoverage:
            deltas = miscoverage[method]
            # A trial is safe only if every follower is: the bound of a chain sums the
            # miscoverage of every group each follower visits (Theorem 1 per follower plus
            # a union bound over followers).
            total = np.zeros(rows.size)
            for i in range(rollout.num_followers):
                visited = _visited_groups(rollout, rows, i, thresholds, n_groups)  # [R, k]
                per_follower = np.zeros(rows.size)
                for g in range(n_groups):
                    per_follower = per_follower + np.where(visited[g], deltas[g], 0.0)
                total = total + per_follower
            bounds = 1.0 - total
            entry["union_bound"] = float(np.mean(bounds))
        out[method] = entry
    return out


def _visited_groups(rollout, rows, follower: int, thresholds, n_groups: int) -> np.ndarray:
    """``[R, k]`` whether each row's cut estimate trajectory of one follower visits each
    risk group of h(x_hat) (cut at its first true violation, as the calibration data)."""
    part = rollout.take(rows)
    ends = part.cut_ends(range(part.num_rows), follower)
    x_hat = part.x_hat[:, :, follower]  # [T+1, k, 3]
    h_hat = barriers_and_min(x_hat, rollout.safe_set, check_values=False)[1]
    groups = risk_group(h_hat, thresholds, check_values=False)  # [T+1, k]
    kept = np.arange(groups.shape[0])[:, None] < ends[None, :]
    return np.stack([((groups == g) & kept).any(axis=0) for g in range(n_groups)])


def _fallback_steps(rollout, rows) -> dict[str, int]:
    """Follower-steps of the rows by the shield's fallback (``none`` excluded), while live;
    ``estimate_held``: steps filtered on a held (invalid) estimate."""
    part = rollout.take(rows)
    code = part.fallback  # [T+1, k, N], -1 where not filtered
    live = part.alive[:, :, None] & (code >= 0)
    out = {name: int(((code == i) & live).sum()) for i, name in enumerate(FALLBACKS) if i}
    out["estimate_held"] = int((live & ~part.valid).sum())
    return out


def _stat(reduce, values: np.ndarray) -> float | None:
    """``reduce(values)`` over the finite values as a float; None when there are none."""
    values = values[np.isfinite(values)]
    return float(reduce(values)) if values.size else None


def _coverage(rollout, rows, srcs, thresholds, n_groups) -> list[dict]:
    """Per follower and group: visits, covered, rate (see :func:`summarise`).

    A trajectory visiting group r is covered there when its trajectory-level score in r,
    with the score its calibration was fitted with, is within the group's bound (every
    barrier's error within its margin, for a margin per barrier).
    """
    from lf_env.model import LeaderFollowerModel
    from safety_filters import BarrierScore, PerBarrierMondrianCP
    from safety_filters.conformal import trajectory_scores

    model = LeaderFollowerModel(safe_set_config=rollout.safe_set)
    barrier_score = BarrierScore(model.barriers, model.lipschitz)

    def risk_fn(x_hat):
        return barriers_and_min(x_hat, model.safe_set, check_values=False)[1]

    result = []
    for i, src in enumerate(srcs):
        trues, ests = rollout.cut_pairs(rows, i)
        ests = [xh for x, xh in zip(trues, ests, strict=True) if len(x)]
        trues = [x for x in trues if len(x)]
        score = barrier_score if getattr(src, "score_", "norm") == "barrier" else None
        if isinstance(src, PerBarrierMondrianCP):
            cov = src.coverage(trues, ests, risk_fn, score=barrier_score)
            visits, covered = cov["visits"], cov["covered"]
        elif isinstance(src, RiskAwareMondrianCP):
            cov = src.coverage(trues, ests, risk_fn, score=score)
            visits, covered = cov["visits"], cov["covered"]
        else:
            bound = float(src.quantile_) if isinstance(src, GlobalCP) else 0.0
            per_group = trajectory_scores(trues, ests, thresholds, risk_fn, score=score)
            visits = np.array([s.size for s in per_group])
            covered = np.array([int((s <= bound).sum()) for s in per_group])
        rate = [int(c) / int(v) if v else None for c, v in zip(covered, visits, strict=True)]
        result.append(
            {
                "follower": i + 1,
                "visits": [int(v) for v in visits],
                "covered": [int(c) for c in covered],
                "rate": rate,
            }
        )
    return result


def coverage_test(group: int, label: str, n: int, covered: int, target: float) -> dict:
    """One group's one-sided binomial coverage test on the test trials: ``n`` trials
    visiting the group, ``covered`` of them, ``p_value = P(Binomial(n, target) <= covered)``
    (the probability of so few covered trials if the coverage met its target; None for
    n = 0) and ``below`` when it is under :data:`COVERAGE_TEST_LEVEL`."""
    p = binomial_cdf(covered, n, target) if n else None
    return {
        "group": int(group), "label": label, "n": int(n), "covered": int(covered),
        "target": float(target), "p_value": p,
        "below": p is not None and p < COVERAGE_TEST_LEVEL,
    }  # fmt: skip


def validity_mark(entry: dict) -> str:
    """A method's validity as a mark: "✓" certified, "✗" not certified, "" without a
    certificate; then "↓" when its test-trial coverage is significantly below target in
    some group (:func:`coverage_tests`)."""
    mark = {True: "✓", False: "✗", None: ""}[entry.get("certified")]
    tests = entry.get("coverage_test") or []
    if any(t["below"] for follower in tests for t in follower):
        mark += "↓"
    return mark


def _below(entry: dict) -> list[str]:
    """The groups (with the follower, in a chain) whose test-trial coverage is below target."""
    tests = entry.get("coverage_test") or []
    chain = len(tests) > 1
    return [
        f"{t['group']}{f' of follower {i + 1}' if chain else ''} ({t['label']}: "
        f"{t['covered']}/{t['n']} covered, target {t['target']:.2f}, p = {t['p_value']:.2g})"
        for i, follower in enumerate(tests)
        for t in follower
        if t["below"]
    ]


def validity_verdict(entry: dict) -> str | None:
    """A calibrated method's verdict, the one that may stand beside its union bound:
    "not valid here (coverage below target in group ...)" when its test-trial coverage is
    significantly below target somewhere, else "certified" or "not certified" by its
    certificate, else "unchecked" (no certificate); None without a calibration."""
    if entry.get("coverage_test") is None:
        return None
    below = _below(entry)
    if below:
        return "not valid here (coverage below target in group " + "; ".join(below) + ")"
    return {True: "certified", False: "not certified", None: "unchecked"}[entry.get("certified")]


def guarantee_line(method: str, entry: dict) -> str | None:
    """A calibrated method's guarantee as one Markdown line, its verdict first: the union
    bound it states, what its certificates and the trials show. A bound never stands
    without its verdict (:func:`validity_verdict`). ``entry`` is a summary entry of one
    protocol or of the suite (certificates over every seed and follower); None without a
    calibration."""
    verdict = entry.get("validity")
    if verdict is None:
        return None
    text = f"- `{method}`: **{verdict}**: union bound {entry['stated_bound']:.2f}"
    certs = entry.get("certificate") or []
    if certs:
        bounds = sorted(c["union_bound"] for c in certs)
        spread = f"{bounds[0]:.3f}" + ("" if len(bounds) == 1 else f" to {bounds[-1]:.3f}")
        plural = "s" if len(certs) > 1 else ""
        text += (
            f"; certificate{plural} on {certs[0]['runs']} fresh runs, each group at confidence "
            f"{certs[0]['confidence']:g}: bound from the runs {spread} (confidence "
            f"{certs[0]['union_bound_confidence']:g})"
        )
        failed = list(
            dict.fromkeys(
                f"group {g['group']}: {g['reason']}"
                for c in certs
                for g in c["groups"]
                if not g["certified"]
            )
        )
        if failed:
            text += "; not certified: " + "; ".join(failed[:3]) + (" ..." if failed[3:] else "")
    records = entry.get("certification")
    for record in [records] if isinstance(records, dict) else records or []:
        text += (
            f"; {record['summary']} after {record['find_iterations']} find iterations "
            f"({record['runs']} runs)"
        )
    safety = entry.get("safety_rate", 1.0 - entry.get("violation_rate", 0.0))
    return text + f"; empirical safety rate {safety:.2f}, success rate {entry['success_rate']:.2f}."


def group_labels(n_groups: int) -> list[str]:
    """The risk groups' names, from the highest risk: high, medium, low for the paper's three
    groups, "all steps" for one group (a global bound), "group r" otherwise."""
    if n_groups == 1:
        return ["all steps"]
    return ["high", "medium", "low"] if n_groups == 3 else [f"group {r}" for r in range(n_groups)]
