"""The source row of the stage table: camera and ground-truth channels, and their codecs.

Every source frame becomes these messages (Foxglove well-known schemas, so any MCAP tool shows
them): color ``rgb8``, depth ``16UC1`` (mm) or ``32FC1`` (m), calibration, and where the source has
ground truth the camera pose and the class and instance label images (``16UC1``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from scipy.spatial.transform import Rotation

from inseg_log.arrays import pack_image, timestamp, unpack_image
from inseg_log.frame import Frame, Intrinsics
from inseg_log.stage import Channel

COLOR = "/camera/color"
DEPTH = "/camera/depth"
CALIBRATION = "/camera/calibration"
GT_POSE = "/gt/pose"
GT_CLASS = "/gt/class"
GT_INSTANCE = "/gt/instance"

WORLD_FRAME = "world"
CAMERA_FRAME = "camera"

SOURCE_CHANNELS: tuple[Channel, ...] = (
    Channel(COLOR, RawImage, doc="color image, rgb8", view="color"),
    Channel(
        DEPTH, RawImage, doc="depth, 16UC1 millimetres or 32FC1 metres; 0 = missing", view="depth"
    ),
    Channel(CALIBRATION, CameraCalibration, doc="pinhole intrinsics (K, P), no distortion"),
    Channel(GT_POSE, FrameTransform, doc="ground-truth camera-to-world pose", view="gt_pose"),
    Channel(
        GT_CLASS,
        RawImage,
        doc="ground-truth class ids (inseg_log.classes), 16UC1",
        view="class_image",
    ),
    Channel(GT_INSTANCE, RawImage, doc="ground-truth instance ids, 16UC1", view="segment_image"),
)
SOURCE_TOPICS = tuple(c.topic for c in SOURCE_CHANNELS)


def pose_message(
    pose: np.ndarray, stamp_ns: int, parent: str = WORLD_FRAME, child: str = CAMERA_FRAME
) -> FrameTransform:
    """foxglove.FrameTransform for a (4, 4) child-to-parent (camera-to-world) transform."""
    pose = np.asarray(pose, dtype=np.float64)
    qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
    tx, ty, tz = pose[:3, 3]
    return FrameTransform(
        timestamp=timestamp(stamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=tx, y=ty, z=tz),
        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )


def pose_matrix(message: FrameTransform) -> np.ndarray:
    """(4, 4) float64 transform of a foxglove.FrameTransform."""
    r = message.rotation
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    t = message.translation
    pose[:3, 3] = (t.x, t.y, t.z)
    return pose


def calibration_message(intrinsics: Intrinsics, stamp_ns: int) -> CameraCalibration:
    """foxglove.CameraCalibration of a distortion-free pinhole camera."""
    k = intrinsics
    return CameraCalibration(
        timestamp=timestamp(stamp_ns),
        frame_id=CAMERA_FRAME,
        width=k.width,
        height=k.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def intrinsics_of(message: CameraCalibration) -> Intrinsics:
    """Intrinsics of a foxglove.CameraCalibration (from K)."""
    k = message.K
    return Intrinsics(
        fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=message.width, height=message.height
    )


def encode_depth(depth_m: np.ndarray, encoding: str, stamp_ns: int) -> RawImage:
    """Depth in metres -> RawImage; 16UC1 rounds to millimetres (0 stays 0 = missing). NaN,
    infinite, negative and (16UC1) out-of-range depths become 0."""
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if encoding == "16UC1":
        mm = np.rint(depth_m * np.float32(1000.0))  # NaN compares false below: 0
        keep = (mm > 0) & (mm <= 0xFFFF)
        return pack_image(np.where(keep, mm, 0).astype(np.uint16), "16UC1", stamp_ns)
    depth_m = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0)
    depth_m[depth_m < 0] = 0.0
    return pack_image(depth_m, "32FC1", stamp_ns)


def decode_depth(message: RawImage) -> np.ndarray:
    """RawImage depth -> (H, W) float32 metres with 0 for missing (NaN and inf become 0)."""
    image = unpack_image(message)
    if message.encoding == "16UC1":
        depth = image.astype(np.float32) * np.float32(0.001)
        depth[image == 0xFFFF] = 0.0
        return depth
    if message.encoding == "32FC1":
        depth = np.nan_to_num(image.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        depth[depth < 0] = 0.0
        return depth
    raise ValueError(f"unsupported depth encoding {message.encoding!r}")


def frame_messages(frame: Frame, depth_encoding: str) -> dict[str, Any]:
    """The source-row messages of one frame (ground truth only where the frame has it)."""
    h, w = frame.depth.shape
    if frame.color.shape[:2] != (h, w):
        raise ValueError(
            f"frame {frame.index}: color {frame.color.shape[:2]} and depth {(h, w)} sizes differ"
        )
    stamp = frame.timestamp_ns
    messages: dict[str, Any] = {
        COLOR: pack_image(frame.color, "rgb8", stamp),
        DEPTH: encode_depth(frame.depth, depth_encoding, stamp),
        CALIBRATION: calibration_message(frame.intrinsics, stamp),
    }
    if frame.gt_pose is not None:
        messages[GT_POSE] = pose_message(frame.gt_pose, stamp)
    if frame.gt_class is not None:
        messages[GT_CLASS] = pack_image(frame.gt_class, "16UC1", stamp)
    if frame.gt_instance is not None:
        messages[GT_INSTANCE] = pack_image(frame.gt_instance, "16UC1", stamp)
    return messages


def color_of(inputs: Mapping[str, Any]) -> np.ndarray:
    """(H, W, 3) uint8 RGB view of the frame's color message."""
    return unpack_image(inputs[COLOR])


def depth_of(inputs: Mapping[str, Any]) -> np.ndarray:
    """(H, W) float32 metres of the frame's depth message."""
    return decode_depth(inputs[DEPTH])
