"""The learned detector: a small encoder-decoder that labels each pixel, in plain torch.

Classes: background, ROSbot, the predecessor Jackal and a Jackal farther ahead
(:data:`perception.detector.PREDECESSOR_TYPES`). A detection of type k is the largest
8-connected blob of pixels labelled k (:func:`perception.detector.detect_mask`, shared with
the colour detector). Architecture and training: docs/camera.md ("The learned detector");
weights as the bearing network's (:mod:`perception.weights_file`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

try:
    import torch
    from torch import nn
    from torch.nn import functional as F
except ImportError as exc:  # pragma: no cover - exercised only without torch
    raise ImportError(
        "perception.detector_net needs torch, which is not installed. Install the perception "
        "extra: pip install 'lf-env[perception]'"
    ) from exc

from perception.detector import Detections, detect_mask
from perception.weights_file import WeightsKind, load_network, save_checked

__all__ = [
    "DEFAULT_WEIGHTS",
    "DetectorConfig",
    "DetectorNet",
    "load_model",
    "save_model",
]

#: The shipped weights (package data).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "detector_net.pt"

_KIND = WeightsKind(
    noun="detector-network",
    fmt="lf_env.detector_net/1",
    hint=(
        "retrain them with `python -m perception.dataset --out data/chain96 --n 48000 "
        "--scene mixed --with-seg` and `python -m perception.train_detector --data "
        "data/chain96 --epochs 5 --out perception/weights/detector_net.pt` (docs/camera.md), "
        "or reinstall lf-env to restore the shipped ones"
    ),
)


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture of a :class:`DetectorNet`.

    Attributes:
        num_types: Predecessor types (2: ROSbot, Jackal); class k + 1 is type k.
        extra_classes: Classes after the types' (1: a Jackal farther ahead, which is not
            the predecessor).
        dims: Channels at 1/2, 1/4 and 1/8 of the input resolution.
        width_px: Image width the network was trained at.
        height_px: Image height the network was trained at.
    """

    num_types: int = 2
    extra_classes: int = 1
    dims: tuple[int, int, int] = (12, 24, 48)
    width_px: int = 96
    height_px: int = 72

    def __post_init__(self) -> None:
        if not isinstance(self.num_types, int) or self.num_types < 1:
            raise ValueError(f"num_types must be an int >= 1, got {self.num_types!r}")
        if not isinstance(self.extra_classes, int) or self.extra_classes < 0:
            raise ValueError(f"extra_classes must be an int >= 0, got {self.extra_classes!r}")
        if len(self.dims) != 3 or any(not isinstance(d, int) or d < 1 for d in self.dims):
            raise ValueError(f"dims must be three positive ints, got {self.dims!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["dims"] = list(self.dims)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DetectorConfig:
        d = dict(d)
        d["dims"] = tuple(d["dims"])
        return cls(**d)


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DetectorNet(nn.Module):
    """Per-pixel classifier: ``[B, 3, H, W]`` -> logits ``[B, C, H, W]``,
    C = 1 + num_types + extra_classes.

    Args:
        config: Architecture.
    """

    def __init__(self, config: DetectorConfig | None = None) -> None:
        super().__init__()
        self.config = config or DetectorConfig()
        c1, c2, c3 = self.config.dims
        self.enc1 = _conv(3, c1, stride=2)
        self.enc2 = nn.Sequential(_conv(c1, c2, stride=2), _conv(c2, c2))
        self.enc3 = nn.Sequential(_conv(c2, c3, stride=2), _conv(c3, c3, dilation=2))
        self.dec2 = _conv(c3 + c2, c2)
        self.dec1 = _conv(c2 + c1, c1)
        self.head = nn.Conv2d(c1, 1 + self.config.num_types + self.config.extra_classes, 1)
        self._folded: tuple | None = None  # (parameter versions, folded layers) of infer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat([_up(e3, e2), e2], 1))
        d1 = self.dec1(torch.cat([_up(d2, e1), e1], 1))
        return F.interpolate(self.head(d1), size=size, mode="bilinear", align_corners=False)

    @torch.inference_mode()
    def infer(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` in eval mode and without autograd, computed faster: each
        BatchNorm folded into its convolution, and each decoder convolution of a
        concatenation split into the sum of its two halves' (no concatenated copy). The
        same function; the floats may differ in their last bits
        (``tests/test_camera_world.py`` checks the labels)."""
        key = tuple((t.data_ptr(), t._version) for t in self.state_dict().values())
        if self._folded is None or self._folded[0] != key:
            self._folded = (key, [_fold(m) for m in self._folded_layers()])
        p = self._folded[1]
        size = x.shape[-2:]
        e1 = _conv_relu(x, p[0])
        e2 = _conv_relu(_conv_relu(e1, p[1]), p[2])
        e3 = _conv_relu(_conv_relu(e2, p[3]), p[4])
        d2 = _conv_relu(_up(e3, e2), p[5], e2)
        d1 = _conv_relu(_up(d2, e1), p[6], e1)
        return F.interpolate(self.head(d1), size=size, mode="bilinear", align_corners=False)

    def _folded_layers(self) -> list[nn.Sequential]:
        return [self.enc1, *self.enc2, *self.enc3, self.dec2, self.dec1]

    def labels(self, rgb: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """``[B, H, W]`` uint8 per-pixel labels (0 background, 1 + type, then the extra
        classes) of uint8 images."""
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be uint8 [B, H, W, 3], got {rgb.dtype} {rgb.shape}")
        b, h, w, _ = rgb.shape
        out = np.zeros((b, h, w), dtype=np.uint8)
        was_training = self.training
        if was_training:
            self.eval()
        scale = self.config.width_px / w
        with torch.inference_mode():
            for start in range(0, b, batch_size):
                x = preprocess(rgb[start : start + batch_size])
                if scale != 1.0:
                    size = (max(8, round(h * scale)), self.config.width_px)
                    x = F.interpolate(x, size=size, mode="area" if scale < 1 else "bilinear")
                logits = self.infer(x)
                if scale != 1.0:
                    logits = F.interpolate(logits, size=(h, w), mode="bilinear")
                out[start : start + batch_size] = logits.argmax(1).to(torch.uint8).numpy()
        if was_training:
            self.train()
        return out

    def detect(
        self, rgb: np.ndarray, types: np.ndarray | None = None, min_area_px: int = 3
    ) -> Detections:
        """Detect each image's predecessor of type ``types[b]`` (None: all 0, the ROSbot):
        the largest blob of pixels labelled with that type."""
        labels = self.labels(rgb)
        b = labels.shape[0]
        types = np.zeros(b, np.int64) if types is None else np.asarray(types).reshape(-1)
        if types.shape[0] != b or (b and (types.min() < 0 or types.max() >= self.config.num_types)):
            raise ValueError(
                f"types must be [{b}] ints in [0, {self.config.num_types}), got {types!r}"
            )
        return detect_mask(labels == (types + 1)[:, None, None].astype(np.uint8), min_area_px)


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


def _fold(block: nn.Sequential) -> tuple:
    """A conv + BatchNorm (eval) + ReLU block as one conv's ``(weight, bias, stride,
    padding, dilation)``."""
    conv, bn = block[0], block[1]
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale[:, None, None, None]
    return weight, bn.bias - bn.running_mean * scale, conv.stride, conv.padding, conv.dilation


def _conv_relu(x: torch.Tensor, folded: tuple, skip: torch.Tensor | None = None) -> torch.Tensor:
    """ReLU of a folded conv of ``x`` or, with ``skip``, of the concatenation ``[x, skip]``
    along channels (as a sum of the two halves' convolutions)."""
    weight, bias, stride, padding, dilation = folded
    if skip is None:
        return F.relu(F.conv2d(x, weight, bias, stride, padding, dilation))
    k = x.shape[1]
    y = F.conv2d(x, weight[:, :k], bias, stride, padding, dilation)
    return F.relu(y.add_(F.conv2d(skip, weight[:, k:], None, stride, padding, dilation)))


def preprocess(rgb: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 ``[B, H, W, 3]`` -> float ``[B, 3, H, W]`` scaled to about [-2, 2]."""
    x = torch.as_tensor(rgb)
    if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"rgb must be uint8 [B, H, W, 3], got {x.dtype} {tuple(x.shape)}")
    return x.permute(0, 3, 1, 2).float().mul_(1.0 / 63.75).sub_(2.0)


def save_model(path: str | Path, model: DetectorNet, meta: dict[str, Any]) -> Path:
    """Write the weights and their sha256 sidecar (as
    :func:`perception.bearing_net.save_model`); returns the sidecar's path."""
    config = model.config.to_dict()
    payload = {"config": config}
    payload["state_dict"] = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return save_checked(path, payload, {"config": config}, meta, _KIND)


def load_model(
    path: str | Path | None = None, *, verify: bool = True
) -> tuple[DetectorNet, dict[str, Any]]:
    """Load a detector network, verified against its sidecar's sha256 unless ``verify`` is
    False (as :func:`perception.bearing_net.load_model`, with the same errors).

    Returns:
        ``(model in eval mode, metadata)``.

    Raises:
        perception.weights_file.WeightsError: missing, corrupted or mismatching weights.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    return load_network(path, _KIND, verify, DetectorConfig, DetectorNet)
