"""lf-bench: the paper's comparison and the benchmark of conditions, on lf_env, perception and
safety_filters (the ``lf-bench`` command is :func:`lf_bench.cli.main`)."""

from __future__ import annotations

from lf_bench.config import ProtocolConfig
from lf_bench.report import run_reproduction

__all__ = ["ProtocolConfig", "run_reproduction"]
