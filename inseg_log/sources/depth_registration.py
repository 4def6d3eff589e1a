"""Depth registration: a depth image reprojected into another (the colour) camera.

Used by the bag reader (``inseg_log.sources.bag_input``) when a recording holds depth from its
own camera (RealSense records so by default). Vectorised numpy: no per-pixel Python loop.
"""

from __future__ import annotations

import numpy as np

from inseg_log.frame import Intrinsics
from inseg_log.sources.errors import SourceError


def register_depth(
    depth_m: np.ndarray,
    depth_k: Intrinsics,
    target_k: Intrinsics,
    target_from_depth: np.ndarray,
) -> np.ndarray:
    """Reproject a depth image into another (colour) camera, with a z-buffer.

    Every valid depth pixel ``(u, v)`` with depth ``z`` is a small square of the depth image,
    ``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``. Its two corners are back-projected at depth
    ``z`` (``X = z K_d^-1 [x, y, 1]``), moved into the target camera (``X' = R X + t``) and
    projected (``x' = fx X'/Z' + cx``); the target pixels whose centres ``c`` fall in the
    projected box, ``ceil(x'_0) <= c < ceil(x'_1)`` half-open (and the same in y), receive the
    ``Z'`` of the pixel centre. Where several depth pixels land on one target pixel the nearest
    wins (minimum ``Z'``). This is the footprint splat of librealsense's ``align`` plus a
    z-buffer: magnifying the depth image leaves no holes, identical cameras give the input
    back exactly, and occluded background never overwrites foreground. Target pixels nothing
    lands on are 0.

    Args:
        depth_m: (Hd, Wd) float32 metres, 0 = no reading.
        depth_k: intrinsics of ``depth_m`` (its width x height).
        target_k: intrinsics of the output image (its width x height).
        target_from_depth: (4, 4) float64, ``p_target = T p_depth`` (metres).

    Returns:
        (target_k.height, target_k.width) float32 metres along the target optical axis.
    """
    if depth_m.shape != (depth_k.height, depth_k.width):
        raise SourceError(
            f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]} but its camera info says "
            f"{depth_k.width}x{depth_k.height}"
        )
    out_h, out_w = target_k.height, target_k.width
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    rot, trans = target_from_depth[:3, :3], target_from_depth[:3, 3]
    u, v = u.astype(np.float64), v.astype(np.float64)

    r, t = rot, trans

    def moved(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R (a z, b z, z) + t for normalised coordinates (a, b): (N,) each, no matmul."""
        return (
            z * (r[0, 0] * a + r[0, 1] * b + r[0, 2]) + t[0],
            z * (r[1, 0] * a + r[1, 1] * b + r[1, 2]) + t[1],
            z * (r[2, 0] * a + r[2, 1] * b + r[2, 2]) + t[2],
        )

    def corner(offset: float) -> tuple[np.ndarray, np.ndarray]:
        px, py, pz = moved(
            (u + offset - depth_k.cx) / depth_k.fx, (v + offset - depth_k.cy) / depth_k.fy
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            return target_k.fx * px / pz + target_k.cx, target_k.fy * py / pz + target_k.cy

    x0, y0 = corner(-0.5)
    x1, y1 = corner(0.5)
    # Depth of the pixel centre in the target camera (Z' of the centre point).
    zc = moved((u - depth_k.cx) / depth_k.fx, (v - depth_k.cy) / depth_k.fy)[2]
    ok = (zc > 0) & np.isfinite(x0) & np.isfinite(x1) & np.isfinite(y0) & np.isfinite(y1)
    # Target pixel centres c with lo <= c < hi (half-open, so neighbouring boxes never share).
    lo_x = np.ceil(np.minimum(x0, x1)[ok]).astype(np.int64)
    hi_x = np.ceil(np.maximum(x0, x1)[ok]).astype(np.int64) - 1
    lo_y = np.ceil(np.minimum(y0, y1)[ok]).astype(np.int64)
    hi_y = np.ceil(np.maximum(y0, y1)[ok]).astype(np.int64) - 1
    zc = zc[ok]
    inside = (hi_x >= 0) & (lo_x < out_w) & (hi_y >= 0) & (lo_y < out_h)
    lo_x, hi_x, lo_y, hi_y, zc = lo_x[inside], hi_x[inside], lo_y[inside], hi_y[inside], zc[inside]
    # z-buffer without a per-pixel loop: one int64 key per (target pixel, depth) candidate,
    # target index in the high 32 bits and the float32 depth's bits (which sort like the
    # positive floats they are) in the low ones; after one sort the first key of each target
    # pixel holds its minimum depth, exactly.
    keys = []
    if zc.size:
        z_bits = zc.astype(np.float32).view(np.uint32).astype(np.int64)
        span_x = int(np.clip((hi_x - lo_x).max(), -1, out_w)) + 1
        span_y = int(np.clip((hi_y - lo_y).max(), -1, out_h)) + 1
        for dy in range(span_y):  # footprint offsets (a few), vectorised over all pixels
            ty = lo_y + dy
            row_ok = (ty <= hi_y) & (ty >= 0) & (ty < out_h)
            for dx in range(span_x):
                tx = lo_x + dx
                hit = row_ok & (tx <= hi_x) & (tx >= 0) & (tx < out_w)
                keys.append(((ty[hit] * out_w + tx[hit]) << 32) | z_bits[hit])
    out = np.zeros(out_h * out_w, np.float32)
    if keys:
        key = np.sort(np.concatenate(keys))
        target = key >> 32
        first = np.ones(key.size, dtype=bool)
        first[1:] = target[1:] != target[:-1]
        out[target[first]] = (key[first] & 0xFFFFFFFF).astype(np.uint32).view(np.float32)
    return out.reshape(out_h, out_w).astype(np.float32)
