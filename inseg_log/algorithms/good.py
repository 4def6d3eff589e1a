"""GOOD, the Global Orthographic Object Descriptor, per segment (paper sec. 3.2, eqs. 4-5).

Reference: S. H. Kasaei, A. M. Tomé, L. Seabra Lopes, M. Oliveira, "GOOD: A global orthographic
object descriptor for 3D object recognition and manipulation", Pattern Recognition Letters 83
(2016) 312-320, doi:10.1016/j.patrec.2016.07.006, and the authors' PCL-style reference
implementation (``GOODEstimation::compute`` in github.com/SeyedHamidreza/GOOD_descriptor).

Steps (our paper's eqs. 4-5 are the LRF; the rest follows GOOD):

1. LRF by PCA (eqs. 4-5): centroid ``o`` and normalised covariance ``C = 1/|U| sum (v-o)(v-o)^T``;
   eigenvectors sorted by eigenvalue, descending: X = largest, Y = second, Z = X x Y (so the frame
   is right-handed; GOOD defines Z by the cross product, not by the third eigenvector).
2. Sign disambiguation (GOOD): for X and for Y, ``s = sgn(sum_i sgn(p_i . a) (p_i . a)^2)`` with
   ``p_i = v_i - o``; the axis is flipped when ``s < 0`` (``s = 0``, a perfectly symmetric
   distribution, keeps the axis). Z is recomputed as X x Y after the flips.
3. Points are transformed into the LRF: ``q_i = [X Y Z]^T (v_i - o)``.
4. Three orthographic projections, in GOOD's order: YoZ (along X), XoZ (along Y), XoY (along Z).
   Each plane is an ``n x n`` grid of side ``L = max(bbox extent in the LRF) + margin``
   (GOOD's ``largest_side``, margin 0.02 m in the reference code), the same ``L`` for all three
   planes: bin width is ``L / n``. The bins are therefore relative to the segment's own size
   and the descriptor is *size-free*: a 3 x 2 m wall and a 0.6 x 0.4 m picture give nearly the
   same histograms (the 2 cm margin is the only trace of the metric size). The metric extent is
   returned beside the descriptor (:class:`GoodBatch`) for callers that want size as a cue.
   Bins are addressed ``floor((q + L/2 - c) / (L/n))`` with the grid centre ``c`` = 0 (the
   centroid, as in the reference code) or the bounding-box centre (``grid_center="bbox"``). A
   point falling outside the grid is dropped, as in the reference code. Bin layout within a
   projection is row-major over (first plane axis, second plane axis): YoZ -> [y][z],
   XoZ -> [x][z], XoY -> [x][y].
   Each projection is normalised to sum to 1 over its in-grid points.
5. Order of the projections: the first is the one with the largest Shannon entropy
   ``-sum h log2 h`` (first in GOOD's order on ties); the other two keep GOOD's order unless the
   first of them has a strictly larger variance than the second, in which case they swap, i.e.
   ascending variance. The variance is that of the bin index ``k = 1..n^2`` of the flattened
   projection under the distribution ``h``, as in the reference code. The three are
   concatenated: ``3 n^2`` values (75 for n = 5).

Ambiguities resolved (stated so the lead can revisit them):

* Sign test: the GOOD paper's squared-projection rule above (what the brief asks for). The
  reference C++ code instead counts points with ``|x| > 1.5 mm`` on each side, keeps the sign
  unless the negative side wins by >= 10 % of the points, and applies the product ``Sx * Sy`` to
  both plane axes; we use the per-axis paper rule and a right-handed frame.
* Bin addressing: ``floor`` rather than the reference code's C ``trunc``, which would also put
  points up to one bin width *below* the grid into bin 0 (but drop those above it).
* Variance ordering: ascending, following the reference code (``variance1 <= variance2`` keeps
  the order).
* The descriptor is invariant to rotations and translations only where the LRF is unique: the
  three eigenvalues distinct, both sign sums non-zero, and no point on a bin edge. Symmetric
  shapes break that, as they do for GOOD itself.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

GridCenter = Literal["centroid", "bbox"]

# (plane axis 0, plane axis 1) in LRF coordinates for GOOD's three projections, in GOOD's order.
_PLANES: tuple[tuple[int, int], ...] = ((1, 2), (0, 2), (0, 1))  # YoZ, XoZ, XoY
PLANE_NAMES: tuple[str, ...] = ("YoZ", "XoZ", "XoY")
# For each choice of first projection, the other two in GOOD's order.
_REMAINING = np.array([[1, 2], [0, 2], [0, 1]], dtype=np.int64)


class GoodConfig(BaseModel):
    """Parameters of the GOOD descriptor (Kasaei et al. 2016)."""

    model_config = ConfigDict(extra="forbid")

    bins: int = Field(
        default=5, ge=1, le=64, description="Bins per side of each projection (n); 3n^2-d."
    )
    margin: float = Field(
        default=0.02,
        ge=0.0,
        description="Added to the largest bounding-box side to get the grid side L, metres "
        "(0.02 in the reference implementation).",
    )
    grid_center: GridCenter = Field(
        default="centroid",
        description="Where the projection grid is centred: the centroid (reference code) or the "
        "centre of the bounding box in the LRF (no point can fall outside the grid).",
    )
    min_points: int = Field(
        default=10, ge=3, description="Segments with fewer points get a zero, invalid descriptor."
    )


class GoodBatch(NamedTuple):
    """Per-segment GOOD descriptors of one frame."""

    descriptors: np.ndarray
    """(n_labels, 3*bins*bins) float32; zero rows where ``valid`` is False."""
    valid: np.ndarray
    """(n_labels,) bool: the segment had >= min_points points and a non-empty grid."""
    extents: np.ndarray
    """(n_labels, 3) float32 bounding-box side lengths along the LRF axes X, Y, Z, metres (the
    size GOOD's bins discard); zero rows where ``valid`` is False."""
    normals: np.ndarray
    """(n_labels, 3) float32 the LRF's Z axis (X x Y: the direction of least spread, a planar
    segment's normal, sign arbitrary) in the input coordinates; zero where not valid."""
    centroids: np.ndarray
    """(n_labels, 3) float32 the centroid ``o`` of eq. 4 in the input coordinates, metres; zero
    where not valid."""


def _check_points(points: np.ndarray, name: str, keep_float32: bool = False) -> np.ndarray:
    """``points`` as a (P, 3) float64 array (float32 kept with ``keep_float32``); ValueError on a
    bad shape or non-finite coordinates."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must have shape (P, 3), got {pts.shape}")
    if not (keep_float32 and pts.dtype == np.float32):
        pts = pts.astype(np.float64, copy=False)
    if not np.isfinite(pts).all():
        raise ValueError(f"{name} contains non-finite coordinates")
    return pts


def _order_projections(hist: np.ndarray) -> np.ndarray:
    """GOOD's view ordering (step 5) for (L, 3, K) normalised projections -> (L, 3) indices."""
    logs = np.log2(hist, out=np.zeros_like(hist), where=hist > 0)
    entropy = -(hist * logs).sum(axis=2)
    first = np.argmax(entropy, axis=1)  # first maximum on ties, as std::max_element
    k = np.arange(1, hist.shape[2] + 1, dtype=np.float64)
    mean = (hist * k).sum(axis=2)
    variance = (hist * (k[None, None, :] - mean[:, :, None]) ** 2).sum(axis=2)
    rest = _REMAINING[first]
    rows = np.arange(hist.shape[0])
    swap = variance[rows, rest[:, 0]] > variance[rows, rest[:, 1]]
    second = np.where(swap, rest[:, 1], rest[:, 0])
    third = np.where(swap, rest[:, 0], rest[:, 1])
    return np.stack([first, second, third], axis=1)


def good_descriptor(
    points: np.ndarray,
    bins: int = 5,
    margin: float = 0.02,
    grid_center: GridCenter = "centroid",
) -> np.ndarray:
    """GOOD descriptor of one point set (Kasaei et al. 2016; steps 1-5 of the module docstring).

    A direct, readable implementation; :func:`good_descriptors` is the batched fast path and is
    tested against this one.

    Args:
        points: (P, 3) float32/float64 coordinates, metres, P >= 3.
        bins: bins per side of each projection (n).
        margin: added to the largest bounding-box side of the object in its LRF, metres.
        grid_center: "centroid" (reference code) or "bbox".

    Returns:
        (3*bins*bins,) float32: three projections of bins*bins values each, each summing to 1.

    Raises:
        ValueError: on a bad shape, non-finite points, fewer than 3 points, or bad parameters.
    """
    pts = _check_points(points, "points")
    if pts.shape[0] < 3:
        raise ValueError(f"GOOD needs at least 3 points, got {pts.shape[0]}")
    config = GoodConfig(bins=bins, margin=margin, grid_center=grid_center)
    n = config.bins

    centred = pts - pts.mean(axis=0)  # eq. 4: o
    covariance = centred.T @ centred / pts.shape[0]  # eq. 4: C, normalised by |U|
    _, vectors = np.linalg.eigh(covariance)  # eq. 5, ascending eigenvalues
    axes = [vectors[:, 2], vectors[:, 1]]  # X = largest, Y = second
    for i, axis in enumerate(axes):
        proj = centred @ axis
        if np.sum(np.sign(proj) * proj**2) < 0:
            axes[i] = -axis
    x_axis, y_axis = axes
    lrf = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)])  # rows X, Y, Z
    local = centred @ lrf.T  # step 3

    lo, hi = local.min(axis=0), local.max(axis=0)
    side = float((hi - lo).max()) + config.margin
    centre = (lo + hi) / 2 if config.grid_center == "bbox" else np.zeros(3)
    width = side / n
    cell = np.floor((local - centre + side / 2) / width).astype(np.int64) if width > 0 else None

    hist = np.zeros((3, n * n))
    for view, (a, b) in enumerate(_PLANES):
        if cell is None:
            continue
        inside = (cell[:, a] >= 0) & (cell[:, a] < n) & (cell[:, b] >= 0) & (cell[:, b] < n)
        np.add.at(hist[view], cell[inside, a] * n + cell[inside, b], 1.0)
    totals = hist.sum(axis=1, keepdims=True)
    if np.any(totals == 0):
        raise ValueError("no point falls inside the projection grid (degenerate point set)")
    hist /= totals
    order = _order_projections(hist[None])[0]
    return hist[order].reshape(-1).astype(np.float32)


