"""RGBD SLIC superpixels (paper section 3.1, eq. 1) and per-superpixel statistics.

Distance between a pixel u and a cluster centre v (eq. 1, a *linear* sum of three norms,
not SLIC's sqrt of a weighted squared sum):

    D_s = d_lab + alpha * d_n + beta * d_xy
    d_lab = ||I_lab(u) - I_lab(v)||_2,  d_n = ||N(u) - N(v)||_2,  d_xy = ||u - v||_2 (pixels)

Colour is CIELAB from ``cv2.cvtColor`` on float32 RGB in [0, 1]: L in [0, 100], a and b in
about [-127, 127]. Pixels without a valid normal (no depth, depth edge, image border) and
clusters whose mean normal is undefined have d_n := 0 for that pair: they are clustered by
colour and position only and still receive a label. With ``use_color=False`` d_lab := 0
(depth-only variant, Tateno et al. 2015).

Algorithm (Achanta et al. 2012 with the distance above): grid seeds with step
S = sqrt(H*W/K), each moved to the lowest-gradient pixel of its 3x3 neighbourhood; for a fixed
number of iterations every cluster scans its 2S x 2S window (clusters in index order, a pixel
keeps the first strictly smallest distance) and centres are recomputed; finally fragments are
made connected: each label keeps its largest fragment, other fragments of at least
``min_size_factor * H*W/K`` pixels become superpixels, smaller ones are absorbed by their
neighbours (breadth-first growth, see ``enforce_connectivity``). Labels are then
0..K'-1 without gaps (K' ~ K).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field


class SlicConfig(BaseModel):
    """RGBD SLIC parameters; defaults are the paper's (section 3.1)."""

    model_config = ConfigDict(extra="forbid")

    n_superpixels: int = Field(250, ge=1, le=100_000, description="Target superpixel count K.")
    alpha: float = Field(110.0, ge=0, description="Weight of the normal distance d_n (eq. 1).")
    beta: float = Field(0.5, ge=0, description="Weight of the pixel distance d_xy (eq. 1).")
    iterations: int = Field(5, ge=1, le=50, description="Assignment/update iterations.")
    min_size_factor: float = Field(
        0.25,
        ge=0,
        le=1,
        description="Secondary disconnected fragments smaller than this fraction of H*W/K are "
        "absorbed by adjacent superpixels (Achanta et al. use 1/4).",
    )
    use_color: bool = Field(
        True, description="False drops d_lab (depth-only variant, Tateno et al. 2015)."
    )

    @classmethod
    def depth_only(cls, **overrides: object) -> SlicConfig:
        """Depth-only settings: ``use_color=False`` and beta raised to 2.0.

        Without d_lab nothing but beta * d_xy regularises the noisy per-pixel normal term; on
        a flat textureless region the colour term usually spreads D_s by ~5-15 units, so beta is
        raised from 0.5 to 2.0 (same ~+15 units over a 2S window at K=250, 320x240) to keep
        superpixels compact. Any field can be overridden.
        """
        values: dict[str, object] = {"use_color": False, "beta": 2.0}
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class SuperpixelStats:
    """Per-superpixel means (paper section 3.1: c_lab, v, n of each superpixel r).

    Attributes:
        color_lab: (K, 3) float32 mean CIELAB colour over all pixels.
        vertex: (K, 3) float32 mean camera-frame point (m) over depth-valid pixels, 0 if none.
        normal: (K, 3) float32 renormalised mean normal over depth-valid pixels, 0 if undefined.
        pixel_count: (K,) int64 pixels per superpixel.
        valid_count: (K,) int64 depth-valid pixels per superpixel.
    """

    color_lab: np.ndarray
    vertex: np.ndarray
    normal: np.ndarray
    pixel_count: np.ndarray
    valid_count: np.ndarray

    @property
    def n_superpixels(self) -> int:
        return int(self.pixel_count.shape[0])


