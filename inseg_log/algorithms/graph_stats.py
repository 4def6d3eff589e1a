"""Numbers that describe a clustering graph: distance and similarity distributions, node degree,
and how clusters relate to ground-truth classes.

Used by ``inseg-log inspect-graph`` to diagnose the affinity graph of eq. 11 and by the
calibration of :class:`inseg_log.algorithms.mcl.MclConfig`. Everything here is a pure function of
arrays; distances are the plain Euclidean ones of numpy (this is a diagnostic, not the
deterministic clustering path).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: Quantiles reported for every distribution.
QUANTILES: tuple[float, ...] = (0.0, 0.1, 0.5, 0.9, 1.0)


def distribution(values: np.ndarray) -> dict[str, float]:
    """min / p10 / median / p90 / max / mean of a 1-D array (all NaN when it is empty)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        return {k: float("nan") for k in ("min", "p10", "median", "p90", "max", "mean")}
    q = np.quantile(x, QUANTILES)
    return {
        "min": float(q[0]),
        "p10": float(q[1]),
        "median": float(q[2]),
        "p90": float(q[3]),
        "max": float(q[4]),
        "mean": float(x.mean()),
    }


def pairwise(a: np.ndarray) -> np.ndarray:
    """Euclidean distances between the rows of (L, D) ``a`` -> (L, L) float64."""
    a = np.asarray(a, dtype=np.float64)
    sq = np.einsum("ij,ij->i", a, a)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (a @ a.T)
    np.fill_diagonal(d2, 0.0)
    return np.sqrt(np.maximum(d2, 0.0))


def upper(matrix: np.ndarray) -> np.ndarray:
    """The strictly upper-triangular entries of a square matrix, (L (L-1) / 2,)."""
    i, j = np.triu_indices(matrix.shape[0], k=1)
    return np.asarray(matrix)[i, j]


