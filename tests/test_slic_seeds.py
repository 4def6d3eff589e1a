"""SLIC seed gradient at the seed patches against a numpy whole-image gradient."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.slic import SlicConfig, _gradient_at, feature_planes, grid_seeds


def _numpy_gradient(planes: np.ndarray, alpha: float) -> np.ndarray:
    p = planes.astype(np.float64)
    _, h, w = p.shape
    g = np.full((h, w), np.inf)
    dx = p[:, 1:-1, 2:] - p[:, 1:-1, :-2]
    dy = p[:, 2:, 1:-1] - p[:, :-2, 1:-1]
    gl = np.linalg.norm(dx[:3], axis=0) + np.linalg.norm(dy[:3], axis=0)
    okx = (p[6, 1:-1, 2:] > 0.5) & (p[6, 1:-1, :-2] > 0.5)
    oky = (p[6, 2:, 1:-1] > 0.5) & (p[6, :-2, 1:-1] > 0.5)
    gn = np.where(okx, np.linalg.norm(dx[3:6], axis=0), 0) + np.where(
        oky, np.linalg.norm(dy[3:6], axis=0), 0
    )
    g[1:-1, 1:-1] = gl + alpha * gn
    return g


def test_gradient_at_matches_numpy_and_seeds_take_the_patch_minimum() -> None:
    rng = np.random.default_rng(2)
    h, w = 30, 40
    lab = rng.normal(scale=10, size=(h, w, 3)).astype(np.float32)
    normals = rng.normal(size=(h, w, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    valid = rng.random((h, w)) > 0.2
    planes = feature_planes(lab, normals, valid)
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    got = _gradient_at(planes, ys.ravel(), xs.ravel(), 1.0, 110.0).reshape(h, w)
    want = _numpy_gradient(planes, 110.0)
    np.testing.assert_allclose(got, want, rtol=1e-6)  # float32 differences in the kernel
    config = SlicConfig(n_superpixels=12)
    centres, _ = grid_seeds(planes, config)
    step = np.sqrt(h * w / 12)
    nx, ny = round(w / step), round(h / step)
    expected = []
    for gy in np.floor((np.arange(ny) + 0.5) * h / ny).astype(int):
        for gx in np.floor((np.arange(nx) + 0.5) * w / nx).astype(int):
            patch = [(gy + dy, gx + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
            expected.append(min(patch, key=lambda yx: want[yx]))  # first minimum, raster order
    assert [tuple(c) for c in centres[:, :2].astype(int).tolist()] == expected
