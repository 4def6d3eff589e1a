"""Metric shape cues per segment: size, orientation to gravity, height (beyond the paper).

GOOD (Kasaei et al. 2016) bins each segment relative to its own extent, so it is size-free and
pose-invariant by design: a wall, a picture on it and a door are nearly the same descriptor. An
indoor map knows more than that. These four cues, averaged per segment like f_GEO (eq. 6), let
the geometric term tell such segments apart:

0. ``log_extent_1``: ln of the largest bounding-box side in the segment's LRF (m);
1. ``log_extent_2``: ln of the second side (m);
2. ``verticality``: ``|n . up|`` of the segment's least-spread axis (its normal, for a planar
   segment): 0 for walls and pictures, 1 for floors, ceilings and table tops;
3. ``height``: the centroid's height above the first camera along ``up`` (m): floors are below
   the camera, ceilings above it.

``up`` is the first camera's up vector in the world frame (-y of the image), which is gravity for
a camera held level at the start; the first camera's position is the height origin.
"""

from __future__ import annotations

import numpy as np

CUE_NAMES: tuple[str, ...] = ("log_extent_1", "log_extent_2", "verticality", "height")
#: Extents are clipped below at 1 cm before the logarithm (a few depth pixels).
MIN_EXTENT_M: float = 0.01
#: The camera's up direction in its own frame (x right, y down, z forward).
CAMERA_UP = np.array([0.0, -1.0, 0.0])


def reference_frame(world_from_camera: np.ndarray) -> np.ndarray:
    """(2, 3) float64: the first camera's up vector and position in the world frame.

    Args:
        world_from_camera: (4, 4) camera-to-world pose of the first frame, metres.
    """
    pose = np.asarray(world_from_camera, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"pose must be a finite (4, 4) matrix, got shape {pose.shape}")
    return np.stack([pose[:3, :3] @ CAMERA_UP, pose[:3, 3]])


def shape_cues(
    extents: np.ndarray,
    normals: np.ndarray,
    centroids: np.ndarray,
    world_from_camera: np.ndarray,
    reference: np.ndarray,
) -> np.ndarray:
    """The four cues of :data:`CUE_NAMES` for one frame's segments.

    Args:
        extents: (L, 3) LRF bounding-box sides, metres (GOOD's batch output).
        normals: (L, 3) least-spread axes in the camera frame (unit, sign arbitrary).
        centroids: (L, 3) centroids in the camera frame, metres.
        world_from_camera: (4, 4) this frame's camera-to-world pose.
        reference: (2, 3) :func:`reference_frame` of the first frame.

    Returns:
        (L, 4) float32 cues.
    """
    extents = np.asarray(extents, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    centroids = np.asarray(centroids, dtype=np.float64)
    n = extents.shape[0]
    if extents.shape != (n, 3) or normals.shape != (n, 3) or centroids.shape != (n, 3):
        raise ValueError(
            f"extents, normals, centroids must all be (L, 3): {extents.shape}, "
            f"{normals.shape}, {centroids.shape}"
        )
    pose = np.asarray(world_from_camera, dtype=np.float64)
    up, origin = np.asarray(reference, dtype=np.float64)
    rotation, translation = pose[:3, :3], pose[:3, 3]
    sides = np.sort(extents[:, :2], axis=1)[:, ::-1]  # LRF X is the largest spread, not side
    log_sides = np.log(np.maximum(sides, MIN_EXTENT_M))
    verticality = np.abs(normals @ rotation.T @ up)
    height = (centroids @ rotation.T + translation - origin) @ up
    return np.column_stack([log_sides, verticality, height]).astype(np.float32)
