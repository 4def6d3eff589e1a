"""Gravity from a frame's normals, and the network's gravity-aligned geometry inputs.

Indoor scenes are full of surfaces that are either level (floor, table and seat tops, ceiling)
or upright (walls, cabinet fronts), so the direction that most normals are parallel or
perpendicular to is gravity (Gupta, Arbelaez and Malik, CVPR 2013, the "HHA" encoding). With it
the network sees what a camera-frame normal hides: how high a surface is above the floor, and
whether it faces up, for any pitch and roll up to ~45 degrees (issue 13: real hand-held frames
are tilted in ways synthetic rooms do not imitate exactly).

Limit: the estimate starts from a level camera, so beyond ~45 degrees of tilt (a camera looking
steeply down at a desk) the floor's normals fall in the "perpendicular" set and it converges to
the other Manhattan axis (90 degrees off): the floor is then taken for a wall, and the heights
measure horizontal distance. The two answers fit the normals equally well; telling them apart
needs a prior on which surfaces face up (floors are seen more often than ceilings), not tried.

Camera frame: x right, y down, z forward (``slam_icp.vertex_normal_maps``).
"""

from __future__ import annotations

import numba
import numpy as np

#: Camera-frame "up" of a level camera, the estimate's starting point and prior.
LEVEL_UP = np.array([0.0, -1.0, 0.0])
#: Heights (m) are divided by this for the network input (rooms are 2.4-3 m high).
HEIGHT_SCALE_M = 3.0
#: Share of the lowest valid points ignored when placing the floor (noise, flying pixels).
_FLOOR_PERCENTILE = 1.0


def estimate_up(
    normal: np.ndarray,
    valid: np.ndarray,
    stride: int = 4,
    thresholds_deg: tuple[float, ...] = (45.0, 20.0),
    iterations: int = 3,
    prior_weight: float = 0.01,
) -> np.ndarray:
    """The camera-frame unit vector pointing up (against gravity), from surface normals.

    Gupta et al.'s estimate: with the current guess g, normals within ``t`` degrees of +-g form
    the "parallel" set and normals within ``t`` degrees of the plane orthogonal to g the
    "perpendicular" set; the new g minimises sum_par sin^2(n, g) + sum_perp cos^2(n, g), the
    smallest eigenvector of (N_perp^T N_perp - N_par^T N_par). A weak prior towards a level
    camera (``prior_weight`` x the number of normals, as sin^2(g, LEVEL_UP)) decides the
    directions a frame leaves free (one wall seen alone).

    Args:
        normal: (H, W, 3) float camera-frame unit normals.
        valid: (H, W) bool, True where ``normal`` is defined.
        stride: every ``stride``-th pixel in x and y is used.
        thresholds_deg: the sets' angular tolerances, one pass of ``iterations`` each.
        iterations: re-estimates per tolerance.
        prior_weight: weight of the level-camera prior per normal used.

    Returns:
        (3,) float64 unit vector with a non-negative component along ``LEVEL_UP``;
        ``LEVEL_UP`` when fewer than 30 normals are valid.
    """
    n = normal[::stride, ::stride][valid[::stride, ::stride]].astype(np.float64)
    if len(n) < 30:
        return LEVEL_UP.copy()
    prior = np.outer(LEVEL_UP, LEVEL_UP) * (prior_weight * len(n))
    up = LEVEL_UP.copy()
    for threshold in np.deg2rad(thresholds_deg):
        for _ in range(iterations):
            cos = np.abs(n @ up)
            parallel = n[cos > np.cos(threshold)]
            perpendicular = n[cos < np.sin(threshold)]
            scatter = perpendicular.T @ perpendicular - parallel.T @ parallel - prior
            up = np.linalg.eigh(scatter)[1][:, 0]
            if up @ LEVEL_UP < 0:
                up = -up
    return up


def gravity_axes(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows r, d, f: camera x made level, down (-``up``), and forward level, a right-handed
    frame equal to the camera's (x, y, z) for a level camera. ``axes @ v`` expresses a
    camera-frame vector v in it."""
    down = -np.asarray(up, np.float64) / np.linalg.norm(up)
    right = np.array([1.0, 0.0, 0.0]) - down[0] * down
    norm = np.linalg.norm(right)
    if norm < 1e-6:  # camera x along gravity (rolled 90 degrees): use z instead
        right = np.array([0.0, 0.0, 1.0]) - down[2] * down
        norm = np.linalg.norm(right)
    right /= norm
    return np.stack([right, down, np.cross(right, down)])


def gravity_geometry(
    normal: np.ndarray, vertex: np.ndarray, valid: np.ndarray, depth_scale_m: float
) -> np.ndarray:
    """The network's ``gravity`` input channels of one frame.

    Args:
        normal: (H, W, 3) float32 camera-frame unit normals.
        vertex: (H, W, 3) float32 camera-frame points in metres (z = depth).
        valid: (H, W) bool, True where both are defined.
        depth_scale_m: depth is divided by this (``unet.DEPTH_SCALE_M``).

    Returns:
        (H, W, 5) float32: the normal in ``gravity_axes`` (3; a level camera's equal the
        camera-frame normal), depth / ``depth_scale_m``, and the height above the floor (the
        1st percentile of the points' heights) / ``HEIGHT_SCALE_M``; all 0 where not
        ``valid``.
    """
    if normal.shape != vertex.shape or normal.shape[:2] != valid.shape:
        raise ValueError(
            f"normal, vertex (H, W, 3) and valid (H, W) must agree, got {normal.shape}, "
            f"{vertex.shape}, {valid.shape}"
        )
    axes = gravity_axes(estimate_up(normal, valid)).astype(np.float32)
    sample = vertex[::2, ::2][valid[::2, ::2]]
    if len(sample) == 0:
        sample = vertex[valid]
    floor = float(np.percentile(sample @ -axes[1], _FLOOR_PERCENTILE)) if len(sample) else 0.0
    return _gravity_channels(normal, vertex, valid, axes, floor, 1.0 / depth_scale_m)


@numba.njit(cache=True, nogil=True)
def _gravity_channels(
    normal: np.ndarray,
    vertex: np.ndarray,
    valid: np.ndarray,
    axes: np.ndarray,
    floor: float,
    inv_depth_scale: float,
) -> np.ndarray:
    """One pass over the pixels: the rotated normal, scaled depth and scaled height above
    ``floor`` (m) of ``gravity_geometry``, zeros where not ``valid``."""
    h, w = valid.shape
    out = np.zeros((h, w, 5), np.float32)
    inv_height = np.float32(1.0 / HEIGHT_SCALE_M)
    for y in range(h):
        for x in range(w):
            if not valid[y, x]:
                continue
            nx, ny, nz = normal[y, x, 0], normal[y, x, 1], normal[y, x, 2]
            px, py, pz = vertex[y, x, 0], vertex[y, x, 1], vertex[y, x, 2]
            for c in range(3):
                out[y, x, c] = axes[c, 0] * nx + axes[c, 1] * ny + axes[c, 2] * nz
            out[y, x, 3] = pz * inv_depth_scale
            height = -(axes[1, 0] * px + axes[1, 1] * py + axes[1, 2] * pz)
            out[y, x, 4] = (height - floor) * inv_height
    return out
