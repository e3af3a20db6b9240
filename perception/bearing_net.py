"""The bearing classifier: a small ConvNeXt-style network in plain torch.

The paper classifies the follower bearing phi into 21 uniform bins over the FOV with a
ConvNeXt and takes the predicted bin's centre as phi_hat. This is the same idea sized for
a CPU at 96 x 72: a patchify stem, three stages of ConvNeXt blocks (depthwise 7 x 7
convolution, LayerNorm, inverted-bottleneck MLP with GELU, layer scale, residual) with
LayerNorm + strided-convolution downsampling between them, and a head that keeps the
horizontal layout (average over rows into a few columns) because bearing is a horizontal
position. An extra input channel holds the normalised column coordinate (CoordConv), so
the network need not infer absolute position from padding alone. The network is fully
convolutional up to an adaptive pooling, so any resolution works (224 x 224 too).

Bins and centres come from :func:`lf_env.sensors.bearing_bin_centers`; the label of an
image is the bin of its true phi clipped to the FOV (a leader beyond the edge is labelled
with the edge bin: a bin centre cannot lie outside the image).

Chains: a network with ``num_types`` = 2 is told which predecessor to look for (0 the
leader's ROSbot, 1 a follower's Jackal, :data:`perception.detector.PREDECESSOR_TYPES`)
through a fifth input plane (-1 or +1), so one network serves every follower of a chain,
also when both robots, or two Jackals, are in view. Weights are saved with a sha256
sidecar and verified at load (:mod:`perception.weights_file`). The shipped weights
(:data:`SHIPPED`): ``bearing_net.pt`` (96 x 72, both types), ``bearing_net_224.pt``
(224 x 224, both types, the paper's input size) and ``bearing_net_v1.pt`` (96 x 72, the
leader only, primitive scene: the first camera world's network);
:func:`default_weights` picks by resolution.
"""

from __future__ import annotations

import math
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
        "perception.bearing_net needs torch, which is not installed. Install the perception "
        "extra: pip install 'lf-env[perception]'"
    ) from exc

from perception.weights_file import (
    WeightsError,
    WeightsKind,
    load_network,
    save_checked,
    sidecar_path,
)

__all__ = [
    "DEFAULT_WEIGHTS",
    "SHIPPED",
    "BearingNet",
    "NetConfig",
    "WeightsError",
    "bin_edges",
    "bin_of",
    "default_weights",
    "load_model",
    "preprocess",
    "save_model",
    "sidecar_path",
]

_DIR = Path(__file__).resolve().parent / "weights"
#: The shipped weights (package data) by image size (width, height).
SHIPPED = {(96, 72): _DIR / "bearing_net.pt", (224, 224): _DIR / "bearing_net_224.pt"}
#: The default weights (96 x 72, both predecessor types).
DEFAULT_WEIGHTS = SHIPPED[(96, 72)]

_KIND = WeightsKind(
    noun="bearing-network",
    fmt="lf_env.bearing_net/1",
    hint=(
        "retrain them with `python -m perception.dataset --out data/chain96 --n 48000 "
        "--scene mixed --with-seg` and `python -m perception.train --data data/chain96 "
        "--epochs 8 --out perception/weights/bearing_net.pt` (docs/camera.md), or reinstall "
        "lf-env to restore the shipped ones"
    ),
    reserved=("config", "bin_centers_rad", "weights_sha256"),
)


def default_weights(width_px: int, height_px: int) -> Path:
    """The shipped weights for images of this size (the 96 x 72 ones for other sizes)."""
    return SHIPPED.get((int(width_px), int(height_px)), DEFAULT_WEIGHTS)


