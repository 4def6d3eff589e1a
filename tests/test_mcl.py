"""Tests of the entropy-weighted similarity (eqs. 10-11), MCL, the cluster tracker and the
cluster image."""

import numpy as np
import pytest

from inseg_log.algorithms.mcl import (
    ClusterTracker,
    MclConfig,
    cluster_image_u16,
    cluster_segments,
    entropy_weights,
    markov_cluster,
    segment_distances,
    similarity_matrix,
)

LOG9 = float(np.log(9.0))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _planted(seed: int, sizes=(7, 5, 9), noise: float = 0.01):
    """Groups of features around random unit centres; returns (f_cnn, f_geo, groups)."""
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(len(sizes)), sizes)
    perm = rng.permutation(groups.size)
    groups = groups[perm]
    centres_cnn = _unit(rng.normal(size=(len(sizes), 64)))
    centres_geo = _unit(rng.uniform(size=(len(sizes), 75)) ** 4)
    f_cnn = _unit(centres_cnn[groups] + noise * rng.normal(size=(groups.size, 64)))
    f_geo = _unit(centres_geo[groups] + noise * rng.normal(size=(groups.size, 75)))
    return f_cnn, f_geo, groups


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when a and b group the nodes identically (up to renumbering)."""
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


@pytest.mark.parametrize("mode", ["full", "geo_only", "cnn_only"])
def test_recovers_planted_clusters(mode: str) -> None:
    f_cnn, f_geo, groups = _planted(0)
    # Eq. 11 scales the features by (1 - w): segments of one class need similar entropies too.
    rng = np.random.default_rng(1)
    entropy = np.array([0.3, 1.0, 1.8])[groups] + rng.uniform(-0.01, 0.01, size=groups.size)
    result = cluster_segments(f_cnn, f_geo, entropy, MclConfig(mode=mode))
    assert result.converged
    assert result.n_clusters == 3
    assert _same_partition(result.assignment, groups)
    # Clusters are numbered by their smallest member.
    first_members = [int(np.flatnonzero(result.assignment == c)[0]) for c in range(3)]
    assert first_members == sorted(first_members)


def test_block_diagonal_similarity() -> None:
    blocks = [4, 6, 3, 5]
    n = sum(blocks)
    s = np.full((n, n), 1e-7)
    start = 0
    for size in blocks:
        s[start : start + size, start : start + size] = 0.8
        start += size
    np.fill_diagonal(s, 1.0)
    s[0, 0] = 0.5  # "one" must not write the self-loop into the caller's matrix
    original = np.asfortranarray(s)
    for self_loop in ("one", "max", "keep"):
        result = markov_cluster(original, MclConfig(self_loop=self_loop))
        np.testing.assert_array_equal(result.assignment, np.repeat(np.arange(4), blocks))
    assert original[0, 0] == 0.5


def test_deterministic_across_runs() -> None:
    rng = np.random.default_rng(2)
    f_cnn = _unit(rng.normal(size=(120, 64)))
    f_geo = _unit(rng.uniform(size=(120, 75)))
    entropy = rng.uniform(0, LOG9, size=120)
    config = MclConfig(eta=2.0)  # weak similarities: many merges, a hard case for ties
    first = cluster_segments(f_cnn, f_geo, entropy, config)
    s_first = similarity_matrix(f_cnn, f_geo, entropy, config)
    for _ in range(3):
        again = cluster_segments(f_cnn.copy(), f_geo.copy(), entropy.copy(), config)
        np.testing.assert_array_equal(again.assignment, first.assignment)
        assert again.n_iter == first.n_iter
        np.testing.assert_array_equal(similarity_matrix(f_cnn, f_geo, entropy, config), s_first)


def test_ablation_modes_ignore_the_other_feature() -> None:
    f_cnn, f_geo, _ = _planted(3)
    rng = np.random.default_rng(4)
    entropy = rng.uniform(0, LOG9, size=f_cnn.shape[0])
    other_cnn = _unit(rng.normal(size=f_cnn.shape))
    other_geo = _unit(rng.uniform(size=f_geo.shape))
    geo_only, cnn_only = MclConfig(mode="geo_only"), MclConfig(mode="cnn_only")
    geo = segment_distances(f_cnn, f_geo, entropy, geo_only)
    np.testing.assert_array_equal(geo, segment_distances(other_cnn, f_geo, entropy, geo_only))
    cnn = segment_distances(f_cnn, f_geo, entropy, cnn_only)
    np.testing.assert_array_equal(cnn, segment_distances(f_cnn, other_geo, entropy, cnn_only))
    a = cluster_segments(f_cnn, f_geo, entropy, MclConfig(mode="geo_only")).assignment
    b = cluster_segments(other_cnn, f_geo, entropy, MclConfig(mode="geo_only")).assignment
    np.testing.assert_array_equal(a, b)
    # Independent check of the formulas.
    sigma_geo, sigma_cnn = geo_only.geo_scale, cnn_only.cnn_scale
    np.testing.assert_allclose(geo[0, 1], np.linalg.norm(f_geo[0] - f_geo[1]) / sigma_geo)
    np.testing.assert_allclose(cnn[2, 3], np.linalg.norm(f_cnn[2] - f_cnn[3]) / sigma_cnn)


def test_full_distance_matches_eq_11_and_entropy_weighting() -> None:
    rng = np.random.default_rng(5)
    f_cnn = _unit(rng.normal(size=(4, 64)))
    f_geo = _unit(rng.uniform(size=(4, 75)))
    entropy = np.array([0.3, 1.1, LOG9, LOG9])
    paper = MclConfig(weighting="features", cnn_scale=1, geo_scale=1, shape_weight=0, knn=None)
    d = segment_distances(f_cnn, f_geo, entropy, paper)
    w = entropy / LOG9
    expected = np.linalg.norm((1 - w[0]) * f_cnn[0] - (1 - w[1]) * f_cnn[1]) + np.linalg.norm(
        w[0] * f_geo[0] - w[1] * f_geo[1]
    )
    np.testing.assert_allclose(d[0, 1], expected, rtol=1e-12)
    # Segments 2 and 3 have the maximal entropy log N: w = 1 and the CNN term vanishes.
    np.testing.assert_allclose(d[2, 3], np.linalg.norm(f_geo[2] - f_geo[3]), rtol=1e-12)
    changed = f_cnn.copy()
    changed[2:] = _unit(rng.normal(size=(2, 64)))
    assert segment_distances(changed, f_geo, entropy, paper)[2, 3] == d[2, 3]
    np.testing.assert_allclose(entropy_weights(np.array([0.0, LOG9, 2 * LOG9])), [0, 1, 1])
    s = similarity_matrix(f_cnn, f_geo, entropy, paper.model_copy(update={"eta": 6.0}))
    np.testing.assert_allclose(s[0, 1], np.exp(-6.0 * expected), rtol=1e-12)
    np.testing.assert_array_equal(np.diag(s), 1.0)


def test_knn_sparsification_keeps_k_neighbours_symmetrised() -> None:
    f_cnn, f_geo, _ = _planted(6)
    entropy = np.full(f_cnn.shape[0], 1.0)
    s = similarity_matrix(f_cnn, f_geo, entropy, MclConfig(knn=2))
    assert np.array_equal(s > 0, (s > 0).T)
    assert np.all((s > 0).sum(axis=1) >= 3)  # self + at least its own 2 neighbours


def test_tracker_keeps_ids_when_a_cluster_gains_a_member() -> None:
    tracker = ClusterTracker()
    labels = np.array([3, 5, 8, 9, 12])
    first = tracker.update(labels, np.array([0, 0, 1, 1, 2]))
    np.testing.assert_array_equal(first, [1, 1, 2, 2, 3])
    # Next frame: a new segment 15 joins the cluster of 8 and 9; MCL numbers clusters by their
    # smallest member, which now happens to be a different order.
    labels2 = np.array([3, 5, 8, 9, 12, 15])
    second = tracker.update(labels2, np.array([1, 1, 0, 0, 2, 0]))
    np.testing.assert_array_equal(second, [1, 1, 2, 2, 3, 2])
    # A brand-new cluster gets a fresh id; a vanished cluster's id is not reused.
    third = tracker.update(np.array([3, 5, 20]), np.array([0, 0, 1]))
    np.testing.assert_array_equal(third, [1, 1, 4])


def test_tracker_split_gives_the_larger_part_the_old_id_and_restores() -> None:
    tracker = ClusterTracker()
    labels = np.arange(1, 7)
    tracker.update(labels, np.zeros(6, dtype=int))
    snap = tracker.snapshot()
    split = tracker.update(labels, np.array([0, 1, 1, 1, 1, 0]))
    np.testing.assert_array_equal(split, [2, 1, 1, 1, 1, 2])
    other = ClusterTracker()
    other.restore(snap)
    np.testing.assert_array_equal(other.update(labels, np.array([0, 1, 1, 1, 1, 0])), split)


def test_cluster_image() -> None:
    rendered = np.array([[0, 3, 3], [5, 7, 0]], dtype=np.uint16)
    out = cluster_image_u16(rendered, labels=np.array([3, 5, 9]), cluster_ids=np.array([2, 4, 1]))
    np.testing.assert_array_equal(out, [[0, 2, 2], [4, 0, 0]])  # 7 is unmapped -> 0


def test_cluster_image_u16() -> None:
    rendered = np.array([[0, 3, 3], [5, 7, 0], [65535, 9, 3]], dtype=np.uint16)
    labels, ids = np.array([3, 5, 9, 65535]), np.array([2, 65535, 1, 7])
    out = cluster_image_u16(rendered, labels, ids)
    assert out.dtype == np.uint16
    # by hand; 7 is unmapped -> 0
    np.testing.assert_array_equal(out, [[0, 2, 2], [65535, 0, 0], [7, 1, 2]])
    with pytest.raises(ValueError, match="16UC1"):
        cluster_image_u16(rendered, labels, np.array([2, 65536, 1, 7]))
    # an id above 65535 is fine while its label is not on the image (tracked off-screen)
    wide = cluster_image_u16(rendered, np.array([3, 5, 9, 65535, 11]),
                             np.array([2, 65535, 1, 7, 70000]))  # fmt: skip
    np.testing.assert_array_equal(wide, out)
    with pytest.raises(ValueError, match="uint16"):
        cluster_image_u16(rendered.astype(np.int32), labels, ids)


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="square"):
        markov_cluster(np.ones((3, 4)))
    with pytest.raises(ValueError, match="non-negative"):
        markov_cluster(-np.ones((3, 3)))
    with pytest.raises(ValueError, match="disagree"):
        segment_distances(np.ones((3, 64)), np.ones((2, 75)), np.ones(3))
    with pytest.raises(ValueError, match="entropy"):
        entropy_weights(np.array([-1.0]))
    with pytest.raises(ValueError, match="unique"):
        ClusterTracker().update(np.array([1, 1]), np.array([0, 0]))
    with pytest.raises(ValueError, match=">= 0"):
        cluster_image_u16(np.array([[1]], np.uint16), np.array([-1]), np.array([1]))
    assert markov_cluster(np.zeros((0, 0))).n_clusters == 0
