"""perception: the real camera pipeline x_hat = pi_theta(RGB-D, IMU, broadcast).

Detectors, range, bearing network, the batched pipeline, the ``"camera"`` estimator, and
the scripts that render data, train and evaluate (perception/README.md lists the modules).
The only package that imports torch, and only in its networks' modules: ``import
perception``, the colour detector, the range estimator and a pipeline with
``detector="hsv", bearing="box"`` work without it (``pip install 'lf-env[perception]'``).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("lf-env")
except PackageNotFoundError:  # the source tree, not installed
    __version__ = "0+unknown"

__all__ = ["PerceptionPipeline", "PipelineConfig"]


def __getattr__(name: str):
    # Lazy: importing the package must not import torch or pybullet.
    if name in __all__:
        from perception import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'perception' has no attribute {name!r}")
