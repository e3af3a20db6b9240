"""The decorators of safety_filters' compiled kernels (numba, cached on disk in a folder keyed
on the sources of safety_filters and lf_env, whose formulas they inline:
:func:`lf_env.jit.use_source_keyed_cache`).

Floats follow numpy's error model (a division by zero gives inf or NaN, never an exception)
and numpy's arithmetic (no fast-math contraction), so a kernel computes what the same numpy
expression computes. The first run compiles the kernels, later runs load them.
"""

from __future__ import annotations

from pathlib import Path

import numba

import lf_env
from lf_env.jit import use_source_keyed_cache

__all__ = ["jit", "row_jit"]

use_source_keyed_cache(Path(__file__).parent, Path(lf_env.__file__).parent)

#: The decorator of every kernel of safety_filters.
jit = numba.njit(cache=True, error_model="numpy", nogil=True)

#: The decorator of a row function (whole arrays and an instance index, called by kernels
#: once per instance): numba inlines it into each caller, since a call that passes many
#: arrays costs more than a row's arithmetic and LLVM does not inline it.
row_jit = numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
