"""Labelled RGB frames for U-Net training, read from folders in the 7-Scenes layout.

Layout (as written by ``inseg_log.sources.sequence_writer.write_sequence``)::

    root/                          # a training root: one sequence or several sub-folders
        seq-00/                    # any depth of sub-folders; each folder is one sequence
            sequence.json          # optional; a "seed" key records the synthetic room seed
            frame-000000.color.png # (H, W, 3) 8-bit RGB (.png or .jpg)
            frame-000000.class.png # (H, W) uint16 class ids of ``inseg_log.classes.CLASS_ID``
            frame-000000.depth.png # (ignored here)
            ...

A root may also be a labelled-dataset source spec (``nyuv2:PATH.mat[,split=train]``,
``sunrgbd:PATH``, ``scannet:SCENE`` or a folder of scenes; ``inseg_log.sources.labelled``): its
frames become ``SourceFrame`` items whose ``gt_class`` (already mapped to the 13 classes) gives
the targets through the same ``class_ids_to_targets``.

A frame is used when both its ``.color`` image and ``.class.png`` exist. Class ids map to training
targets (uint8) by ``class_ids_to_targets``: ``TRAINED_CLASSES`` -> 0..8 in that order;
``NOVEL_CLASSES`` (ceiling, picture, tv, window) and 0 = unknown -> ``IGNORE_INDEX`` (255), so
their pixels never reach the loss and are never seen as a class.

Augmentation (training only, seeded per (seed, epoch, index) so the result does not depend on the
order in which items are read): random horizontal flip, brightness gain, contrast around the
image mean, per-channel colour gains ("hue-ish" white-balance shift), optional random crop.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from inseg_log.classes import CLASS_ID, CLASS_NAMES, TRAINED_CLASSES
from inseg_log.training.augment import DomainRandomConfig, paste_anomalies

#: Target value of pixels the loss ignores (novel classes and unknown).
IGNORE_INDEX = 255

_COLOR_SUFFIXES = (".color.png", ".color.jpg")


def _target_lookup() -> np.ndarray:
    lut = np.full(len(CLASS_NAMES), IGNORE_INDEX, dtype=np.uint8)
    for target, name in enumerate(TRAINED_CLASSES):
        lut[CLASS_ID[name]] = target
    return lut


_TARGET_LUT = _target_lookup()


def class_ids_to_targets(class_ids: np.ndarray) -> np.ndarray:
    """Map ground-truth class ids to training targets.

    Args:
        class_ids: (H, W) integer array of ``CLASS_ID`` values (0 = unknown, 1..13).

    Returns:
        (H, W) uint8: index into ``TRAINED_CLASSES`` (0..8), or ``IGNORE_INDEX`` for novel classes
        and unknown.
    """
    if not np.issubdtype(class_ids.dtype, np.integer):
        raise ValueError(f"class ids must be an integer array, got {class_ids.dtype}")
    if class_ids.size and (class_ids.min() < 0 or class_ids.max() >= len(CLASS_NAMES)):
        raise ValueError(
            f"class ids must lie in [0, {len(CLASS_NAMES) - 1}], "
            f"got [{class_ids.min()}, {class_ids.max()}]"
        )
    return _TARGET_LUT[class_ids]


@dataclass(frozen=True)
class LabelledFrame:
    """Paths of one labelled frame."""

    color: Path
    label: Path
    sequence: Path


@dataclass(frozen=True)
class SourceFrame:
    """Frame ``index`` of a labelled-dataset reader opened from ``spec``; ``sequence`` names the
    scene (the spec itself for NYU / SUN RGB-D single images, so they split by frame)."""

    spec: str
    index: int
    sequence: Path


_LABELLED_KINDS = ("nyuv2", "sunrgbd", "scannet")  # inseg_log.sources.labelled.LABELLED_KINDS


def is_source_spec(root: str | Path) -> bool:
    """True when ``root`` is a labelled-dataset spec (``nyuv2:...``) rather than a folder."""
    kind, sep, _ = str(root).partition(":")
    return bool(sep) and kind.strip().lower() in _LABELLED_KINDS


@lru_cache(maxsize=32)
def open_reader(spec: str, width: int = 320, height: int = 240) -> Any:
    """The reader of ``spec`` at ``width`` x ``height`` (cached: readers index files once).

    Raises:
        ValueError: one line, for a bad spec or layout.
    """
    from inseg_log.errors import InsegError
    from inseg_log.sources.errors import SourceError
    from inseg_log.sources.labelled import open_labelled
    from inseg_log.sources.spec import parse_spec

    try:
        kind, path, options = parse_spec(spec)
        return open_labelled(kind, Path(str(path)), width, height, **options)
    except (SourceError, InsegError) as exc:
        raise ValueError(str(exc)) from None
    except TypeError as exc:
        raise ValueError(f"invalid options in {spec!r}: {exc}") from None


def source_frames(spec: str) -> list[SourceFrame]:
    """The labelled frames of a dataset spec. A ``scannet:`` folder without ``color/`` stands for
    every scene folder below it (one spec per scene, sorted).

    Raises:
        ValueError: bad spec or layout, or a dataset without class labels.
    """
    from inseg_log.sources.spec import parse_spec

    kind, path, _ = parse_spec(spec)
    folder = Path(str(path)).expanduser()
    if kind == "scannet" and folder.is_dir() and not (folder / "color").is_dir():
        _, _, options = spec.partition(",")
        scenes = sorted(p.parent for p in folder.glob("*/color") if p.is_dir())
        if not scenes:
            raise ValueError(f"{folder}: no ScanNet scene folder (SCENE/color/, depth/, ...)")
        return [
            f
            for scene in scenes
            for f in source_frames(f"scannet:{scene}" + (f",{options}" if options else ""))
        ]
    reader = open_reader(spec)
    if not reader.describe().get("has_class_labels", True):
        raise ValueError(
            f"{spec}: no class labels to train on (SUN RGB-D needs FRAME/label37/, ScanNet "
            "needs label-filt/)"
        )
    return [SourceFrame(spec=spec, index=i, sequence=Path(spec)) for i in range(len(reader))]


def find_labelled_frames(root: Path) -> list[LabelledFrame]:
    """All labelled frames under ``root`` (recursively), sorted by path.

    Raises:
        FileNotFoundError: ``root`` is not a directory.
        ValueError: a ``.class.png`` has no matching colour image.
    """
    if is_source_spec(root):
        return source_frames(str(root))  # type: ignore[return-value]
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"training data folder not found: {root}")
    frames = []
    for label in sorted(root.rglob("frame-*.class.png")):
        stem = label.name[: -len(".class.png")]
        colors = [label.with_name(stem + s) for s in _COLOR_SUFFIXES]
        color = next((c for c in colors if c.is_file()), None)
        if color is None:
            raise ValueError(f"{label} has no colour image ({stem}.color.png|jpg)")
        frames.append(LabelledFrame(color=color, label=label, sequence=label.parent))
    return frames


def sequence_seed(sequence: Path) -> int | None:
    """The ``"seed"`` recorded in ``sequence/sequence.json``, or None when absent."""
    meta = Path(sequence) / "sequence.json"
    if not meta.is_file():
        return None
    seed = json.loads(meta.read_text()).get("seed")
    return int(seed) if isinstance(seed, int) else None


def read_labelled_frame(
    frame: LabelledFrame | SourceFrame, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Read one frame at ``width`` x ``height``.

    Returns:
        color: (height, width, 3) uint8 RGB (area-resampled if the file differs in size).
        targets: (height, width) uint8 training targets (nearest-resampled), see
        ``class_ids_to_targets``.
    """
    if isinstance(frame, SourceFrame):
        return _read_source_frame(frame, width, height)
    bgr = cv2.imread(str(frame.color), cv2.IMREAD_COLOR)
    class_ids = cv2.imread(str(frame.label), cv2.IMREAD_UNCHANGED)
    if bgr is None or class_ids is None:
        raise ValueError(f"cannot read {frame.color} or {frame.label}")
    if class_ids.ndim != 2:
        raise ValueError(f"{frame.label} must be a single-channel class-id image")
    if bgr.shape[:2] != class_ids.shape:
        raise ValueError(f"{frame.color} and {frame.label} differ in size")
    color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if color.shape[:2] != (height, width):
        color = cv2.resize(color, (width, height), interpolation=cv2.INTER_AREA)
        class_ids = cv2.resize(class_ids, (width, height), interpolation=cv2.INTER_NEAREST)
    return color, _targets(class_ids, str(frame.label))


