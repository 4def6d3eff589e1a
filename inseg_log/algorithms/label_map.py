"""The 3D segmentation map: map elements that carry segment labels, updated by propagating each
frame's 2D segments (paper sec. 3.1, "3D Segmentation Map Update", after Tateno et al. 2015,
"Real-time and scalable incremental segmentation on dense SLAM", IROS 2015).

Map elements are surfels on a world voxel grid: each voxel of side ``voxel_size`` that a depth
measurement fell into holds one element with a position and a normal (running means), a segment
label and a confidence. Elements live in an open-addressing hash table (numba), so the cost of a
frame depends on the frame, not on the size of the map.

Per frame, given the 2D segments S of the frame, the camera pose and the frame's vertex and
normal maps (camera frame):

0. The frame's normals are averaged over a ``normal_window`` box (crease-preserving), since raw
   central-difference normals are too noisy for the normal test below.
1. *Render* the map's labels into the current view: each valid pixel's measured point is looked
   up in the map; it sees the element of its voxel when the element lies close to the pixel's
   ray (|(p - x_k) . r| < ``max_ray_distance``) and the normals agree
   (n . n_k > ``min_normal_dot``).
   This is the map's label image aligned with the frame (Tateno renders the surfels; the measured
   surface samples the same elements wherever the frame has depth).
2. Count overlaps between each 2D segment and each rendered label.
3. Assign greedily by largest overlap (each label to at most one segment per frame), requiring
   ``min_overlap_pixels`` and ``min_overlap_fraction`` of the segment.
4. Unmatched segments of at least ``min_segment_pixels`` get new labels.
5. Two labels that one segment keeps covering (each mostly inside it) for ``merge_frames``
   consecutive frames are merged (union-find; the smaller label survives).
6. Elements observed by a labelled segment are updated: the confidence rises by one when the
   element's label agrees (up to ``max_confidence``) and falls by one when it disagrees; at zero
   the element takes the segment's label. New voxels become elements with the segment's label.

The published rendered label image R is the map after this frame's update, seen at the frame's
valid pixels (0 elsewhere), so new segments already carry their labels for the feature stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from inseg_log.algorithms.normals import window_normals

_EMPTY = np.int64(-1)
_OFFSET = 1 << 20  # voxel coordinates in [-2^20, 2^20) pack into 21 bits each
_MASK = (1 << 21) - 1


class SegmentMapConfig(BaseModel):
    """Label propagation parameters (distances in metres)."""

    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.02, gt=0, description="Side of a map element's voxel.")
    max_ray_distance: float = Field(
        0.03, gt=0, description="A pixel sees an element this close along its ray."
    )
    min_normal_dot: float = Field(0.7, ge=-1, le=1, description="Normal agreement (cosine).")
    normal_window: int = Field(
        5,
        ge=1,
        description="Odd box side (px) over which the frame's normals are averaged (crease-"
        "preserving, ``normals.window_normals``) before the normal test and the element update; "
        "1 uses them as given. Central-difference normals of raw Kinect-like depth at 1.5-2 m "
        "have a median angle of ~39 degrees to the surface's mean normal, so 35 % of the pixels "
        "failed the 0.7 cosine test and saw no label (synthetic rooms); 5x5 averaging fixes that.",
    )
    min_overlap_pixels: int = Field(20, ge=1, description="Smallest overlap that keeps a label.")
    min_overlap_fraction: float = Field(
        0.2, ge=0, le=1, description="Smallest overlap as a fraction of the segment's pixels."
    )
    min_segment_pixels: int = Field(
        40, ge=1, description="Segments with fewer depth-valid pixels are not mapped."
    )
    min_label_elements: int = Field(
        25,
        ge=1,
        description="Labels carried by fewer elements are not published (not in R, "
        "not live): fragments of small or noisy segments stay out of feature update and "
        "clustering until they grow.",
    )
    merge_fraction: float = Field(
        0.8,
        gt=0,
        le=1,
        description="A label is covered by a segment when this fraction of its "
        "rendered pixels falls inside the segment.",
    )
    merge_min_pixels: int = Field(30, ge=1, description="Covered labels need this many pixels.")
    merge_frames: int = Field(
        5, ge=1, description="Consecutive frames of co-coverage before two labels merge."
    )
    max_confidence: int = Field(10, ge=1, description="Confidence cap of an element's label.")
    initial_capacity: int = Field(1 << 16, ge=16, description="Elements allocated up front.")

    @field_validator("normal_window")
    @classmethod
    def _odd_window(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError(f"normal_window must be odd, got {value}")
        return value


@dataclass(frozen=True)
class SegmapResult:
    """One frame's update of the 3D segmentation map.

    Attributes:
        rendered: (H, W) int32 map labels at the frame's pixels after the update (R), 0 = none.
        segment_to_label: (S,) int32 map label given to each 2D segment (0 = not mapped).
        labels: (L,) int32 live labels (carried by >= ``min_label_elements`` elements), ascending.
        element_counts: (L,) int64 elements carrying each live label.
        merges: (K, 2) int32 (absorbed, survivor) label merges made this frame.
        n_elements: number of map elements (N_s).
    """

    rendered: np.ndarray
    segment_to_label: np.ndarray
    labels: np.ndarray
    element_counts: np.ndarray
    merges: np.ndarray
    n_elements: int


# -- hash table of voxel keys -> element rows (open addressing, linear probing) ---------------
@numba.njit(cache=True, nogil=True, inline="always")
def _slot(key: np.int64, mask: np.int64) -> np.int64:
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    h ^= h >> np.uint64(29)
    return np.int64(h & np.uint64(mask))


@numba.njit(cache=True, nogil=True)
def _find(table_keys: np.ndarray, table_rows: np.ndarray, keys: np.ndarray) -> np.ndarray:
    mask = np.int64(table_keys.shape[0] - 1)
    out = np.full(keys.shape[0], -1, np.int64)
    for i in range(keys.shape[0]):
        s = _slot(keys[i], mask)
        while table_keys[s] != -1:
            if table_keys[s] == keys[i]:
                out[i] = table_rows[s]
                break
            s = (s + 1) & mask
    return out


@numba.njit(cache=True, nogil=True)
def _insert(table_keys: np.ndarray, table_rows: np.ndarray, key: np.int64, row: np.int64) -> None:
    mask = np.int64(table_keys.shape[0] - 1)
    s = _slot(key, mask)
    while table_keys[s] != -1:
        s = (s + 1) & mask
    table_keys[s] = key
    table_rows[s] = row


@numba.njit(cache=True, nogil=True)
def _insert_all(table_keys: np.ndarray, table_rows: np.ndarray, keys: np.ndarray) -> None:
    """Insert ``keys[r] -> r`` for every row r, in row order (lookups depend only on the pairs)."""
    for r in range(keys.shape[0]):
        _insert(table_keys, table_rows, keys[r], np.int64(r))


@numba.njit(cache=True, nogil=True)
def _rehash(table_keys: np.ndarray, table_rows: np.ndarray, capacity: int):
    new_keys = np.full(capacity, -1, np.int64)
    new_rows = np.full(capacity, -1, np.int64)
    for s in range(table_keys.shape[0]):
        if table_keys[s] != -1:
            _insert(new_keys, new_rows, table_keys[s], table_rows[s])
    return new_keys, new_rows


@numba.njit(cache=True, nogil=True)
def _frame_points(vertex, normal, valid, rot, trans, voxel_size):
    """The frame's valid pixels with finite vertices in raster order, their world points,
    world normals, unit world ray directions and voxel keys (as ``voxel_keys``) in one pass
    over the points (a fixed-order loop rather than BLAS, so results do not depend on the BLAS
    build or threads).

    Returns pix (P,) int64 flat pixel indices, points, normals, rays (P, 3) float64, keys (P,)
    int64 and whether every point lies inside the representable map.
    """
    pix = np.empty(valid.shape[0], np.int64)
    n = 0
    for p in range(valid.shape[0]):
        if (
            valid[p]
            and np.isfinite(vertex[p, 0])
            and np.isfinite(vertex[p, 1])
            and np.isfinite(vertex[p, 2])
        ):
            pix[n] = p
            n += 1
    pix = pix[:n]
    points = np.empty((n, 3), np.float64)
    normals = np.empty((n, 3), np.float64)
    rays = np.empty((n, 3), np.float64)
    keys = np.empty(n, np.int64)
    inside = True
    lo, hi = -float(_OFFSET), float(_MASK - _OFFSET)
    for i in range(n):
        p = pix[i]
        x, y, z = np.float64(vertex[p, 0]), np.float64(vertex[p, 1]), np.float64(vertex[p, 2])
        nx, ny, nz = np.float64(normal[p, 0]), np.float64(normal[p, 1]), np.float64(normal[p, 2])
        norm = np.sqrt(x * x + y * y + z * z)
        inv = 1.0 / norm if norm > 1e-9 else 0.0
        key = np.int64(0)
        for c in range(3):
            q = rot[c, 0] * x + rot[c, 1] * y + rot[c, 2] * z  # camera ray rotated into the world
            points[i, c] = q + trans[c]
            normals[i, c] = rot[c, 0] * nx + rot[c, 1] * ny + rot[c, 2] * nz
            rays[i, c] = q * inv
            f = np.floor(points[i, c] / voxel_size)
            if not (lo <= f <= hi):
                inside = False
                f = 0.0
            key = (key << np.int64(21)) | (np.int64(f) + np.int64(_OFFSET))
        keys[i] = key
    return pix, points, normals, rays, keys, inside


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(P, 3) world points (m) -> (P,) int64 packed voxel coordinates (non-negative)."""
    ijk = np.floor(points.astype(np.float64) / voxel_size).astype(np.int64) + _OFFSET
    if ijk.size and (ijk.min() < 0 or ijk.max() > _MASK):
        raise ValueError("points lie outside the representable map (+-20000 voxels)")
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


