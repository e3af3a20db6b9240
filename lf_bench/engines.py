"""Where lf-bench's protocols run: in this process, or as tasks on a Ray cluster.

``--engine ray`` runs each protocol's calibration and each method's trials as Ray tasks
and joins them with :func:`lf_bench.report.assemble`, giving the local run's numbers
(docs/benchmark.md, "Engines"). Ray is optional: ``pip install 'lf-env[distributed]'``.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from typing import Any

__all__ = ["init_ray", "ray_protocols"]


def init_ray(address: str | None, jobs: int):
    """Import and start Ray (or join ``address``); a one-line error without the extra."""
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            "--engine ray needs Ray: pip install 'lf-env[distributed]' (or choose --engine local)"
        ) from None
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=jobs, **kwargs)
    return ray


def _calibrate_task(config):
    """A Ray task: the calibrations of one protocol (and the warnings they raised)."""
    from lf_bench.report import calibrate

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cal = calibrate(config)
    return cal.by_method, cal, sorted({str(w.message) for w in caught})


def _trials_task(config, by_method, method: str):
    """A Ray task: one method's test trials (and certification runs) of one protocol."""
    from lf_bench.report import batch_rows
    from lf_bench.rollout import rollout

    row_methods, seeds, _ = batch_rows(config, [method])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rollout(config, seeds, row_methods, by_method)


def ray_protocols(
    configs: Sequence, address: str | None, jobs: int, progress: bool = True
) -> Iterator[tuple[Any, Any, list[str]]]:
    """Run protocols as Ray tasks; yields ``(config, run, warnings)`` in ``configs`` order."""
    from dataclasses import replace

    from tqdm.auto import tqdm

    from lf_bench.report import assemble

    ray = init_ray(address, jobs)
    # A camera piece waits on its render actors, which hold the CPUs.
    configs = [replace(c, render_engine="ray") if c.estimator == "camera" else c for c in configs]
    cpus = {c.estimator: (0 if c.estimator == "camera" else 1) for c in configs}
    calibrate = ray.remote(num_returns=3)(_calibrate_task)
    trials = ray.remote(_trials_task)
    cal_refs = [calibrate.options(num_cpus=cpus[cfg.estimator]).remote(cfg) for cfg in configs]
    trial_refs = [
        [
            trials.options(num_cpus=cpus[cfg.estimator]).remote(cfg, by_method, m)
            for m in cfg.methods
        ]
        for cfg, (by_method, _, _) in zip(configs, cal_refs, strict=True)
    ]
    total = sum(1 + len(t) for t in trial_refs)
    bar = tqdm(total=total, desc="lf-bench (ray tasks)", unit="task", disable=not progress)
    pending = [r for refs in trial_refs for r in refs] + [c[0] for c in cal_refs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            bar.update(len(done))
    finally:
        bar.close()
    for cfg, (_, cal_ref, notes_ref), refs in zip(configs, cal_refs, trial_refs, strict=True):
        run = assemble(cfg, ray.get(cal_ref), ray.get(refs))
        yield cfg, run, ray.get(notes_ref)
