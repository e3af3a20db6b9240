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
from safety_filters.in_loop import DEFAULT_INFLATIONS

__all__ = ["COLLECTORS", "ProtocolConfig", "camera_kwargs"]

COLLECTORS = ("no_filter", "nominal", "oracle")


@dataclass(frozen=True)
class ProtocolConfig:
    """Everything that defines a reproduction run (defaults = the paper's protocol).

    Attributes:
        trials: Test trials per method.
        calibration_runs: Calibration runs.
        followers: Followers in the chain (each shielded with its own calibration).
        seed: Base seed of the protocol's blocks of world seeds (:meth:`seed_blocks`: the
            trials, the calibration runs, the refinements, the certification runs, the
            certified methods' find and inflation steps), which never share a seed.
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
        certify_runs: Fresh runs on which every calibrated method is certified in its own
            closed loop, in the batch of the trials (0: none; the certified methods have
            their own certificates). At confidence 0.95 a group with delta = 0.01 can be
            certified only from 368 runs on (zero visits, or 368 visits without an
            exceedance), so 400 is the default (docs/benchmark.md).
        certification_confidence: 1 - alpha of every certificate (and of the certified
            methods' whole find-and-certify procedure).
        certified_find_iterations: K, the most find iterations of a certified method, each
            on ``calibration_runs`` fresh runs under its current shield.
        certified_step_runs: Fresh runs of each inflation step of a certified method. With
            alpha spent over the five steps a delta = 0.01 group needs at least 528.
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
    certify_runs: int = 400
    certification_confidence: float = 0.95
    certified_find_iterations: int = 4
    certified_step_runs: int = 600

    def __post_init__(self) -> None:
        estimators = tuple(e for e in available_estimators() if e != "none")
        if self.estimator not in estimators:
            raise ValueError(f"estimator must be one of {estimators}, got {self.estimator!r}")
        for name in (
            "trials", "calibration_runs", "followers", "certified_find_iterations",
            "certified_step_runs",
        ):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if (
            not isinstance(self.certify_runs, int)
            or isinstance(self.certify_runs, bool)
            or self.certify_runs < 0
        ):
            raise ValueError(f"certify_runs must be an integer >= 0, got {self.certify_runs!r}")
        if not 0.0 < self.certification_confidence < 1.0:
            raise ValueError(
                f"certification_confidence must be in (0, 1), got {self.certification_confidence}"
            )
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
        _check_disjoint(self.seed_blocks())

    def world_config(self) -> WorldConfig:
        """The world of this run (its followers, no termination: rows freeze instead)."""
        return replace(self.world, num_followers=self.followers, terminate_on_violation=False)

    def world_fingerprint(self) -> dict:
        """The fingerprint of this run's world (:func:`lf_env.config.world_fingerprint`),
        what every calibration it fits records: that of its world's estimator, the camera
        pipeline's provenance included, without starting it."""
        world = self.world_config()
        if self.estimator == "camera":
            from perception.analysis.provenance import camera_world_fingerprint

            kwargs = camera_kwargs(self)
            return camera_world_fingerprint(world, kwargs["pipeline"], kwargs["render_config"])
        from lf_env.core import World

        core = World(world, 1, estimator=self.estimator)
        try:
            return core.world_fingerprint
        finally:
            core.close()

    def seed_blocks(self) -> dict[str, range]:
        """Every block of world seeds the protocol may run, by name (pairwise disjoint,
        checked at construction; a row's numbers depend only on its seed and method).

        From ``base = seed * 1_000_003``: ``trials`` at ``base + k``; ``calibration`` (the
        collector's runs) at ``base + 10_000_000 + j``; ``refinement_k`` (the k-th
        calibration refinement, the closed-loop method's included) 1_000_000 further per
        round; ``certification`` (every calibrated method's certificate) at
        ``base + 30_000_000 + j``; a certified method's ``find_k`` at
        ``base + 40_000_000 + (k - 1) * 1_000_000 + j`` and ``inflation_j`` at
        ``base + 50_000_000 + (j - 1) * 1_000_000 + i``.
        """
        base = self.seed * 1_000_003
        cal = base + 10_000_000
        blocks = {
            "trials": range(base, base + self.trials),
            "calibration": range(cal, cal + self.calibration_runs),
        }
        for k in range(1, max(self.calibration_iterations, 1) + 1):
            start = cal + k * 1_000_000
            blocks[f"refinement_{k}"] = range(start, start + self.calibration_runs)
        start = base + 30_000_000
        blocks["certification"] = range(start, start + self.certify_runs)
        for k in range(1, self.certified_find_iterations + 1):
            start = base + 40_000_000 + (k - 1) * 1_000_000
            blocks[f"find_{k}"] = range(start, start + self.calibration_runs)
        for j in range(1, len(DEFAULT_INFLATIONS) + 1):
            start = base + 50_000_000 + (j - 1) * 1_000_000
            blocks[f"inflation_{j}"] = range(start, start + self.certified_step_runs)
        return blocks

    def calibration_seeds(self) -> list[int]:
        """Seeds of the calibration runs."""
        return list(self.seed_blocks()["calibration"])

    def trial_seeds(self) -> list[int]:
        """Seeds of the test trials (the same for every method: paired comparison)."""
        return list(self.seed_blocks()["trials"])

    def refinement_seeds(self, k: int) -> list[int]:
        """Seeds of the k-th (1-based) calibration refinement round."""
        return list(self.seed_blocks()[f"refinement_{k}"])

    def certification_seeds(self) -> list[int]:
        """Seeds of every calibrated method's certification runs (the same for every
        method, like the trials)."""
        return list(self.seed_blocks()["certification"])

    def find_seeds(self) -> list[list[int]]:
        """The certified methods' find blocks, one per iteration."""
        blocks = self.seed_blocks()
        return [list(blocks[f"find_{k}"]) for k in range(1, self.certified_find_iterations + 1)]

    def inflation_seeds(self) -> list[list[int]]:
        """The certified methods' certification blocks, one per inflation step."""
        blocks = self.seed_blocks()
        return [list(blocks[f"inflation_{j}"]) for j in range(1, len(DEFAULT_INFLATIONS) + 1)]

    def to_dict(self) -> dict:
        """JSON-ready description of the run."""
        out = asdict(self)
        out["methods"] = list(self.methods)
        return out