# Batched path: per-point passes as sequential numba loops (fixed summation order, so results
# are deterministic); the per-segment 3x3 eigenproblems stay in numpy's batched eigh.


@numba.njit(cache=True, nogil=True)
def _moments(points, labels, n_labels):
    """Per-label counts (n,), centroids (n, 3) and normalised covariances (n, 3, 3) (eq. 4)."""
    counts = np.zeros(n_labels, dtype=np.int64)
    centroid = np.zeros((n_labels, 3))
    for i in range(points.shape[0]):
        label = labels[i]
        counts[label] += 1
        for k in range(3):
            centroid[label, k] += points[i, k]
    for label in range(n_labels):
        if counts[label] > 0:
            for k in range(3):
                centroid[label, k] /= counts[label]
    covariance = np.zeros((n_labels, 3, 3))
    for i in range(points.shape[0]):
        label = labels[i]
        d0 = points[i, 0] - centroid[label, 0]
        d1 = points[i, 1] - centroid[label, 1]
        d2 = points[i, 2] - centroid[label, 2]
        covariance[label, 0, 0] += d0 * d0
        covariance[label, 0, 1] += d0 * d1
        covariance[label, 0, 2] += d0 * d2
        covariance[label, 1, 1] += d1 * d1
        covariance[label, 1, 2] += d1 * d2
        covariance[label, 2, 2] += d2 * d2
    for label in range(n_labels):
        n = max(counts[label], 1)
        for a in range(3):
            for b in range(a, 3):
                covariance[label, a, b] /= n
                covariance[label, b, a] = covariance[label, a, b]
    return counts, centroid, covariance


