"""The perception pipeline x_hat = pi_theta(y): RGB-D frames and headings -> estimates.

Per image (batched), each image with the type of predecessor its camera looks for (0 the
leader's ROSbot, 1 a follower's Jackal: :data:`perception.detector.PREDECESSOR_TYPES`;
follower 1 sees the leader, follower k >= 2 a Jackal):

1. **detect** the predecessor: the learned detector (:mod:`perception.detector_net`,
   ``detector="net"``) or the colour baseline (:mod:`perception.detector`,
   ``detector="hsv"``); no blob -> invalid;
2. **bearing** phi_hat: the bearing network's predicted bin centre (the paper; told the
   type), or with ``bearing="box"`` the geometric bearing of the box centre through the
   intrinsics;
3. **range** L_hat: mean valid depth inside the (central half of the) box, converted from
   z-depth to distance along the line of sight and corrected by the type's
   surface-to-centre distance (:mod:`perception.range`; the paper's plain mean depth in the
   full box is ``range_box="full", euclidean=False``, no offsets);
4. **leader bearing** alpha_hat = wrap(theta_pred - theta_imu - phi_hat) (docs/conventions.md §2
   sign; theta_pred is the predecessor's broadcast heading, theta_imu the own IMU's).

In the world, the pipeline runs behind lf_env's estimation seam as the ``"camera"``
estimator (:class:`perception.estimator.CameraEstimator`): ``gym.make(
"lf_env:LeaderFollower-v0", estimator="camera")`` gives the surrogate estimator's observation
vector and info keys with the real pipeline's estimate (the seam adds timing and
hold-last-valid), so shields and nominal policies run on it unchanged.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lf_env import checks as check
from lf_env.config import CameraConfig
from lf_env.sensors import leader_bearing
from perception.detector import JACKAL_YELLOW, LEADER_RED, ColourTarget, detect_types
from perception.range import box_mean_depth, central_boxes, mask_median_depth, range_from_depth

__all__ = [
    "DETECTORS",
    "RANGE_BOXES",
    "PIPELINE_PRESETS",
    "PerceptionPipeline",
    "PerceptionResult",
    "PipelineConfig",
]

#: Values of :attr:`PipelineConfig.detector`.
DETECTORS = ("net", "hsv")
#: Values of :attr:`PipelineConfig.range_box`.
RANGE_BOXES = ("mask", "central", "full")


@dataclass(frozen=True)
class PipelineConfig:
    """Choices of the perception pipeline.

    Attributes:
        bearing: ``"net"`` (bearing classifier, the paper) or ``"box"`` (box centre).
        detector: ``"net"`` (the learned detector, :mod:`perception.detector_net`) or
            ``"hsv"`` (the colour baseline, :mod:`perception.detector`; faster, see
            ``benchmarks/bench_camera.py``).
        range_box: Where the range's depth comes from: ``"mask"`` (the median depth of the
            detection's own pixels: no background, the default), ``"central"`` (the mean
            over the box's central half: less background than the box) or ``"full"`` (the
            mean over the box, the paper's).
        central_fraction: Size of the central box relative to the full one.
        euclidean: Convert the mean z-depth to distance with cos(phi_hat).
        surface_offset_m: Added to the range of a ROSbot (the leader): the median depth of
            its visible pixels lies short of its centre. 0.07 m is the median offset of
            the default pipeline (mask range, learned detector) on the held-out renders of
            the realistic scene (docs/camera.md; 0.09 m on the primitive scene); the
            central-box range of the surrogate fit has 0.12 m (``"improved_range"``).
        follower_surface_offset_m: The same for a Jackal (a follower seen by the follower
            behind it): 0.18 m, measured the same way (0.21 m on the primitive scene;
            0.25 m, half its 0.508 m length, with the central-box range).
        min_area_px: Smallest blob accepted as a detection, px.
        target: The ROSbot's colour window (``detector="hsv"``).
        follower_target: The Jackal's colour window (``detector="hsv"``).
        weights: Bearing-network weights (``None``: the shipped ones for the camera's
            resolution, :func:`perception.bearing_net.default_weights`).
        detector_weights: Detector-network weights (``None``: the shipped ones).
        verify_weights: Check the weights' sha256 against the ``weights_sha256`` of their
            JSON sidecar at load (:func:`perception.bearing_net.load_model`,
            :func:`perception.detector_net.load_model`); set False only for weights of
            one's own training runs whose sidecar is missing or stale.
    """

    bearing: str = "net"
    detector: str = "net"
    range_box: str = "mask"
    central_fraction: float = 0.5
    euclidean: bool = True
    surface_offset_m: float = 0.07
    follower_surface_offset_m: float = 0.18
    min_area_px: int = 3
    target: ColourTarget = field(default_factory=lambda: LEADER_RED)
    follower_target: ColourTarget = field(default_factory=lambda: JACKAL_YELLOW)
    weights: str | Path | None = None
    detector_weights: str | Path | None = None
    verify_weights: bool = True

    def __post_init__(self) -> None:
        check.flag("verify_weights", self.verify_weights)
        check.flag("euclidean", self.euclidean)
        check.choice("bearing", self.bearing, ("net", "box"))
        check.choice("detector", self.detector, DETECTORS)
        check.choice("range_box", self.range_box, RANGE_BOXES)
        check.finite("central_fraction", self.central_fraction)
        if not 0.0 < self.central_fraction <= 1.0:
            raise ValueError(f"central_fraction must be in (0, 1], got {self.central_fraction!r}")
        check.finite("surface_offset_m", self.surface_offset_m)
        check.finite("follower_surface_offset_m", self.follower_surface_offset_m)
        check.int_at_least("min_area_px", self.min_area_px, 1)
        check.instance_of("target", self.target, ColourTarget)
        check.instance_of("follower_target", self.follower_target, ColourTarget)

    @property
    def surface_offsets_m(self) -> np.ndarray:
        """``[2]`` surface offset of each predecessor type (ROSbot, Jackal), m."""
        return np.array([self.surface_offset_m, self.follower_surface_offset_m])


#: Named pipelines: lf-env's default, the central-box range, the paper's, the box-centre
#: bearing, and the colour detector. The surrogate preset of the same name in
#: :data:`lf_env.config.SENSOR_PRESETS` ("default", "improved_range", "paper",
#: "edge_bias") is the fit of each on the default camera world (``python -m
#: perception.analysis --pipeline NAME --preset NAME``), which records what it was fitted to.
PIPELINE_PRESETS: dict[str, PipelineConfig] = {
    # lf-env's default: the network's bin centre; the median depth of the detection's
    # pixels, converted to a distance with cos(phi_hat), plus the surface-to-centre offset.
    "default": PipelineConfig(),
    # The central-box range: the mean depth of the central half box, converted with
    # cos(phi_hat), plus the offsets measured for it.
    "improved_range": PipelineConfig(
        range_box="central", surface_offset_m=0.12, follower_surface_offset_m=0.25
    ),
    # The paper's: the network's bin centre; the mean z-depth of the whole box, neither
    # converted by cos(phi_hat) nor offset.
    "paper": PipelineConfig(
        range_box="full", euclidean=False, surface_offset_m=0.0, follower_surface_offset_m=0.0
    ),
    # The bearing of the detector's box centre (no network), the range of "improved_range".
    "edge_bias": PipelineConfig(
        bearing="box", range_box="central", surface_offset_m=0.12, follower_surface_offset_m=0.25
    ),
    # lf-env's estimators behind the colour detector (the fast baseline).
    "hsv": PipelineConfig(detector="hsv"),
}


@dataclass
class PerceptionResult:
    """Everything the pipeline computed for a batch of B images.

    Attributes:
        x_hat: ``[B, 3]`` [L_hat, alpha_hat, phi_hat] (NaN where not valid).
        valid: ``[B]`` the predecessor was detected (and had valid depth).
        boxes: ``[B, 4]`` detector boxes (u0, v0, u1, v1), -1 where none.
        phi_box: ``[B]`` geometric bearing of the box centre, rad.
        phi_net: ``[B]`` bearing network's bin centre, rad (NaN with ``bearing="box"``).
        mean_z: ``[B]`` the range's z-depth (the mask's median or the box's mean), m.
    """

    x_hat: np.ndarray
    valid: np.ndarray
    boxes: np.ndarray
    phi_box: np.ndarray
    phi_net: np.ndarray
    mean_z: np.ndarray


class PerceptionPipeline:
    """Batched perception: RGB-D + headings -> relative-state estimate.

    Args:
        camera: The camera the images come from (intrinsics, resolution).
        config: Pipeline choices.
        model: A bearing network to use instead of loading ``config.weights``.
        detector_model: A detector network to use instead of loading
            ``config.detector_weights``.

    Raises:
        perception.weights_file.WeightsError: the weights are missing or corrupted.
        ImportError: a network is needed and torch is not installed.
    """

    def __init__(
        self,
        camera: CameraConfig | None = None,
        config: PipelineConfig | None = None,
        model: Any = None,
        detector_model: Any = None,
    ) -> None:
        from lf_env.bullet.camera import CameraModel

        self.camera_config = camera or CameraConfig()
        self.config = config or PipelineConfig()
        self.camera = CameraModel(self.camera_config)
        width, height = self.camera_config.width_px, self.camera_config.height_px
        self.model = None
        self.detector_model = None
        self.meta: dict[str, Any] = {}
        self.detector_meta: dict[str, Any] = {}
        if self.config.detector == "net":
            if detector_model is None:
                from perception.detector_net import load_model as load_detector

                detector_model, self.detector_meta = load_detector(
                    self.config.detector_weights, verify=self.config.verify_weights
                )
            self.detector_model = detector_model
        if self.config.bearing == "net":
            if model is None:
                from perception.bearing_net import default_weights, load_model

                model, self.meta = load_model(
                    self.config.weights or default_weights(width, height),
                    verify=self.config.verify_weights,
                )
            self.model = model
            net = model.config
            if (net.width_px, net.height_px) != (width, height):
                warnings.warn(
                    f"the bearing network was trained on {net.width_px}x{net.height_px} images "
                    f"but the camera gives {width}x{height}; its accuracy is unknown there. "
                    "Retrain with `python -m perception.dataset --width W --height H` and "
                    "`python -m perception.train`.",
                    stacklevel=2,
                )
            if abs(net.psi_max_rad - self.camera_config.fov_rad / 2) > 1e-9:
                raise ValueError(
                    f"the bearing network's bins span psi_max = {net.psi_max_rad} rad, but "
                    f"the camera's half FOV is {self.camera_config.fov_rad / 2} rad"
                )

    def detect(self, rgb: np.ndarray, types: np.ndarray):
        """The detector's :class:`~perception.detector.Detections` of each image's type."""
        cfg = self.config
        if self.detector_model is not None:
            return self.detector_model.detect(rgb, types, cfg.min_area_px)
        return detect_types(rgb, types, (cfg.target, cfg.follower_target), cfg.min_area_px)

    def run(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        heading_imu: np.ndarray,
        heading_pred: np.ndarray,
        types: np.ndarray | None = None,
    ) -> PerceptionResult:
        """Estimate the relative state from a batch of observations.

        Args:
            rgb: ``[B, H, W, 3]`` uint8 images.
            depth: ``[B, H, W]`` float depth, m (0 or NaN = missing).
            heading_imu: ``[B]`` own IMU heading, rad.
            heading_pred: ``[B]`` predecessor's broadcast heading, rad.
            types: ``[B]`` predecessor type each camera looks for (None: all 0, the
                leader; :func:`perception.detector.predecessor_types` gives a chain's).

        Returns:
            A :class:`PerceptionResult`: ``x_hat [B, 3]`` and ``valid [B]`` (``x_hat`` is NaN
            where ``valid`` is False: predecessor not detected, or no valid depth in its
            box), with the intermediate results.
        """
        rgb = np.asarray(rgb)
        depth = np.asarray(depth)
        if rgb.ndim != 4 or depth.shape != rgb.shape[:3]:
            raise ValueError(
                f"rgb must be [B, H, W, 3] and depth [B, H, W]; got {rgb.shape} and {depth.shape}"
            )
        b = rgb.shape[0]
        heading_imu = np.asarray(heading_imu, dtype=float).reshape(b)
        heading_pred = np.asarray(heading_pred, dtype=float).reshape(b)
        types = np.zeros(b, np.int64) if types is None else np.asarray(types, np.int64)
        if types.shape != (b,) or (b and (types.min() < 0 or types.max() > 1)):
            raise ValueError(f"types must be [{b}] values 0 (ROSbot) or 1 (Jackal), got {types!r}")
        cfg = self.config
        det = self.detect(rgb, types)
        phi_box = self.camera.bearing_of_column(det.centers[:, 0])
        phi_net = np.full(b, np.nan)
        if cfg.bearing == "net":
            if det.found.any():
                _, phi_net[det.found] = self.model.predict(rgb[det.found], types[det.found])
            phi_hat = phi_net
        else:
            phi_hat = phi_box
        if cfg.range_box == "mask":
            mean_z, _ = mask_median_depth(depth, det.mask)
        else:
            boxes = (
                central_boxes(det.boxes, cfg.central_fraction)
                if cfg.range_box == "central"
                else det.boxes
            )
            mean_z, _ = box_mean_depth(depth, boxes)
        offset = cfg.surface_offsets_m[types]
        l_hat = range_from_depth(mean_z, phi_hat, cfg.euclidean, 0.0) + offset
        alpha_hat = leader_bearing(heading_pred, heading_imu, phi_hat)
        valid = det.found & np.isfinite(l_hat) & np.isfinite(phi_hat)
        x_hat = np.stack([l_hat, alpha_hat, phi_hat], axis=-1)
        x_hat[~valid] = np.nan
        return PerceptionResult(x_hat, valid, det.boxes, phi_box, phi_net, mean_z)