def rgb_to_lab(color: np.ndarray) -> np.ndarray:
    """Convert an RGB image to CIELAB (D65) with OpenCV.

    Args:
        color: (H, W, 3) uint8 RGB.

    Returns:
        (H, W, 3) float32 Lab: L in [0, 100], a and b in about [-127, 127].
    """
    if not isinstance(color, np.ndarray) or color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(
            f"rgb_to_lab: color must be (H, W, 3), got {getattr(color, 'shape', None)}"
        )
    if color.dtype != np.uint8:
        raise ValueError(f"rgb_to_lab: color must be uint8 RGB, got {color.dtype}")
    rgb = color.astype(np.float32) * np.float32(1.0 / 255.0)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)


@njit(cache=True, nogil=True, inline="always")
def _distance(
    dl0: float,
    dl1: float,
    dl2: float,
    dn0: float,
    dn1: float,
    dn2: float,
    dy: float,
    dx: float,
    color_weight: float,
    alpha: float,
    beta: float,
) -> float:
    """Eq. 1 from component differences: w_c*||dlab|| + alpha*||dn|| + beta*||dxy||."""
    d_lab = np.sqrt(dl0 * dl0 + dl1 * dl1 + dl2 * dl2)
    d_n = np.sqrt(dn0 * dn0 + dn1 * dn1 + dn2 * dn2)
    d_xy = np.sqrt(dy * dy + dx * dx)
    return color_weight * d_lab + alpha * d_n + beta * d_xy


def slic_distance(
    lab_u: np.ndarray,
    lab_v: np.ndarray,
    normal_u: np.ndarray | None,
    normal_v: np.ndarray | None,
    xy_u: np.ndarray,
    xy_v: np.ndarray,
    alpha: float = 110.0,
    beta: float = 0.5,
    use_color: bool = True,
) -> float:
    """D_s of eq. 1 between one pixel and one centre, through the kernel's own function.

    Args:
        lab_u, lab_v: (3,) CIELAB colours.
        normal_u, normal_v: (3,) normals, or None when undefined (then d_n := 0).
        xy_u, xy_v: (2,) image coordinates in pixels.
        alpha, beta: eq. 1 weights.
        use_color: False sets d_lab := 0.

    Returns:
        The distance as a Python float.
    """
    dl = np.asarray(lab_u, dtype=np.float64) - np.asarray(lab_v, dtype=np.float64)
    if normal_u is None or normal_v is None:
        dn = np.zeros(3)
    else:
        dn = np.asarray(normal_u, dtype=np.float64) - np.asarray(normal_v, dtype=np.float64)
    dxy = np.asarray(xy_u, dtype=np.float64) - np.asarray(xy_v, dtype=np.float64)
    return float(
        _distance(
            dl[0], dl[1], dl[2], dn[0], dn[1], dn[2], dxy[1], dxy[0],
            1.0 if use_color else 0.0, alpha, beta,
        )
    )  # fmt: skip


# Centre layout: y, x, L, a, b, nx, ny, nz, normal_defined (0/1).
_CENTRE_WIDTH = 9
# Plane layout of the per-pixel feature stack: L, a, b, nx, ny, nz, normal_valid (0/1).
_PLANES = 7


def feature_planes(lab: np.ndarray, normals: np.ndarray, normal_valid: np.ndarray) -> np.ndarray:
    """Stack the SLIC features as contiguous float32 planes (SIMD-friendly kernel layout).

    Returns:
        (7, H, W) float32: L, a, b, nx, ny, nz, normal_valid (1.0/0.0); normals 0 where invalid.
    """
    _check_inputs(lab, normals, normal_valid)
    return _stack_planes(
        np.ascontiguousarray(lab, dtype=np.float32),
        np.ascontiguousarray(normals, dtype=np.float32),
        np.ascontiguousarray(normal_valid),
    )