@numba.njit(cache=True, nogil=True)
def _sign_sums(points, labels, centroid, x_axis, y_axis):
    """Per-label sum of sgn(p.a) (p.a)^2 for a = X and a = Y (GOOD sign test) -> (n, 2)."""
    out = np.zeros((centroid.shape[0], 2))
    for i in range(points.shape[0]):
        label = labels[i]
        px = 0.0
        py = 0.0
        for k in range(3):
            d = points[i, k] - centroid[label, k]
            px += d * x_axis[label, k]
            py += d * y_axis[label, k]
        out[label, 0] += px * abs(px)
        out[label, 1] += py * abs(py)
    return out


@numba.njit(cache=True, nogil=True)
def _local(points, labels, centroid, lrf):
    """LRF coordinates q = lrf[label] (v - o) of every point, (M, 3) (step 3)."""
    local = np.empty((points.shape[0], 3))
    for i in range(points.shape[0]):
        label = labels[i]
        for r in range(3):
            acc = 0.0
            for k in range(3):
                acc += lrf[label, r, k] * (points[i, k] - centroid[label, k])
            local[i, r] = acc
    return local


@numba.njit(cache=True, nogil=True)
def _bounds(local, labels, n_labels):
    """Per-label minima and maxima of the LRF coordinates, two (n, 3); 0 for empty labels."""
    lo = np.full((n_labels, 3), np.inf)
    hi = np.full((n_labels, 3), -np.inf)
    for i in range(local.shape[0]):
        label = labels[i]
        for k in range(3):
            lo[label, k] = min(lo[label, k], local[i, k])
            hi[label, k] = max(hi[label, k], local[i, k])
    for label in range(n_labels):
        if lo[label, 0] > hi[label, 0]:
            for k in range(3):
                lo[label, k] = 0.0
                hi[label, k] = 0.0
    return lo, hi