@dataclass(frozen=True)
class NetConfig:
    """Architecture and label definition of a :class:`BearingNet`.

    Attributes:
        num_classes: Bearing bins over the FOV (paper: 21).
        psi_max_rad: Half FOV the bins span, rad.
        dims: Channels of the three stages.
        depths: ConvNeXt blocks per stage.
        head_columns: Columns the head pools the last feature map into.
        width_px: Image width the network was trained at.
        height_px: Image height the network was trained at.
        num_types: Predecessor types it tells apart (1: the leader only; 2: the leader's
            ROSbot and a follower's Jackal, given as an extra input plane).
        stem_stride: Side of the patchify stem's patches (4 at 96 x 72; the 224 x 224
            weights use 8, so that their feature maps, and their cost on a CPU, stay close
            to the 96 x 72 network's).
    """

    num_classes: int = 21
    psi_max_rad: float = 0.76
    dims: tuple[int, ...] = (24, 48, 96)
    depths: tuple[int, ...] = (1, 1, 1)
    head_columns: int = 6
    width_px: int = 96
    height_px: int = 72
    num_types: int = 1
    stem_stride: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.num_classes, int) or self.num_classes < 2:
            raise ValueError(f"num_classes must be an int >= 2, got {self.num_classes!r}")
        if self.num_types not in (1, 2):
            raise ValueError(f"num_types must be 1 or 2, got {self.num_types!r}")
        if not isinstance(self.stem_stride, int) or self.stem_stride < 1:
            raise ValueError(f"stem_stride must be an int >= 1, got {self.stem_stride!r}")
        if not 0 < self.psi_max_rad < math.pi / 2:
            raise ValueError(f"psi_max_rad must be in (0, pi/2), got {self.psi_max_rad!r}")
        if len(self.dims) != len(self.depths) or len(self.dims) == 0:
            raise ValueError(
                f"dims and depths must be equally long and non-empty, got {self.dims!r}, "
                f"{self.depths!r}"
            )

    @property
    def bin_centers(self) -> np.ndarray:
        """``[num_classes]`` bin centres, rad (:func:`lf_env.sensors.bearing_bin_centers`)."""
        from lf_env.sensors import bearing_bin_centers

        return bearing_bin_centers(self.psi_max_rad, self.num_classes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (lists for tuples)."""
        d = asdict(self)
        d["dims"], d["depths"] = list(self.dims), list(self.depths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetConfig:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["dims"], d["depths"] = tuple(d["dims"]), tuple(d["depths"])
        return cls(**d)


def bin_edges(psi_max_rad: float, num_classes: int) -> np.ndarray:
    """``[num_classes + 1]`` bin edges over [-psi_max, psi_max], rad."""
    return np.linspace(-psi_max_rad, psi_max_rad, num_classes + 1)


def bin_of(phi: np.ndarray, psi_max_rad: float, num_classes: int) -> np.ndarray:
    """Class index ``[...]`` of bearings ``phi`` (rad), clipped to the edge bins."""
    width = 2.0 * psi_max_rad / num_classes
    idx = np.floor((np.asarray(phi, dtype=float) + psi_max_rad) / width)
    return np.clip(idx, 0, num_classes - 1).astype(np.int64)


class _LayerNorm2d(nn.Module):
    """LayerNorm over the channel axis of an NCHW tensor."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # One fused layer_norm on the NHWC view (several times faster than the
        # mean/var arithmetic at batch 1).
        y = F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), self.weight, self.bias, self.eps)
        return y.permute(0, 3, 1, 2)


