"""The feature stage's label lookups against the NumPy operations they replace."""

from __future__ import annotations

import numpy as np
import pytest

from inseg_log.stages.features import _descriptors_of, _member


def _dense(seen, labels, descriptors, valid, dim):
    """The former code: a table indexed by label, written in message order."""
    n = int(max(seen.max(initial=0), labels.max(initial=0))) + 1
    geo = np.zeros((n, dim), np.float32)
    ok = np.zeros(n, bool)
    geo[labels] = descriptors
    ok[labels] = valid
    return geo[seen], ok[seen]


@pytest.mark.parametrize("order", ["ascending", "shuffled", "repeated", "empty"])
def test_descriptor_rows_equal_the_dense_table(order: str) -> None:
    rng = np.random.default_rng(3)
    labels = np.sort(rng.choice(np.arange(1, 5000), 60, replace=False))
    if order == "shuffled":
        labels = rng.permutation(labels)
    elif order == "repeated":
        labels = np.concatenate([labels, labels[:7]])
    elif order == "empty":
        labels = labels[:0]
    descriptors = rng.normal(size=(labels.size, 5)).astype(np.float32)
    valid = rng.random(labels.size) < 0.7
    # Seen labels: some with a descriptor, some without, one beyond every descriptor label.
    seen = np.unique(np.concatenate([labels[::2], rng.integers(1, 6000, 20), [7000]]))
    got = _descriptors_of(seen, labels, descriptors, valid, 5)
    want = _dense(seen, labels, descriptors, valid, 5)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert got[0].dtype == np.float32 and got[1].dtype == bool


def test_member_equals_isin() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        values = np.sort(rng.integers(0, 300, rng.integers(0, 50)))
        pool = rng.integers(0, 400, rng.integers(0, 50))
        np.testing.assert_array_equal(_member(values, pool), np.isin(values, pool))


def test_descriptor_arrays_that_disagree_are_refused() -> None:
    labels = np.array([1, 4, 9])
    with pytest.raises(ValueError, match="descriptors"):
        _descriptors_of(labels, labels, np.zeros((2, 5), np.float32), np.ones(3, bool), 5)
    with pytest.raises(ValueError, match="valid"):
        _descriptors_of(labels, labels, np.zeros((3, 5), np.float32), np.ones(2, bool), 5)