@numba.njit(cache=True, nogil=True)
def _histograms(local, labels, origin, width, bins):
    """Counts of the three projections (n, 3, bins*bins) (step 4); out-of-grid points dropped."""
    n_labels = origin.shape[0]
    hist = np.zeros((n_labels, 3, bins * bins))
    cell = np.empty(3, dtype=np.int64)
    for i in range(local.shape[0]):
        label = labels[i]
        if width[label] <= 0.0:
            continue
        for k in range(3):
            cell[k] = np.int64(np.floor((local[i, k] - origin[label, k]) / width[label]))
        for view in range(3):
            a = 0 if view > 0 else 1
            b = 1 if view == 2 else 2
            ca = cell[a]
            cb = cell[b]
            if 0 <= ca < bins and 0 <= cb < bins:
                hist[label, view, ca * bins + cb] += 1.0
    return hist


def good_descriptors(
    vertices: np.ndarray,
    labels: np.ndarray,
    n_labels: int,
    bins: int = 5,
    min_points: int = 10,
    margin: float = 0.02,
    grid_center: GridCenter = "centroid",
) -> GoodBatch:
    """GOOD descriptors of every segment of a frame at once (paper eqs. 4-5 + GOOD).

    Same definition as :func:`good_descriptor`, vectorised over segments: four sequential
    passes over the points (numba: moments, sign sums, LRF coordinates with bounds, histograms)
    and numpy's batched ``eigh`` on the (n_labels, 3, 3) covariance stack.

    Args:
        vertices: (M, 3) float32/float64 points, metres (e.g. the valid pixels of the vertex
            map V_t). Filter out missing depth and unlabelled pixels before calling.
        labels: (M,) int segment label of each vertex, in [0, n_labels). Label 0 is treated like
            any other; callers that use 0 for "none" should drop those vertices (or ignore row 0).
        n_labels: number of rows of the output (max label + 1 or more).
        bins: bins per side of each projection (n).
        min_points: segments with fewer vertices get a zero row and ``valid`` False (>= 3).
        margin: added to the largest bounding-box side, metres.
        grid_center: "centroid" (reference code) or "bbox".

    Returns:
        :class:`GoodBatch` with ``descriptors`` (n_labels, 3*bins*bins) float32, ``valid``
        (n_labels,) bool, and each segment's LRF extents, normal and centroid.

    Raises:
        ValueError: on mismatched shapes, non-finite vertices or labels outside [0, n_labels).
    """
    config = GoodConfig(bins=bins, margin=margin, grid_center=grid_center, min_points=min_points)
    # float32 points stay float32: the passes convert each coordinate to float64 before any
    # arithmetic (the same values as a float64 copy, without the copy)
    pts = np.ascontiguousarray(_check_points(vertices, "vertices", keep_float32=True))
    lab = np.asarray(labels)
    if lab.shape != (pts.shape[0],):
        raise ValueError(f"labels must have shape ({pts.shape[0]},), got {lab.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integers, got dtype {lab.dtype}")
    if n_labels < 1:
        raise ValueError(f"n_labels must be >= 1, got {n_labels}")
    lab = np.ascontiguousarray(lab, dtype=np.int64)
    if lab.size and (lab.min() < 0 or lab.max() >= n_labels):
        raise ValueError(f"labels must lie in [0, {n_labels}), got [{lab.min()}, {lab.max()}]")
    n = config.bins

    counts, centroid, covariance = _moments(pts, lab, n_labels)
    valid = counts >= config.min_points
    covariance[~valid] = np.eye(3)
    _, vectors = np.linalg.eigh(covariance)  # eq. 5, ascending eigenvalues
    x_axis = np.ascontiguousarray(vectors[:, :, 2])
    y_axis = np.ascontiguousarray(vectors[:, :, 1])
    signs = np.where(_sign_sums(pts, lab, centroid, x_axis, y_axis) < 0, -1.0, 1.0)
    x_axis *= signs[:, :1]
    y_axis *= signs[:, 1:]
    lrf = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1)  # rows X, Y, Z

    local = _local(pts, lab, centroid, lrf)
    lo, hi = _bounds(local, lab, n_labels)
    side = (hi - lo).max(axis=1) + config.margin
    centre = (lo + hi) / 2 if config.grid_center == "bbox" else np.zeros((n_labels, 3))
    origin = centre - side[:, None] / 2
    hist = _histograms(local, lab, origin, side / n, n)

    totals = hist.sum(axis=2)
    valid &= (totals > 0).all(axis=1)
    hist /= np.maximum(totals, 1.0)[:, :, None]
    order = _order_projections(hist)
    ordered = np.take_along_axis(hist, order[:, :, None], axis=1).reshape(n_labels, -1)
    out = np.zeros((n_labels, 3 * n * n), dtype=np.float32)
    out[valid] = ordered[valid]
    keep = valid[:, None]
    extents = np.where(keep, hi - lo, 0.0).astype(np.float32)
    normals = np.where(keep, lrf[:, 2], 0.0).astype(np.float32)
    centroids = np.where(keep, centroid, 0.0).astype(np.float32)
    return GoodBatch(out, valid, extents, normals, centroids)