# -- the per-pixel element update --------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _update_elements(
    rows, keys, pixel_label, points, normals, frame_id,
    table_keys, table_rows, elem_label, elem_conf, elem_pos, elem_normal, elem_weight,
    elem_seen, label_root, label_count, n_elements, max_conf,
):  # fmt: skip
    """Apply one frame's labels to the elements in raster order; one vote per element and frame.

    Returns the new element count, or -1 when the element arrays are full (caller grows them).
    """
    capacity = elem_label.shape[0]
    mask = np.int64(table_keys.shape[0] - 1)
    for i in range(rows.shape[0]):
        lab = pixel_label[i]
        if lab <= 0:
            continue
        r = rows[i]
        if r < 0:
            # a voxel new before this frame: probe as _find, inline (a _find of a 1-element
            # slice allocated per pixel: ~half of this loop's time)
            key = keys[i]
            s = _slot(key, mask)
            while table_keys[s] != -1:
                if table_keys[s] == key:
                    r = table_rows[s]
                    break
                s = (s + 1) & mask
            if r < 0:
                if n_elements >= capacity:
                    return -1
                r = n_elements
                table_keys[s] = key  # the first free slot of key's probe: _insert's slot
                table_rows[s] = r
                elem_label[r] = lab
                elem_conf[r] = 1
                for c in range(3):
                    elem_pos[r, c] = points[i, c]
                    elem_normal[r, c] = normals[i, c]
                elem_weight[r] = 1.0
                elem_seen[r] = frame_id
                label_count[lab] += 1
                n_elements += 1
                continue
        if elem_seen[r] == frame_id:
            continue
        elem_seen[r] = frame_id
        current = label_root[elem_label[r]]
        if current == lab:
            elem_conf[r] = min(elem_conf[r] + 1, max_conf)
        else:
            elem_conf[r] -= 1
            if elem_conf[r] <= 0:
                label_count[current] -= 1
                label_count[lab] += 1
                elem_label[r] = lab
                elem_conf[r] = 1
        w = min(elem_weight[r], 20.0)
        for c in range(3):
            elem_pos[r, c] = (elem_pos[r, c] * w + points[i, c]) / (w + 1.0)
        nx = elem_normal[r, 0] * w + normals[i, 0]
        ny = elem_normal[r, 1] * w + normals[i, 1]
        nz = elem_normal[r, 2] * w + normals[i, 2]
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        if norm > 0:
            elem_normal[r, 0] = nx / norm
            elem_normal[r, 1] = ny / norm
            elem_normal[r, 2] = nz / norm
        elem_weight[r] = w + 1.0
    return n_elements


