"""The in-memory RGB-D frame every source yields and every stage starts from."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from inseg_log.sources.errors import SourceError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        # NaN or zero focal lengths used to record junk (exit 0) or divide by zero mid-run.
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0:
            raise SourceError(
                "camera intrinsics must be finite with fx, fy > 0, got "
                f"fx={self.fx:g} fy={self.fy:g} cx={self.cx:g} cy={self.cy:g}"
            )
        if self.width < 1 or self.height < 1:
            raise SourceError(f"camera image size must be >= 1x1, got {self.width}x{self.height}")

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics for the same camera resampled to ``width`` x ``height``.

        Uses the pixel-centre convention: a pixel centre ``u`` maps to ``(u + 0.5) * s - 0.5``.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )


@dataclass
class Frame:
    """One RGB-D frame at processing resolution.

    Attributes:
        index: 0-based frame number within the sequence.
        timestamp_ns: source time in nanoseconds (strictly increasing within a sequence).
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 metres along the optical axis; 0 marks a missing measurement.
        intrinsics: camera intrinsics for this resolution.
        gt_pose: (4, 4) float64 camera-to-world transform, or None when unknown.
        gt_class: (H, W) uint16 class ids (see ``inseg_log.classes``), or None.
        gt_instance: (H, W) uint16 instance ids (0 = none), or None.
    """

    index: int
    timestamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    gt_pose: np.ndarray | None = None
    gt_class: np.ndarray | None = None
    gt_instance: np.ndarray | None = None
    extras: dict[str, object] = field(default_factory=dict)