def camera_kwargs(config: ProtocolConfig) -> dict:
    """The camera estimator's arguments: workers, pipeline and render configuration."""
    from dataclasses import replace as dc_replace

    from lf_env.bullet import RenderConfig
    from lf_env.config import override
    from perception.pipeline import PIPELINE_PRESETS, PipelineConfig

    pipe = config.pipeline
    if isinstance(pipe, str):
        if pipe not in PIPELINE_PRESETS:
            raise ValueError(
                f"unknown pipeline {pipe!r}; expected one of {sorted(PIPELINE_PRESETS)}"
            )
        pipe = PIPELINE_PRESETS[pipe]
    elif isinstance(pipe, dict):
        pipe = dc_replace(PipelineConfig(), **pipe)
    render = override(RenderConfig(), dict(config.render)) if config.render else None
    return {
        "workers": config.render_workers,
        "engine": config.render_engine,
        "pipeline": pipe,
        "render_config": render,
    }


def _check_disjoint(blocks: dict[str, range]) -> None:
    """No two blocks of seeds share a seed (a shared seed would repeat a run)."""
    spans = sorted((r.start, r.stop, name) for name, r in blocks.items() if len(r))
    for (_, stop, a), (start, _, b) in zip(spans, spans[1:], strict=False):
        if start < stop:
            raise ValueError(
                f"the seed blocks {a!r} ({blocks[a].start}..{blocks[a].stop - 1}) and {b!r} "
                f"({blocks[b].start}..{blocks[b].stop - 1}) overlap: reduce the runs or "
                "iterations (each block has room for 1,000,000 seeds)"
            )
