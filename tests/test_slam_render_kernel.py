"""The ray cast's post-processing kernel (``slam_map.finish_render``) against the vectorised
numpy expressions it replaced (an independent computation): the same bytes, dtype and shape."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.slam_map import _count_positive, finish_render


def _numpy_reference(depth, vertex_o3d, normal_o3d, index8, ratio8, tsdf, trunc_m):
    hit = depth > 0
    sdf = np.sum(tsdf[np.where(hit[..., None], index8, 0)] * ratio8, axis=-1)
    corrected = np.where(hit, depth + sdf * trunc_m, 0).astype(np.float32)
    scale = np.divide(corrected, depth, out=np.zeros_like(corrected), where=hit)
    hit &= corrected > 0
    depth = np.where(hit, corrected, 0).astype(np.float32)
    vertex = np.where(hit[..., None], vertex_o3d * scale[..., None], 0).astype(np.float32)
    normal = np.where(hit[..., None], normal_o3d, 0).astype(np.float32)
    flip = np.sum(normal * vertex, axis=-1) > 0
    normal[flip] *= -1
    nearest = np.argmax(ratio8, axis=-1)
    index = np.take_along_axis(index8, nearest[..., None], axis=-1)[..., 0]
    return depth, vertex, normal, np.where(hit, index, -1).astype(np.int64)


def test_finish_render_matches_the_numpy_expressions_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    h, w, voxels = 30, 40, 5000
    depth = rng.uniform(0.3, 4.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = 0.0  # no hit
    depth[0, :5] = 0.01  # the correction takes these behind the camera: no hit either
    vertex = rng.normal(size=(h, w, 3)).astype(np.float32)
    normal = rng.normal(size=(h, w, 3)).astype(np.float32)
    normal[1, 1] = 0.0  # signed zeros
    index8 = rng.integers(0, voxels, (h, w, 8)).astype(np.int64)
    ratio8 = rng.dirichlet(np.ones(8), (h, w)).astype(np.float32)
    ratio8[2, 2] = 0.125  # a tie: the first heaviest voxel wins
    tsdf = rng.uniform(-1.0, 1.0, voxels).astype(np.float32)
    tsdf[index8[0, :5]] = -1.0
    trunc_m = np.float32(4.0 * 0.02)
    got = finish_render(depth, vertex, normal, index8, ratio8, tsdf, trunc_m)
    want = _numpy_reference(depth, vertex, normal, index8, ratio8, tsdf, trunc_m)
    assert (got[0][0, :5] == 0).all() and (got[3][0, :5] == -1).all()
    for a, b in zip(got, want, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()


def test_count_positive_counts_repeated_rows() -> None:
    values = np.array([[1.0, 0.0, -2.0], [0.5, 0.5, 0.0]], np.float32)
    rows = np.array([1, 0, 1], np.int32)
    assert _count_positive(values, rows) == int((values[rows] > 0).sum()) == 5
    assert _count_positive(values, rows[:0]) == 0
