"""Per-frame cost of GOOD + the feature update at 320x240, and of MCL at 250 segments.

Run: ``.venv/bin/pytest tests/bench_clustering.py --benchmark-enable -q``
(targets: GOOD + feature update <= 10 ms per frame; similarity + MCL <= 10 ms at 250 segments).
"""

from __future__ import annotations

import numpy as np
import pytest

from inseg_log.algorithms.features import SegmentFeatures
from inseg_log.algorithms.good import good_descriptors
from inseg_log.algorithms.mcl import MclConfig, cluster_segments, markov_cluster, similarity_matrix

H, W = 240, 320


def _voronoi_labels(n_segments: int, seed: int = 0) -> np.ndarray:
    """(H, W) labels 1..n of the nearest of n random seeds: superpixel-like compact regions."""
    rng = np.random.default_rng(seed)
    seeds = rng.uniform([0, 0], [H, W], size=(n_segments, 2))
    yy, xx = np.mgrid[0:H, 0:W]
    d = (yy[..., None] - seeds[:, 0]) ** 2 + (xx[..., None] - seeds[:, 1]) ** 2
    return (d.argmin(axis=-1) + 1).astype(np.int32)


def _frame(n_segments: int):
    rng = np.random.default_rng(1)
    rendered = _voronoi_labels(n_segments)
    rendered[:10] = 0  # some unlabelled pixels
    yy, xx = np.mgrid[0:H, 0:W]
    depth = 2.0 + 0.3 * np.sin(xx / 25.0) + 0.2 * np.cos(yy / 17.0)
    vertices = np.stack(
        [(xx - 160) / 292.5 * depth, (yy - 120) / 292.5 * depth, depth], axis=-1
    ).astype(np.float32)
    cnn = rng.normal(size=(64, H, W)).astype(np.float32)
    entropy = rng.uniform(0, np.log(9), size=(H, W)).astype(np.float32)
    return rendered, vertices, cnn, entropy


@pytest.mark.parametrize("n_segments", [100, 250])
def test_bench_good_and_feature_update(benchmark, n_segments: int) -> None:  # type: ignore[no-untyped-def]
    rendered, vertices, cnn, entropy = _frame(n_segments)
    features = SegmentFeatures()

    def step() -> None:
        mask = rendered > 0
        geo = good_descriptors(vertices[mask], rendered[mask], n_segments + 1)
        features.update(rendered, cnn, entropy, geo.descriptors, geo.valid)

    benchmark(step)
    assert features.n_segments == np.unique(rendered[rendered > 0]).size


@pytest.mark.parametrize("n_segments", [100, 250])
def test_bench_good_only(benchmark, n_segments: int) -> None:  # type: ignore[no-untyped-def]
    rendered, vertices, _, _ = _frame(n_segments)
    mask = rendered > 0
    pts, labels = vertices[mask], rendered[mask]
    result = benchmark(good_descriptors, pts, labels, n_segments + 1)
    assert result.valid.sum() >= 0.9 * n_segments


def _segment_table(n_segments: int, n_classes: int = 20):
    rng = np.random.default_rng(2)
    classes = rng.integers(0, n_classes, size=n_segments)
    centres_cnn = rng.normal(size=(n_classes, 64))
    centres_geo = rng.uniform(size=(n_classes, 75)) ** 3
    f_cnn = centres_cnn[classes] + 0.1 * rng.normal(size=(n_segments, 64))
    f_geo = centres_geo[classes] + 0.02 * rng.normal(size=(n_segments, 75))
    f_cnn /= np.linalg.norm(f_cnn, axis=1, keepdims=True)
    f_geo /= np.linalg.norm(f_geo, axis=1, keepdims=True)
    entropy = rng.uniform(0, np.log(9), size=n_classes)[classes]
    return f_cnn, f_geo, entropy


def test_bench_similarity_and_mcl_250(benchmark) -> None:  # type: ignore[no-untyped-def]
    f_cnn, f_geo, entropy = _segment_table(250)
    result = benchmark(cluster_segments, f_cnn, f_geo, entropy, MclConfig())
    assert result.converged


def test_bench_mcl_only_250(benchmark) -> None:  # type: ignore[no-untyped-def]
    f_cnn, f_geo, entropy = _segment_table(250)
    s = similarity_matrix(f_cnn, f_geo, entropy)
    result = benchmark(markov_cluster, s)
    assert result.converged


def _drifting_map(n_segments: int, n_frames: int, changed_per_frame: int, seed: int = 3):
    """A 1000-segment map seen over frames: each frame updates the features of the segments it
    sees (``changed_per_frame``, ~6 % of the map), as the feature stage does."""
    rng = np.random.default_rng(seed)
    n_classes = 25
    classes = rng.integers(0, n_classes, n_segments)
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    cnn = unit(rng.normal(size=(n_classes, 64))[classes] + 0.5 * rng.normal(size=(n_segments, 64)))
    geo = rng.uniform(size=(n_classes, 75))[classes] ** 3
    geo = unit(geo + 0.1 * rng.uniform(size=(n_segments, 75)))
    shape = rng.normal(size=(n_classes, 4))[classes] + 0.2 * rng.normal(size=(n_segments, 4))
    entropy = rng.uniform(0.5, 2.0, n_segments)
    frames = []
    for _ in range(n_frames):
        seen = rng.choice(n_segments, changed_per_frame, replace=False)
        cnn = cnn.copy()
        cnn[seen] = unit(cnn[seen] + 0.02 * rng.normal(size=(changed_per_frame, 64)))
        entropy = entropy.copy()
        entropy[seen] = np.clip(entropy[seen] + 0.01 * rng.normal(size=changed_per_frame), 0, 2.1)
        frames.append((cnn, geo, entropy, shape))
    return np.arange(1, n_segments + 1), frames


def test_bench_cluster_stage_1000_segments(benchmark) -> None:  # type: ignore[no-untyped-def]
    """The cluster stage's work per frame at 1000 live segments, 60 of them updated a frame
    (target: median <= 15 ms, p90 <= 30 ms on the 2-core machine)."""
    from inseg_log.algorithms.mcl import ClusterTracker, DistanceCache

    labels, frames = _drifting_map(1000, 40, 60)
    config = MclConfig()
    cache, tracker = DistanceCache(), ClusterTracker()
    state = {"k": 0}
    cluster_segments(*frames[0][:3], config, frames[0][3], cache=cache, labels=labels)

    def step() -> None:
        cnn, geo, entropy, shape = frames[1 + state["k"] % (len(frames) - 1)]
        state["k"] += 1
        result = cluster_segments(cnn, geo, entropy, config, shape, cache=cache, labels=labels)
        tracker.update(labels, result.assignment)

    benchmark.pedantic(step, rounds=30, iterations=1)
    assert cache.recomputed_rows <= 60