def degree(similarity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per node of an (L, L) similarity: the number of non-zero off-diagonal edges (L,) int and
    the off-diagonal weight sum (L,) float."""
    s = np.asarray(similarity, dtype=np.float64).copy()
    np.fill_diagonal(s, 0.0)
    return (s > 0).sum(axis=1), s.sum(axis=1)


def segment_classes(
    rendered: np.ndarray, gt: np.ndarray, labels: np.ndarray, n_classes: int
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth class pixels of each segment in one frame.

    Args:
        rendered: (H, W) int segment label per pixel, 0 = none.
        gt: (H, W) int ground-truth class per pixel, 0 = unlabelled (ignored).
        labels: (L,) int segment labels (e.g. the feature table's rows).
        n_classes: number of class ids including 0.

    Returns:
        counts (L, n_classes) int64 pixels of each class under each segment (column 0 zero),
        majority (L,) int64 the segment's majority class (0 where it has no labelled pixel).
    """
    rendered = np.asarray(rendered, dtype=np.int64)
    gt = np.asarray(gt, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    if rendered.shape != gt.shape:
        raise ValueError(f"rendered {rendered.shape} and gt {gt.shape} differ in shape")
    top = int(max(rendered.max(initial=0), labels.max(initial=0))) + 1
    row = np.full(top, -1, dtype=np.int64)
    row[labels] = np.arange(labels.size)
    r = row[rendered.ravel()]
    g = gt.ravel()
    keep = (r >= 0) & (g > 0) & (g < n_classes)
    counts = np.zeros((labels.size, n_classes), dtype=np.int64)
    np.add.at(counts, (r[keep], g[keep]), 1)
    majority = np.where(counts.sum(axis=1) > 0, np.argmax(counts, axis=1), 0)
    return counts, majority


@dataclass(frozen=True)
class ClusterQuality:
    """How clusters of segments relate to ground-truth classes, weighted by labelled pixels.

    purity: fraction of labelled pixels whose cluster's majority class is their class.
    coverage: per class, the fraction of its pixels in its single largest cluster (mean over
    the classes present).
    classes_per_cluster: (C,) number of classes holding >= ``share`` of each cluster's pixels.
    clusters_per_class: {class id: number of clusters holding >= ``share`` of its pixels}.
    sizes: (C,) segments per cluster.
    """

    purity: float
    coverage: float
    classes_per_cluster: np.ndarray
    clusters_per_class: dict[int, int]
    sizes: np.ndarray


def cluster_quality(
    assignment: np.ndarray, class_counts: np.ndarray, share: float = 0.1
) -> ClusterQuality:
    """Purity and coverage of a clustering.

    Args:
        assignment: (L,) int cluster index per segment, 0 .. C-1.
        class_counts: (L, K) int pixels of each class per segment (:func:`segment_classes`).
        share: a class counts as present in a cluster (and a cluster in a class) when it holds at
            least this fraction of the pixels.
    """
    assignment = np.asarray(assignment, dtype=np.int64)
    counts = np.asarray(class_counts, dtype=np.int64)
    n_clusters = int(assignment.max(initial=-1)) + 1
    per_cluster = np.zeros((n_clusters, counts.shape[1]), dtype=np.int64)
    np.add.at(per_cluster, assignment, counts)
    total = per_cluster.sum()
    sizes = np.bincount(assignment, minlength=n_clusters)
    if total == 0:
        return ClusterQuality(float("nan"), float("nan"), np.zeros(n_clusters, int), {}, sizes)
    purity = float(per_cluster.max(axis=1).sum() / total)
    class_total = per_cluster.sum(axis=0)
    present = np.flatnonzero(class_total > 0)
    coverage = float(np.mean(per_cluster[:, present].max(axis=0) / class_total[present]))
    cluster_total = np.maximum(per_cluster.sum(axis=1, keepdims=True), 1)
    classes_per_cluster = (per_cluster / cluster_total >= share).sum(axis=1)
    clusters_per_class = {
        int(c): int((per_cluster[:, c] / class_total[c] >= share).sum()) for c in present
    }
    return ClusterQuality(purity, coverage, classes_per_cluster, clusters_per_class, sizes)


def same_class_split(
    distances: Mapping[str, np.ndarray], majority: np.ndarray
) -> dict[str, dict[str, dict[str, float]]]:
    """Each distance term's distribution over pairs of segments of the same majority class and
    of different classes (segments without a labelled pixel are left out)."""
    majority = np.asarray(majority)
    i, j = np.triu_indices(majority.size, k=1)
    labelled = (majority[i] > 0) & (majority[j] > 0)
    same = labelled & (majority[i] == majority[j])
    differ = labelled & (majority[i] != majority[j])
    out = {}
    for name, d in distances.items():
        values = np.asarray(d)[i, j]
        out[name] = {"same": distribution(values[same]), "different": distribution(values[differ])}
    return out


def id_change_fraction(
    prev_labels: np.ndarray, prev_ids: np.ndarray, labels: np.ndarray, ids: np.ndarray
) -> float:
    """Fraction of the segments present in two consecutive frames whose cluster id changed
    (NaN when they share no segment)."""
    _, a, b = np.intersect1d(prev_labels, labels, return_indices=True)
    if a.size == 0:
        return float("nan")
    return float(np.mean(np.asarray(prev_ids)[a] != np.asarray(ids)[b]))


def recording_id_changes(path: str) -> dict[str, float]:
    """Cluster-id stability of a recording's /cluster/assignments: the mean, median and p90 over
    consecutive frame pairs of :func:`id_change_fraction`."""
    from inseg_log.arrays import unpack_array
    from inseg_log.replayer.reader import Recording

    fractions = []
    prev = None
    with Recording.open(path) as rec:
        for msg in rec.messages(["/cluster/assignments"]):
            cur = (unpack_array(msg.message.labels), unpack_array(msg.message.clusters))
            if prev is not None:
                fractions.append(id_change_fraction(*prev, *cur))
            prev = cur
    values = np.array([f for f in fractions if np.isfinite(f)])
    if values.size == 0:
        return {"frames": 0, "mean": float("nan"), "median": float("nan"), "p90": float("nan")}
    return {
        "frames": int(values.size),
        "mean": float(values.mean()),
        "median": float(np.median(values)),
        "p90": float(np.percentile(values, 90)),
    }
