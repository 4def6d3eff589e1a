"""The calibrated affinity graph: shape cues, per-term scales, kNN graph, sparse MCL, the
distance cache, and clustering of real GOOD descriptors of a synthetic room."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from inseg_log.algorithms import graph_stats as gs
from inseg_log.algorithms.good import good_descriptors
from inseg_log.algorithms.mcl import (
    DistanceCache,
    DistanceInputs,
    MclConfig,
    _knn_lists,
    cluster_segments,
    entropy_weights,
    markov_cluster,
    markov_cluster_sparse,
    segment_distances,
    similarity_graph,
)
from inseg_log.algorithms.shape_cues import reference_frame, shape_cues
from inseg_log.classes import CLASS_ID

GOLDEN = Path(__file__).parent / "goldens" / "pipeline.mcap"


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _table(n: int, seed: int = 0, n_classes: int = 6):
    rng = np.random.default_rng(seed)
    classes = rng.integers(0, n_classes, n)
    cnn = _unit(rng.normal(size=(n_classes, 64))[classes] + 0.3 * rng.normal(size=(n, 64)))
    geo = _unit(rng.uniform(size=(n_classes, 75))[classes] ** 3 + 0.05 * rng.uniform(size=(n, 75)))
    shape = rng.normal(size=(n_classes, 4))[classes] + 0.1 * rng.normal(size=(n, 4))
    entropy = rng.uniform(0, np.log(9), n)
    return cnn, geo, entropy, shape, classes


def test_shape_cues_against_hand_computation() -> None:
    # First camera: 1.4 m above the world origin, z up, looking along world +x, level.
    # Camera axes in world: x_c -> -y_w, y_c -> -z_w (image down), z_c -> +x_w.
    r0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    pose0 = np.eye(4)
    pose0[:3, :3], pose0[:3, 3] = r0, [0, 0, 1.4]
    reference = reference_frame(pose0)
    np.testing.assert_allclose(reference[0], [0, 0, 1], atol=1e-12)  # up = world z
    np.testing.assert_allclose(reference[1], [0, 0, 1.4])
    # Later camera: 0.5 m along x, yawed 90 degrees about world z.
    yaw = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = yaw @ r0, [0.5, 0, 1.4]
    # A floor patch 1.4 m below (camera y is down: +1.4 along y_c) with normal along y_c, and a
    # wall patch 2 m ahead whose normal is the optical axis.
    extents = np.array([[2.0, 0.5, 0.01], [3.0, 2.0, 0.02]])
    normals = np.array([[0, 1.0, 0], [0, 0, -1.0]])
    centroids = np.array([[0, 1.4, 2.0], [0, -0.3, 2.0]])
    cues = shape_cues(extents, normals, centroids, pose, reference)
    np.testing.assert_allclose(cues[:, 0], np.log([2.0, 3.0]), rtol=1e-6)
    np.testing.assert_allclose(cues[:, 1], np.log([0.5, 2.0]), rtol=1e-6)
    np.testing.assert_allclose(cues[:, 2], [1.0, 0.0], atol=1e-6)  # floor horizontal, wall not
    np.testing.assert_allclose(cues[:, 3], [-1.4, 0.3], atol=1e-6)  # heights above camera 0


@pytest.mark.parametrize("mode", ["full", "geo_only", "cnn_only"])
@pytest.mark.parametrize("weighting", ["features", "distances"])
def test_distances_match_an_independent_formula(mode: str, weighting: str) -> None:
    cnn, geo, entropy, shape, _ = _table(12)
    config = MclConfig(mode=mode, weighting=weighting)
    d = segment_distances(cnn, geo, entropy, config, shape)
    w = entropy / np.log(9)
    cues = shape / np.array(config.shape_scales)
    for i, j in [(0, 1), (3, 7), (11, 2)]:
        dc = np.linalg.norm(cnn[i] - cnn[j]) / config.cnn_scale
        dg = np.linalg.norm(geo[i] - geo[j]) / config.geo_scale
        ds = config.shape_weight * np.linalg.norm(cues[i] - cues[j])
        if mode == "cnn_only":
            expected = dc
        elif mode == "geo_only":
            expected = dg + ds
        elif weighting == "distances":
            wij = (w[i] + w[j]) / 2
            expected = (1 - wij) * dc + wij * (dg + ds)
        else:  # eq. 11 as printed, each term over its scale
            expected = (
                np.linalg.norm((1 - w[i]) * cnn[i] - (1 - w[j]) * cnn[j]) / config.cnn_scale
                + np.linalg.norm(w[i] * geo[i] - w[j] * geo[j]) / config.geo_scale
                + config.shape_weight * np.linalg.norm(w[i] * cues[i] - w[j] * cues[j])
            )
        np.testing.assert_allclose(d[i, j], expected, rtol=1e-12)
    np.testing.assert_array_equal(d, d.T)
    np.testing.assert_array_equal(np.diag(d), 0.0)


def test_distances_weighting_equals_eq_11_when_entropies_are_equal() -> None:
    cnn, geo, _, shape, _ = _table(10)
    entropy = np.full(10, 0.7)
    a = segment_distances(cnn, geo, entropy, MclConfig(weighting="features"), shape)
    b = segment_distances(cnn, geo, entropy, MclConfig(weighting="distances"), shape)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_knn_lists_match_a_stable_argsort() -> None:
    rng = np.random.default_rng(3)
    d = np.round(rng.uniform(size=(40, 40)), 2)  # many ties
    d = (d + d.T) / 2
    np.fill_diagonal(d, 0)
    off = d.copy()
    np.fill_diagonal(off, np.inf)
    expected = np.argsort(off, axis=1, kind="stable")[:, :5]
    np.testing.assert_array_equal(_knn_lists(d, 5), expected)


def test_knn_graph_is_symmetric_and_keeps_each_nodes_neighbours() -> None:
    cnn, geo, entropy, shape, _ = _table(30)
    config = MclConfig(knn=4)
    d = segment_distances(cnn, geo, entropy, config, shape)
    graph = similarity_graph(d, config).toarray()
    assert np.array_equal(graph > 0, (graph > 0).T)
    np.testing.assert_array_equal(np.diag(graph), 1.0)
    nearest = np.argsort(d + np.diag(np.full(30, np.inf)), axis=1)[:, :4]
    for i in range(30):
        np.testing.assert_allclose(graph[i, nearest[i]], np.exp(-config.eta * d[i, nearest[i]]))


@pytest.mark.parametrize(("n", "knn"), [(25, None), (80, 6), (300, 10)])
def test_sparse_mcl_equals_dense_mcl(n: int, knn: int | None) -> None:
    cnn, geo, entropy, shape, _ = _table(n, seed=n)
    config = MclConfig(knn=knn, prune_top_k=None)  # the dense path prunes top-k after normalising
    graph = similarity_graph(segment_distances(cnn, geo, entropy, config, shape), config)
    dense = markov_cluster(graph.toarray(), config)
    sparse = markov_cluster_sparse(graph, config)
    np.testing.assert_array_equal(sparse.assignment, dense.assignment)
    assert (sparse.n_clusters, sparse.n_iter, sparse.converged) == (
        dense.n_clusters, dense.n_iter, dense.converged,
    )  # fmt: skip


def test_distance_cache_recomputes_changed_rows_only_and_is_bit_exact() -> None:
    cnn, geo, entropy, shape, _ = _table(60)
    labels = np.arange(100, 160)
    config = MclConfig()
    cache = DistanceCache()
    first = cache.distances(labels, DistanceInputs.build(cnn, geo, entropy, config, shape))
    assert cache.recomputed_rows == 60
    # Next frame: 5 segments updated, 2 removed, 3 new ones (labels ascending, as the table).
    rng = np.random.default_rng(9)
    keep = np.r_[0:20, 22:60]
    cnn2, geo2, ent2 = cnn[keep], geo[keep], entropy[keep]
    shape2, labels2 = shape[keep], labels[keep]
    changed = [1, 7, 30, 31, 50]
    cnn2[changed] = _unit(cnn2[changed] + 0.2 * rng.normal(size=(5, 64)))
    ent2[changed] += 0.1
    extra_cnn, extra_geo, extra_ent, extra_shape, _ = _table(3, seed=4)
    cnn2, geo2 = np.r_[cnn2, extra_cnn], np.r_[geo2, extra_geo]
    ent2, shape2 = np.r_[ent2, extra_ent], np.r_[shape2, extra_shape]
    labels2 = np.r_[labels2, [200, 201, 202]]
    inputs = DistanceInputs.build(cnn2, geo2, ent2, config, shape2)
    cached = cache.distances(labels2, inputs)
    assert cache.recomputed_rows == 5 + 3
    np.testing.assert_array_equal(cached, inputs.rows(np.arange(inputs.n)))
    assert first.shape == (60, 60)
    # Clustering with and without the cache gives the same result.
    a = cluster_segments(cnn2, geo2, ent2, config, shape2, cache=DistanceCache(), labels=labels2)
    b = cluster_segments(cnn2, geo2, ent2, config, shape2)
    np.testing.assert_array_equal(a.assignment, b.assignment)


def _room_segments():
    """GOOD descriptors and shape cues of the GT instances of one synthetic-room frame."""
    from inseg_log.algorithms.normals import vertex_map
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    source = SyntheticSource(SyntheticConfig(seed=1001, frames=300, width=160, height=120))
    frames = [source.frame(i) for i in range(0, 300, 15)]
    out = []
    reference = reference_frame(frames[0].gt_pose)
    for frame in frames:
        vertex = vertex_map(frame.depth, frame.intrinsics)
        valid = vertex[..., 2] > 0
        instance = frame.gt_instance.astype(np.int64)
        mask = valid & (instance > 0)
        labels, compact = np.unique(instance[mask], return_inverse=True)
        batch = good_descriptors(vertex[mask], compact, labels.size, min_points=50)
        cls = np.array([np.bincount(frame.gt_class[mask][compact == k]).argmax()
                        for k in range(labels.size)])  # fmt: skip
        cues = shape_cues(batch.extents, batch.normals, batch.centroids, frame.gt_pose, reference)
        ok = batch.valid
        out.append((batch.descriptors[ok], cues[ok], cls[ok]))
    geo = np.concatenate([g for g, _, _ in out])
    cues = np.concatenate([c for _, c, _ in out])
    classes = np.concatenate([k for _, _, k in out])
    return _unit(geo.astype(np.float64)), cues.astype(np.float64), classes


def test_geometry_keeps_planar_classes_of_different_size_and_orientation_apart() -> None:
    geo, cues, classes = _room_segments()
    planar = np.isin(classes, [CLASS_ID["wall"], CLASS_ID["floor"], CLASS_ID["picture"],
                               CLASS_ID["ceiling"], CLASS_ID["window"]])  # fmt: skip
    geo, cues, classes = geo[planar], cues[planar], classes[planar]
    assert {CLASS_ID["wall"], CLASS_ID["floor"], CLASS_ID["picture"]} <= set(classes.tolist())
    cnn = np.zeros((len(classes), 64))
    entropy = np.zeros(len(classes))
    result = cluster_segments(cnn, geo, entropy, MclConfig(mode="geo_only"), cues)
    assert result.n_clusters > 1
    clusters_of = {c: set(result.assignment[classes == c].tolist()) for c in np.unique(classes)}
    wall, floor, picture = (clusters_of[CLASS_ID[k]] for k in ("wall", "floor", "picture"))
    # Floors (horizontal) never share a cluster with walls or pictures (vertical) ...
    assert not floor & wall and not floor & picture
    # ... and most picture segments are not in a wall's cluster (size tells them apart).
    in_wall = np.isin(result.assignment[classes == CLASS_ID["picture"]], list(wall))
    assert in_wall.mean() < 0.5
    # GOOD alone (the paper's descriptor) cannot do this: one cluster or walls with pictures.
    alone = cluster_segments(cnn, geo, entropy, MclConfig(mode="geo_only", shape_weight=0.0))
    wall_alone = set(alone.assignment[classes == CLASS_ID["wall"]].tolist())
    picture_alone = alone.assignment[classes == CLASS_ID["picture"]]
    assert alone.n_clusters == 1 or np.isin(picture_alone, list(wall_alone)).mean() >= 0.5


@pytest.mark.skipif(not GOLDEN.is_file(), reason="pipeline golden missing")
def test_geo_only_on_the_pipeline_golden_gives_several_clusters() -> None:
    from inseg_log.arrays import unpack_array
    from inseg_log.replayer.reader import Recording

    with Recording.open(GOLDEN) as rec:
        table = list(rec.messages(["/features/segments"]))[-1].message
    labels = unpack_array(table.labels)
    shape = unpack_array(table.shape) if table.HasField("shape") else None
    assert shape is not None and shape.shape == (labels.size, 4)
    result = cluster_segments(
        unpack_array(table.cnn), unpack_array(table.geo), unpack_array(table.entropy),
        MclConfig(mode="geo_only"), shape,
    )  # fmt: skip
    assert labels.size >= 4 and result.n_clusters > 1


def test_inspect_graph_numbers_against_numpy(demo_recording: Path, cli) -> None:  # type: ignore[no-untyped-def]
    import json

    from inseg_log.arrays import unpack_array
    from inseg_log.replayer.reader import Recording

    result = cli("inspect-graph", str(demo_recording), "--json", "--set", "cluster.knn=3")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    with Recording.open(demo_recording) as rec:
        last = rec.processed_frames()[-1]
        table = next(iter(rec.messages(["/features/segments"], frames=[last]))).message
        cluster_config = rec.manifest.config["cluster"]
    cnn, geo = unpack_array(table.cnn).astype(float), unpack_array(table.geo).astype(float)
    entropy = unpack_array(table.entropy).astype(float)
    config = MclConfig(**{**cluster_config, "knn": 3})
    n = len(entropy)
    assert report["frame"] == last and report["segments"] == n
    i, j = np.triu_indices(n, 1)
    d_cnn = np.linalg.norm(cnn[i] - cnn[j], axis=1) / config.cnn_scale
    assert report["terms"]["cnn"]["median"] == pytest.approx(np.median(d_cnn), rel=1e-9)
    assert report["terms"]["cnn"]["max"] == pytest.approx(d_cnn.max(), rel=1e-9)
    w = entropy_weights(entropy)
    assert report["entropy_weight"]["mean"] == pytest.approx(w.mean(), rel=1e-9)
    d = segment_distances(cnn, geo, entropy, config, unpack_array(table.shape))
    s = np.exp(-config.eta * d)
    nearest = np.argsort(d + np.diag(np.full(n, np.inf)), axis=1, kind="stable")[:, :3]
    keep = np.zeros((n, n), bool)
    np.put_along_axis(keep, nearest, True, axis=1)
    keep |= keep.T
    edges = keep.sum(axis=1)
    assert report["degree"]["edges"]["median"] == pytest.approx(np.median(edges))
    assert report["similarity"]["max"] == pytest.approx(s[i, j][keep[i, j]].max(), rel=1e-9)
    assert report["clusters"] >= 1


def test_cluster_quality_counts() -> None:
    # 3 segments: two of class 5 (100 and 50 px), one of class 12 (80 px) + 20 px of class 5.
    counts = np.zeros((3, 14), int)
    counts[0, 5], counts[1, 5], counts[2, 12], counts[2, 5] = 100, 50, 80, 20
    quality = gs.cluster_quality(np.array([0, 0, 1]), counts)
    assert quality.purity == pytest.approx((150 + 80) / 250)
    assert quality.coverage == pytest.approx((150 / 170 + 1.0) / 2)
    assert quality.clusters_per_class == {5: 2, 12: 1}
    np.testing.assert_array_equal(quality.classes_per_cluster, [1, 2])


def test_id_change_fraction() -> None:
    # Segments 3 and 5 keep their ids, 8 changes, 9 is new, 1 left the map.
    fraction = gs.id_change_fraction(
        np.array([1, 3, 5, 8]), np.array([1, 1, 2, 2]), np.array([3, 5, 8, 9]),
        np.array([1, 2, 3, 3]),
    )  # fmt: skip
    assert fraction == pytest.approx(1 / 3)
    assert np.isnan(gs.id_change_fraction(np.array([1]), np.array([1]), np.array([2]),
                                          np.array([1])))  # fmt: skip


def test_recording_id_changes(demo_recording: Path) -> None:
    stats = gs.recording_id_changes(str(demo_recording))
    assert stats["frames"] == 3 and 0.0 <= stats["mean"] <= 1.0


def test_keep_largest_matches_a_stable_sort_with_ties() -> None:
    from inseg_log.algorithms.mcl import _keep_largest

    rng = np.random.default_rng(12)
    for trial in range(50):
        n = int(rng.integers(5, 60))
        k = int(rng.integers(1, n))
        cols = rng.permutation(200)[:n].astype(np.int64)
        acc = np.zeros(200)
        acc[cols] = np.round(rng.uniform(size=n), 1)  # many ties
        # Reference: k largest, ties to the lower column index.
        order = sorted(cols.tolist(), key=lambda j: (-acc[j], j))[:k]
        work = cols.copy()
        kept = _keep_largest(acc.copy(), work, n, k, np.empty(n), np.empty(n, np.int64))
        assert kept == k, trial
        assert sorted(work[:kept].tolist()) == sorted(order), trial


def test_distance_cache_sees_arrays_changed_in_place() -> None:
    cnn, geo, entropy, shape, _ = _table(20)
    labels = np.arange(20)
    config = MclConfig()
    cache = DistanceCache()
    cache.distances(labels, DistanceInputs.build(cnn, geo, entropy, config, shape))
    cnn[3] = _unit(np.ones((1, 64)))[0]  # the caller reuses its buffer
    inputs = DistanceInputs.build(cnn, geo, entropy, config, shape)
    d = cache.distances(labels, inputs)
    assert cache.recomputed_rows == 1
    np.testing.assert_array_equal(d, inputs.rows(np.arange(20)))


def test_sparse_mcl_on_a_dense_knn_graph() -> None:
    cnn, geo, entropy, shape, _ = _table(120, seed=5)
    dense = cluster_segments(cnn, geo, entropy, MclConfig(knn=None, prune_top_k=None), shape)
    full_knn = cluster_segments(cnn, geo, entropy, MclConfig(knn=500, prune_top_k=None), shape)
    np.testing.assert_array_equal(dense.assignment, full_knn.assignment)