@numba.njit(cache=True, nogil=True)
def _visible_labels(
    rows, points, normals, ray_dirs, elem_label, elem_pos, elem_normal, label_root, max_ray, min_dot
):
    """Label each pixel sees (0 = none) under the ray-distance and normal tests."""
    out = np.zeros(rows.shape[0], np.int64)
    for i in range(rows.shape[0]):
        r = rows[i]
        if r < 0:
            continue
        d = 0.0
        dot = 0.0
        for c in range(3):
            d += (points[i, c] - elem_pos[r, c]) * ray_dirs[i, c]
            dot += normals[i, c] * elem_normal[r, c]
        if abs(d) < max_ray and dot > min_dot:
            out[i] = label_root[elem_label[r]]
    return out


@numba.njit(cache=True, nogil=True)
def _greedy_match(pair_seg, pair_label, pair_count, seg_size, min_pixels, min_fraction, seg_label):
    """Step 3 over pairs sorted by decreasing overlap: a segment takes the first label not yet
    taken whose overlap passes both thresholds (``seg_label`` updated in place)."""
    top = 0
    for i in range(pair_label.shape[0]):
        top = max(top, pair_label[i])
    used = np.zeros(top + 1, np.bool_)
    for i in range(pair_seg.shape[0]):
        s, lab, c = pair_seg[i], pair_label[i], pair_count[i]
        if seg_label[s] != 0 or used[lab]:
            continue
        if c >= min_pixels and c >= min_fraction * seg_size[s]:
            seg_label[s] = lab
            used[lab] = True


