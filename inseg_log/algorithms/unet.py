"""U-Net semantic segmentation giving per-pixel class probabilities and 64-d deep features.

Implements the network of the paper's section 3.2 ("Deep Feature Extraction/Update", "Entropy
Computation/Update"): a U-Net (Ronneberger et al., MICCAI 2015) trained on the 9
``TRAINED_CLASSES``. Its softmax output gives ``P_c(u)`` for the entropy (eq. 9) and the output of
the layer just before the last (1x1) classification layer is the per-frame deep feature map
``F^CNN_t(u)`` with ``S = 64`` channels (used by eq. 8).

Architecture (sized for CPU speed at 320x240, see ``tests/bench_unet.py``):

* A stem 3x3 convolution of stride ``stem_stride`` (default 2), so encoder level ``i`` works at
  stride ``stem_stride * 2**i`` with ``channels[i]`` channels (default 24-48-96-128 at strides
  2-4-8-16). Each level is max-pool 2x2 (not the stem) then two conv3x3-BN-ReLU blocks.
* Decoder levels ``i = L-2 .. 1``: bilinear x2 upsampling, concatenation with the encoder skip, two
  conv3x3-BN-ReLU blocks with ``channels[i]`` channels.
* Feature head at the stem resolution: upsample, concatenate with the level-0 skip, a depthwise
  3x3 conv-BN-ReLU then a pointwise 1x1 conv-BN-ReLU to ``feature_dim`` channels. This is the deep
  feature map; a 1x1 convolution maps it to the class logits.
* With ``stem_stride == 2`` the features and logits are computed at half resolution and bilinearly
  upsampled to the input size. Because the classifier is a 1x1 convolution and bilinear
  interpolation is an affine combination with weights summing to 1, classifying the upsampled
  features equals upsampling the half-resolution logits (up to float rounding), so the returned
  logits are exactly "the classifier applied to the returned features".

Input normalisation is fixed inside the model: ``forward`` takes RGB in [0, 255] as float and
subtracts/divides the ImageNet mean/std (times 255). With ``geometry="normal_depth"`` four more
input channels follow the RGB ones (``geometry_input``): the camera-frame unit normal of the
pixel and its depth in metres divided by ``DEPTH_SCALE_M``, all zero where the depth is missing;
with ``geometry="gravity"`` five (``gravity.gravity_geometry``): the normal in a gravity-aligned
frame estimated from the frame's normals, the depth, and the height above the floor.
Geometry does not depend on texture, lighting or white balance, which is what differs most
between the synthetic training rooms and real cameras (issue 13). Inputs whose size is not a
multiple of the total stride are replicate-padded and the outputs cropped back.

Determinism: on CPU with a fixed ``torch.get_num_threads()`` the forward pass is bit-identical run
to run (tested in ``tests/test_unet.py``). ``torch.use_deterministic_algorithms(True)`` does not
break any CPU op used here; the training loop enables it while it runs.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Any, Literal

import numba
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import nn

from inseg_log.algorithms.gravity import gravity_geometry
from inseg_log.classes import TRAINED_CLASSES

#: Version of the checkpoint dictionary layout written by ``inseg_log.training.train``.
CHECKPOINT_FORMAT = 1

_IMAGENET_MEAN_255 = (0.485 * 255.0, 0.456 * 255.0, 0.406 * 255.0)
_IMAGENET_STD_255 = (0.229 * 255.0, 0.224 * 255.0, 0.225 * 255.0)
#: Input channels each ``UNetConfig.geometry`` adds after RGB.
GEOMETRY_CHANNELS = {"none": 0, "normal_depth": 4, "gravity": 5}
#: Depth (m) is divided by this for the network input (indoor depth is 0.5-5 m).
DEPTH_SCALE_M = 4.0


@numba.njit(cache=True, nogil=True)
def class_argmax(probs: np.ndarray) -> np.ndarray:
    """``np.argmax(probs, axis=0)`` of (N, H, W) class scores, in one pass over channel planes
    (numpy's strided reduction over axis 0 costs ~10x more): the first largest class, a NaN
    counting as the largest, as numpy does. Returns (H, W) int64."""
    n, h, w = probs.shape
    out = np.zeros((h, w), np.int64)
    best = probs[0].copy()
    for k in range(1, n):
        plane = probs[k]
        for y in range(h):
            for x in range(w):
                b = best[y, x]
                if b != b:  # NaN: already the maximum
                    continue
                v = plane[y, x]
                if v > b or v != v:
                    best[y, x] = v
                    out[y, x] = k
    return out


def geometry_input(normal: np.ndarray, depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The network's ``normal_depth`` input channels of one frame.

    Args:
        normal: (H, W, 3) float32 camera-frame unit normals (x right, y down, z forward), as
            ``/surface/maps`` and ``slam_icp.vertex_normal_maps`` give them.
        depth: (H, W) float depth in metres along the optical axis (0 = missing).
        valid: (H, W) bool, True where the normal is defined.

    Returns:
        (H, W, 4) float32: normal x, y, z and depth / ``DEPTH_SCALE_M``; all four are 0 where
        ``valid`` is False.
    """
    if normal.shape[:2] != depth.shape or valid.shape != depth.shape or normal.shape[2:] != (3,):
        raise ValueError(
            f"normal (H, W, 3), depth and valid (H, W) must agree, got {normal.shape}, "
            f"{depth.shape}, {valid.shape}"
        )
    out = np.empty((*depth.shape, 4), np.float32)
    out[..., :3] = normal
    out[..., 3] = depth * np.float32(1.0 / DEPTH_SCALE_M)
    out[~valid] = 0.0
    return out


def network_geometry(
    mode: str, normal: np.ndarray, vertex: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """The (H, W, ``GEOMETRY_CHANNELS[mode]``) float32 geometry inputs of one frame from its
    (H, W, 3) camera-frame normals and points (m) and (H, W) validity: ``geometry_input`` for
    ``normal_depth``, ``gravity.gravity_geometry`` for ``gravity``."""
    if mode == "normal_depth":
        return geometry_input(normal, vertex[..., 2], valid)
    if mode == "gravity":
        return gravity_geometry(normal, vertex, valid, DEPTH_SCALE_M)
    raise ValueError(f"no geometry inputs named {mode!r}")


class UNetConfig(BaseModel):
    """Architecture of the segmentation U-Net."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: tuple[int, ...] = Field(
        default=(24, 48, 96, 128),
        description="Encoder widths per level; level i runs at stride stem_stride * 2**i.",
    )
    stem_stride: Literal[1, 2] = Field(
        default=2,
        description="Stride of the first convolution; 2 computes features at 1/2 resolution "
        "and upsamples them bilinearly to the input size.",
    )
    n_classes: int = Field(default=len(TRAINED_CLASSES), gt=1, description="Output classes.")
    feature_dim: int = Field(
        default=64, gt=0, description="Channels S of the deep feature map (paper: 64)."
    )
    geometry: Literal["none", "normal_depth", "gravity"] = Field(
        default="none",
        description="extra inputs after RGB: 'normal_depth' = camera-frame normal (3) and "
        "depth / DEPTH_SCALE_M (1), zeros where the depth is missing (see geometry_input); "
        "'gravity' = the normal in a gravity-aligned frame estimated from the frame's normals "
        "(3), depth / DEPTH_SCALE_M and height above the floor / 3 m (see "
        "gravity.gravity_geometry)",
    )

    @field_validator("channels")
    @classmethod
    def _check_channels(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if len(value) < 2:
            raise ValueError(f"channels needs at least 2 levels, got {value}")
        if any(c <= 0 for c in value):
            raise ValueError(f"channels must be positive, got {value}")
        return value

    @property
    def geometry_channels(self) -> int:
        """Input channels after the 3 RGB ones."""
        return GEOMETRY_CHANNELS[self.geometry]

    @property
    def in_channels(self) -> int:
        """Input channels of ``UNet.forward``."""
        return 3 + self.geometry_channels

    @property
    def total_stride(self) -> int:
        """Input height and width are padded to a multiple of this."""
        return self.stem_stride * 2 ** (len(self.channels) - 1)


def _conv_bn_relu(
    c_in: int, c_out: int, kernel: int = 3, stride: int = 1, groups: int = 1
) -> list[nn.Module]:
    return [
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    ]


class UNet(nn.Module):
    """U-Net returning class logits and the deep feature map at input resolution."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or UNetConfig()
        ch = self.config.channels
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN_255).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "inv_std", 1.0 / torch.tensor(_IMAGENET_STD_255).view(1, 3, 1, 1), persistent=False
        )
        stem = _conv_bn_relu(self.config.in_channels, ch[0], 3, self.config.stem_stride)
        stem += _conv_bn_relu(ch[0], ch[0])
        self.encoder = nn.ModuleList([nn.Sequential(*stem)])
        for i in range(1, len(ch)):
            self.encoder.append(
                nn.Sequential(
                    nn.MaxPool2d(2), *_conv_bn_relu(ch[i - 1], ch[i]), *_conv_bn_relu(ch[i], ch[i])
                )
            )
        self.decoder = nn.ModuleList(
            nn.Sequential(*_conv_bn_relu(ch[i + 1] + ch[i], ch[i]), *_conv_bn_relu(ch[i], ch[i]))
            for i in range(len(ch) - 2, 0, -1)
        )
        head_in = ch[1] + ch[0]
        self.feature_head = nn.Sequential(
            *_conv_bn_relu(head_in, head_in, 3, groups=head_in),
            *_conv_bn_relu(head_in, self.config.feature_dim, 1),
        )
        self.classifier = nn.Conv2d(self.config.feature_dim, self.config.n_classes, 1)

    def forward(
        self, x: torch.Tensor, full_resolution_features: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Segment a batch of RGB(-D) images.

        Args:
            x: (B, C, H, W) float, C = ``config.in_channels``: RGB with values in [0, 255] (not
                normalised), then the ``geometry_input`` channels if the network has them.
            full_resolution_features: upsample the features to (H, W); False returns them at
                the resolution they are computed at, (ceil(H / s), ceil(W / s)) with
                s = ``stem_stride`` (the logits are always upsampled).

        Returns:
            logits: (B, n_classes, H, W) float class scores (softmax gives P_c(u), eq. 9).
            features: (B, feature_dim, H, W) float deep features F^CNN_t(u) (eq. 8), the input of
            the 1x1 classifier (non-negative: they follow a ReLU).
        """
        c = self.config.in_channels
        if x.ndim != 4 or x.shape[1] != c:
            raise ValueError(f"expected input of shape (B, {c}, H, W), got {tuple(x.shape)}")
        height, width = x.shape[-2:]
        stride = self.config.total_stride
        pad_h, pad_w = (-height) % stride, (-width) % stride
        if c == 3:
            x = (x - self.mean) * self.inv_std
        else:
            x = torch.cat([(x[:, :3] - self.mean) * self.inv_std, x[:, 3:]], dim=1)
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        skips: list[torch.Tensor] = []
        for level in self.encoder:
            x = level(x)
            skips.append(x)
        for level, skip in zip(self.decoder, skips[-2:0:-1], strict=True):
            x = _upsample_to(x, skip.shape[-2:])
            x = level(torch.cat([x, skip], dim=1))
        x = _upsample_to(x, skips[0].shape[-2:])
        features = self.feature_head(torch.cat([x, skips[0]], dim=1))
        # Outputs are returned in NCHW layout: converting at half resolution is 4x cheaper than a
        # channels-last full-resolution result converted by the caller.
        features = features.contiguous()
        logits = self.classifier(features).contiguous()
        s = self.config.stem_stride
        if s > 1:
            full = (height + pad_h, width + pad_w)
            logits = _upsample_to(logits, full)
            if not full_resolution_features:
                half = (-(-height // s), -(-width // s))
                return _crop(logits, height, width), _crop(features, *half)
            features = _upsample_to(features, full)
        return _crop(logits, height, width), _crop(features, height, width)


def _crop(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``x[..., :height, :width]``, and ``x`` itself when that is all of it: an exported graph
    then has no Slice (at 320x240 four of them copied 9 MB of outputs, ~2.5 ms a frame)."""
    if x.shape[-2:] == (height, width):
        return x
    return x[..., :height, :width]


def _upsample_to(x: torch.Tensor, size: torch.Size | tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def non_finite_tensors(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors of a state dict that hold NaN or infinity."""
    return [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]


def load_checkpoint(path: Path) -> tuple[UNet, dict[str, Any]]:
    """Load a checkpoint written by ``inseg_log.training.train.save_checkpoint``.

    Args:
        path: the ``.pt`` file (a dict of plain Python/tensor values, loaded with
            ``weights_only=True``).

    Returns:
        The UNet in eval mode on the CPU in float32, and the checkpoint dictionary (keys
        ``format``, ``model_state``, ``unet_config``, ``train_config``, ``data``, ``metrics``,
        ``classes``, ``torch_version``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch's unpickler fails on junk in many ways: UnpicklingError,
        # RuntimeError, EOFError, OSError for a cut file; IndexError, KeyError, ... for a text
        # file. Any of them means "not a checkpoint we can read"
        raise ValueError(f"{path} is not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not an inseg-log U-Net checkpoint (format {CHECKPOINT_FORMAT})"
        )
    if tuple(checkpoint["classes"]) != TRAINED_CLASSES:
        raise ValueError(
            f"{path} was trained on classes {checkpoint['classes']}, expected {TRAINED_CLASSES}"
        )
    model = UNet(UNetConfig.model_validate(checkpoint["unet_config"]))
    state = {
        k: v.float() if v.is_floating_point() else v for k, v in checkpoint["model_state"].items()
    }
    broken = non_finite_tensors(state)
    if broken:  # a diverged training run: every output would be NaN
        raise ValueError(
            f"{path} holds non-finite weights ({len(broken)} tensors, e.g. {broken[0]}): "
            "a diverged training run"
        )
    model.load_state_dict(state)
    return model.eval(), checkpoint


class SegmentationNetwork:
    """Inference wrapper: one RGB frame in, class probabilities and deep features out."""

    def __init__(self, model: UNet, device: torch.device, checkpoint_sha256: str = "") -> None:
        self.model = model.eval().to(device=device, memory_format=torch.channels_last)
        self.device = device
        self._sha256 = checkpoint_sha256

    @classmethod
    def from_checkpoint(
        cls, path: Path | str, device: Literal["auto", "cpu", "cuda"] | None = None
    ) -> SegmentationNetwork:
        """Load a trained checkpoint.

        Args:
            path: ``.pt`` checkpoint (see ``load_checkpoint``).
            device: ``"cuda"`` or ``None``/``"auto"`` use CUDA when it is available, else the CPU
                (a warning is issued when ``"cuda"`` was asked for but is missing); ``"cpu"``
                forces the CPU. CUDA is never required.
        """
        if device not in (None, "auto", "cpu", "cuda"):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or None, got {device!r}")
        use_cuda = device != "cpu" and torch.cuda.is_available()
        if device == "cuda" and not use_cuda:
            warnings.warn("CUDA requested but not available; using the CPU", stacklevel=2)
        model, _ = load_checkpoint(Path(path))
        return cls(model, torch.device("cuda" if use_cuda else "cpu"), file_sha256(Path(path)))

    @property
    def checkpoint_sha256(self) -> str:
        """Hex SHA-256 of the checkpoint file the weights came from ("" if built in memory)."""
        return self._sha256

    @property
    def config(self) -> UNetConfig:
        """The architecture of the loaded network."""
        return self.model.config

    def predict(
        self,
        color: np.ndarray,
        full_resolution_features: bool = True,
        geometry: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel class probabilities and deep features of one frame (paper eqs. 8-9 inputs).

        Args:
            color: (H, W, 3) uint8 RGB image (any size; 320x240 is the processing resolution).
            full_resolution_features: False returns the features at the resolution the network
                computes them (1/``stem_stride``), saving the 64-channel upsampling.
            geometry: (H, W, G) float32 ``geometry_input`` channels; required when the network
                has geometry inputs (G = ``config.geometry_channels``), ignored otherwise.

        Returns:
            probs: (n_classes, H, W) float32 softmax over ``TRAINED_CLASSES`` (sums to 1 per pixel).
            features: (feature_dim, H, W) float32 deep feature map F^CNN_t (or at 1/stride).
        """
        x = torch.from_numpy(network_input(color, geometry, self.config)).to(self.device)
        x = x.unsqueeze(0).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            logits, features = self.model(x, full_resolution_features)
            probs = torch.softmax(logits[0], dim=0)
        return (
            np.ascontiguousarray(probs.cpu().numpy(), dtype=np.float32),
            np.ascontiguousarray(features[0].cpu().numpy(), dtype=np.float32),
        )


def network_input(color: np.ndarray, geometry: np.ndarray | None, config: UNetConfig) -> np.ndarray:
    """The (C, H, W) float32 input of one frame: RGB in [0, 255], then the geometry channels.

    Raises ValueError for a wrong colour image or a missing or mis-sized geometry input."""
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(
            f"color must be (H, W, 3) uint8 RGB, got shape {color.shape} dtype {color.dtype}"
        )
    g = config.geometry_channels
    if g == 0:
        return np.ascontiguousarray(color.transpose(2, 0, 1), dtype=np.float32)
    if geometry is None:
        raise ValueError(f"this network needs {config.geometry} inputs (depth) besides colour")
    if geometry.shape != (*color.shape[:2], g):
        raise ValueError(
            f"geometry must be {(*color.shape[:2], g)} for this frame, got {geometry.shape}"
        )
    out = np.empty((3 + g, *color.shape[:2]), np.float32)
    out[:3] = color.transpose(2, 0, 1)
    out[3:] = geometry.transpose(2, 0, 1)
    return out


def add_geometry_inputs(model: UNet, geometry: str = "normal_depth") -> UNet:
    """A copy of ``model`` with ``geometry`` input channels, fine-tuning's start: an RGB network
    gets zero stem weights for every geometry channel, so it computes exactly what ``model``
    computes until it is trained; a ``normal_depth`` network becoming ``gravity`` keeps its
    normal and depth weights (a level camera's gravity-frame normal is its camera-frame one)
    and gets zero weights for the height."""
    have = model.config.geometry
    if geometry not in GEOMETRY_CHANNELS or geometry == "none":
        raise ValueError(f"no geometry inputs named {geometry!r}")
    if have == geometry or (have != "none" and (have, geometry) != ("normal_depth", "gravity")):
        raise ValueError(f"the network already has {have} inputs, cannot add {geometry}")
    config = model.config.model_copy(update={"geometry": geometry})
    out = UNet(config)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    key = "encoder.0.0.weight"
    weight = state[key]
    added = config.in_channels - model.config.in_channels
    extra = torch.zeros((weight.shape[0], added, *tuple(weight.shape[2:])), dtype=weight.dtype)
    state[key] = torch.cat([weight, extra], dim=1)
    out.load_state_dict(state)
    return out.train(model.training)
