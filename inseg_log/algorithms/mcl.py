"""3D segment clustering: entropy-weighted similarity and Markov clustering (paper sec. 3.2).

Similarity between segments i, j (paper eqs. 10-11)::

    w_i = e_i / log N                                   (eq. 10, N trained classes)
    d(i, j) = ||(1 - w_i) f_CNN_i - (1 - w_j) f_CNN_j|| + ||w_i f_GEO_i - w_j f_GEO_j||
    s(i, j) = exp(-eta d(i, j))                         (eq. 11)

clustered with the Markov cluster algorithm of S. van Dongen, "Graph clustering by flow
simulation", PhD thesis, University of Utrecht, 2000 (expansion = matrix power, inflation =
Hadamard power followed by column normalisation, pruning of small entries).

Determinism: distances and the MCL expansion are numba loops with a fixed summation order in
float64 (no BLAS, whose blocking and threading can change rounding between machines), so the
same inputs give bit-identical matrices and assignments anywhere. Clusters are read with
explicit tolerances (``attractor_tol``, ``assignment_tol``) and ties go to the lowest index.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
import scipy.sparse as sp
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.sparse.csgraph import connected_components

SimilarityMode = Literal["full", "geo_only", "cnn_only"]
SelfLoop = Literal["one", "max", "keep"]
Weighting = Literal["features", "distances"]
#: Number of shape cues (inseg_log.algorithms.shape_cues.CUE_NAMES).
N_SHAPE_CUES = 4


class MclConfig(BaseModel):
    """Similarity (eqs. 10-11) and Markov clustering parameters.

    With ``weighting="features"``, ``cnn_scale = geo_scale = 1``, ``shape_weight = 0`` and no
    sparsification this is the paper's eq. 11 exactly; the defaults differ where calibration on
    training rooms showed the paper's constants collapse the graph (docs/results.md, "Discovery:
    the affinity graph").
    """

    model_config = ConfigDict(extra="forbid")

    eta: float = Field(
        default=1.5,
        gt=0,
        allow_inf_nan=False,
        description="eta of eq. 11: s = exp(-eta d). The paper's 6.0 was for unscaled distances; "
        "1.5 on the scaled terms (sigma_CNN, sigma_GEO) maximises (majority + one-to-one mean "
        "IoU) / 2 on training rooms (synthetic seeds 20-23; docs/results.md).",
    )
    mode: SimilarityMode = Field(
        default="full",
        description="'full' = entropy-weighted eq. 11; 'geo_only' d = ||f_GEO_i - f_GEO_j||; "
        "'cnn_only' d = ||f_CNN_i - f_CNN_j|| (the paper's ablation).",
    )
    n_trained_classes: int = Field(default=9, ge=2, description="N of eq. 10 (w = e / log N).")
    weighting: Weighting = Field(
        default="distances",
        description="How eq. 10's weights enter d in 'full' mode: 'features' = eq. 11 as "
        "printed, ||(1-w_i) f_i - (1-w_j) f_j|| + ||w_i g_i - w_j g_j||; 'distances' = the same "
        "blend applied to the distances with the pair's mean weight w = (w_i + w_j) / 2, "
        "(1-w) ||f_i - f_j|| + w ||g_i - g_j||, which equals eq. 11 when w_i = w_j and does not "
        "turn an entropy difference into a geometric distance when they differ (chosen on "
        "training rooms: one-to-one mean IoU 53.1 against 43.5 for 'features').",
    )
    cnn_scale: float = Field(
        default=0.31,
        gt=0,
        allow_inf_nan=False,
        description="sigma_CNN: the CNN term of d is divided by it (1 = the paper). 0.31 was "
        "the median ||f_CNN_i - f_CNN_j|| over all segment pairs of training rooms (seeds "
        "20-23) with the RGB network; with today's default network that median is 0.91, but "
        "0.31 stays the best of 0.31-0.9 at any eta of 1.5-3 on training rooms 20-25 "
        "(docs/results.md, session 9), so the CNN term weighs about three times the GOOD one.",
    )
    geo_scale: float = Field(
        default=0.37,
        gt=0,
        allow_inf_nan=False,
        description="sigma_GEO: the GOOD term of d is divided by it (1 = the paper). 0.37 is the "
        "median ||f_GEO_i - f_GEO_j|| over all segment pairs of training rooms (seeds 20-25; "
        "0.33 over seeds 20-23 alone).",
    )
    shape_weight: float = Field(
        default=1.0,
        ge=0,
        allow_inf_nan=False,
        description="Weight of the metric shape cues (size, verticality, height; "
        "inseg_log.algorithms.shape_cues) added to the geometric term; 0 = GOOD only (the paper). "
        "1.0 chosen on training rooms (0.5: one-to-one 53.6 but majority 71.8).",
    )
    shape_scales: tuple[float, float, float, float] = Field(
        default=(0.6, 0.6, 0.5, 0.5),
        description="Per-cue scales of the shape term (ln m, ln m, |cos|, m): the cue difference "
        "that counts as one unit of distance. Extents and height: the median absolute "
        "difference over segment pairs of training rooms (0.58, 0.57, 0.51); verticality: half "
        "its range (its median difference is ~0, most segments being walls).",
    )
    knn: int | None = Field(
        default=10,
        ge=1,
        description="Keep each node's k most similar neighbours (symmetrised); None = the dense "
        "graph of the paper. 10: as accurate as dense on training rooms and what makes "
        "clustering O(L k) rather than O(L^2) per MCL iteration (sparse MCL).",
    )
    similarity_threshold: float = Field(
        default=0.0, ge=0, lt=1, description="Drop similarities below this value."
    )
    self_loop: SelfLoop = Field(
        default="one",
        description="Diagonal before MCL: 'one' (= s(i, i) of eq. 11), 'max' (max of the "
        "column's other entries, van Dongen's default) or 'keep' (as given).",
    )
    expansion: int = Field(default=2, ge=2, le=4, description="Matrix power of the expansion step.")
    inflation: float = Field(
        default=1.6,
        gt=1,
        le=10,
        description="Hadamard power of the inflation (van Dongen's default 2.0; 1.6 chosen on "
        "training rooms with the kNN graph: fewer, larger clusters).",
    )
    prune_threshold: float = Field(
        default=1e-3,
        ge=0,
        lt=1,
        description="Entries below this fraction of their column (after inflation) become 0 "
        "(1e-3: same clusters as 1e-5 on training rooms within 0.3 mean IoU, ~1.5x faster).",
    )
    prune_top_k: int | None = Field(
        default=20,
        ge=1,
        description="Also keep only the k largest entries of each column (bounds the cost of an "
        "MCL iteration on large maps; 20 leaves the training-room scores unchanged).",
    )
    max_iter: int = Field(default=100, ge=1, le=10000, description="Iteration cap.")
    tol: float = Field(
        default=1e-6, gt=0, description="Converged when max |M' - M| < tol."
    )
    attractor_tol: float = Field(
        default=1e-6, gt=0, description="A row is an attractor when its diagonal exceeds this."
    )
    assignment_tol: float = Field(
        default=1e-9, ge=0, description="Attractor values within this of the max are ties."
    )

    @field_validator("shape_scales")
    @classmethod
    def _positive_scales(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(np.isfinite(v) and v > 0 for v in value):
            raise ValueError("every shape scale must be finite and > 0")
        return value


@dataclass(frozen=True)
class MclResult:
    """Clusters of the nodes: ``assignment`` (L,) int64 in [0, n_clusters), numbered by each
    cluster's smallest node index; ``n_iter`` iterations run; ``converged`` within ``tol``.
    """

    assignment: np.ndarray
    n_clusters: int
    n_iter: int
    converged: bool


def entropy_weights(entropy: np.ndarray, n_trained_classes: int = 9) -> np.ndarray:
    """Eq. 10: w = e / log N, clipped to [0, 1]. (L,) entropy in nats -> (L,) float64."""
    e = np.asarray(entropy, dtype=np.float64)
    if e.ndim != 1 or not np.isfinite(e).all() or (e.size and e.min() < 0):
        raise ValueError("entropy must be a 1-D array of finite, non-negative values (nats)")
    return np.clip(e / np.log(n_trained_classes), 0.0, 1.0)


def _check_features(
    f_cnn: np.ndarray, f_geo: np.ndarray, entropy: np.ndarray, shape: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    cnn = np.asarray(f_cnn, dtype=np.float64)
    geo = np.asarray(f_geo, dtype=np.float64)
    n = cnn.shape[0]
    if cnn.ndim != 2 or geo.ndim != 2 or geo.shape[0] != n or np.shape(entropy) != (n,):
        raise ValueError(
            f"f_cnn (L, S), f_geo (L, G), entropy (L,) disagree: {cnn.shape}, {geo.shape}, "
            f"{np.shape(entropy)}"
        )
    if not (np.isfinite(cnn).all() and np.isfinite(geo).all()):
        raise ValueError("features contain non-finite values")
    cues = None
    if shape is not None:
        cues = np.asarray(shape, dtype=np.float64)
        if cues.shape != (n, N_SHAPE_CUES) or not np.isfinite(cues).all():
            raise ValueError(f"shape must be finite (L, {N_SHAPE_CUES}), got {cues.shape}")
    return cnn, geo, cues


def term_distances(
    f_cnn: np.ndarray,
    f_geo: np.ndarray,
    entropy: np.ndarray,
    config: MclConfig | None = None,
    shape: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The terms that make up d(i, j), each (L, L) float64 symmetric with a zero diagonal.

    ``cnn`` = ||f_CNN_i - f_CNN_j|| / sigma_CNN, ``geo`` = ||f_GEO_i - f_GEO_j|| / sigma_GEO,
    ``shape`` = shape_weight ||(x_i - x_j) / shape_scales|| (only with ``shape`` given and a
    positive weight), and the weights ``w`` (L,) of eq. 10. :func:`segment_distances` combines
    them according to the mode and the weighting.
    """
    config = config or MclConfig()
    cnn, geo, cues = _check_features(f_cnn, f_geo, entropy, shape)
    terms = {
        "cnn": _pairwise_distances(cnn) / config.cnn_scale,
        "geo": _pairwise_distances(geo) / config.geo_scale,
    }
    if cues is not None and config.shape_weight > 0:
        scaled = cues / np.asarray(config.shape_scales)
        terms["shape"] = config.shape_weight * _pairwise_distances(scaled)
    return terms


