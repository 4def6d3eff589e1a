"""Superpixel adjacency against a plain set of neighbouring pixel pairs (random tiny labels)."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.merge import superpixel_adjacency


def test_adjacency_is_every_4_neighbour_pair_once() -> None:
    rng = np.random.default_rng(11)
    labels = rng.integers(0, 9, (7, 10))
    h, w = labels.shape
    pairs = set()
    for y in range(h):
        for x in range(w):
            for ny, nx in ((y, x + 1), (y + 1, x)):
                if ny < h and nx < w and labels[y, x] != labels[ny, nx]:
                    a, b = sorted((int(labels[y, x]), int(labels[ny, nx])))
                    pairs.add((a, b))
    got = superpixel_adjacency(labels)
    assert got.dtype == np.int32
    assert [tuple(p) for p in got.tolist()] == sorted(pairs)
