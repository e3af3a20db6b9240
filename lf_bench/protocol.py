"""The paper's protocol (docs/conventions.md §8) on the batched core and the batched shield.

1. **Calibration**: ``calibration_runs`` independent runs of the closed loop under an
   explicit *data-collection* method (default ``"nominal"``: the formation controller
   filtered by the CBF on the raw estimate). Each follower's trajectory pair (x, x_hat) is
   cut where its true state first leaves the safe set: after that the leader is lost and
   the estimate no longer describes the same closed loop. Each follower gets its own
   calibration: risk-aware Mondrian CP, plain Mondrian CP (one delta), and the global
   baselines (one bound calibrated on the low-risk, or the high-risk, group only).
2. **Test**: ``trials`` fresh seeds per method, all methods in ONE batched world (a row per
   trial and method), the shield solving every row at once. A trial ends (and its row
   freezes) at its first failure: a true safety violation (``h(x) < -safety_tol``) or a
   step where the QP was not feasible.
3. Metrics and figures come from the recorded arrays (lf_bench.metrics, figures).

lf_bench is the application layer on top of all three packages; nothing in lf_env's
core imports it, so ``import lf_env`` stays free of cvxpy and torch.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from lf_bench.methods import ALL_METHODS, CLOSED_LOOP, MARGIN_METHODS, PAPER_METHODS, fit_margin
from lf_bench.policy import check_policy
from lf_bench.rollout import Rollout, rollout
from lf_env import paper
from lf_env.config import WorldConfig, replace
from lf_env.model import LeaderFollowerModel
from safety_filters import ConformalWarning
from safety_filters.conformal import MarginSource

__all__ = [
    "ALL_METHODS",
    "BACKENDS",
    "COLLECTORS",
    "PAPER_METHODS",
    "Calibrations",
    "ProtocolConfig",
    "Rollout",
    "collect",
    "fit_calibrations",
    "rollout",
]

COLLECTORS = ("no_filter", "nominal", "oracle")
#: Where the estimate comes from: the surrogate, or the camera pipeline on pybullet renders.
BACKENDS = ("fast", "pybullet")


@dataclass(frozen=True)
class ProtocolConfig:
    """Everything that defines a reproduction run (defaults = the paper's protocol).

    Attributes:
        trials: Test trials per method.
        calibration_runs: Calibration runs.
        followers: Followers in the chain (each shielded with its own calibration).
        seed: Base seed; calibration runs use ``seed * 1_000_003 + 10_000_000 + j`` and test
            trial k uses ``seed * 1_000_003 + k``, so they never share a seed.
        methods: Methods to test (subset of :data:`ALL_METHODS`).
        thresholds: Mondrian thresholds tau.
        miscoverage: Risk-aware per-group delta.
        buffer: Smooth-margin buffer epsilon.
        mondrian_miscoverage: The single delta of plain Mondrian CP.
        global_low_miscoverage: delta of the low-risk-only global bound.
        global_high_miscoverage: delta of the high-risk-only global bound.
        collector: Method that collects the calibration runs (:data:`COLLECTORS`).
        calibration_iterations: Fixed-point refinements of the calibrations (0 = the
            paper's single pass). In each, every margin method collects fresh calibration
            runs under its OWN shield with its current calibration and is refitted on those
            runs pooled with the earlier ones (the collector's included), so that the
            calibration contains trajectories of the closed loop it is tested in
            (trajectory exchangeability, Assumption 1, holds only within one closed loop).
        cbf_gain: gamma of every CBF.
        qp_backend: QP backend of the shield.
        safety_tol: A true state with h(x) >= -safety_tol counts as safe. The
            continuous-time CBF condition under a zero-order hold leaks by a sampling
            error of order 1e-4 when the state rides the boundary; 1e-3 absorbs that and
            nothing a perception error does. 0 is the strict criterion.
        world: The world's configuration (termination is handled here, so
            ``terminate_on_violation`` is ignored).
        backend: Where each follower's estimate comes from: ``"fast"`` (the world's
            ``"surrogate"`` estimator) or ``"pybullet"`` (the ``"camera"`` estimator: its
            RGB-D camera rendered at the World's poses and the real perception pipeline,
            :mod:`perception.estimator`). The same seam (:mod:`lf_env.estimation`) as the
            environments'.
        render_workers: Render workers of the camera estimator (None: its default,
            one per core, at most one per world; 0: in process).
        render_engine: What a render worker is: ``"process"`` (a local process) or
            ``"ray"`` (a Ray actor; lf-bench's ``--engine ray`` sets it on the pybullet
            backend).
        condition: Name of the condition the world comes from (a label, for reports).
        pipeline: The camera pipeline of the pybullet backend: a name of
            ``perception.pipeline.PIPELINE_PRESETS`` or a dict of ``PipelineConfig``
            fields (None: the default pipeline).
        render: ``{"part.field": value}`` overrides of the camera backend's
            ``RenderConfig``.
        policy: Path of a stable-baselines3 model (.zip) that replaces the scripted
            formation controller as every method's nominal controller (None: the scripted
            one). It must act on the envs' observation layout (:mod:`lf_bench.policy`).
    """

    trials: int = paper.TRIALS
    calibration_runs: int = paper.CALIBRATION_RUNS
    followers: int = 1
    seed: int = 0
    methods: tuple[str, ...] = ALL_METHODS
    thresholds: tuple[float, ...] = paper.RISK_THRESHOLDS
    miscoverage: tuple[float, ...] = paper.MISCOVERAGE
    buffer: float = paper.BUFFER
    mondrian_miscoverage: float = 0.10
    global_low_miscoverage: float = paper.GLOBAL_LOW_MISCOVERAGE
    global_high_miscoverage: float = paper.GLOBAL_HIGH_MISCOVERAGE
    collector: str = "nominal"
    calibration_iterations: int = 0
    cbf_gain: float = paper.CBF_GAIN
    qp_backend: str = "exact"
    safety_tol: float = 1e-3
    world: WorldConfig = field(default_factory=WorldConfig)
    backend: str = "fast"
    render_workers: int | None = None
    render_engine: str = "process"
    condition: str | None = None
    pipeline: str | dict | None = None
    render: dict = field(default_factory=dict)
    policy: str | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in ("trials", "calibration_runs", "followers"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        unknown = [m for m in self.methods if m not in ALL_METHODS]
        if unknown or not self.methods:
            raise ValueError(f"unknown methods {unknown}; expected some of {ALL_METHODS}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must not repeat, got {self.methods}")
        taus = self.thresholds
        if len(taus) < 1 or any(b <= a for a, b in zip(taus, taus[1:], strict=False)):
            raise ValueError(f"thresholds must be strictly increasing, got {taus}")
        if len(self.miscoverage) != len(taus) + 1:
            raise ValueError(
                f"miscoverage needs {len(taus) + 1} values (one per group), got {self.miscoverage}"
            )
        for name, values in (
            ("miscoverage", self.miscoverage),
            ("mondrian_miscoverage", (self.mondrian_miscoverage,)),
            ("global_low_miscoverage", (self.global_low_miscoverage,)),
            ("global_high_miscoverage", (self.global_high_miscoverage,)),
        ):
            if any(not 0.0 < d < 1.0 for d in values):
                raise ValueError(f"{name} must be in (0, 1), got {values}")
        gaps = np.diff(taus)
        if not 0.0 < self.buffer or (gaps.size and self.buffer >= gaps.min()):
            raise ValueError(
                f"buffer must be > 0 and smaller than every threshold gap {gaps.tolist()}, "
                f"got {self.buffer}"
            )
        if (
            not isinstance(self.calibration_iterations, int)
            or isinstance(self.calibration_iterations, bool)
            or self.calibration_iterations < 0
        ):
            raise ValueError(
                "calibration_iterations must be a non-negative integer, got "
                f"{self.calibration_iterations!r}"
            )
        if self.collector not in COLLECTORS:
            raise ValueError(f"collector must be one of {COLLECTORS}, got {self.collector!r}")
        if self.render_workers is not None and (
            isinstance(self.render_workers, bool)
            or not isinstance(self.render_workers, int)
            or self.render_workers < 0
        ):
            raise ValueError(
                f"render_workers must be None or an int >= 0, got {self.render_workers!r}"
            )
        if self.render_engine not in ("process", "ray"):
            raise ValueError(
                f"render_engine must be 'process' or 'ray', got {self.render_engine!r}"
            )
        if self.safety_tol < 0:
            raise ValueError(f"safety_tol must be >= 0, got {self.safety_tol}")
        if self.policy is not None:
            check_policy(self.policy)

    def world_config(self) -> WorldConfig:
        """The world of this run (its followers, no termination: rows freeze instead)."""
        return replace(self.world, num_followers=self.followers, terminate_on_violation=False)

    def calibration_seeds(self) -> list[int]:
        """Seeds of the calibration runs."""
        base = self.seed * 1_000_003 + 10_000_000
        return [base + j for j in range(self.calibration_runs)]

    def trial_seeds(self) -> list[int]:
        """Seeds of the test trials (the same for every method: paired comparison)."""
        base = self.seed * 1_000_003
        return [base + k for k in range(self.trials)]

    def to_dict(self) -> dict:
        """JSON-ready description of the run."""
        out = asdict(self)
        out["methods"] = list(self.methods)
        return out


@dataclass
class Calibrations:
    """Per-follower calibrations of every margin method, and the data they came from.

    Attributes:
        by_method: Method name -> one margin source per follower.
        data: The calibration rollout.
        pairs: Per follower, the cut (x, x_hat) trajectory pairs.
    """

    by_method: dict[str, list[MarginSource]]
    data: Rollout
    pairs: list[tuple[list[np.ndarray], list[np.ndarray]]]


def collect(config: ProtocolConfig, progress: Callable[[int], None] | None = None) -> Rollout:
    """Run the calibration runs under ``config.collector``."""
    seeds = config.calibration_seeds()
    return rollout(config, seeds, [config.collector] * len(seeds), progress=progress)


def _pairs(data: Rollout, rows, follower: int) -> tuple[list, list]:
    trues, ests = zip(*(data.cut_pairs(j, follower) for j in rows), strict=True)
    return list(trues), list(ests)


def fit_calibrations(
    config: ProtocolConfig, data: Rollout, progress: Callable[[int], None] | None = None
) -> Calibrations:
    """Fit every margin method of ``config.methods`` per follower (:mod:`lf_bench.methods`).

    The offline methods are fitted on the collector's cut calibration trajectories. A
    closed-loop method (``risk_aware_closed_loop``) then collects fresh runs under its own
    shield with its offline calibration and is refitted on those pooled with the
    collector's. With ``config.calibration_iterations`` > 0 every margin method is refined
    that many times the same way (see :class:`ProtocolConfig`); ``data`` and ``pairs`` stay
    those of the collector's runs. Warnings of the fits are re-emitted once each, naming the
    method and the follower.
    """
    model = LeaderFollowerModel.from_config(config.world_config())
    methods = [m for m in config.methods if m in MARGIN_METHODS]
    source = {"collector": config.collector, "runs": config.calibration_runs, "seed": config.seed}
    pairs = [_pairs(data, range(data.x_true.shape[1]), i) for i in range(config.followers)]
    notes: dict[tuple[str, int], list[str]] = {}

    def fit(method: str, recipe: str, trues, ests, follower: int, src: dict) -> MarginSource:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConformalWarning)
            cal = fit_margin(recipe, config, trues, ests, model, {**src, "follower": follower})
        notes[(method, follower)] = [str(w.message) for w in caught]
        return cal

    by_method: dict[str, list[MarginSource]] = {}
    for m in methods:
        recipe = CLOSED_LOOP.get(m, m)
        by_method[m] = [
            fit(m, recipe, t, e, i + 1, {**source, "iteration": 0})
            for i, (t, e) in enumerate(pairs)
        ]
    base = config.calibration_seeds()
    # Refinements pool their runs with the collector's: a shield that keeps its closed loop
    # out of the high-risk group collects no data there, and dropping the collector's runs
    # would leave that group without a certificate.
    pooled = {m: [(list(t), list(e)) for t, e in pairs] for m in methods}
    rounds = [(k, methods) for k in range(config.calibration_iterations)]
    loop = [m for m in methods if m in CLOSED_LOOP]
    if loop and not rounds:
        rounds = [(0, loop)]
    for k, refine in rounds:
        seeds = [s + (k + 1) * 1_000_000 for s in base]
        n = len(seeds)
        again = rollout(
            config, seeds * len(refine), [m for m in refine for _ in seeds], by_method, progress
        )
        for j, m in enumerate(refine):
            src = {**source, "collector": f"{config.collector} + {m}", "iteration": k + 1}
            refitted = []
            for i in range(config.followers):
                trues, ests = _pairs(again, range(j * n, (j + 1) * n), i)
                pooled[m][i][0].extend(trues)
                pooled[m][i][1].extend(ests)
                refitted.append(fit(m, CLOSED_LOOP.get(m, m), *pooled[m][i], i + 1, src))
            by_method[m] = refitted
    for (method, follower), messages in notes.items():
        for message in dict.fromkeys(messages):
            warnings.warn(f"{method}, follower {follower}: {message}", ConformalWarning, 2)
    return Calibrations(by_method, data, pairs)