def segment_distances(
    f_cnn: np.ndarray,
    f_geo: np.ndarray,
    entropy: np.ndarray,
    config: MclConfig | None = None,
    shape: np.ndarray | None = None,
) -> np.ndarray:
    """Pairwise segment distances d(i, j) of eq. 11 (or an ablation mode).

    Args:
        f_cnn: (L, S) deep features (L2-normalised means from the feature store).
        f_geo: (L, G) GOOD features (L2-normalised means).
        entropy: (L,) mean entropy in nats.
        config: mode, weighting, per-term scales and the shape weight.
        shape: (L, 4) mean shape cues (or None: GOOD is the whole geometric term).

    Returns:
        (L, L) float64 symmetric distances with a zero diagonal.
    """
    inputs = DistanceInputs.build(f_cnn, f_geo, entropy, config or MclConfig(), shape)
    return inputs.rows(np.arange(inputs.n))


@dataclass(frozen=True)
class DistanceInputs:
    """Per-segment arrays from which every d(i, j) is computed entry by entry.

    Each entry depends only on rows i and j and is summed in a fixed order (:func:`_distance_rows`),
    so any subset of rows computed later equals the same rows of the full matrix bit for bit;
    :class:`DistanceCache` relies on that.
    """

    a: np.ndarray  # (L, S) CNN features (scaled by 1 - w in eq. 11's feature weighting)
    b: np.ndarray  # (L, G) GOOD features (scaled by w likewise)
    c: np.ndarray  # (L, 4) shape cues / shape_scales (scaled by w likewise), or (L, 0)
    w: np.ndarray  # (L,) eq. 10 weights
    coef: np.ndarray  # (3,) 1/sigma_CNN, 1/sigma_GEO, shape weight; 0 = term unused
    blend: bool  # d = (1 - w_ij) CNN + w_ij GEO with w_ij = (w_i + w_j) / 2, else the sum

    @property
    def n(self) -> int:
        return self.a.shape[0]

    @classmethod
    def build(
        cls,
        f_cnn: np.ndarray,
        f_geo: np.ndarray,
        entropy: np.ndarray,
        config: MclConfig,
        shape: np.ndarray | None = None,
    ) -> DistanceInputs:
        cnn, geo, cues = _check_features(f_cnn, f_geo, entropy, shape)
        w = entropy_weights(entropy, config.n_trained_classes)
        use_shape = cues is not None and config.shape_weight > 0 and config.mode != "cnn_only"
        c = cues / np.asarray(config.shape_scales) if use_shape else np.zeros((cnn.shape[0], 0))
        coef = np.array(
            [
                0.0 if config.mode == "geo_only" else 1.0 / config.cnn_scale,
                0.0 if config.mode == "cnn_only" else 1.0 / config.geo_scale,
                config.shape_weight if use_shape else 0.0,
            ]
        )
        blend = config.mode == "full" and config.weighting == "distances"
        if config.mode == "full" and config.weighting == "features":
            cnn, geo, c = (1.0 - w)[:, None] * cnn, w[:, None] * geo, w[:, None] * c
        # Own copies: DistanceCache compares later frames with these rows, so a caller that
        # changes its arrays in place must not change them too.
        return cls(
            np.array(cnn, order="C"), np.array(geo, order="C"), np.array(c, order="C"), w,
            coef, blend,
        )  # fmt: skip

    def rows(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), L) float64 distances of the given rows to every segment."""
        return _distance_rows(
            self.a, self.b, self.c, self.w, np.asarray(rows, np.int64), self.coef, self.blend
        )


@numba.njit(cache=True, nogil=True)
def _squared_rows(a: np.ndarray, at: np.ndarray, i: int, acc: np.ndarray) -> None:
    """acc[j] = sum_k (a[i, k] - a[j, k])^2, k ascending (``at`` = a.T contiguous)."""
    acc[:] = 0.0
    for k in range(a.shape[1]):
        aik = a[i, k]
        col = at[k]
        for j in range(acc.shape[0]):
            diff = aik - col[j]
            acc[j] += diff * diff


@numba.njit(cache=True, nogil=True)
def _distance_rows(a, b, c, w, rows, coef, blend):
    """Distances of ``rows`` to all segments from :class:`DistanceInputs` arrays -> (R, L)."""
    n = a.shape[0]
    at = np.ascontiguousarray(a.T)
    bt = np.ascontiguousarray(b.T)
    ct = np.ascontiguousarray(c.T)
    out = np.zeros((rows.shape[0], n))
    acc = np.empty(n)
    for r in range(rows.shape[0]):
        i = rows[r]
        geo_part = np.zeros(n)
        if coef[1] > 0.0:
            _squared_rows(b, bt, i, acc)
            for j in range(n):
                geo_part[j] = np.sqrt(acc[j]) * coef[1]
        if coef[2] > 0.0:
            _squared_rows(c, ct, i, acc)
            for j in range(n):
                geo_part[j] += np.sqrt(acc[j]) * coef[2]
        row = out[r]
        if coef[0] > 0.0:
            _squared_rows(a, at, i, acc)
            for j in range(n):
                cnn_part = np.sqrt(acc[j]) * coef[0]
                if blend:
                    pair_w = (w[i] + w[j]) / 2.0
                    row[j] = (1.0 - pair_w) * cnn_part + pair_w * geo_part[j]
                else:
                    row[j] = cnn_part + geo_part[j]
        else:
            row[:] = geo_part
        row[i] = 0.0
    return out


def similarity_matrix(
    f_cnn: np.ndarray,
    f_geo: np.ndarray,
    entropy: np.ndarray,
    config: MclConfig | None = None,
    shape: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 11 similarities s = exp(-eta d), with the optional kNN / threshold sparsification.

    Arguments as :func:`segment_distances`. Returns (L, L) float64, symmetric, diagonal 1.
    """
    config = config or MclConfig()
    d = segment_distances(f_cnn, f_geo, entropy, config, shape)
    return similarity_graph(d, config).toarray()