class SegmentMap:
    """The labelled element map and its label bookkeeping (union-find, counts, merge counters).

    All state is in numpy arrays; ``snapshot``/``restore`` copy them, so a restored map continues
    bit for bit.
    """

    def __init__(self, config: SegmentMapConfig | None = None) -> None:
        self.config = config or SegmentMapConfig()
        cap = self.config.initial_capacity
        table = 1 << int(np.ceil(np.log2(2 * cap)))
        self.table_keys = np.full(table, -1, np.int64)
        self.table_rows = np.full(table, -1, np.int64)
        self.elem_label = np.zeros(cap, np.int64)
        self.elem_conf = np.zeros(cap, np.int32)
        self.elem_pos = np.zeros((cap, 3), np.float64)
        self.elem_normal = np.zeros((cap, 3), np.float64)
        self.elem_weight = np.zeros(cap, np.float64)
        self.elem_seen = np.full(cap, -1, np.int64)
        self.n_elements = 0
        self.label_root = np.zeros(1, np.int64)  # label 0 = none
        self.label_count = np.zeros(1, np.int64)
        self.pair_streak: dict[tuple[int, int], int] = {}
        self.frame_id = 0

    # -- growth ------------------------------------------------------------------------------
    def _new_labels(self, n: int) -> np.ndarray:
        first = self.label_root.shape[0]
        ids = np.arange(first, first + n, dtype=np.int64)
        self.label_root = np.concatenate([self.label_root, ids])
        self.label_count = np.concatenate([self.label_count, np.zeros(n, np.int64)])
        return ids

    def _grow_elements(self, needed: int) -> None:
        cap = self.elem_label.shape[0]
        if needed <= cap:
            return
        new = max(needed, 2 * cap)
        for name in (
            "elem_label",
            "elem_conf",
            "elem_pos",
            "elem_normal",
            "elem_weight",
            "elem_seen",
        ):
            old = getattr(self, name)
            fill = -1 if name == "elem_seen" else 0
            grown = np.full((new, *old.shape[1:]), fill, old.dtype)
            grown[:cap] = old
            setattr(self, name, grown)
        table = self.table_keys.shape[0]
        while table < 2 * new:
            table *= 2
        if table != self.table_keys.shape[0]:
            self.table_keys, self.table_rows = _rehash(self.table_keys, self.table_rows, table)

    # -- one frame ---------------------------------------------------------------------------
    def step(
        self,
        segments: np.ndarray,
        pose: np.ndarray,
        vertex: np.ndarray,
        normal: np.ndarray,
        valid: np.ndarray,
    ) -> SegmapResult:
        """Propagate one frame's 2D segments into the map.

        Args:
            segments: (H, W) int 2D segment ids 0..S-1 (merging stage).
            pose: (4, 4) camera-to-world transform.
            vertex: (H, W, 3) float32 camera-frame points, metres.
            normal: (H, W, 3) float32 camera-frame unit normals.
            valid: (H, W) bool where vertex and normal are valid.
        """
        cfg = self.config
        h, w = segments.shape
        if vertex.shape != (h, w, 3) or normal.shape != (h, w, 3) or valid.shape != (h, w):
            raise ValueError(
                f"segments {segments.shape}, vertex {vertex.shape}, normal {normal.shape} and "
                f"valid {valid.shape} sizes differ"
            )
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError("pose must be a finite (4, 4) matrix")
        self.frame_id += 1
        rot, trans = pose[:3, :3], pose[:3, 3]
        if cfg.normal_window > 1:
            # a copy: window_normals drops pixels whose window sum vanishes
            valid = np.array(valid, dtype=bool)
            normal = window_normals(
                np.where(valid[..., None], normal, np.float32(0)).astype(np.float32, copy=False),
                valid,
                np.ascontiguousarray(vertex, dtype=np.float32),
                cfg.normal_window,
            )
        pix, points, normals, ray_dirs, keys, inside = _frame_points(
            vertex.reshape(-1, 3),
            normal.reshape(-1, 3),
            valid.reshape(-1),
            np.ascontiguousarray(rot),
            trans.copy(),
            float(cfg.voxel_size),
        )
        if not inside:
            raise ValueError("points lie outside the representable map (+-20000 voxels)")
        seg = segments.reshape(-1)[pix].astype(np.int64)
        n_segments = int(segments.max(initial=-1)) + 1

        rows = _find(self.table_keys, self.table_rows, keys)
        prior = self._visible(rows, points, normals, ray_dirs)
        seg_size = np.bincount(seg, minlength=n_segments)
        pair_seg, pair_label, pair_count = _overlaps(seg, prior)
        seg_label = self._assign(seg_size, pair_seg, pair_label, pair_count)
        merges = self._merge_covered(seg_label, pair_seg, pair_label, pair_count, prior)

        pixel_label = seg_label[seg]
        self._grow_elements(self.n_elements + int(np.count_nonzero(pixel_label)))
        n = _update_elements(
            rows, keys, pixel_label, points, normals, self.frame_id, self.table_keys,
            self.table_rows, self.elem_label, self.elem_conf, self.elem_pos, self.elem_normal,
            self.elem_weight, self.elem_seen, self.label_root, self.label_count,
            self.n_elements, cfg.max_confidence,
        )  # fmt: skip
        assert n >= 0, "element arrays were grown for every pixel"
        self.n_elements = int(n)

        # an element keeps its row (growing rehashes keys, not rows): look up only new voxels
        rows_after = rows.copy()
        new_voxels = np.flatnonzero(rows < 0)
        rows_after[new_voxels] = _find(self.table_keys, self.table_rows, keys[new_voxels])
        seen = self._visible(rows_after, points, normals, ray_dirs)
        is_root = self.label_root == np.arange(self.label_root.shape[0])
        published = is_root & (self.label_count >= cfg.min_label_elements)
        live = np.flatnonzero(published)
        rendered = np.zeros(h * w, np.int32)
        rendered[pix] = np.where(published[seen], seen, 0)
        return SegmapResult(
            rendered=rendered.reshape(h, w),
            segment_to_label=seg_label.astype(np.int32),
            labels=live.astype(np.int32),
            element_counts=self.label_count[live].copy(),
            merges=np.array(merges, np.int32).reshape(-1, 2),
            n_elements=self.n_elements,
        )

    def _visible(self, rows, points, normals, ray_dirs) -> np.ndarray:
        """(P,) label each pixel sees (0 = none), see ``_visible_labels``."""
        cfg = self.config
        return _visible_labels(
            rows,
            points,
            normals,
            ray_dirs,
            self.elem_label,
            self.elem_pos,
            self.elem_normal,
            self.label_root,
            cfg.max_ray_distance,
            cfg.min_normal_dot,
        )

    def _assign(
        self,
        seg_size: np.ndarray,
        pair_seg: np.ndarray,
        pair_label: np.ndarray,
        pair_count: np.ndarray,
    ) -> np.ndarray:
        """Greedy one-to-one matching by overlap, then new labels for the rest (steps 3-4)."""
        cfg = self.config
        seg_label = np.zeros(seg_size.shape[0], np.int64)
        order = np.lexsort((pair_label, pair_seg, -pair_count))
        _greedy_match(
            pair_seg[order].astype(np.int64),
            pair_label[order].astype(np.int64),
            pair_count[order].astype(np.int64),
            seg_size.astype(np.int64),
            int(cfg.min_overlap_pixels),
            float(cfg.min_overlap_fraction),
            seg_label,
        )
        fresh = np.flatnonzero((seg_label == 0) & (seg_size >= cfg.min_segment_pixels))
        if fresh.size:
            seg_label[fresh] = self._new_labels(fresh.size)
        return seg_label

    def _merge_covered(
        self,
        seg_label: np.ndarray,
        pair_seg: np.ndarray,
        pair_label: np.ndarray,
        pair_count: np.ndarray,
        prior: np.ndarray,
    ) -> list[tuple[int, int]]:
        """Count frames in which one segment covers two labels; merge persistent pairs (step 5)."""
        cfg = self.config
        label_pixels = np.bincount(prior, minlength=self.label_root.shape[0])
        covered = (pair_count >= cfg.merge_min_pixels) & (
            pair_count >= cfg.merge_fraction * label_pixels[pair_label]
        )
        seen_now: set[tuple[int, int]] = set()
        for s, lab in zip(pair_seg[covered], pair_label[covered], strict=True):
            owner = int(seg_label[s])
            other = int(self.label_root[lab])
            if owner <= 0 or other == owner:
                continue
            seen_now.add((min(owner, other), max(owner, other)))
        streak = {p: self.pair_streak.get(p, 0) + 1 for p in sorted(seen_now)}
        merges: list[tuple[int, int]] = []
        for (a, b), count in streak.items():
            ra, rb = int(self.label_root[a]), int(self.label_root[b])
            if count >= cfg.merge_frames and ra != rb:
                survivor, absorbed = min(ra, rb), max(ra, rb)
                self.label_root[self.label_root == absorbed] = survivor
                self.label_count[survivor] += self.label_count[absorbed]
                self.label_count[absorbed] = 0
                seg_label[seg_label == absorbed] = survivor
                merges.append((absorbed, survivor))
        self.pair_streak = {
            p: c for p, c in streak.items() if self.label_root[p[0]] != self.label_root[p[1]]
        }
        return merges

    # -- state -------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, np.ndarray]:
        n = self.n_elements
        pairs = np.array(
            [(a, b, c) for (a, b), c in sorted(self.pair_streak.items())], np.int64
        ).reshape(-1, 3)
        return {
            # the hash table is rebuilt on restore: only the voxel key of each element is kept
            "elem_key": self._element_keys(),
            "table_size": np.array(self.table_keys.shape[0], np.int64),
            "elem_label": self.elem_label[:n].copy(),
            "elem_conf": self.elem_conf[:n].copy(),
            "elem_pos": self.elem_pos[:n].copy(),
            "elem_normal": self.elem_normal[:n].copy(),
            "elem_weight": self.elem_weight[:n].copy(),
            "elem_seen": self.elem_seen[:n].copy(),
            "capacity": np.array(self.elem_label.shape[0], np.int64),
            "label_root": self.label_root.copy(),
            "label_count": self.label_count.copy(),
            "pair_streak": pairs,
            "frame_id": np.array(self.frame_id, np.int64),
        }

    def _element_keys(self) -> np.ndarray:
        """(N_s,) voxel key of each element, by element row."""
        occupied = self.table_keys != -1
        keys = np.empty(self.n_elements, np.int64)
        keys[self.table_rows[occupied]] = self.table_keys[occupied]
        return keys

    def restore(self, state: dict[str, np.ndarray]) -> None:
        n = int(state["elem_label"].shape[0])
        cap = int(state["capacity"])
        self.table_keys = np.full(int(state["table_size"]), -1, np.int64)
        self.table_rows = np.full(int(state["table_size"]), -1, np.int64)
        _insert_all(self.table_keys, self.table_rows, np.asarray(state["elem_key"], np.int64))
        for name, fill in (
            ("elem_label", 0),
            ("elem_conf", 0),
            ("elem_pos", 0),
            ("elem_normal", 0),
            ("elem_weight", 0),
            ("elem_seen", -1),
        ):
            saved = np.asarray(state[name])
            arr = np.full((cap, *saved.shape[1:]), fill, saved.dtype)
            arr[:n] = saved
            setattr(self, name, arr)
        self.n_elements = n
        self.label_root = np.array(state["label_root"], np.int64)
        self.label_count = np.array(state["label_count"], np.int64)
        self.pair_streak = {(int(a), int(b)): int(c) for a, b, c in state["pair_streak"]}
        self.frame_id = int(state["frame_id"])

    def element_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """(N_s, 3) element positions (m) and (N_s,) their current labels."""
        n = self.n_elements
        return self.elem_pos[:n].copy(), self.label_root[self.elem_label[:n]]


def _overlaps(seg: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(segment, label, pixel count) for every co-occurring pair with a label > 0, sorted."""
    mask = prior > 0
    if not mask.any():
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    s, lab = seg[mask], prior[mask]
    width = int(lab.max()) + 1
    codes, counts = np.unique(s * width + lab, return_counts=True)
    return codes // width, codes % width, counts
