"""Incremental per-segment deep, geometric and entropy features (paper sec. 3.2, eqs. 6, 7, 9).

For every segment label ``l`` of the 3D segmentation map the paper keeps running means:

* ``f_CNN_l`` (S = 64) over every pixel ever rendered with label ``l`` (eq. 7, count Gamma),
* ``e_l`` over the same pixels (eq. 9, same count Gamma),
* ``f_GEO_l`` (G = 75) over every frame with a valid GOOD descriptor for ``l`` (eq. 6, count
  Omega).

We store the exact running **sums** (float64) and counts and divide on read, so the incremental
update equals the batch mean over all observations (eqs. 6, 7, 9 unrolled) without drift. The
paper's ``1/Z`` normalising constants are read as L2 normalisation of the mean feature vectors:
:meth:`SegmentFeatures.table` returns unit-norm ``f_CNN`` and ``f_GEO`` (zero vectors stay
zero) for clustering, while the raw means are available too. Storage is one row per live segment
(``O(N_l (S + G + 1))``) plus a label -> row lookup table of 4 bytes per label id, never per map
element.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

_SUM_BLOCK = 8  # channels summed together: independent accumulators break the add latency chain


class FeatureConfig(BaseModel):
    """Dimensions of the per-segment features (paper sec. 3.2)."""

    model_config = ConfigDict(extra="forbid")

    cnn_dim: int = Field(default=64, ge=1, description="S: channels of the deep feature map.")
    geo_dim: int = Field(default=75, ge=1, description="G: length of the GOOD descriptor.")
    initial_capacity: int = Field(default=256, ge=1, description="Rows allocated up front.")


@dataclass(frozen=True)
class FrameFeatureStats:
    """One frame's contribution, per segment present in the rendered label image.

    ``labels`` (K,) int64 ascending, label 0 excluded; ``pixel_count`` (K,) int64 pixels of each
    label; ``cnn_sum`` (K, S) float64 sums of the deep features over those pixels;
    ``entropy_sum`` (K,) float64 sums of the pixel entropy; ``geo`` (K, G) float32 the frame's
    GOOD descriptors and ``geo_valid`` (K,) bool whether each one was used (eq. 6).
    """

    labels: np.ndarray
    pixel_count: np.ndarray
    cnn_sum: np.ndarray
    entropy_sum: np.ndarray
    geo: np.ndarray
    geo_valid: np.ndarray


@dataclass(frozen=True)
class SegmentTable:
    """The per-segment features for clustering, one row per live segment, labels ascending.

    ``labels`` (L,) int64; ``f_cnn`` (L, S) and ``f_geo`` (L, G) float32 L2-normalised means
    (the paper's 1/Z; zero where never observed); ``cnn_mean`` (L, S) and ``geo_mean`` (L, G)
    float32 raw means; ``entropy`` (L,) float32 mean pixel entropy in nats; ``pixel_count``
    (L,) int64 Gamma; ``geo_count`` (L,) int64 Omega.
    """

    labels: np.ndarray
    f_cnn: np.ndarray
    f_geo: np.ndarray
    cnn_mean: np.ndarray
    geo_mean: np.ndarray
    entropy: np.ndarray
    pixel_count: np.ndarray
    geo_count: np.ndarray


@numba.njit(cache=True, nogil=True)
def _run_sums_block(labels, values, c0, width, out) -> None:
    """Adds the per-label sums of channels c0 .. c0+width-1 (width <= _SUM_BLOCK) to ``out``."""
    acc = np.zeros(_SUM_BLOCK)
    current = labels[0]
    for p in range(labels.shape[0]):
        label = labels[p]
        if label != current:
            for k in range(width):
                out[current, c0 + k] += acc[k]
                acc[k] = 0.0
            current = label
        for k in range(width):
            acc[k] += values[c0 + k, p]
    for k in range(width):
        out[current, c0 + k] += acc[k]


@numba.njit(cache=True, nogil=True)
def _run_sums_full_block(labels, values, c0, out) -> None:
    """:func:`_run_sums_block` for a full block, with a compile-time trip count (unrolled)."""
    acc = np.zeros(_SUM_BLOCK)
    current = labels[0]
    for p in range(labels.shape[0]):
        label = labels[p]
        if label != current:
            for k in range(_SUM_BLOCK):
                out[current, c0 + k] += acc[k]
                acc[k] = 0.0
            current = label
        for k in range(_SUM_BLOCK):
            acc[k] += values[c0 + k, p]
    for k in range(_SUM_BLOCK):
        out[current, c0 + k] += acc[k]


@numba.njit(cache=True, nogil=True)
def _run_sums(labels: np.ndarray, values: np.ndarray, n_labels: int) -> np.ndarray:
    """Per-label sums of (C, P) ``values`` over P pixels with (P,) ``labels`` -> (n_labels, C).

    Sequential, fixed summation order (deterministic) in float64. Runs of equal consecutive
    labels accumulate in registers, ``_SUM_BLOCK`` channels at a time, so the adds of different
    channels do not wait on each other.
    """
    n_channels = values.shape[0]
    out = np.zeros((n_labels, n_channels))
    if labels.shape[0] == 0:
        return out
    for c0 in range(0, n_channels, _SUM_BLOCK):
        if c0 + _SUM_BLOCK <= n_channels:
            _run_sums_full_block(labels, values, c0, out)
        else:
            _run_sums_block(labels, values, c0, n_channels - c0, out)
    return out


def _l2_normalise(x: np.ndarray) -> np.ndarray:
    # np.linalg.norm(x, axis=1) of a real array, without its dispatch: the same sums, bit for bit.
    norm = np.sqrt(np.add.reduce(x * x, axis=1, keepdims=True))
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0)


def frame_feature_stats(
    rendered: np.ndarray,
    cnn_features: np.ndarray,
    entropy: np.ndarray,
    geo: np.ndarray,
    geo_valid: np.ndarray,
) -> FrameFeatureStats:
    """A frame's per-segment sums and counts: the observation terms of eqs. 6, 7 and 9.

    Args:
        rendered: (H, W) int rendered segmentation map R, 0 = no segment, labels >= 0.
        cnn_features: (S, H, W) float32 per-pixel deep features F_CNN_t (channel-first).
        entropy: (H, W) float32 per-pixel entropy E (eq. 8), nats.
        geo: (n, G) float32 the frame's GOOD descriptors F_GEO_t indexed by label, n > max(R).
        geo_valid: (n,) bool, which rows of ``geo`` are valid.

    Returns:
        :class:`FrameFeatureStats` for the labels present in R (label 0 excluded).

    Raises:
        ValueError: on inconsistent shapes, negative labels or non-finite features.
    """
    r = np.asarray(rendered)
    if r.ndim != 2 or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"rendered must be a 2-D integer label image, got {r.dtype} {r.shape}")
    h, w = r.shape
    if cnn_features.ndim != 3 or cnn_features.shape[1:] != (h, w):
        raise ValueError(f"cnn_features must be (S, {h}, {w}), got {cnn_features.shape}")
    if entropy.shape != (h, w):
        raise ValueError(f"entropy must be ({h}, {w}), got {entropy.shape}")
    if geo.ndim != 2 or geo_valid.shape != (geo.shape[0],):
        raise ValueError(f"geo (n, G) and geo_valid (n,) disagree: {geo.shape}, {geo_valid.shape}")
    flat = r.reshape(-1).astype(np.int64)
    top = int(flat.max(initial=0))
    if flat.size and flat.min() < 0:
        raise ValueError("rendered labels must be >= 0")
    if top >= geo.shape[0]:
        raise ValueError(f"geo has {geo.shape[0]} rows but R holds label {top}")
    n = top + 1
    counts = np.bincount(flat, minlength=n)
    cnn = np.ascontiguousarray(cnn_features, dtype=np.float32).reshape(-1, h * w)
    ent = np.ascontiguousarray(entropy, dtype=np.float32).reshape(1, h * w)
    present = np.flatnonzero(counts[1:]) + 1
    cnn_sum = _run_sums(flat, cnn, n)[present]
    entropy_sum = _run_sums(flat, ent, n)[present, 0]
    if not (np.isfinite(cnn_sum).all() and np.isfinite(entropy_sum).all()):
        raise ValueError("cnn_features or entropy contain non-finite values on labelled pixels")
    return FrameFeatureStats(
        labels=present.astype(np.int64),
        pixel_count=counts[present].astype(np.int64),
        cnn_sum=cnn_sum,
        entropy_sum=entropy_sum,
        geo=np.asarray(geo, dtype=np.float32)[present],
        geo_valid=np.asarray(geo_valid, dtype=bool)[present],
    )


@dataclass(frozen=True)
class FramePool:
    """One frame's per-pixel network outputs pooled per label of the rendered image R.

    ``labels`` (K,) int64 ascending, label 0 excluded; ``pixel_count`` (K,) int64;
    ``cnn_sum`` (K, S) float64 sums of the deep features; ``entropy_sum`` (K,) float64 sums of
    the pixel entropy (nats); ``prob_sum`` (K, N) float64 sums of the softmax. The sums are the
    ones :func:`frame_feature_stats` takes (same order of summation, so bit for bit the same).
    """

    labels: np.ndarray
    pixel_count: np.ndarray
    cnn_sum: np.ndarray
    entropy_sum: np.ndarray
    prob_sum: np.ndarray

    def stats(
        self, sums: np.ndarray, geo: np.ndarray | None = None, valid: np.ndarray | None = None
    ) -> FrameFeatureStats:
        """The :class:`FrameFeatureStats` of ``sums`` ((K, C), e.g. ``cnn_sum`` or ``prob_sum``)
        with (K, G) ``geo`` and (K,) ``valid`` per label (default: one zero, invalid column)."""
        k = self.labels.shape[0]
        return FrameFeatureStats(
            labels=self.labels,
            pixel_count=self.pixel_count,
            cnn_sum=sums,
            entropy_sum=self.entropy_sum,
            geo=np.zeros((k, 1), np.float32) if geo is None else geo,
            geo_valid=np.zeros(k, bool) if valid is None else valid,
        )


def pool_frame(
    rendered: np.ndarray, cnn_features: np.ndarray, probs: np.ndarray, entropy: np.ndarray
) -> FramePool:
    """Per-label sums of the network outputs over R (the pooling half of eqs. 7 and 9).

    Args:
        rendered: (H, W) int rendered segmentation map R, 0 = no segment, labels >= 0.
        cnn_features: (S, H, W) float32 per-pixel deep features (channel-first).
        probs: (N, H, W) float32 per-pixel softmax.
        entropy: (H, W) float32 per-pixel entropy (eq. 8), nats.

    Returns:
        :class:`FramePool` for the labels present in R.

    Raises:
        ValueError: on inconsistent shapes, negative labels or non-finite values on labelled
        pixels.
    """
    r = np.asarray(rendered)
    if r.ndim != 2 or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"rendered must be a 2-D integer label image, got {r.dtype} {r.shape}")
    h, w = r.shape
    for name, a in (("cnn_features", cnn_features), ("probs", probs)):
        if a.ndim != 3 or a.shape[1:] != (h, w):
            raise ValueError(f"{name} must be (C, {h}, {w}), got {a.shape}")
    if entropy.shape != (h, w):
        raise ValueError(f"entropy must be ({h}, {w}), got {entropy.shape}")
    flat = r.reshape(-1).astype(np.int64)
    if flat.size and flat.min() < 0:
        raise ValueError("rendered labels must be >= 0")
    n = int(flat.max(initial=0)) + 1
    counts = np.bincount(flat, minlength=n)
    present = np.flatnonzero(counts[1:]) + 1
    sums = []
    for a in (cnn_features, probs, entropy[None]):
        values = np.ascontiguousarray(a, dtype=np.float32).reshape(-1, h * w)
        sums.append(_run_sums(flat, values, n)[present])
    if not all(np.isfinite(s).all() for s in sums):
        raise ValueError("network outputs contain non-finite values on labelled pixels")
    return FramePool(
        labels=present.astype(np.int64),
        pixel_count=counts[present].astype(np.int64),
        cnn_sum=sums[0],
        entropy_sum=np.ascontiguousarray(sums[2][:, 0]),
        prob_sum=sums[1],
    )


class SegmentFeatures:
    """Running per-segment features of the 3D segmentation map (eqs. 6, 7, 9).

    Rows are compact (one per live label, swap-removed on merge); ``_row_of`` maps label -> row
    (-1 for none) and grows with the largest label seen.
    """

    _ARRAYS = ("labels", "cnn_sum", "geo_sum", "entropy_sum", "pixel_count", "geo_count")
    _FIELDS = tuple("_" + name for name in _ARRAYS)

    def __init__(self, config: FeatureConfig | None = None) -> None:
        self.config = config or FeatureConfig()
        self._n = 0
        self._allocate(self.config.initial_capacity)
        self._row_of = np.full(self.config.initial_capacity, -1, dtype=np.int32)

    def _allocate(self, capacity: int) -> None:
        s, g = self.config.cnn_dim, self.config.geo_dim
        self._labels = np.zeros(capacity, dtype=np.int64)
        self._cnn_sum = np.zeros((capacity, s))
        self._geo_sum = np.zeros((capacity, g))
        self._entropy_sum = np.zeros(capacity)
        self._pixel_count = np.zeros(capacity, dtype=np.int64)
        self._geo_count = np.zeros(capacity, dtype=np.int64)

    def _grow_rows(self, needed: int) -> None:
        capacity = self._labels.shape[0]
        if needed <= capacity:
            return
        old = {name: getattr(self, "_" + name)[: self._n] for name in self._ARRAYS}
        self._allocate(max(needed, 2 * capacity))
        for name, array in old.items():
            getattr(self, "_" + name)[: self._n] = array

    def _grow_lookup(self, max_label: int) -> None:
        if max_label < self._row_of.shape[0]:
            return
        grown = np.full(max(max_label + 1, 2 * self._row_of.shape[0]), -1, dtype=np.int32)
        grown[: self._row_of.shape[0]] = self._row_of
        self._row_of = grown

    def _rows_for(self, labels: np.ndarray) -> np.ndarray:
        """Rows of (K,) unique labels, creating zero rows for new ones (in the given order)."""
        if labels.size == 0:
            return np.zeros(0, dtype=np.int64)
        self._grow_lookup(int(labels.max()))
        rows = self._row_of[labels].astype(np.int64)
        new = labels[rows < 0]
        if new.size:
            self._grow_rows(self._n + new.size)
            fresh = np.arange(self._n, self._n + new.size)
            self._labels[fresh] = new
            self._row_of[new] = fresh
            self._n += new.size
            rows = self._row_of[labels].astype(np.int64)
        return rows

    @property
    def n_segments(self) -> int:
        """Number of live segments."""
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes held by the feature storage (allocated capacity, lookup table included)."""
        return sum(getattr(self, "_" + name).nbytes for name in self._ARRAYS) + self._row_of.nbytes

    def baseline_bytes(self, n_elements: int) -> int:
        """Memory of the per-element baseline of the paper: n_elements * (S + G + 1) float32."""
        return int(n_elements) * (self.config.cnn_dim + self.config.geo_dim + 1) * 4

    def update(
        self,
        rendered: np.ndarray,
        cnn_features: np.ndarray,
        entropy: np.ndarray,
        geo: np.ndarray,
        geo_valid: np.ndarray,
    ) -> FrameFeatureStats:
        """Fold one frame into the running means (eqs. 6, 7, 9); arguments as
        :func:`frame_feature_stats`, whose result is returned (for recording).
        """
        if cnn_features.shape[0] != self.config.cnn_dim:
            raise ValueError(
                f"expected {self.config.cnn_dim} CNN channels, got {cnn_features.shape}"
            )
        if geo.ndim != 2 or geo.shape[1] != self.config.geo_dim:
            raise ValueError(f"expected GOOD length {self.config.geo_dim}, got {geo.shape}")
        stats = frame_feature_stats(rendered, cnn_features, entropy, geo, geo_valid)
        self.apply(stats)
        return stats

    def apply(self, stats: FrameFeatureStats) -> None:
        """Fold precomputed frame statistics into the running sums (eqs. 6, 7, 9)."""
        rows = self._rows_for(stats.labels)
        self._cnn_sum[rows] += stats.cnn_sum
        self._entropy_sum[rows] += stats.entropy_sum
        self._pixel_count[rows] += stats.pixel_count
        valid_rows = rows[stats.geo_valid]
        self._geo_sum[valid_rows] += stats.geo[stats.geo_valid]
        self._geo_count[valid_rows] += 1

    def merge(self, absorbed: int, survivor: int) -> None:
        """The map merged segment ``absorbed`` into ``survivor``: pool their observations.

        Sums and counts add, so the survivor's means become the count-weighted means. A label
        never observed is a no-op source; a missing survivor takes over the absorbed row.

        Raises:
            ValueError: if the two labels are equal or negative.
        """
        if absorbed == survivor or absorbed < 0 or survivor < 0:
            raise ValueError(f"cannot merge label {absorbed} into {survivor}")
        src = self._row(absorbed)
        if src < 0:
            return
        dst = self._row(survivor)
        if dst < 0:
            self._grow_lookup(survivor)
            self._labels[src] = survivor
            self._row_of[survivor] = src
            self._row_of[absorbed] = -1
            return
        self._cnn_sum[dst] += self._cnn_sum[src]
        self._geo_sum[dst] += self._geo_sum[src]
        self._entropy_sum[dst] += self._entropy_sum[src]
        self._pixel_count[dst] += self._pixel_count[src]
        self._geo_count[dst] += self._geo_count[src]
        self._remove_row(src)

    def remove(self, label: int) -> None:
        """Forget a segment (e.g. deleted from the map); unknown labels are a no-op."""
        row = self._row(label)
        if row >= 0:
            self._remove_row(row)

    def _row(self, label: int) -> int:
        return int(self._row_of[label]) if 0 <= label < self._row_of.shape[0] else -1

    def _remove_row(self, row: int) -> None:
        last = self._n - 1
        labels = self._labels
        self._row_of[labels[row]] = -1
        arrays = [getattr(self, name) for name in self._FIELDS]
        if row != last:
            for array in arrays:
                array[row] = array[last]
            self._row_of[labels[row]] = row
        for array in arrays:
            array[last] = 0
        self._n = last

    def sorted_labels(self) -> np.ndarray:
        """(L,) int64 the labels held, ascending (``table().labels`` without the table)."""
        return np.sort(self._labels[: self._n])

    def _ordered_means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row order by ascending label (L,), mean CNN (L, S) and mean GEO (L, G) float64."""
        order = np.argsort(self._labels[: self._n], kind="stable")
        cnn_mean = self._cnn_sum[order] / np.maximum(self._pixel_count[order], 1)[:, None]
        geo_mean = self._geo_sum[order] / np.maximum(self._geo_count[order], 1)[:, None]
        return order, cnn_mean, geo_mean

    def means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Labels (L,) int64 ascending, mean CNN (L, S) and mean GEO (L, G) float32: the
        ``labels``, ``cnn_mean`` and ``geo_mean`` of :meth:`table` without the rest."""
        order, cnn_mean, geo_mean = self._ordered_means()
        return self._labels[order], cnn_mean.astype(np.float32), geo_mean.astype(np.float32)

    def table(self) -> SegmentTable:
        """Current per-segment features, labels ascending (see :class:`SegmentTable`)."""
        order, cnn_mean, geo_mean = self._ordered_means()
        gamma = self._pixel_count[order]
        omega = self._geo_count[order]
        g = np.maximum(gamma, 1)[:, None]
        return SegmentTable(
            labels=self._labels[order].copy(),
            f_cnn=_l2_normalise(cnn_mean).astype(np.float32),
            f_geo=_l2_normalise(geo_mean).astype(np.float32),
            cnn_mean=cnn_mean.astype(np.float32),
            geo_mean=geo_mean.astype(np.float32),
            entropy=(self._entropy_sum[order] / g[:, 0]).astype(np.float32),
            pixel_count=gamma.copy(),
            geo_count=omega.copy(),
        )

    def snapshot(self) -> dict[str, np.ndarray]:
        """The live rows as copies, in storage order; :meth:`restore` rebuilds bit-exactly."""
        return {name: getattr(self, "_" + name)[: self._n].copy() for name in self._ARRAYS}

    def restore(self, snapshot: dict[str, np.ndarray]) -> None:
        """Replace the state by a :meth:`snapshot` (validated)."""
        missing = set(self._ARRAYS) - set(snapshot)
        if missing:
            raise ValueError(f"snapshot lacks {sorted(missing)}")
        labels = np.asarray(snapshot["labels"], dtype=np.int64)
        n = labels.shape[0]
        s, g = self.config.cnn_dim, self.config.geo_dim
        expected = {"cnn_sum": (n, s), "geo_sum": (n, g), "entropy_sum": (n,)}
        expected |= {"pixel_count": (n,), "geo_count": (n,)}
        for name, shape in expected.items():
            if np.shape(snapshot[name]) != shape:
                raise ValueError(
                    f"snapshot[{name!r}] has shape {np.shape(snapshot[name])}, expected {shape}"
                )
        if n and (labels.min() < 0 or np.unique(labels).size != n):
            raise ValueError("snapshot labels must be unique and >= 0")
        self._n = 0
        self._allocate(max(n, self.config.initial_capacity))
        self._row_of = np.full(
            max(self.config.initial_capacity, int(labels.max(initial=0)) + 1), -1, dtype=np.int32
        )
        for name in self._ARRAYS:
            array = getattr(self, "_" + name)
            array[:n] = np.asarray(snapshot[name], dtype=array.dtype)
        self._row_of[labels] = np.arange(n, dtype=np.int32)
        self._n = n
