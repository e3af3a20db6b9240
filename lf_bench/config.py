"""The configuration of a reproduction run: sizes, calibration settings, world and estimator.

:class:`ProtocolConfig` is what :mod:`lf_bench.rollout`, :mod:`lf_bench.protocol` and the CLI
share; it lives below them so that none of them imports another for it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from lf_bench.methods import ALL_METHODS
from lf_bench.policy import check_policy
from lf_env import paper
from lf_env.config import WorldConfig
from lf_env.estimation import available_estimators
from perception.estimator import ENGINES

__all__ = ["COLLECTORS", "ProtocolConfig"]

COLLECTORS = ("no_filter", "nominal", "oracle")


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
        estimator: Where each follower's estimate comes from, as for the envs: a name of
            :func:`lf_env.estimation.available_estimators` other than ``"none"``.
        render_workers: Render workers of the camera estimator (None: its default,
            one per core, at most one per world; 0: in process).
        render_engine: What a render worker of the camera estimator is: ``"local"`` (a
            local process) or ``"ray"`` (a Ray actor; lf-bench's ``--engine ray`` sets it).
        condition: Name of the condition the world comes from (a label, for reports).
        pipeline: The perception pipeline of the camera estimator: a name of
            ``perception.pipeline.PIPELINE_PRESETS`` or a dict of ``PipelineConfig``
            fields (None: the default pipeline).
        render: ``{"part.field": value}`` overrides of the camera estimator's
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
    estimator: str = "surrogate"
    render_workers: int | None = None
    render_engine: str = "local"
    condition: str | None = None
    pipeline: str | dict | None = None
    render: dict = field(default_factory=dict)
    policy: str | None = None

    def __post_init__(self) -> None:
        estimators = tuple(e for e in available_estimators() if e != "none")
        if self.estimator not in estimators:
            raise ValueError(f"estimator must be one of {estimators}, got {self.estimator!r}")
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
        if self.render_engine not in ENGINES:
            raise ValueError(f"render_engine must be one of {ENGINES}, got {self.render_engine!r}")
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
