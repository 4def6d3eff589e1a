"""SLAM stage: dense frame-to-model tracking and fusion (paper sec. 3.1, "Dense SLAM")."""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

from inseg_log.algorithms.slam import DenseSlam, SlamConfig
from inseg_log.arrays import header
from inseg_log.camera import (
    CALIBRATION,
    COLOR,
    DEPTH,
    GT_POSE,
    color_of,
    depth_of,
    intrinsics_of,
    pose_matrix,
    pose_message,
)
from inseg_log.schemas.inseg.v1.geometry_pb2 import SlamStatus
from inseg_log.stage import Channel, FrameContext, Stage

POSE = "/slam/pose"
STATUS = "/slam/status"


class SlamStage(Stage):
    name = "slam"
    summary = "dense frame-to-model tracking (projective ICP) and TSDF fusion"
    config_model = SlamConfig
    inputs = (COLOR, DEPTH, CALIBRATION)
    optional_inputs = (GT_POSE,)
    outputs = (
        Channel(POSE, FrameTransform, doc="estimated camera-to-world pose", view="camera_pose"),
        Channel(STATUS, SlamStatus, doc="tracking status, residuals, map size", view="slam_status"),
    )
    stateful = True

    def __init__(self, config: SlamConfig, run: Any) -> None:
        super().__init__(config, run)
        self.slam = DenseSlam(config)

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        gt = pose_matrix(inputs[GT_POSE]) if GT_POSE in inputs else None
        result = self.slam.step(
            color_of(inputs), depth_of(inputs), intrinsics_of(inputs[CALIBRATION]), gt
        )
        head = header(frame.index, frame.stamp_ns)
        return {
            POSE: pose_message(result.pose, frame.stamp_ns),
            STATUS: SlamStatus(
                header=head,
                tracking_ok=result.tracking_ok,
                failure_reason="" if result.tracking_ok else result.reason,
                fitness=_finite(result.fitness),
                inlier_rmse=_finite(result.inlier_rmse),
                map_size=result.map_size,
                pose_source=self.config.pose_source,
                state=result.state,
                keyframe=result.keyframe,
                keyframes=result.keyframes,
                keyframe_store_bytes=self.slam.keyframes.nbytes,
            ),
        }

    def frame_note(self, outputs: Mapping[str, Any]) -> str | None:
        """Frames not fused: tracking rejected, lost (re-localising) or re-localised and not
        yet verified, with the kind of reason (its numbers left out, so frames group)."""
        status = outputs.get(STATUS)
        if status is None or status.tracking_ok:
            return None
        if status.state == "relocalised":
            if "verifying" in status.failure_reason:
                return "re-localised, not fused until a tracked frame verifies it"
            if status.keyframe >= 0:
                how = "a keyframe"
            elif "global" in status.failure_reason:
                how = "whole-map registration"
            else:
                how = "the last pose"
            return f"re-localised from {how}, not fused until verified"
        why = reason_kind(status.failure_reason)
        if status.pose_source == "ground_truth":  # nothing is tracked: only fusion is skipped
            return f"not fused ({why})"
        if status.state == "lost":
            return f"tracking lost, not fused ({why})"
        return f"tracking rejected, not fused ({why})"

    def snapshot(self) -> dict[str, np.ndarray]:
        return self.slam.snapshot()

    def restore(self, state: Mapping[str, np.ndarray]) -> None:
        self.slam.restore(dict(state))


def reason_kind(reason: str) -> str:
    """A tracking failure's reason without its numbers: ``"too few valid depth pixels (0)"`` ->
    ``"too few valid depth pixels"``, ``"lost: no keyframe verified"`` -> ``"no keyframe
    verified"``."""
    text = reason.removeprefix("lost:").strip()
    text = re.split(r"[\d(]", text, maxsplit=1)[0].strip(" <>=,.:")
    return text or "no reason given"


def _finite(value: float) -> float:
    return float(value) if np.isfinite(value) else 0.0
