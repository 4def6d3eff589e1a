"""SegmentFeatures.sorted_labels: the labels held, ascending, after adds, merges and removals."""

from __future__ import annotations

import numpy as np

from inseg_log.algorithms.features import FeatureConfig, SegmentFeatures


def test_sorted_labels_track_the_table() -> None:
    store = SegmentFeatures(FeatureConfig(cnn_dim=2, geo_dim=1))
    rendered = np.array([[5, 5, 2], [9, 2, 0]])
    feats = np.ones((2, 2, 3), np.float32)
    store.update(rendered, feats, np.zeros((2, 3), np.float32), np.zeros((10, 1), np.float32),
                 np.zeros(10, bool))  # fmt: skip
    assert store.sorted_labels().tolist() == [2, 5, 9] == store.table().labels.tolist()
    store.remove(5)
    store.merge(9, 2)
    assert store.sorted_labels().tolist() == store.table().labels.tolist() == [2]
