"""The label map's one-pass frame points against numpy: valid finite pixels, world points,
normals, rays and voxel keys (``voxel_keys``); out-of-map points flagged."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.label_map import _frame_points, voxel_keys


def test_frame_points_match_numpy() -> None:
    rng = np.random.default_rng(5)
    n = 600
    vertex = rng.normal(scale=2.0, size=(n, 3)).astype(np.float32)
    vertex[::17, 1] = np.nan
    normal = rng.normal(size=(n, 3)).astype(np.float32)
    valid = rng.random(n) > 0.3
    angle = 0.4
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    trans = np.array([0.5, -1.0, 2.0])
    pix, points, normals, rays, keys, inside = _frame_points(
        vertex, normal, valid, rot, trans, 0.02
    )
    assert inside
    want_pix = np.flatnonzero(valid & np.isfinite(vertex).all(axis=1))
    np.testing.assert_array_equal(pix, want_pix)
    v = vertex[want_pix].astype(np.float64)
    np.testing.assert_allclose(points, v @ rot.T + trans, atol=1e-12)
    np.testing.assert_allclose(normals, normal[want_pix].astype(np.float64) @ rot.T, atol=1e-12)
    np.testing.assert_allclose(
        rays, (v @ rot.T) / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-12
    )
    np.testing.assert_array_equal(keys, voxel_keys(points, 0.02))


def test_frame_points_flag_points_outside_the_map() -> None:
    vertex = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1e5]], np.float32)
    *_, inside = _frame_points(
        vertex, np.zeros_like(vertex), np.ones(2, bool), np.eye(3), np.zeros(3), 0.02
    )
    assert not inside


def test_greedy_match_follows_the_overlap_order_and_thresholds() -> None:
    from inseg_log.algorithms.label_map import _greedy_match

    rng = np.random.default_rng(9)
    seg = rng.integers(0, 6, 40)
    lab = rng.integers(1, 9, 40)
    count = rng.integers(1, 60, 40)
    size = rng.integers(20, 150, 6)
    order = np.lexsort((lab, seg, -count))
    got = np.zeros(6, np.int64)
    _greedy_match(seg[order], lab[order], count[order], size, 20, 0.2, got)
    want, used = np.zeros(6, np.int64), set()
    for s, la, c in sorted(zip(seg, lab, count, strict=True), key=lambda t: (-t[2], t[0], t[1])):
        if want[s] or la in used or c < 20 or c < 0.2 * size[s]:
            continue
        want[s] = la
        used.add(la)
    np.testing.assert_array_equal(got, want)
    assert got.any()
