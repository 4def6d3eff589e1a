"""enforce_connectivity against a plain-Python reference on tiny noisy label images: fragments
from scipy.ndimage.label (4-connected), anchors (largest fragment per label, raster-first on
ties, or >= min_size), then FIFO growth from the anchors in raster order (up, down, left, right)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from scipy import ndimage

from inseg_log.algorithms.slic import enforce_connectivity


def _reference(labels: np.ndarray, min_size: int) -> tuple[np.ndarray, int]:
    h, w = labels.shape
    fragments = []  # (first raster pixel, label, pixel mask)
    for value in np.unique(labels):
        comp, n = ndimage.label(labels == value)  # 4-connectivity by default
        for c in range(1, n + 1):
            mask = comp == c
            fragments.append((int(np.flatnonzero(mask.ravel())[0]), int(value), mask))
    fragments.sort(key=lambda f: f[0])
    largest: dict[int, tuple[int, int]] = {}
    for i, (_, value, mask) in enumerate(fragments):
        size = int(mask.sum())
        if value not in largest or size > largest[value][1]:
            largest[value] = (i, size)
    out = np.full((h, w), -1, np.int64)
    k = 0
    for i, (_, value, mask) in enumerate(fragments):
        if largest[value][0] == i or mask.sum() >= min_size:
            out[mask] = k
            k += 1
    queue = deque((y, x) for y in range(h) for x in range(w) if out[y, x] >= 0)
    while queue:
        y, x = queue.popleft()
        for ny, nx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
            if 0 <= ny < h and 0 <= nx < w and out[ny, nx] < 0:
                out[ny, nx] = out[y, x]
                queue.append((ny, nx))
    return out, k


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_enforce_connectivity_matches_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    blocks = (np.arange(12)[:, None] // 4) * 4 + np.arange(16)[None, :] // 4
    labels = np.where(rng.random((12, 16)) < 0.3, rng.integers(0, 12, (12, 16)), blocks)
    got, k = enforce_connectivity(labels.astype(np.int32), 3)
    want, k_want = _reference(labels, 3)
    assert k == k_want
    np.testing.assert_array_equal(got, want)