def similarity_graph(d: np.ndarray, config: MclConfig) -> sp.csr_matrix:
    """The sparse affinity graph of (L, L) distances: s = exp(-eta d) on each node's ``knn``
    nearest neighbours (symmetrised: an edge when either end has the other among its k; ties
    go to the lower index), entries below ``similarity_threshold`` dropped, diagonal 1.
    Without ``knn`` every pair is an edge.
    """
    n = d.shape[0]
    if config.knn is not None and config.knn < n - 1:
        nearest = _knn_lists(np.ascontiguousarray(d), config.knn)
        rows = np.repeat(np.arange(n), config.knn)
        edges = sp.csr_matrix((np.ones(rows.size), (rows, nearest.ravel())), shape=(n, n))
        edges = (edges + edges.T).tocsr()
        edges.sort_indices()
        i = np.repeat(np.arange(n), np.diff(edges.indptr))
        j = edges.indices
        values = np.exp(-config.eta * d[i, j])
    else:
        i, j = np.nonzero(~np.eye(n, dtype=bool))
        values = np.exp(-config.eta * d[i, j])
    keep = values >= config.similarity_threshold if config.similarity_threshold > 0 else None
    if keep is not None:
        i, j, values = i[keep], j[keep], values[keep]
    diag = np.arange(n)
    graph = sp.csr_matrix(
        (np.r_[values, np.ones(n)], (np.r_[i, diag], np.r_[j, diag])), shape=(n, n)
    )
    graph.sort_indices()
    return graph


@numba.njit(cache=True, nogil=True)
def _knn_lists(d: np.ndarray, k: int) -> np.ndarray:
    """(n, k) indices of each row's k smallest off-diagonal distances, ascending (ties: the
    lower index first)."""
    n = d.shape[0]
    out = np.empty((n, k), dtype=np.int64)
    best = np.empty(k)
    for i in range(n):
        count = 0
        for j in range(n):
            if j == i:
                continue
            v = d[i, j]
            if count == k and v >= best[k - 1]:
                continue
            p = count if count < k else k - 1
            while p > 0 and best[p - 1] > v:
                if p < k:
                    best[p] = best[p - 1]
                    out[i, p] = out[i, p - 1]
                p -= 1
            best[p] = v
            out[i, p] = j
            if count < k:
                count += 1
    return out


class DistanceCache:
    """The last frame's distance matrix, so that only segments whose inputs changed are
    recomputed (a frame updates the segments it sees, a few percent of a large map).

    Derived state: it is not snapshotted; an empty cache computes everything, and because each
    entry depends only on its two rows (:class:`DistanceInputs`) the result is the same bit for
    bit either way.
    """

    def __init__(self) -> None:
        self._labels: np.ndarray | None = None
        self._inputs: DistanceInputs | None = None
        self._d: np.ndarray | None = None
        self.recomputed_rows = 0

    def distances(self, labels: np.ndarray, inputs: DistanceInputs) -> np.ndarray:
        """(L, L) distances of ``inputs`` whose rows belong to (L,) unique ``labels``.

        The result is the cache's own matrix, valid until the next call (which may update it in
        place); copy it to keep it.
        """
        labels = np.asarray(labels, dtype=np.int64)
        old = self._inputs
        changed = np.arange(labels.size)
        d = None
        if (
            old is not None
            and self._labels is not None
            and self._d is not None
            and old.blend == inputs.blend
            and np.array_equal(old.coef, inputs.coef)
            and old.a.shape[1:] == inputs.a.shape[1:]
            and old.b.shape[1:] == inputs.b.shape[1:]
            and old.c.shape[1:] == inputs.c.shape[1:]
        ):
            if np.array_equal(labels, self._labels):  # the usual frame: update in place
                new_pos = old_pos = np.arange(labels.size)
            else:
                _, new_pos, old_pos = np.intersect1d(labels, self._labels, return_indices=True)
            same = _same_rows(
                new_pos, old_pos, inputs.w, old.w, inputs.a, old.a, inputs.b, old.b,
                inputs.c, old.c,
            )  # fmt: skip
            keep_new, keep_old = new_pos[same], old_pos[same]
            if np.array_equal(labels, self._labels):
                d = self._d
            else:
                d = np.empty((labels.size, labels.size))
                _put_block(d, keep_new, self._d, keep_old)  # d[ix_(new, new)] = old[ix_(old, old)]
            mask = np.ones(labels.size, dtype=bool)
            mask[keep_new] = False
            changed = np.flatnonzero(mask)
        rows = inputs.rows(changed)
        if d is None:
            d = rows
        else:
            _put_rows(d, changed, rows)
        self._labels, self._inputs, self._d = labels.copy(), inputs, d
        self.recomputed_rows = int(changed.size)
        return d


@numba.njit(cache=True, nogil=True)
def _same_rows(new_pos, old_pos, w_new, w_old, a_new, a_old, b_new, b_old, c_new, c_old):
    """(P,) bool: whether row ``new_pos[p]`` of the new inputs equals row ``old_pos[p]`` of the
    old ones in w, a, b and c (float ==, as numpy's ``np.all(x == y, axis=1)``)."""
    out = np.empty(new_pos.shape[0], dtype=np.bool_)
    for p in range(new_pos.shape[0]):
        i, k = new_pos[p], old_pos[p]
        same = w_new[i] == w_old[k]
        for q in range(a_new.shape[1]):
            if not same:
                break
            same = a_new[i, q] == a_old[k, q]
        for q in range(b_new.shape[1]):
            if not same:
                break
            same = b_new[i, q] == b_old[k, q]
        for q in range(c_new.shape[1]):
            if not same:
                break
            same = c_new[i, q] == c_old[k, q]
        out[p] = same
    return out


