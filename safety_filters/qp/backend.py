"""What a per-instance (iterative) QP backend is: a solver object kept by its user.

A backend object holds its solver set-ups (one per row count), so whoever solves many
batches keeps one object and passes it to :func:`~safety_filters.qp.solve_qp` each time:
the shield builds and keeps its own. There is no module-level cache.
"""

from __future__ import annotations

import importlib
from typing import Any, ClassVar

import numpy as np

from safety_filters.qp.prepare import QPData

__all__ = ["QPBackend", "require"]


class QPBackend:
    """Base of the iterative backends: a ``name`` and :meth:`solve_prepared`."""

    name: ClassVar[str]

    def solve_prepared(self, data: QPData) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Raw ``(u [B, 2], feasible [B], info)`` of a prepared batch."""
        raise NotImplementedError


def require(module: str) -> Any:
    """Import a solver package, or say which package to install."""
    try:
        return importlib.import_module(module)
    except ImportError as err:  # pragma: no cover - both are core dependencies
        raise ImportError(
            f"the {module!r} QP backend needs the {module} package: pip install {module}"
        ) from err
