"""Geometry inputs of training frames: depth files to the network's geometry channels.

The channels are computed exactly as the pipeline computes them at run time (the surface stage's
default depth range and discontinuity threshold, ``slam_icp.vertex_normal_maps``,
``unet.geometry_input``), so a network sees the same kind of input in training and in a run.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from inseg_log.algorithms.slam_icp import vertex_normal_maps
from inseg_log.algorithms.unet import network_geometry


def frame_geometry(depth: np.ndarray, k: np.ndarray, mode: str = "normal_depth") -> np.ndarray:
    """(H, W, G) float32 ``unet.network_geometry`` channels (G = ``GEOMETRY_CHANNELS[mode]``:
    4 for ``normal_depth``, 5 for ``gravity``) of a (H, W) depth map in metres (0 = missing)
    seen through the (3, 3) camera matrix ``k`` (pixels); ValueError for another ``mode``."""
    from inseg_log.stages.surface import SurfaceConfig

    cfg = SurfaceConfig()
    depth = np.where((depth >= cfg.depth_min) & (depth <= cfg.depth_max), depth, 0)
    vertex, normal, valid = vertex_normal_maps(depth.astype(np.float32), k, cfg.max_rel_jump)
    return network_geometry(mode, normal, vertex, valid)


def read_depth_file(color_path: Path, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth and camera matrix of a frame in the 7-Scenes layout, at ``width`` x ``height``.

    Reads ``frame-N.depth.png`` (uint16 millimetres) beside ``frame-N.color.png`` and the
    folder's ``camera-intrinsics.txt`` (3x3 K of the colour image's size); resamples the depth
    by nearest neighbour and scales K. Returns (height, width) float32 metres and (3, 3) K.
    Raises ValueError (one line) when either file is missing or unreadable.
    """
    depth_path = Path(str(color_path).replace(".color.", ".depth."))
    k_path = Path(color_path).parent / "camera-intrinsics.txt"
    raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED) if depth_path.is_file() else None
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{depth_path}: no readable depth image (the network needs depth)")
    try:
        k = np.loadtxt(k_path).reshape(3, 3)
    except (OSError, ValueError):
        raise ValueError(f"{k_path}: no 3x3 camera matrix (the network needs intrinsics)") from None
    color = cv2.imread(str(color_path), cv2.IMREAD_UNCHANGED)
    native_h, native_w = color.shape[:2] if color is not None else raw.shape
    depth = raw.astype(np.float32) * np.float32(1e-3)
    if depth.shape != (height, width):
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    scale = np.diag([width / native_w, height / native_h, 1.0])
    return depth, scale @ k


def crop_flip(
    geometry: np.ndarray, y0: int, x0: int, height: int, width: int, flip: bool
) -> np.ndarray:
    """The (height, width, G) crop of geometry channels at (y0, x0), mirrored left-right when
    ``flip`` (which negates the normal's first component: the camera frame's x axis, and the
    gravity frame's levelled x, point right)."""
    out = geometry[y0 : y0 + height, x0 : x0 + width]
    if flip:
        out = out[:, ::-1].copy()
        out[..., 0] *= -1.0
    return np.ascontiguousarray(out)