class _Block(nn.Module):
    """ConvNeXt block: dwconv 7x7 -> LN -> Linear(4x) -> GELU -> Linear -> scale, residual."""

    def __init__(self, dim: int, layer_scale: float = 0.1) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel_size=7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.pw1 = nn.Linear(dim, 4 * dim)
        self.pw2 = nn.Linear(4 * dim, dim)
        self.gamma = nn.Parameter(layer_scale * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.dwconv(x).permute(0, 2, 3, 1)
        y = self.pw2(F.gelu(self.pw1(self.norm(y))))
        return x + (self.gamma * y).permute(0, 3, 1, 2)


class BearingNet(nn.Module):
    """ConvNeXt-style bearing classifier.

    Input: ``[B, C, H, W]`` float from :func:`preprocess` (normalised RGB, column
    coordinate, and with ``num_types`` = 2 the type plane; C = 4 or 5). Output:
    ``[B, num_classes]`` logits.

    Args:
        config: Architecture and bins.
    """

    def __init__(self, config: NetConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetConfig()
        dims, depths = self.config.dims, self.config.depths
        self.in_channels = 4 if self.config.num_types == 1 else 5
        self.stem = nn.Sequential(
            nn.Conv2d(self.in_channels, dims[0], self.config.stem_stride, self.config.stem_stride),
            _LayerNorm2d(dims[0]),
        )
        stages: list[nn.Module] = []
        for i, (dim, depth) in enumerate(zip(dims, depths, strict=True)):
            layers: list[nn.Module] = []
            if i > 0:
                layers += [_LayerNorm2d(dims[i - 1]), nn.Conv2d(dims[i - 1], dim, 2, stride=2)]
            layers += [_Block(dim) for _ in range(depth)]
            stages.append(nn.Sequential(*layers))
        self.stages = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool2d((1, self.config.head_columns))
        feat = dims[-1] * self.config.head_columns
        self.head_norm = nn.LayerNorm(feat, eps=1e-6)
        self.head = nn.Linear(feat, self.config.num_classes)
        self.apply(self._init)
        self._centers = self.config.bin_centers

    @staticmethod
    def _init(module: nn.Module) -> None:
        if isinstance(module, (nn.Conv2d, nn.Linear)):
            nn.init.trunc_normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stages(self.stem(x))
        x = self.pool(x).flatten(1)
        return self.head(self.head_norm(x))

    def predict(
        self, rgb: np.ndarray, types: np.ndarray | None = None, batch_size: int = 256
    ) -> tuple[np.ndarray, np.ndarray]:
        """Classify uint8 images (in eval mode, without autograd).

        Args:
            rgb: ``[B, H, W, 3]`` uint8.
            types: ``[B]`` predecessor type to look for (None: all 0, the leader).
            batch_size: Images per forward pass.

        Returns:
            ``(classes [B] int64, phi_hat [B] rad)`` with phi_hat the bins' centres.

        Raises:
            ValueError: a type the network does not know (a leader-only network asked
                for a Jackal).
        """
        types = check_types(types, rgb.shape[0], self.config.num_types)
        was_training = self.training
        if was_training:
            self.eval()
        out = []
        with torch.inference_mode():
            for start in range(0, rgb.shape[0], batch_size):
                sl = slice(start, start + batch_size)
                x = preprocess(rgb[sl], types[sl] if self.config.num_types > 1 else None)
                out.append(self(x).argmax(1).numpy())
        if was_training:
            self.train()
        cls = np.concatenate(out) if out else np.zeros(0, dtype=np.int64)
        return cls, self._centers[cls]


def check_types(types: np.ndarray | None, n: int, num_types: int) -> np.ndarray:
    """``[n]`` int64 types (zeros for None), checked against what a network knows."""
    if types is None:
        return np.zeros(n, dtype=np.int64)
    types = np.asarray(types, dtype=np.int64).reshape(-1)
    if types.shape[0] != n:
        raise ValueError(f"need one type per image: {types.shape[0]} types for {n} images")
    if n and (types.min() < 0 or types.max() >= num_types):
        known = "the leader's look only (type 0)" if num_types == 1 else "types 0 and 1"
        raise ValueError(
            f"these weights know {known}, got types {np.unique(types).tolist()}: a follower "
            "behind a follower looks for a Jackal (type 1); use weights trained on both "
            "types (the shipped bearing_net.pt, or `python -m perception.train` on a chain "
            "dataset)"
        )
    return types


_COORD_CACHE: dict[tuple[int, int], torch.Tensor] = {}


def preprocess(rgb: np.ndarray | torch.Tensor, types: np.ndarray | None = None) -> torch.Tensor:
    """uint8 images ``[B, H, W, 3]`` -> network input ``[B, 4 or 5, H, W]`` float32.

    RGB is scaled to about [-2, 2]; the fourth channel is the column coordinate in [-1, 1];
    with ``types`` (``[B]`` 0 or 1) a fifth plane holds -1 (ROSbot) or +1 (Jackal).
    """
    x = torch.as_tensor(rgb)
    if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"rgb must be uint8 [B, H, W, 3], got {x.dtype} {tuple(x.shape)}")
    b, h, w, _ = x.shape
    x = x.permute(0, 3, 1, 2).float().mul_(1.0 / 63.75).sub_(2.0)
    key = (h, w)
    if key not in _COORD_CACHE:
        _COORD_CACHE[key] = torch.linspace(-1.0, 1.0, w).view(1, 1, 1, w).expand(1, 1, h, w)
    planes = [x, _COORD_CACHE[key].expand(b, 1, h, w)]
    if types is not None:
        t = torch.as_tensor(np.asarray(types), dtype=torch.float32).view(b, 1, 1, 1)
        planes.append((2.0 * t - 1.0).expand(b, 1, h, w))
    return torch.cat(planes, dim=1)


def save_model(path: str | Path, model: BearingNet, meta: dict[str, Any]) -> Path:
    """Write the weights (``.pt``) and a JSON sidecar beside them (``.json``).

    The sidecar records the weights' sha256 (``weights_sha256``), which :func:`load_model`
    checks, the network's config and its bin centres, then ``meta``.

    Args:
        path: Weights file to write.
        model: The trained network.
        meta: Training metadata (command, data, accuracy, ...); JSON-serialisable, without
            the keys save_model writes itself (``config``, ``bin_centers_rad``,
            ``weights_sha256``).

    Returns:
        The JSON's path.

    Raises:
        ValueError: ``meta`` sets one of the keys save_model writes.
    """
    config = model.config.to_dict()
    payload = {"config": config}
    payload["state_dict"] = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    written = {"config": config, "bin_centers_rad": model.config.bin_centers.tolist()}
    return save_checked(path, payload, written, meta, _KIND)


def load_model(
    path: str | Path | None = None, *, verify: bool = True
) -> tuple[BearingNet, dict[str, Any]]:
    """Load a bearing network.

    Args:
        path: Weights file (default: the shipped :data:`DEFAULT_WEIGHTS`).
        verify: Check, before reading the weights, that their sha256 is the one recorded
            as ``weights_sha256`` in the JSON sidecar beside them (:func:`save_model`
            writes it; ``perception.train`` uses save_model). ``False`` skips the sidecar
            checks, for weights of one's own whose sidecar is missing or stale; then an
            unreadable sidecar only warns and the metadata is ``{"config": ...}``.

    Returns:
        ``(model in eval mode, metadata)``; the metadata is the sidecar's content when
        there is one, else ``{"config": ...}``.

    Raises:
        WeightsError: the file is missing, unreadable, corrupted or not a bearing network;
            with ``verify``, also a missing, corrupted or incomplete sidecar, or weights
            whose sha256 differs from the sidecar's. Each message says what was expected,
            what was found and what to do.
        ValueError: ``verify`` is not a bool.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    return load_network(path, _KIND, verify, NetConfig, BearingNet)