def _targets(class_ids: np.ndarray, where: str) -> np.ndarray:
    """``class_ids_to_targets`` with a one-line error naming the frame whose classes do not fit."""
    try:
        return class_ids_to_targets(class_ids)
    except ValueError as exc:
        raise ValueError(
            f"{where}: {exc}; labels must be the 13 classes of inseg_log.classes (raw NYU, NYU40, "
            "SUN RGB-D 37 or ScanNet ids: read them with nyuv2:, sunrgbd: or scannet:)"
        ) from None


def _read_source_frame(
    frame: SourceFrame, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    from inseg_log.sources.errors import SourceError

    try:
        data = open_reader(frame.spec, width, height).frame(frame.index)
    except SourceError as exc:
        raise ValueError(str(exc)) from None
    if data.gt_class is None:
        raise ValueError(f"{frame.spec} frame {frame.index}: no class labels")
    return data.color, _targets(data.gt_class, f"{frame.spec} frame {frame.index}")


def read_labelled_geometry(
    frame: LabelledFrame | SourceFrame, width: int, height: int, mode: str = "normal_depth"
) -> np.ndarray:
    """(height, width, G) float32 ``mode`` network inputs of one frame (its depth and
    intrinsics, see ``inseg_log.training.geometry``); ValueError (one line) without depth."""
    from inseg_log.training.geometry import frame_geometry, read_depth_file

    if isinstance(frame, SourceFrame):
        from inseg_log.sources.errors import SourceError

        try:
            data = open_reader(frame.spec, width, height).frame(frame.index)
        except SourceError as exc:
            raise ValueError(str(exc)) from None
        return frame_geometry(data.depth, data.intrinsics.matrix(), mode)
    depth, k = read_depth_file(frame.color, width, height)
    return frame_geometry(depth, k, mode)


#: The anomalies' sizes and count (``DomainRandomConfig.anomalies``) of the shipped recipe.
_ANOMALY_SHAPES = DomainRandomConfig()


class AugmentConfig(BaseModel):
    """Photometric and flip augmentation of training frames."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    hflip: bool = Field(default=True, description="Flip horizontally with probability 1/2.")
    brightness: float = Field(default=0.25, ge=0.0, lt=1.0, description="Gain in 1 +- this.")
    contrast: float = Field(default=0.25, ge=0.0, lt=1.0, description="Contrast in 1 +- this.")
    channel_gain: float = Field(
        default=0.08, ge=0.0, lt=1.0, description="Per-channel (R, G, B) gain in 1 +- this."
    )
    p_anomaly: float = Field(
        default=0.0,
        ge=0.0,
        le=1.0,
        description="Share of training crops given 1-2 flat appearance anomalies whose pixels the "
        "loss pushes to the uniform softmax (outlier exposure, as the shipped default network was "
        "trained; training.augment.OUTLIER); 0: off.",
    )
    oe_weight: float = Field(
        default=0.5, ge=0.0, description="Weight of the outlier-exposure loss (with p_anomaly)."
    )


def augment(
    color: np.ndarray,
    targets: np.ndarray,
    config: AugmentConfig,
    rng: np.random.Generator,
    crop: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Randomly crop, flip and colour-jitter one frame.

    Args:
        color: (H, W, 3) uint8 RGB.
        targets: (H, W) uint8 targets.
        config: augmentation strengths.
        rng: source of randomness (the caller seeds it).
        crop: optional (width, height) of a random crop (must fit in the image).

    Returns:
        color: (h, w, 3) float32 RGB in [0, 255]; targets: (h, w) uint8.
    """
    color, targets, _ = augment_rgbd(color, targets, None, config, rng, crop)
    return color, targets


def augment_rgbd(
    color: np.ndarray,
    targets: np.ndarray,
    geometry: np.ndarray | None,
    config: AugmentConfig,
    rng: np.random.Generator,
    crop: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``augment`` with (H, W, G) geometry channels (or None) given the same crop and flip."""
    height, width = targets.shape
    x0 = y0 = 0
    crop_w, crop_h = width, height
    if crop is not None:
        crop_w, crop_h = crop
        if crop_w > width or crop_h > height:
            raise ValueError(f"crop {crop} larger than the image {width}x{height}")
        x0 = int(rng.integers(0, width - crop_w + 1))
        y0 = int(rng.integers(0, height - crop_h + 1))
        color = color[y0 : y0 + crop_h, x0 : x0 + crop_w]
        targets = targets[y0 : y0 + crop_h, x0 : x0 + crop_w]
    flip = config.hflip and rng.random() < 0.5
    if flip:
        color, targets = color[:, ::-1], targets[:, ::-1]
    if geometry is not None:
        from inseg_log.training.geometry import crop_flip

        geometry = crop_flip(geometry, y0, x0, crop_h, crop_w, flip)
    out = color.astype(np.float32)
    gain = 1.0 + rng.uniform(-config.brightness, config.brightness)
    contrast = 1.0 + rng.uniform(-config.contrast, config.contrast)
    channel = 1.0 + rng.uniform(-config.channel_gain, config.channel_gain, size=3)
    mean = out.mean()
    out = ((out - mean) * contrast + mean) * (gain * channel.astype(np.float32))
    out = np.clip(out, 0.0, 255.0)
    if config.p_anomaly > 0 and rng.random() < config.p_anomaly:
        unit = out / np.float32(255.0)
        targets = np.array(targets)  # a writable copy (targets may be a flipped view)
        paste_anomalies(unit, targets, _ANOMALY_SHAPES, rng)
        out = unit * np.float32(255.0)
    return out, np.ascontiguousarray(targets), geometry


class LabelledFrameDataset:
    """Indexable labelled frames producing network-ready arrays.

    ``dataset[i]`` (or ``dataset.item(i, epoch)``) returns ``(image (C, h, w) float32, targets
    (h, w) int64)``: RGB in [0, 255] (C = 3), then, unless ``geometry`` is ``"none"``, the
    frame's geometry channels (``"normal_depth"``: C = 7; ``"gravity"``: C = 8; from its depth
    and intrinsics). With ``augment=None``
    frames are returned unchanged at ``width`` x ``height``; otherwise augmented with a
    generator seeded by (seed, epoch, i).
    """

    def __init__(
        self,
        frames: list[LabelledFrame],
        width: int = 320,
        height: int = 240,
        augment_config: AugmentConfig | None = None,
        crop: tuple[int, int] | None = None,
        seed: int = 0,
        geometry: str = "none",
    ) -> None:
        if not frames:
            raise ValueError("dataset has no labelled frames")
        self.frames = list(frames)
        self.width, self.height = width, height
        self.augment_config = augment_config
        self.crop = crop
        self.seed = seed
        self.geometry = geometry

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.item(index, epoch=0)

    def item(self, index: int, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``index`` as augmented in ``epoch`` (see class docstring for shapes)."""
        frame = self.frames[index]
        color, targets = read_labelled_frame(frame, self.width, self.height)
        geometry = (
            read_labelled_geometry(frame, self.width, self.height, self.geometry)
            if self.geometry != "none"
            else None
        )
        if self.augment_config is None:
            image = color.astype(np.float32)
        else:
            rng = np.random.default_rng([self.seed, epoch, index])
            image, targets, geometry = augment_rgbd(
                color, targets, geometry, self.augment_config, rng, self.crop
            )
        if geometry is not None:
            image = np.concatenate([image, geometry], axis=2)
        return np.ascontiguousarray(image.transpose(2, 0, 1)), targets.astype(np.int64)