@numba.njit(cache=True, nogil=True)
def _put_block(d, new, old_d, old):
    """``d[np.ix_(new, new)] = old_d[np.ix_(old, old)]``."""
    for r in range(new.shape[0]):
        src, dst = old_d[old[r]], d[new[r]]
        for c in range(new.shape[0]):
            dst[new[c]] = src[old[c]]


@numba.njit(cache=True, nogil=True)
def _put_rows(d, changed, rows):
    """``d[changed, :] = rows`` then ``d[:, changed] = rows.T`` (in that order, as numpy)."""
    for r in range(changed.shape[0]):
        d[changed[r], :] = rows[r]
    for r in range(changed.shape[0]):
        j = changed[r]
        for i in range(d.shape[0]):
            d[i, j] = rows[r, i]


# MCL runs on T = M^T (C order), so each column of the column-stochastic M is a contiguous row.


@numba.njit(cache=True, nogil=True)
def _pairwise_distances(a: np.ndarray) -> np.ndarray:
    """Euclidean distances between the rows of (L, D) ``a`` -> (L, L), exactly symmetric.

    Sums over the D coordinates in a fixed order (vectorised across j), so no BLAS is involved.
    """
    n, dim = a.shape
    at = np.ascontiguousarray(a.T)
    out = np.zeros((n, n))
    for i in range(n):
        row = out[i]
        for k in range(dim):
            aik = a[i, k]
            for j in range(n):
                diff = aik - at[k, j]
                row[j] += diff * diff
    return np.sqrt(out)