@njit(cache=True, nogil=True)
def _stack_planes(lab: np.ndarray, normals: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``feature_planes`` in one pass (float32 copies; normals 0 where invalid)."""
    h, w = valid.shape
    planes = np.empty((_PLANES, h, w), dtype=np.float32)
    for y in range(h):
        for x in range(w):
            for c in range(3):
                planes[c, y, x] = lab[y, x, c]
            ok = valid[y, x]
            for c in range(3):
                planes[3 + c, y, x] = normals[y, x, c] if ok else np.float32(0.0)
            planes[6, y, x] = np.float32(1.0) if ok else np.float32(0.0)
    return planes


@njit(cache=True, nogil=True)
def assign_pixels(
    planes: np.ndarray,
    centres: np.ndarray,
    window: float,
    color_weight: float,
    alpha: float,
    beta: float,
    labels: np.ndarray,
    dist: np.ndarray,
) -> None:
    """One SLIC assignment step (in place): each centre claims the pixels of its window.

    Clusters are visited in index order and a pixel moves only on a strictly smaller D_s, so
    ties go to the lower cluster index (deterministic). d_n is multiplied by the pixel's and the
    centre's normal-validity flags (d_n := 0 when either normal is undefined).

    Args:
        planes: (7, H, W) float32 from ``feature_planes``.
        centres: (K, 9) float64 rows (y, x, L, a, b, nx, ny, nz, normal_defined).
        window: half window size S in pixels; the window is [c - S, c + S] in x and y.
        color_weight: 1.0, or 0.0 for the depth-only variant.
        alpha, beta: eq. 1 weights.
        labels: (H, W) int32, updated where a smaller distance is found (others keep theirs).
        dist: (H, W) float32 scratch, overwritten.
    """
    h, w = labels.shape
    dist[:, :] = np.inf
    cw = np.float32(color_weight)
    bt = np.float32(beta)
    tmp = np.empty(w, dtype=np.float32)
    for k in range(centres.shape[0]):
        cy = centres[k, 0]
        cx = centres[k, 1]
        y0 = max(0, int(np.floor(cy - window)))
        y1 = min(h, int(np.ceil(cy + window)) + 1)
        x0 = max(0, int(np.floor(cx - window)))
        x1 = min(w, int(np.ceil(cx + window)) + 1)
        c0 = np.float32(centres[k, 2])
        c1 = np.float32(centres[k, 3])
        c2 = np.float32(centres[k, 4])
        m0 = np.float32(centres[k, 5])
        m1 = np.float32(centres[k, 6])
        m2 = np.float32(centres[k, 7])
        an = np.float32(alpha * centres[k, 8])
        fcy = np.float32(cy)
        fcx = np.float32(cx)
        n = x1 - x0
        k32 = np.int32(k)
        for y in range(y0, y1):
            dy = np.float32(y) - fcy
            # Two passes per window row: the pure arithmetic pass vectorises (SIMD sqrt), the
            # compare pass keeps the strict "<" rule.
            for i in range(n):
                x = x0 + i
                tmp[i] = _distance(
                    planes[0, y, x] - c0,
                    planes[1, y, x] - c1,
                    planes[2, y, x] - c2,
                    planes[3, y, x] - m0,
                    planes[4, y, x] - m1,
                    planes[5, y, x] - m2,
                    dy,
                    np.float32(x) - fcx,
                    cw,
                    an * planes[6, y, x],
                    bt,
                )
            drow = dist[y]
            lrow = labels[y]
            for i in range(n):
                old = drow[x0 + i]
                new = tmp[i]
                better = new < old
                drow[x0 + i] = new if better else old
                lrow[x0 + i] = k32 if better else lrow[x0 + i]


@njit(cache=True, nogil=True)
def _update_centres(planes: np.ndarray, labels: np.ndarray, centres: np.ndarray) -> None:
    """Recompute centres as cluster means (normals: renormalised mean over valid pixels)."""
    k_total = centres.shape[0]
    sums = np.zeros((k_total, 8))
    counts = np.zeros(k_total)
    ncounts = np.zeros(k_total)
    h, w = labels.shape
    for y in range(h):
        for x in range(w):
            k = labels[y, x]
            counts[k] += 1.0
            sums[k, 0] += y
            sums[k, 1] += x
            sums[k, 2] += planes[0, y, x]
            sums[k, 3] += planes[1, y, x]
            sums[k, 4] += planes[2, y, x]
            if planes[6, y, x] > 0.5:
                ncounts[k] += 1.0
                sums[k, 5] += planes[3, y, x]
                sums[k, 6] += planes[4, y, x]
                sums[k, 7] += planes[5, y, x]
    for k in range(k_total):
        if counts[k] == 0:
            continue  # an empty cluster keeps its old centre
        for j in range(5):
            centres[k, j] = sums[k, j] / counts[k]
        norm = np.sqrt(sums[k, 5] ** 2 + sums[k, 6] ** 2 + sums[k, 7] ** 2)
        if ncounts[k] > 0 and norm > 1e-9:
            centres[k, 5] = sums[k, 5] / norm
            centres[k, 6] = sums[k, 6] / norm
            centres[k, 7] = sums[k, 7] / norm
            centres[k, 8] = 1.0
        else:
            centres[k, 5] = 0.0
            centres[k, 6] = 0.0
            centres[k, 7] = 0.0
            centres[k, 8] = 0.0


@njit(cache=True, nogil=True)
def _iterate(
    planes: np.ndarray,
    centres: np.ndarray,
    labels: np.ndarray,
    window: float,
    color_weight: float,
    alpha: float,
    beta: float,
    iterations: int,
) -> None:
    """``iterations`` assignment steps, the centres updated between them (``labels`` in place;
    the centres after the last assignment are never used, so they are not recomputed)."""
    dist = np.empty(labels.shape, dtype=np.float32)
    for it in range(iterations):
        assign_pixels(planes, centres, window, color_weight, alpha, beta, labels, dist)
        if it + 1 < iterations:
            _update_centres(planes, labels, centres)


@njit(cache=True, nogil=True)
def _components(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """4-connected components of equal label, numbered in raster order of their first pixel.

    Union-find over the raster (each set's root is its first pixel in raster order; a pixel
    joins its left neighbour, then its upper one unless the up-left pixel already links the
    two), then one pass numbering the roots in raster order: the same components and numbers as
    a flood fill from each unvisited pixel in raster order, without a queue.

    Returns:
        comp: (H, W) int32 component ids; size: (C,) int64 pixel counts; owner: (C,) input label.
    """
    h, w = labels.shape
    n = h * w
    flat = labels.ravel()
    parent = np.arange(n, dtype=np.int32)
    for y in range(h):
        row = y * w
        for x in range(w):
            p = row + x
            lab = flat[p]
            left = x > 0 and flat[p - 1] == lab
            if left:
                a = p - 1
                while parent[a] != a:
                    a = parent[a]
                parent[p] = a
            if y > 0 and flat[p - w] == lab and not (left and flat[p - w - 1] == lab):
                a = p - w
                while parent[a] != a:
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                b = p
                while parent[b] != b:
                    b = parent[b]
                if a < b:  # the smaller index stays the root: roots are first pixels
                    parent[b] = a
                elif b < a:
                    parent[a] = b
    comp = np.empty((h, w), dtype=np.int32)
    cflat = comp.ravel()
    size = np.zeros(n, dtype=np.int64)
    owner = np.zeros(n, dtype=np.int64)
    n_comp = 0
    for p in range(n):
        a = parent[p]
        while parent[a] != a:
            a = parent[a]
        parent[p] = a
        if a == p:
            cflat[p] = n_comp
            owner[n_comp] = flat[p]
            n_comp += 1
        else:
            cflat[p] = cflat[a]
        size[cflat[p]] += 1
    return comp, size[:n_comp], owner[:n_comp]


@njit(cache=True, nogil=True)
def enforce_connectivity(labels: np.ndarray, min_size: int) -> tuple[np.ndarray, int]:
    """Make every superpixel one 4-connected region and relabel to 0..K'-1.

    Each input label keeps its largest 4-connected fragment (first in raster order on ties), and
    any other fragment of at least ``min_size`` pixels becomes a superpixel of its own; these
    "anchors" are numbered in raster order of their first pixel. The remaining small fragments
    are absorbed by breadth-first growth from all anchors at once (FIFO in raster order, so a
    pixel joins the anchor that reaches it first; neighbours in the order up, down, left,
    right). Unlike Achanta's single raster pass, orphans cannot chain into one huge region when
    the input labels are noisy.

    Args:
        labels: (H, W) int32 input labels (non-negative ids).
        min_size: size in pixels from which a secondary fragment is kept.

    Returns:
        (H, W) int32 contiguous connected labels and their count K'.
    """
    h, w = labels.shape
    comp, size, owner = _components(labels)
    n_comp = size.shape[0]
    n_labels = 0
    for c in range(n_comp):
        n_labels = max(n_labels, owner[c] + 1)
    largest = np.full(n_labels, -1, dtype=np.int64)
    for c in range(n_comp):
        o = owner[c]
        if largest[o] < 0 or size[c] > size[largest[o]]:
            largest[o] = c
    new_id = np.full(n_comp, -1, dtype=np.int32)
    k = 0
    for c in range(n_comp):
        if largest[owner[c]] == c or size[c] >= min_size:
            new_id[c] = k
            k += 1
    out = np.empty((h, w), dtype=np.int32)
    for y in range(h):
        for x in range(w):
            out[y, x] = new_id[comp[y, x]]
    qy = np.empty(h * w, dtype=np.int32)
    qx = np.empty(h * w, dtype=np.int32)
    # The growth's queue starts with the anchor pixels in raster order; only those next to an
    # orphan pixel can ever assign one, so the others are left out (same growth, same order).
    tail = 0
    for y in range(h):
        for x in range(w):
            if out[y, x] < 0:
                continue
            if (
                (y > 0 and out[y - 1, x] < 0)
                or (y + 1 < h and out[y + 1, x] < 0)
                or (x > 0 and out[y, x - 1] < 0)
                or (x + 1 < w and out[y, x + 1] < 0)
            ):
                qy[tail], qx[tail] = y, x
                tail += 1
    head = 0
    while head < tail:
        cy, cx = qy[head], qx[head]
        head += 1
        lab = out[cy, cx]
        if cy > 0 and out[cy - 1, cx] < 0:
            out[cy - 1, cx] = lab
            qy[tail], qx[tail] = cy - 1, cx
            tail += 1
        if cy + 1 < h and out[cy + 1, cx] < 0:
            out[cy + 1, cx] = lab
            qy[tail], qx[tail] = cy + 1, cx
            tail += 1
        if cx > 0 and out[cy, cx - 1] < 0:
            out[cy, cx - 1] = lab
            qy[tail], qx[tail] = cy, cx - 1
            tail += 1
        if cx + 1 < w and out[cy, cx + 1] < 0:
            out[cy, cx + 1] = lab
            qy[tail], qx[tail] = cy, cx + 1
            tail += 1
    return out, k


@njit(cache=True, nogil=True)
def _gradient_at(
    planes: np.ndarray, ys: np.ndarray, xs: np.ndarray, color_weight: float, alpha: float
) -> np.ndarray:
    """Seed gradient in eq. 1 units at the pixels (ys[i], xs[i]) -> (N,) float64:
    ||dLab_x|| + ||dLab_y|| + alpha (||dN_x|| + ||dN_y||).

    Central differences; a normal difference counts only where both neighbours have a normal.
    Border pixels get +inf so they are never chosen as seeds.
    """
    _, h, w = planes.shape
    g = np.full(ys.shape[0], np.inf)
    for i in range(ys.shape[0]):
        y, x = ys[i], xs[i]
        if not (1 <= y < h - 1 and 1 <= x < w - 1):
            continue
        gl = 0.0
        gn = 0.0
        for axis in range(2):
            ya, xa, yb, xb = (y, x + 1, y, x - 1) if axis == 0 else (y + 1, x, y - 1, x)
            s = 0.0
            for c in range(3):
                diff = planes[c, ya, xa] - planes[c, yb, xb]
                s += diff * diff
            gl += np.sqrt(s)
            if planes[6, ya, xa] > 0.5 and planes[6, yb, xb] > 0.5:
                s = 0.0
                for c in range(3, 6):
                    diff = planes[c, ya, xa] - planes[c, yb, xb]
                    s += diff * diff
                gn += np.sqrt(s)
        g[i] = color_weight * gl + alpha * gn
    return g


def grid_seeds(planes: np.ndarray, config: SlicConfig) -> tuple[np.ndarray, float]:
    """Initial centres on a regular grid, each moved to the lowest gradient in its 3x3 patch.

    The grid has round(W/S) x round(H/S) cells with S = sqrt(H*W/K) (so ~K seeds) and seeds at
    the cell centres; ties in the 3x3 patch go to the first pixel in raster order.

    Args:
        planes: (7, H, W) float32 from ``feature_planes``.
        config: SLIC parameters (K, alpha, use_color).

    Returns:
        centres: (K0, 9) float64 (y, x, L, a, b, nx, ny, nz, normal_defined).
        window: search half-window S' = max(cell width, cell height) in pixels.
    """
    _, h, w = planes.shape
    step = np.sqrt(h * w / config.n_superpixels)
    nx = max(1, round(w / step))
    ny = max(1, round(h / step))
    sx, sy = w / nx, h / ny
    gy, gx = np.meshgrid(
        np.floor((np.arange(ny) + 0.5) * sy).astype(np.int64),
        np.floor((np.arange(nx) + 0.5) * sx).astype(np.int64),
        indexing="ij",
    )
    gy, gx = gy.ravel(), gx.ravel()
    offsets = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    py = np.clip(gy[:, None] + offsets[None, :, 0], 0, h - 1)
    px = np.clip(gx[:, None] + offsets[None, :, 1], 0, w - 1)
    # the gradient only at the 3x3 patches (~9K pixels, not the whole image)
    grad = _gradient_at(
        planes, py.ravel(), px.ravel(), 1.0 if config.use_color else 0.0, float(config.alpha)
    )
    best = np.argmin(grad.reshape(py.shape), axis=1)
    rows = np.arange(gy.size)
    sy_best, sx_best = py[rows, best], px[rows, best]
    centres = np.zeros((gy.size, _CENTRE_WIDTH), dtype=np.float64)
    centres[:, 0] = sy_best
    centres[:, 1] = sx_best
    centres[:, 2:9] = planes[:, sy_best, sx_best].T
    return centres, float(max(sx, sy))


def slic_rgbd(
    lab: np.ndarray,
    normals: np.ndarray,
    normal_valid: np.ndarray,
    config: SlicConfig | None = None,
) -> np.ndarray:
    """RGBD SLIC superpixels with the eq. 1 distance (paper section 3.1).

    Args:
        lab: (H, W, 3) float32 CIELAB image (``rgb_to_lab``).
        normals: (H, W, 3) float32 unit camera-frame normals, 0 where undefined.
        normal_valid: (H, W) bool, True where the normal is defined.
        config: SLIC parameters.

    Returns:
        (H, W) int32 labels 0..K'-1, every label one 4-connected region, no gaps; K' ~ K.
    """
    config = config or SlicConfig()
    _check_inputs(lab, normals, normal_valid)
    h, w = normal_valid.shape
    if config.n_superpixels > h * w:
        raise ValueError(f"slic_rgbd: {config.n_superpixels} superpixels > {h * w} pixels")
    planes = feature_planes(lab, normals, normal_valid)
    centres, window = grid_seeds(planes, config)
    labels = _initial_labels(h, w, config.n_superpixels)
    _iterate(
        planes,
        centres,
        labels,
        window,
        1.0 if config.use_color else 0.0,
        float(config.alpha),
        float(config.beta),
        int(config.iterations),
    )
    min_size = int(config.min_size_factor * h * w / config.n_superpixels)
    connected, _ = enforce_connectivity(labels, min_size)
    return connected


def _initial_labels(h: int, w: int, n_superpixels: int) -> np.ndarray:
    """Grid-cell labels matching ``grid_seeds`` (kept by pixels that no window reaches)."""
    step = np.sqrt(h * w / n_superpixels)
    nx = max(1, round(w / step))
    ny = max(1, round(h / step))
    row = np.minimum((np.arange(h) * ny) // h, ny - 1)
    col = np.minimum((np.arange(w) * nx) // w, nx - 1)
    return (row[:, None] * nx + col[None, :]).astype(np.int32)


@njit(cache=True, nogil=True)
def _accumulate_stats(
    labels: np.ndarray,
    lab: np.ndarray,
    vertices: np.ndarray,
    normals: np.ndarray,
    valid: np.ndarray,
    k: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-label float64 sums (Lab | vertex, normal over valid), pixel and valid counts.

    One sequential raster pass (fixed summation order, so results are bit-reproducible); it
    replaces 9 np.bincount calls, ~10x faster at 320x240.
    """
    sums = np.zeros((k, 9))
    count = np.zeros(k, dtype=np.int64)
    vcount = np.zeros(k, dtype=np.int64)
    h, w = labels.shape
    for y in range(h):
        for x in range(w):
            r = labels[y, x]
            count[r] += 1
            for c in range(3):
                sums[r, c] += lab[y, x, c]
            if valid[y, x]:
                vcount[r] += 1
                for c in range(3):
                    sums[r, 3 + c] += vertices[y, x, c]
                    sums[r, 6 + c] += normals[y, x, c]
    return sums, count, vcount


def superpixel_stats(
    labels: np.ndarray,
    lab: np.ndarray,
    vertices: np.ndarray,
    normals: np.ndarray,
    valid: np.ndarray,
) -> SuperpixelStats:
    """Mean colour, vertex and normal of every superpixel (paper section 3.1).

    Args:
        labels: (H, W) int32 superpixel ids 0..K-1.
        lab: (H, W, 3) float32 CIELAB image.
        vertices: (H, W, 3) float32 camera-frame points (m).
        normals: (H, W, 3) float32 normals, 0 where undefined (zeros do not change the
            direction of the renormalised sum, so depth-valid pixels without a normal are
            harmless).
        valid: (H, W) bool depth validity; vertices and normals are averaged over it.

    Returns:
        SuperpixelStats with K = labels.max() + 1 rows.
    """
    _check_inputs(lab, normals, valid)
    if labels.shape != valid.shape or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(
            f"superpixel_stats: labels must be integer {valid.shape}, got "
            f"{labels.dtype} {labels.shape}"
        )
    if vertices.shape != lab.shape:
        raise ValueError(f"superpixel_stats: vertices {vertices.shape} != {lab.shape}")
    if labels.size and labels.min() < 0:
        raise ValueError("superpixel_stats: labels must be non-negative")
    k = int(labels.max()) + 1 if labels.size else 0
    sums, count, vcount = _accumulate_stats(
        np.ascontiguousarray(labels, dtype=np.int32),
        np.ascontiguousarray(lab, dtype=np.float32),
        np.ascontiguousarray(vertices, dtype=np.float32),
        np.ascontiguousarray(normals, dtype=np.float32),
        np.ascontiguousarray(valid),
        k,
    )
    color = sums[:, 0:3] / np.maximum(count, 1)[:, None]
    vertex = np.where(vcount[:, None] > 0, sums[:, 3:6] / np.maximum(vcount, 1)[:, None], 0.0)
    nsum = sums[:, 6:9]
    nnorm = np.linalg.norm(nsum, axis=1)
    normal = np.where(
        nnorm[:, None] > 1e-9, nsum / np.where(nnorm > 1e-9, nnorm, 1.0)[:, None], 0.0
    )
    return SuperpixelStats(
        color_lab=color.astype(np.float32),
        vertex=vertex.astype(np.float32),
        normal=normal.astype(np.float32),
        pixel_count=count.astype(np.int64),
        valid_count=vcount,
    )


def _check_inputs(lab: np.ndarray, normals: np.ndarray, valid: np.ndarray) -> None:
    for name, arr in (("lab", lab), ("normals", normals)):
        if not isinstance(arr, np.ndarray) or arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(f"{name} must be (H, W, 3), got {getattr(arr, 'shape', None)}")
    if lab.shape != normals.shape:
        raise ValueError(f"lab {lab.shape} and normals {normals.shape} shapes differ")
    if not isinstance(valid, np.ndarray) or valid.dtype != np.bool_:
        raise ValueError(f"mask must be a bool array, got {getattr(valid, 'dtype', None)}")
    if valid.shape != lab.shape[:2]:
        raise ValueError(f"mask {valid.shape} does not match image {lab.shape[:2]}")
