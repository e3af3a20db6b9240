"""The decorator of safety_filters' compiled kernels (numba, cached on disk).

Floats follow numpy's error model (a division by zero gives inf or NaN, never an exception)
and numpy's arithmetic (no fast-math contraction), so a kernel computes what the same numpy
expression computes. The first run compiles the kernels, later runs load them.
"""

from __future__ import annotations

import numba

__all__ = ["jit"]

#: The decorator of every kernel of safety_filters.
jit = numba.njit(cache=True, error_model="numpy", nogil=True)
