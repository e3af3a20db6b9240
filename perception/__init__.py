"""perception: the real camera pipeline x_hat = pi_theta(RGB-D, IMU, broadcast).

* :mod:`perception.detector`: predecessor detection by HSV colour segmentation, the fast
  baseline (numpy/scipy), and the predecessor types (ROSbot, Jackal) of a chain;
* :mod:`perception.detector_net`: the learned detector, a small per-pixel network (torch);
* :mod:`perception.range`: range from the mean depth in the predecessor's box (numpy);
* :mod:`perception.bearing_net`: the ConvNeXt-style bearing classifier (torch);
* :mod:`perception.pipeline`: the batched pipeline;
* :mod:`perception.estimator`: the pipeline on rendered frames as lf_env's ``"camera"``
  estimator (``gym.make("lf_env:LeaderFollower-v0", estimator="camera")``), for chains too;
* :mod:`perception.dataset`, :mod:`perception.train`, :mod:`perception.train_detector`:
  render data of a chain's views and train the networks; :mod:`perception.weights_file`:
  their checksummed weights files;
* :mod:`perception.evaluate`, :mod:`perception.metrics`: the pipeline's accuracy and the
  detectors' quality by band on held-out renders;
* :mod:`perception.analysis`, :mod:`perception.fit`: closed-loop error analysis and the fit
  of the surrogate.

This is the only package that imports torch, and only in its networks' modules (and the
training scripts): ``import perception``, the colour detector, the range estimator and a
pipeline with ``detector="hsv", bearing="box"`` work without it. Install it with
``pip install 'lf-env[perception]'``.
"""

from __future__ import annotations

__all__ = ["PerceptionPipeline", "PipelineConfig"]


def __getattr__(name: str):
    # Lazy: importing the package must not import torch or pybullet.
    if name in __all__:
        from perception import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'perception' has no attribute {name!r}")