@numba.njit(cache=True, nogil=True)
def _nonzero_lists(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column indices of the non-zeros of each row: ``idx[k, :count[k]]`` ascending."""
    n, m = b.shape
    idx = np.empty((n, m), dtype=np.int32)
    count = np.zeros(n, dtype=np.int64)
    for k in range(n):
        c = 0
        for j in range(m):
            if b[k, j] != 0.0:
                idx[k, c] = j
                c += 1
        count[k] = c
    return idx, count


@numba.njit(cache=True, nogil=True)
def _matmul_row(a, a_idx, a_count, b, b_idx, b_count, i, row) -> None:
    """row = a[i] @ b summed over the non-zeros of a[i] in list order, skipping zeros of b[k].

    Dense rows of ``b`` use a contiguous (vectorised) loop that also adds the zeros, sparse
    rows their index list; adding 0.0 changes nothing, so both paths give the same sums.
    """
    m = b.shape[1]
    row[:] = 0.0
    for p in range(a_count[i]):
        k = a_idx[i, p]
        aik = a[i, k]
        nnz = b_count[k]
        if 4 * nnz > m:
            brow = b[k]
            for j in range(m):
                row[j] += aik * brow[j]
        else:
            for q in range(nnz):
                j = b_idx[k, q]
                row[j] += aik * b[k, j]


@numba.njit(cache=True, nogil=True)
def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b with :func:`_matmul_row` (fixed order, no BLAS)."""
    a_idx, a_count = _nonzero_lists(a)
    b_idx, b_count = _nonzero_lists(b)
    out = np.empty((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        _matmul_row(a, a_idx, a_count, b, b_idx, b_count, i, out[i])
    return out


@numba.njit(cache=True, nogil=True)
def _normalise_rows(t: np.ndarray) -> None:
    for i in range(t.shape[0]):
        total = t[i].sum()
        if total > 0.0:
            t[i] /= total


@numba.njit(cache=True, nogil=True)
def _mcl_step(a, a_idx, a_count, t, t_idx, t_count, inflation, threshold):
    """One MCL iteration on T = M^T (``a`` = T^(e-1), both with non-zero lists), row by row:
    expansion (a @ t), inflation (Hadamard power, normalise), pruning (entries below
    ``threshold`` after normalisation become 0, never the row maximum), renormalisation.

    A row whose expansion only meets sparse rows of ``t`` is processed on the columns it
    touches (cost ~ non-zeros, not L); otherwise on all columns. Both visit terms in an order
    fixed by the data, so the result is deterministic. Returns the new T, its non-zero lists
    and max |T' - T|.
    """
    n, m = t.shape
    out = np.zeros((n, m))
    out_idx = np.empty((n, m), dtype=np.int32)
    out_count = np.zeros(n, dtype=np.int64)
    mark = np.full(m, -1, dtype=np.int64)
    touched = np.empty(m, dtype=np.int64)
    square = inflation == 2.0
    delta = 0.0
    for i in range(n):
        row = out[i]
        dense = False
        for p in range(a_count[i]):
            if 4 * t_count[a_idx[i, p]] > m:
                dense = True
                break
        n_touched = 0
        if dense:
            for p in range(a_count[i]):
                k = a_idx[i, p]
                aik = a[i, k]
                brow = t[k]
                for j in range(m):
                    row[j] += aik * brow[j]
            for j in range(m):
                mark[j] = i
                touched[j] = j
            n_touched = m
        else:
            for p in range(a_count[i]):
                k = a_idx[i, p]
                aik = a[i, k]
                for q in range(t_count[k]):
                    j = t_idx[k, q]
                    if mark[j] != i:
                        mark[j] = i
                        touched[n_touched] = j
                        n_touched += 1
                    row[j] += aik * t[k, j]
        total = 0.0
        peak = 0.0
        for c in range(n_touched):
            j = touched[c]
            v = row[j] * row[j] if square else row[j] ** inflation
            row[j] = v
            total += v
            peak = max(peak, v)
        cut = threshold * total  # v / total < threshold, without dividing first
        kept = 0.0
        for c in range(n_touched):
            j = touched[c]
            v = row[j]
            if v < cut and v < peak:
                row[j] = 0.0
            else:
                kept += v
        count = 0
        for c in range(n_touched):
            j = touched[c]
            v = row[j] / kept if kept > 0.0 else 0.0
            row[j] = v
            if v != 0.0:
                out_idx[i, count] = j
                count += 1
            delta = max(delta, abs(v - t[i, j]))
        out_count[i] = count
        for q in range(t_count[i]):  # entries of the old row that the new one no longer has
            j = t_idx[i, q]
            if mark[j] != i:
                delta = max(delta, t[i, j])
    return out, out_idx, out_count, delta


# -- sparse MCL: T = M^T in CSR form (row i of T = column i of M, column indices ascending) --


@numba.njit(cache=True, nogil=True)
def _csr_from_dense(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR arrays (indptr, indices, data) of the non-zeros of a dense (n, n) matrix."""
    n = t.shape[0]
    indptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        c = 0
        for j in range(n):
            if t[i, j] != 0.0:
                c += 1
        indptr[i + 1] = indptr[i] + c
    indices = np.empty(indptr[n], dtype=np.int64)
    data = np.empty(indptr[n])
    for i in range(n):
        p = indptr[i]
        for j in range(n):
            if t[i, j] != 0.0:
                indices[p] = j
                data[p] = t[i, j]
                p += 1
    return indptr, indices, data


@numba.njit(cache=True, nogil=True)
def _kth_largest(values: np.ndarray, count: int, k: int) -> float:
    """The k-th largest of ``values[:count]`` (1-based k), by in-place selection (Hoare's
    quickselect with a middle pivot: deterministic, no allocation; reorders ``values``)."""
    target = count - k  # index of the k-th largest in ascending order
    lo, hi = 0, count - 1
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            break
    return values[target]


@numba.njit(cache=True, nogil=True)
def _keep_largest(acc, cols, count, k, scratch, ties):
    """Keep the k largest ``acc[cols[:count]]`` (ties: the lower column index), zero the rest;
    the kept columns are moved to the front of ``cols`` in their order. ``scratch`` and ``ties``
    are work arrays of at least ``count`` entries. Returns k."""
    for c in range(count):
        scratch[c] = acc[cols[c]]
    kth = _kth_largest(scratch, count, k)
    above = 0
    n_ties = 0
    for c in range(count):
        v = acc[cols[c]]
        if v > kth:
            above += 1
        elif v == kth:
            ties[n_ties] = cols[c]
            n_ties += 1
    last_tie = np.sort(ties[:n_ties])[k - above - 1]  # ties up to this column index are kept
    m = 0
    for c in range(count):
        j = cols[c]
        v = acc[j]
        if v > kth or (v == kth and j <= last_tie):
            cols[m] = j
            m += 1
        else:
            acc[j] = 0.0
    return m


@numba.njit(cache=True, nogil=True)
def _sparse_mcl_step(indptr, indices, data, inflation, threshold, top_k, changed):
    """One MCL iteration on CSR T: expansion T @ T, inflation, pruning (entries below
    ``threshold`` of the row total, never the row maximum; then all but the ``top_k`` largest
    when ``top_k`` > 0, ties to the lower index), renormalisation.

    Each entry's expansion sum runs over the row's stored order of k, and row totals over the
    order in which columns are first touched, so a new row is a function of the stored old row
    i and the stored rows k it holds alone (column indices within a row are not sorted).
    ``changed`` (n,) bool says which stored rows differ from the previous iteration's (all True
    on the first): a row that did not change and holds only unchanged rows k would be computed
    from the same inputs as last time, so it is copied instead, bit for bit the same. Returns
    the new CSR arrays, max |T' - T| and the new ``changed``.
    """
    n = indptr.shape[0] - 1
    bound = 0  # entries the expansion can produce: per row at most n (a dense graph: n^2)
    for i in range(n):
        row_bound = 0
        for p in range(indptr[i], indptr[i + 1]):
            k = indices[p]
            row_bound += indptr[k + 1] - indptr[k]
        bound += min(row_bound, n)
    out_ptr = np.zeros(n + 1, dtype=np.int64)
    out_idx = np.empty(bound, dtype=np.int64)
    out_val = np.empty(bound)
    acc = np.zeros(n)
    old = np.zeros(n)
    mark = np.full(n, -1, dtype=np.int64)
    touched = np.empty(n + 1, dtype=np.int64)  # + 1: the branch-free append's spare slot
    scratch = np.empty(n)
    ties = np.empty(n, dtype=np.int64)
    square = inflation == 2.0
    delta = 0.0
    pos = 0
    now_changed = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        fixed = not changed[i]
        if fixed:
            for p in range(indptr[i], indptr[i + 1]):
                if changed[indices[p]]:
                    fixed = False
                    break
        if fixed:  # same inputs as last iteration: the same row again
            for p in range(indptr[i], indptr[i + 1]):
                out_idx[pos] = indices[p]
                out_val[pos] = data[p]
                pos += 1
            out_ptr[i + 1] = pos
            continue
        start = pos
        n_touched = 0
        for p in range(indptr[i], indptr[i + 1]):
            k = indices[p]
            tik = data[p]
            for q in range(indptr[k], indptr[k + 1]):
                j = indices[q]
                touched[n_touched] = j  # kept (count advanced) only on j's first touch
                n_touched += mark[j] != i
                mark[j] = i
                acc[j] += tik * data[q]  # acc is all zero between rows: 0 + first term
        cols = touched  # first-touch order: fixed by the matrix, so sums stay deterministic
        total = 0.0
        peak = 0.0
        for c in range(n_touched):
            j = cols[c]
            v = acc[j] * acc[j] if square else acc[j] ** inflation
            acc[j] = v
            total += v
            peak = max(peak, v)
        cut = threshold * total
        kept_n = 0
        for c in range(n_touched):
            j = cols[c]
            if acc[j] < cut and acc[j] < peak:
                acc[j] = 0.0
            else:
                cols[kept_n] = j
                kept_n += 1
        if top_k > 0 and kept_n > top_k:
            kept_n = _keep_largest(acc, cols, kept_n, top_k, scratch, ties)
        kept = 0.0
        for c in range(kept_n):
            kept += acc[cols[c]]
        for p in range(indptr[i], indptr[i + 1]):
            old[indices[p]] = data[p]
        for c in range(kept_n):
            j = cols[c]
            v = acc[j] / kept if kept > 0.0 else 0.0
            if v != 0.0:
                out_idx[pos] = j
                out_val[pos] = v
                pos += 1
            delta = max(delta, abs(v - old[j]))
            old[j] = -1.0  # seen
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            if old[j] >= 0.0:  # an old entry the new row no longer has
                delta = max(delta, data[p])
            old[j] = 0.0
        for c in range(kept_n):
            old[cols[c]] = 0.0
            acc[cols[c]] = 0.0  # pruned entries were zeroed above: acc is all zero again
        out_ptr[i + 1] = pos
        same = pos - start == indptr[i + 1] - indptr[i]
        if same:
            for c in range(pos - start):
                p = indptr[i] + c
                if out_idx[start + c] != indices[p] or out_val[start + c] != data[p]:
                    same = False
                    break
        now_changed[i] = not same
    return out_ptr, out_idx[:pos].copy(), out_val[:pos].copy(), delta, now_changed


@numba.njit(cache=True, nogil=True)
def _sparse_mcl_run(indptr, indices, data, inflation, threshold, top_k, tol, max_iter):
    """:func:`_sparse_mcl_step` until max |T' - T| < ``tol`` or ``max_iter`` iterations.
    Returns the final CSR arrays, the iterations run and whether it converged."""
    changed = np.ones(indptr.shape[0] - 1, dtype=np.bool_)
    n_iter = 0
    converged = False
    for it in range(1, max_iter + 1):
        n_iter = it
        indptr, indices, data, delta, changed = _sparse_mcl_step(
            indptr, indices, data, inflation, threshold, top_k, changed
        )
        if delta < tol:
            converged = True
            break
    return indptr, indices, data, n_iter, converged


@numba.njit(cache=True, nogil=True)
def _sparse_targets(indptr, indices, data, attractor_tol, assignment_tol):
    """Per node (row of T): the attractor it joins (see :func:`_clusters_from_attractors`)."""
    n = indptr.shape[0] - 1
    attractor = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for p in range(indptr[i], indptr[i + 1]):
            if indices[p] == i and data[p] > attractor_tol:
                attractor[i] = True
    any_attractor = attractor.any()
    target = np.zeros(n, dtype=np.int64)
    for i in range(n):
        best = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            if (not any_attractor) or attractor[indices[p]]:
                best = max(best, data[p])
        use_all = best <= 0.0  # no attractor reaches the node: its own row decides
        if use_all:
            for p in range(indptr[i], indptr[i + 1]):
                best = max(best, data[p])
        target[i] = n
        for p in range(indptr[i], indptr[i + 1]):
            eligible = use_all or (not any_attractor) or attractor[indices[p]]
            if eligible and data[p] >= best - assignment_tol:
                target[i] = min(target[i], indices[p])  # ties: the lowest index
        if target[i] == n:
            target[i] = i
    return target


def markov_cluster_sparse(similarity: sp.csr_matrix | np.ndarray, config: MclConfig) -> MclResult:
    """:func:`markov_cluster` on a sparse graph, in CSR form throughout (cost ~ non-zeros).

    Same expansion (2 only), inflation, pruning, convergence and attractor rules; ``prune_top_k``
    is applied inside each iteration. Used by :func:`cluster_segments` when the graph is
    sparsified (``knn``), where it is what keeps clustering fast at 1000 segments.
    """
    if config.expansion != 2:
        raise ValueError("the sparse MCL implements expansion 2 only")
    if sp.issparse(similarity):
        s = sp.csr_matrix(similarity, dtype=np.float64, copy=True)
    else:
        s = sp.csr_matrix(np.asarray(similarity, dtype=np.float64))
    n = s.shape[0]
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise ValueError(f"similarity must be square (L, L), got {s.shape}")
    if n == 0:
        return MclResult(np.zeros(0, dtype=np.int64), 0, 0, True)
    if not np.isfinite(s.data).all() or (s.data.size and s.data.min() < 0):
        raise ValueError("similarity must be finite and non-negative")
    t = s.T.tocsr()
    t.setdiag(_self_loops(t, config))
    t.eliminate_zeros()
    t.sort_indices()
    totals = np.asarray(t.sum(axis=1)).ravel()
    t = sp.diags(np.where(totals > 0, 1.0 / np.where(totals > 0, totals, 1.0), 0.0)) @ t
    t = t.tocsr()
    t.sort_indices()
    return _mcl_csr(t.indptr.astype(np.int64), t.indices.astype(np.int64), t.data, config)


def _mcl_csr(
    indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, config: MclConfig
) -> MclResult:
    """MCL iterations and the clusters of a row-stochastic CSR T (int64 indices, columns
    ascending within each row)."""
    top_k = config.prune_top_k if config.prune_top_k is not None else 0
    indptr, indices, data, n_iter, converged = _sparse_mcl_run(
        indptr, indices, data, config.inflation, config.prune_threshold, top_k,
        config.tol, config.max_iter,
    )  # fmt: skip
    target = _sparse_targets(indptr, indices, data, config.attractor_tol, config.assignment_tol)
    assignment, n_clusters = _target_components(target)
    return MclResult(assignment, int(n_clusters), int(n_iter), bool(converged))


@numba.njit(cache=True, nogil=True)
def _target_components(target: np.ndarray) -> tuple[np.ndarray, int]:
    """:func:`_components` by union-find: clusters as connected components of
    node -> target, numbered by smallest member (the same numbering, without scipy)."""
    n = target.shape[0]
    parent = np.arange(n)
    for i in range(n):
        a, b = i, target[i]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            parent[max(a, b)] = min(a, b)
    number = np.full(n, -1, dtype=np.int64)
    out = np.empty(n, dtype=np.int64)
    count = 0
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        if number[r] < 0:
            number[r] = count
            count += 1
        out[i] = number[r]
    return out, count


def _self_loops(t: sp.csr_matrix, config: MclConfig) -> np.ndarray:
    """Diagonal values per ``config.self_loop`` for the sparse path."""
    diag = t.diagonal()
    if config.self_loop == "one":
        return np.ones(t.shape[0])
    if config.self_loop == "max":
        off = t - sp.diags(diag)
        loops = off.max(axis=1).toarray().ravel()
        return np.where(loops > 0, loops, 1.0)
    return diag


def _components(target: np.ndarray) -> tuple[np.ndarray, int]:
    """Clusters as connected components of node -> target, numbered by smallest member."""
    n = target.shape[0]
    graph = sp.csr_matrix((np.ones(n), (np.arange(n), target)), shape=(n, n))
    n_clusters, component = connected_components(graph, directed=False)
    _, first = np.unique(component, return_index=True)
    rank = np.empty(n_clusters, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n_clusters)
    return rank[component], int(n_clusters)


def _keep_top_k(t: np.ndarray, k: int) -> np.ndarray:
    """Zero all but the k largest entries of each row of T (ties: lower index kept)."""
    order = np.argsort(-t, axis=1, kind="stable")
    keep = np.zeros_like(t, dtype=bool)
    np.put_along_axis(keep, order[:, :k], True, axis=1)
    t = np.where(keep, t, 0.0)
    _normalise_rows(t)
    return t


def _clusters_from_attractors(t: np.ndarray, config: MclConfig) -> tuple[np.ndarray, int]:
    """Each node j (row j of T, column j of M) joins the attractor holding its largest value,
    the lowest index among values within ``assignment_tol``; attractors joined to each other
    (overlapping attractor systems) form one cluster.
    """
    n = t.shape[0]
    attractor = np.diag(t) > config.attractor_tol
    pull = np.where(attractor[None, :], t, 0.0) if attractor.any() else t.copy()
    orphan = pull.max(axis=1) <= 0  # no attractor reaches the node (only without convergence)
    pull[orphan] = t[orphan]
    best = pull.max(axis=1)
    target = np.argmax(pull >= best[:, None] - config.assignment_tol, axis=1)
    graph = sp.csr_matrix((np.ones(n), (np.arange(n), target)), shape=(n, n))
    n_clusters, component = connected_components(graph, directed=False)
    # Renumber by smallest member so the numbering does not depend on the graph traversal.
    _, first = np.unique(component, return_index=True)
    rank = np.empty(n_clusters, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n_clusters)
    return rank[component], int(n_clusters)


def markov_cluster(similarity: np.ndarray, config: MclConfig | None = None) -> MclResult:
    """Markov clustering (van Dongen 2000) of a non-negative similarity matrix.

    Self-loops per ``config.self_loop``, column normalisation, then repeated expansion
    (``M^expansion``), inflation (Hadamard power ``inflation``, column normalisation) and
    pruning (entries below ``prune_threshold``, optionally all but the top k per column, then
    renormalisation) until ``max |M' - M| < tol`` or ``max_iter``; clusters are read from the
    attractors (rows with a diagonal above ``attractor_tol``).

    Args:
        similarity: (L, L) float non-negative similarities (e.g. :func:`similarity_matrix`).
        config: parameters (defaults: the paper's eta = 6, expansion 2, inflation 2).

    Returns:
        :class:`MclResult`.

    Raises:
        ValueError: if the matrix is not square, not finite or has negative entries.
    """
    config = config or MclConfig()
    s = np.asarray(similarity, dtype=np.float64)
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise ValueError(f"similarity must be square (L, L), got {s.shape}")
    n = s.shape[0]
    if n == 0:
        return MclResult(np.zeros(0, dtype=np.int64), 0, 0, True)
    if not np.isfinite(s).all() or s.min() < 0:
        raise ValueError("similarity must be finite and non-negative")
    t = np.array(s.T, order="C", copy=True)  # row i of T = column i of M; never alias input
    if config.self_loop == "one":
        np.fill_diagonal(t, 1.0)
    elif config.self_loop == "max":
        off = t.copy()
        np.fill_diagonal(off, 0.0)
        loops = off.max(axis=1)
        np.fill_diagonal(t, np.where(loops > 0, loops, 1.0))
    _normalise_rows(t)
    converged = False
    n_iter = 0
    t_idx, t_count = _nonzero_lists(t)
    for n_iter in range(1, config.max_iter + 1):  # noqa: B007 (reported after the loop)
        power, p_idx, p_count = t, t_idx, t_count
        if config.expansion > 2:
            for _ in range(config.expansion - 2):
                power = _matmul(power, t)
            p_idx, p_count = _nonzero_lists(power)
        nxt, nxt_idx, nxt_count, delta = _mcl_step(
            power, p_idx, p_count, t, t_idx, t_count, config.inflation, config.prune_threshold
        )
        if config.prune_top_k is not None and config.prune_top_k < n:
            nxt = _keep_top_k(nxt, config.prune_top_k)
            nxt_idx, nxt_count = _nonzero_lists(nxt)
            delta = float(np.abs(nxt - t).max())
        t, t_idx, t_count = nxt, nxt_idx, nxt_count
        if delta < config.tol:
            converged = True
            break
    assignment, n_clusters = _clusters_from_attractors(t, config)
    return MclResult(assignment, n_clusters, n_iter, converged)


def cluster_segments(
    f_cnn: np.ndarray,
    f_geo: np.ndarray,
    entropy: np.ndarray,
    config: MclConfig | None = None,
    shape: np.ndarray | None = None,
    cache: DistanceCache | None = None,
    labels: np.ndarray | None = None,
) -> MclResult:
    """Eqs. 10-11 similarities followed by Markov clustering; rows are segments.

    With ``cache`` (and the rows' ``labels``) only changed rows of d are recomputed. A kNN graph
    is clustered by :func:`markov_cluster_sparse`, a dense one by :func:`markov_cluster`; both
    give the same clusters on the same graph.
    """
    config = config or MclConfig()
    inputs = DistanceInputs.build(f_cnn, f_geo, entropy, config, shape)
    if cache is not None:
        if labels is None:
            raise ValueError("a distance cache needs the segments' labels")
        d = cache.distances(labels, inputs)
    else:
        d = inputs.rows(np.arange(inputs.n))
    if config.knn is not None and config.expansion == 2 and config.self_loop != "max":
        return _mcl_csr(*_transition_csr(d, config), config)
    graph = similarity_graph(d, config)
    if config.knn is not None and config.expansion == 2:
        return markov_cluster_sparse(graph, config)
    return markov_cluster(graph.toarray(), config)


def _transition_csr(d: np.ndarray, config: MclConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The row-stochastic CSR T that :func:`markov_cluster_sparse` makes of
    ``similarity_graph(d, config)`` (self-loops "one" or "keep", both 1 on this graph), built
    without scipy: the same entries, the same values bit for bit (the same ``np.exp`` over the
    same edge order, the same ``np.add.reduceat`` row totals), columns ascending.

    Returns int64 ``indptr`` (L + 1,), int64 ``indices`` and float64 ``data``.
    """
    n = d.shape[0]
    if n == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0)
    if config.knn is not None and config.knn < n - 1:
        ptr, idx = _symmetric_knn_edges(_knn_lists(np.ascontiguousarray(d), config.knn))
    else:
        ptr, idx = _all_pairs(n)
    rows, exponent = _edge_exponents(d, ptr, idx, -config.eta)  # -eta * d[rows, idx]
    values = np.exp(exponent)  # numpy's exp, as scipy's construction
    keep = values >= config.similarity_threshold if config.similarity_threshold > 0 else None
    if keep is not None:
        rows, idx, values = rows[keep], idx[keep], values[keep]
    indptr, indices, data = _transposed_with_diagonal(rows, idx, values, n)
    totals = np.add.reduceat(data, indptr[:-1])  # every row holds its diagonal: none empty
    if not _scale_rows(indptr, data, totals):  # a product that underflowed: scipy drops it
        indptr, indices, data = _drop_zeros(indptr, indices, data)
    return indptr, indices, data


@numba.njit(cache=True, nogil=True)
def _edge_exponents(d, ptr, idx, neg_eta):
    """The source row of each CSR edge (``np.repeat(arange(n), diff(ptr))``) and
    ``neg_eta * d[row, idx]`` (the same product as numpy's ``-eta * d[rows, idx]``)."""
    rows = np.empty(idx.shape[0], dtype=np.int64)
    out = np.empty(idx.shape[0])
    for i in range(ptr.shape[0] - 1):
        for e in range(ptr[i], ptr[i + 1]):
            rows[e] = i
            out[e] = neg_eta * d[i, idx[e]]
    return rows, out


@numba.njit(cache=True, nogil=True)
def _scale_rows(indptr, data, totals):
    """``data *= 1 / total`` of its row (0 where the total is not positive), in place, as
    ``np.repeat(scale, diff(indptr)) * data``; returns whether every product is non-zero."""
    nonzero = True
    for i in range(indptr.shape[0] - 1):
        scale = 1.0 / totals[i] if totals[i] > 0 else 0.0
        for p in range(indptr[i], indptr[i + 1]):
            data[p] = scale * data[p]
            nonzero = nonzero and data[p] != 0.0
    return nonzero


@numba.njit(cache=True, nogil=True)
def _symmetric_knn_edges(nearest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr, indices) of the edges i - j where either end has the other among its
    (n, k) ``nearest``, columns ascending; no diagonal."""
    n, k = nearest.shape
    mark = np.full(n, -1, dtype=np.int64)
    degree = np.zeros(n, dtype=np.int64)
    for i in range(n):
        for c in range(k):
            degree[nearest[i, c]] += 1
    rev_ptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        rev_ptr[i + 1] = rev_ptr[i] + degree[i]
    fill = rev_ptr[:-1].copy()
    rev = np.empty(n * k, dtype=np.int64)
    for i in range(n):
        for c in range(k):
            j = nearest[i, c]
            rev[fill[j]] = i
            fill[j] += 1
    indptr = np.zeros(n + 1, dtype=np.int64)
    indices = np.empty(2 * n * k, dtype=np.int64)
    pos = 0
    for i in range(n):
        start = pos
        for c in range(k):
            j = nearest[i, c]
            if mark[j] != i:
                mark[j] = i
                indices[pos] = j
                pos += 1
        for p in range(rev_ptr[i], rev_ptr[i + 1]):
            j = rev[p]
            if mark[j] != i:
                mark[j] = i
                indices[pos] = j
                pos += 1
        indices[start:pos] = np.sort(indices[start:pos])
        indptr[i + 1] = pos
    return indptr, indices[:pos].copy()


@numba.njit(cache=True, nogil=True)
def _all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr, indices) of every off-diagonal pair of n nodes, columns ascending."""
    indptr = np.zeros(n + 1, dtype=np.int64)
    indices = np.empty(n * (n - 1), dtype=np.int64)
    pos = 0
    for i in range(n):
        for j in range(n):
            if j != i:
                indices[pos] = j
                pos += 1
        indptr[i + 1] = pos
    return indptr, indices


@numba.njit(cache=True, nogil=True)
def _transposed_with_diagonal(rows, cols, values, n):
    """CSR of the transpose of the (n, n) matrix with off-diagonal entries ``values`` at
    (``rows``, ``cols``) (row-major order, no duplicates) and 1 on the diagonal; zero entries
    dropped; columns ascending."""
    count = np.ones(n, dtype=np.int64)  # the diagonal
    for e in range(rows.shape[0]):
        if values[e] != 0.0:
            count[cols[e]] += 1
    indptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        indptr[i + 1] = indptr[i] + count[i]
    fill = indptr[:-1].copy()
    indices = np.empty(indptr[n], dtype=np.int64)
    data = np.empty(indptr[n])
    e = 0
    for i in range(n):  # source rows ascending, so every output row's columns ascend
        # output row i holds column i now: its entries from source rows < i are placed, those
        # from rows > i come later (source row i itself only fills other output rows)
        indices[fill[i]] = i
        data[fill[i]] = 1.0
        fill[i] += 1
        while e < rows.shape[0] and rows[e] == i:
            if values[e] != 0.0:
                j = cols[e]
                indices[fill[j]] = i
                data[fill[j]] = values[e]
                fill[j] += 1
            e += 1
    return indptr, indices, data


@numba.njit(cache=True, nogil=True)
def _drop_zeros(indptr, indices, data):
    """The CSR arrays without their zero entries."""
    n = indptr.shape[0] - 1
    out_ptr = np.zeros(n + 1, dtype=np.int64)
    out_idx = np.empty(indices.shape[0], dtype=np.int64)
    out_val = np.empty(data.shape[0])
    pos = 0
    for i in range(n):
        for p in range(indptr[i], indptr[i + 1]):
            if data[p] != 0.0:
                out_idx[pos] = indices[p]
                out_val[pos] = data[p]
                pos += 1
        out_ptr[i + 1] = pos
    return out_ptr, out_idx[:pos].copy(), out_val[:pos].copy()


@numba.njit(cache=True, nogil=True)
def _take_ids(olds: np.ndarray, news: np.ndarray, cluster_id: np.ndarray) -> None:
    """Greedy matching in the given pair order: new cluster ``news[p]`` takes the previous id
    ``olds[p]`` unless either is already matched (``cluster_id`` 0 = unmatched; in place)."""
    used = np.zeros(olds.max() + 1 if olds.size else 1, dtype=np.bool_)
    for p in range(olds.shape[0]):
        old, new = olds[p], news[p]
        if cluster_id[new] == 0 and not used[old]:
            cluster_id[new] = old
            used[old] = True


class ClusterTracker:
    """Keeps cluster ids stable from frame to frame (ids start at 1; 0 means "no cluster").

    Each new cluster takes the previous id it shares the most member segments with, greedily by
    overlap size (ties: smaller previous id, then smaller new cluster index); unmatched clusters
    get fresh ids in order of their index.
    """

    def __init__(self) -> None:
        self._labels = np.zeros(0, dtype=np.int64)
        self._ids = np.zeros(0, dtype=np.int64)
        self._next_id = 1

    def update(self, labels: np.ndarray, assignment: np.ndarray) -> np.ndarray:
        """Stable ids for this frame's clustering.

        Args:
            labels: (L,) int segment labels, unique.
            assignment: (L,) int cluster index of each segment (e.g. ``MclResult.assignment``).

        Returns:
            (L,) int64 stable cluster id of each segment (>= 1).
        """
        labels = np.asarray(labels, dtype=np.int64)
        assignment = np.asarray(assignment, dtype=np.int64)
        if labels.shape != assignment.shape or labels.ndim != 1:
            raise ValueError(
                f"labels and assignment must be (L,), got {labels.shape}, {assignment.shape}"
            )
        if np.unique(labels).size != labels.size:
            raise ValueError("labels must be unique")
        if assignment.size and assignment.min() < 0:
            raise ValueError("assignment must be >= 0")
        n_clusters = int(assignment.max(initial=-1)) + 1
        cluster_id = np.zeros(n_clusters, dtype=np.int64)
        _, prev_pos, cur_pos = np.intersect1d(self._labels, labels, return_indices=True)
        if prev_pos.size:
            # (old id, new cluster) pairs as one key each: np.unique's order is the rows' order
            keys, overlap = np.unique(
                self._ids[prev_pos] * n_clusters + assignment[cur_pos], return_counts=True
            )
            pairs = np.stack([keys // n_clusters, keys % n_clusters], axis=1)
            order = np.lexsort((pairs[:, 1], pairs[:, 0], -overlap))
            _take_ids(pairs[order, 0], pairs[order, 1], cluster_id)
        present = np.zeros(n_clusters, dtype=bool)
        present[assignment] = True
        fresh = np.flatnonzero((cluster_id == 0) & present)  # in order of their index
        cluster_id[fresh] = self._next_id + np.arange(fresh.size)
        self._next_id += int(fresh.size)
        ids = cluster_id[assignment]
        self._labels, self._ids = labels.copy(), ids.copy()
        return ids

    def snapshot(self) -> dict[str, np.ndarray]:
        """State as arrays (labels, ids of the last frame, next fresh id)."""
        return {
            "labels": self._labels.copy(),
            "ids": self._ids.copy(),
            "next_id": np.array([self._next_id], dtype=np.int64),
        }

    def restore(self, snapshot: dict[str, np.ndarray]) -> None:
        """Replace the state by a :meth:`snapshot`."""
        labels = np.asarray(snapshot["labels"], dtype=np.int64)
        ids = np.asarray(snapshot["ids"], dtype=np.int64)
        if labels.shape != ids.shape or labels.ndim != 1:
            raise ValueError("snapshot labels and ids must be equal-length 1-D arrays")
        self._labels, self._ids = labels.copy(), ids.copy()
        self._next_id = int(np.asarray(snapshot["next_id"]).reshape(-1)[0])


@numba.njit(cache=True, nogil=True)
def _gather_u16(lut: np.ndarray, image: np.ndarray) -> np.ndarray:
    """out[y, x] = lut[image[y, x]] for a (H, W) uint16 image and a uint16 lut."""
    out = np.empty(image.shape, dtype=np.uint16)
    flat, src = out.reshape(-1), image.reshape(-1)
    for p in range(src.shape[0]):
        flat[p] = lut[src[p]]
    return out


def cluster_image_u16(
    rendered: np.ndarray, labels: np.ndarray, cluster_ids: np.ndarray
) -> np.ndarray:
    """Per-pixel cluster ids of a uint16 rendered label image through a lookup table, as the
    uint16 image a 16UC1 message holds (one pass); ValueError when a pixel's id exceeds 65535
    (ids of labels not on the image may).

    Args:
        rendered: (H, W) uint16 segment labels, 0 = none.
        labels: (L,) int segment labels of the mapping.
        cluster_ids: (L,) int cluster id of each label (>= 0).

    Returns:
        (H, W) uint16 cluster ids; 0 where the pixel has no label or its label is not mapped.
    """
    r = np.asarray(rendered)
    labels = np.asarray(labels, dtype=np.int64)
    cluster_ids = np.asarray(cluster_ids)
    if r.ndim != 2 or r.dtype != np.uint16:
        raise ValueError(f"rendered must be a 2-D uint16 image, got {r.dtype} {r.shape}")
    if labels.shape != cluster_ids.shape or labels.ndim != 1:
        raise ValueError("labels and cluster_ids must be equal-length 1-D arrays")
    if labels.size and (labels.min() < 0 or cluster_ids.min() < 0):
        raise ValueError("labels and cluster ids must be >= 0")
    big = cluster_ids > 0xFFFF
    if big.any():  # fine unless such an id is on a pixel (as packing the int32 image would say)
        on_image = np.zeros(0x10000, dtype=bool)
        on_image[r.ravel()] = True
        shown = labels[big]
        shown = shown[(shown > 0) & (shown <= 0xFFFF)]
        if on_image[shown].any():
            raise ValueError("cluster ids do not fit 16UC1")
        cluster_ids = np.where(big, 0, cluster_ids)
    lut = np.zeros(max(0x10000, int(labels.max(initial=0)) + 1), dtype=np.uint16)
    lut[labels] = cluster_ids
    lut[0] = 0
    return _gather_u16(lut, np.ascontiguousarray(r))
