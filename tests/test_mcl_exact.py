"""The fast clustering path is bit for bit the reference one: the transition matrix against the
scipy construction, the MCL iterations (with copied unchanged rows) against a plain Python
transcription of the iteration, the components against scipy's connected components."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from inseg_log.algorithms.mcl import (
    MclConfig,
    _components,
    _sparse_mcl_run,
    _target_components,
    _transition_csr,
    cluster_segments,
    markov_cluster_sparse,
    segment_distances,
    similarity_graph,
)


def _distances(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cnn = rng.normal(size=(n, 8))
    geo = rng.normal(size=(n, 6))
    cnn /= np.linalg.norm(cnn, axis=1, keepdims=True)
    geo /= np.linalg.norm(geo, axis=1, keepdims=True)
    entropy = rng.uniform(0, 2, n)
    return segment_distances(cnn, geo, entropy, MclConfig(shape_weight=0.0))


def _scipy_transition(d: np.ndarray, config: MclConfig):
    """T as markov_cluster_sparse builds it from similarity_graph, with scipy."""
    s = sp.csr_matrix(similarity_graph(d, config), dtype=np.float64, copy=True)
    t = s.T.tocsr()
    t.setdiag(np.ones(t.shape[0]))
    t.eliminate_zeros()
    t.sort_indices()
    totals = np.asarray(t.sum(axis=1)).ravel()
    t = sp.diags(np.where(totals > 0, 1.0 / np.where(totals > 0, totals, 1.0), 0.0)) @ t
    t = t.tocsr()
    t.sort_indices()
    return t.indptr.astype(np.int64), t.indices.astype(np.int64), t.data


@pytest.mark.parametrize(
    ("seed", "n", "knn", "threshold"),
    [(0, 40, 5, 0.0), (1, 25, 10, 0.0), (2, 8, 10, 0.0), (3, 60, 3, 0.2), (4, 1, 10, 0.0)],
)
def test_transition_matrix_equals_the_scipy_construction(seed, n, knn, threshold) -> None:
    d = _distances(seed, n)
    config = MclConfig(knn=knn, similarity_threshold=threshold)
    for ours, theirs in zip(_transition_csr(d, config), _scipy_transition(d, config), strict=True):
        assert ours.dtype == theirs.dtype
        np.testing.assert_array_equal(ours, theirs)
    assert _transition_csr(np.zeros((0, 0)), config)[0].tolist() == [0]


def _reference_step(indptr, indices, data, inflation, threshold, top_k):
    """One sparse MCL iteration in plain Python (the documented rules, no row copying)."""
    n = len(indptr) - 1
    out_ptr, out_idx, out_val, delta = [0], [], [], 0.0
    for i in range(n):
        acc: dict[int, float] = {}  # first-touch order
        for p in range(indptr[i], indptr[i + 1]):
            k, tik = int(indices[p]), float(data[p])
            for q in range(indptr[k], indptr[k + 1]):
                j = int(indices[q])
                acc[j] = acc.get(j, 0.0) + tik * float(data[q])
        v = {j: (a * a if inflation == 2.0 else a**inflation) for j, a in acc.items()}
        total = 0.0
        for x in v.values():
            total += x
        peak = max(v.values(), default=0.0)
        cols = [j for j, x in v.items() if not (x < threshold * total and x < peak)]
        if top_k > 0 and len(cols) > top_k:
            best = set(sorted(cols, key=lambda j: (-v[j], j))[:top_k])  # ties: lower index
            cols = [j for j in cols if j in best]
        kept = 0.0
        for j in cols:
            kept += v[j]
        old = {int(indices[p]): float(data[p]) for p in range(indptr[i], indptr[i + 1])}
        for j in cols:
            x = v[j] / kept if kept > 0.0 else 0.0
            if x != 0.0:
                out_idx.append(j)
                out_val.append(x)
            delta = max(delta, abs(x - old.pop(j, 0.0)))
        for rest in old.values():
            delta = max(delta, rest)
        out_ptr.append(len(out_idx))
    return np.array(out_ptr), np.array(out_idx, dtype=np.int64), np.array(out_val), delta


def _reference_run(indptr, indices, data, config: MclConfig):
    top_k = config.prune_top_k or 0
    for it in range(1, config.max_iter + 1):
        indptr, indices, data, delta = _reference_step(
            indptr, indices, data, config.inflation, config.prune_threshold, top_k
        )
        if delta < config.tol:
            return indptr, indices, data, it, True
    return indptr, indices, data, config.max_iter, False


@pytest.mark.parametrize(
    ("seed", "n", "inflation", "top_k"),
    [(0, 30, 1.6, 20), (1, 45, 2.0, 5), (2, 20, 1.6, None), (3, 45, 1.3, 3)],
)
def test_mcl_iterations_equal_a_plain_transcription(seed, n, inflation, top_k) -> None:
    config = MclConfig(knn=6, inflation=inflation, prune_top_k=top_k, max_iter=60)
    t = _transition_csr(_distances(seed, n), config)
    ref = _reference_run(*t, config)
    ours = _sparse_mcl_run(
        *t, config.inflation, config.prune_threshold, config.prune_top_k or 0, config.tol,
        config.max_iter,
    )  # fmt: skip
    assert ours[3:] == ref[3:]
    assert ref[3] >= 3  # enough iterations for rows to settle and be copied
    for a, b in zip(ours[:3], ref[:3], strict=True):
        np.testing.assert_array_equal(a, b)


def test_union_find_components_number_like_scipy() -> None:
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 50, 200):
        target = rng.integers(0, n, n)
        own = rng.random(n) < 0.3
        target[own] = np.arange(n)[own]
        ours, count = _target_components(target)
        theirs, their_count = _components(target)
        assert count == their_count
        np.testing.assert_array_equal(ours, theirs)


def test_cluster_segments_equals_the_scipy_path() -> None:
    rng = np.random.default_rng(9)
    n = 70
    group = rng.integers(0, 4, n)  # four groups of similar segments
    cnn = rng.normal(size=(4, 8))[group] + 0.1 * rng.normal(size=(n, 8))
    geo = rng.normal(size=(4, 6))[group] + 0.1 * rng.normal(size=(n, 6))
    entropy = rng.uniform(0, 2, n)
    config = MclConfig(shape_weight=0.0)
    ours = cluster_segments(cnn, geo, entropy, config)
    d = segment_distances(cnn, geo, entropy, config)
    theirs = markov_cluster_sparse(similarity_graph(d, config), config)
    np.testing.assert_array_equal(ours.assignment, theirs.assignment)
    assert (ours.n_clusters, ours.n_iter, ours.converged) == (
        theirs.n_clusters,
        theirs.n_iter,
        theirs.converged,
    )
    assert 1 < ours.n_clusters < n
