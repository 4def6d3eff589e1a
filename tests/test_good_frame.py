"""GOOD stage's per-frame grouping: the labels of R and their descriptors equal those of a
direct np.unique grouping (independent computation), gaps in the label ids included."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.good import GoodConfig, good_descriptors
from inseg_log.stages.good import frame_descriptors


def test_frame_descriptors_group_like_np_unique() -> None:
    rng = np.random.default_rng(3)
    h, w = 24, 32
    rendered = np.zeros((h, w), np.int64)
    rendered[:12, :16], rendered[:12, 16:], rendered[12:, :] = 3, 7, 50
    rendered[rng.random((h, w)) < 0.1] = 0
    vertex = rng.normal(size=(h, w, 3)).astype(np.float32)
    valid = rng.random((h, w)) > 0.2
    config = GoodConfig(min_points=5)
    labels, batch, counts = frame_descriptors(rendered, vertex, valid, config)

    mask = valid & (rendered > 0)
    expect_labels, inverse = np.unique(rendered[mask], return_inverse=True)
    expect = good_descriptors(
        vertex[mask], inverse, expect_labels.size, bins=config.bins, min_points=5
    )
    assert labels.tolist() == [3, 7, 50] == expect_labels.tolist()
    assert counts.tolist() == np.bincount(inverse).tolist()
    for got, want in zip(batch, expect, strict=True):
        np.testing.assert_array_equal(got, want)


def test_frame_descriptors_of_an_empty_frame() -> None:
    labels, batch, counts = frame_descriptors(
        np.zeros((4, 5), np.int64), np.zeros((4, 5, 3), np.float32), np.ones((4, 5), bool),
        GoodConfig(),
    )  # fmt: skip
    assert labels.size == 0 and counts.size == 0 and batch.descriptors.shape[0] == 0
