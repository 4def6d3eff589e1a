"""Global registration of a depth frame against the whole TSDF map, for relocalisation beyond
the reach of ICP from the stored keyframes (a camera covered and carried into a view that no
keyframe is near).

FPFH descriptors (Rusu et al., ICRA 2009) of the map's surface points and of the frame's
points, mutual nearest matches in descriptor space, and a RANSAC over them that is seeded and
vectorised, so the same map and frame always give the same pose (Open3D's own RANSAC draws
its samples in threads and is not reproducible run to run; replay must be). The pose found is
only a first guess: the caller refines it by ICP against the map and decides whether to accept
it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d

#: Descriptor radius and normal radius in voxels of the downsampling grid.
FEATURE_RADIUS_VOXELS = 5.0
NORMAL_RADIUS_VOXELS = 2.5
#: Matches each RANSAC hypothesis is first scored on; the best are then scored on all matches.
SCORE_SUBSET = 256
RESCORED = 16


@dataclass(frozen=True)
class PointFeatures:
    """Points (N, 3) float64 metres, in their own frame, and their FPFH descriptors (N, 33)."""

    points: np.ndarray
    features: np.ndarray

    def __len__(self) -> int:
        return self.points.shape[0]


def point_features(
    points: np.ndarray, voxel: float, facing: np.ndarray | None = None
) -> PointFeatures:
    """FPFH descriptors of ``points`` (N, 3) metres after a ``voxel`` grid downsampling.

    Normals are estimated from the neighbours (the TSDF's own are too noisy for FPFH) and turned
    to face like ``facing`` (N, 3) (e.g. the TSDF's normals, which face the free space), or,
    without it, towards the origin (a camera-frame cloud): both sides must agree, since FPFH
    depends on the normals' signs.
    """
    # In a canonical order, before and after the grid: the map's points come out of Open3D in
    # a thread-dependent order, and the neighbour sums (normals, FPFH) and the matches' ties
    # follow the order; sorted, the same point set always gives the same descriptors.
    points = np.asarray(points, np.float64)
    order = _canonical(points)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[order]))
    if facing is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(facing, np.float64)[order])
    cloud = cloud.voxel_down_sample(voxel)
    grid_points = np.asarray(cloud.points)
    order = _canonical(grid_points)
    reference = np.asarray(cloud.normals)[order] if facing is not None else None
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(grid_points[order]))
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_VOXELS * voxel, max_nn=30)
    )
    normals = np.asarray(cloud.normals)
    if reference is None:
        reference = -np.asarray(cloud.points)  # towards the camera at the origin
    flip = np.einsum("ij,ij->i", normals, reference) < 0
    normals[flip] *= -1.0
    cloud.normals = o3d.utility.Vector3dVector(normals)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=FEATURE_RADIUS_VOXELS * voxel, max_nn=100)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(cloud, search)
    return PointFeatures(np.asarray(cloud.points), np.asarray(fpfh.data).T.copy())


def _canonical(points: np.ndarray) -> np.ndarray:
    """Indices (N,) sorting (N, 3) points by x, then y, then z."""
    return np.lexsort(points.T[::-1]) if len(points) else np.zeros(0, np.int64)


def mutual_matches(source: PointFeatures, target: PointFeatures) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (M,), (M,) of points that are each other's nearest descriptor (Euclidean;
    exhaustive, in a fixed order: a k-d tree is slow in 33 dimensions, and BLAS sums would
    depend on the thread count)."""
    if len(source) == 0 or len(target) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    to_target, to_source = _nearest_both_ways(
        np.ascontiguousarray(source.features, np.float32),
        np.ascontiguousarray(target.features.T, np.float32),
    )
    src = np.flatnonzero(to_source[to_target] == np.arange(len(source)))
    return src, to_target[src]


@numba.njit(cache=True, nogil=True)
def _nearest_both_ways(a: np.ndarray, bt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest row of b for each row of ``a`` (N, D), and nearest row of a for each column of
    ``bt`` (D, M) = b transposed; squared distances summed over D in order (ties: lower index)."""
    n, dim = a.shape
    m = bt.shape[1]
    to_b = np.zeros(n, dtype=np.int64)
    to_a = np.zeros(m, dtype=np.int64)
    best_b = np.full(m, np.inf, dtype=np.float32)
    acc = np.empty(m, dtype=np.float32)
    for i in range(n):
        acc[:] = 0.0
        for k in range(dim):
            aik = a[i, k]
            col = bt[k]
            for j in range(m):
                diff = aik - col[j]
                acc[j] += diff * diff
        best = np.inf
        for j in range(m):
            v = acc[j]
            if v < best:
                best = v
                to_b[i] = j
            if v < best_b[j]:
                best_b[j] = v
                to_a[j] = i
    return to_b, to_a


def rigid_fits(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotations (H, 3, 3) and translations (H, 3) taking each ``p[h]`` (H, K, 3)
    onto ``q[h]`` (Kabsch, with the reflection case turned into a rotation)."""
    pc, qc = p.mean(axis=1, keepdims=True), q.mean(axis=1, keepdims=True)
    cov = np.einsum("hki,hkj->hij", p - pc, q - qc)
    u, _, vt = np.linalg.svd(cov)
    flip = np.sign(np.linalg.det(np.einsum("hji,hkj->hik", vt, u)))
    vt[:, 2, :] *= flip[:, None]
    r = np.einsum("hji,hkj->hik", vt, u)
    t = qc[:, 0] - np.einsum("hij,hj->hi", r, pc[:, 0])
    return r, t


def _inliers(r: np.ndarray, t: np.ndarray, p: np.ndarray, q: np.ndarray, dist: float) -> np.ndarray:
    moved = np.einsum("hij,mj->hmi", r, p) + t[:, None, :]
    return (np.sum((moved - q[None]) ** 2, axis=2) < dist * dist).sum(axis=1)


def _consistent(p: np.ndarray, q: np.ndarray, tolerance: float, shortest: float) -> np.ndarray:
    """(H,) bool: samples whose three pairwise distances agree between ``p`` and ``q`` (H, 3, 3)
    within ``tolerance`` (relative) and are at least ``shortest`` metres (not degenerate)."""
    ok = np.ones(p.shape[0], dtype=bool)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        dp = np.linalg.norm(p[:, a] - p[:, b], axis=1)
        dq = np.linalg.norm(q[:, a] - q[:, b], axis=1)
        ok &= (np.abs(dp - dq) <= tolerance * np.maximum(dp, dq)) & (dp >= shortest)
    return ok


def register(
    source: PointFeatures,
    target: PointFeatures,
    inlier_dist: float,
    hypotheses: int,
    seed: int,
    min_inliers: int = 12,
    samples_per_hypothesis: int = 25,
) -> tuple[np.ndarray, int] | None:
    """The rigid transform (4, 4) taking ``source`` points onto ``target`` points that the most
    descriptor matches agree with (within ``inlier_dist`` metres), and that number; None when
    fewer than ``min_inliers`` agree.

    Three-match samples are drawn with ``seed``; those whose pairwise distances disagree by
    more than 10 % (no rigid motion maps them) are dropped before any fit, as in Open3D's
    edge-length checker; up to ``hypotheses`` of the rest are fitted and scored.
    """
    src, dst = mutual_matches(source, target)
    if src.size < max(3, min_inliers):
        return None
    p, q = source.points[src], target.points[dst]
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, src.size, size=(hypotheses * samples_per_hypothesis, 3))
    picks = picks[_consistent(p[picks], q[picks], 0.1, inlier_dist)][:hypotheses]
    if picks.shape[0] == 0:
        return None
    r, t = rigid_fits(p[picks], q[picks])
    subset = rng.permutation(src.size)[:SCORE_SUBSET]
    rough = _inliers(r, t, p[subset], q[subset], inlier_dist)
    top = np.argsort(-rough, kind="stable")[:RESCORED]
    counts = _inliers(r[top], t[top], p, q, inlier_dist)
    best = int(top[int(np.argmax(counts))])
    n_best = int(counts.max())
    if n_best < min_inliers:
        return None
    moved = np.einsum("ij,mj->mi", r[best], p) + t[best]  # as _inliers does
    inside = np.sum((moved - q) ** 2, axis=1) < inlier_dist * inlier_dist
    r_fit, t_fit = rigid_fits(p[inside][None], q[inside][None])  # refit on all agreeing matches
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = r_fit[0], t_fit[0]
    return pose, n_best


def map_features(grid: o3d.t.geometry.VoxelBlockGrid, voxel: float) -> PointFeatures:
    """FPFH descriptors of the surface of a TSDF voxel-block grid (world frame)."""
    cloud = grid.extract_point_cloud(weight_threshold=3.0)
    if cloud.is_empty():
        return PointFeatures(np.zeros((0, 3)), np.zeros((0, 33)))
    points = cloud.point.positions.numpy()
    normals = cloud.point.normals.numpy() if "normals" in cloud.point else None
    return point_features(points, voxel, facing=normals)


def frame_features(vertex: np.ndarray, valid: np.ndarray, voxel: float) -> PointFeatures:
    """FPFH descriptors of a frame's valid camera-frame points (``vertex`` (H, W, 3) metres)."""
    return point_features(vertex[valid].astype(np.float64), voxel)
