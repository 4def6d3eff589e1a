"""The labelled point map of a recording, for viewing and export.

Each frame's vertex map (``/slam/surface``, camera frame) is moved to the world with the estimated
pose (``/slam/pose``, else ``/gt/pose``) and voxel-downsampled; every voxel keeps the latest point
and the latest labels observed in it: the rendered 3D segment label R (``/segmap/rendered``), the
cluster id (``/cluster/image``) and the ground-truth class (``/gt/class``). Segment merges of the
3D map (``SegmentLabels.merges``) are applied to stored labels, and cluster ids are read through the
latest segment -> cluster assignment when one is known, so old voxels follow re-clustering.

The map is bounded: past ``max_points`` voxels the least recently seen ones are dropped, so memory
stays constant on long recordings. Frames without a vertex map fall back to back-projecting the
depth image with the calibration.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from inseg_log.arrays import unpack_array, unpack_image
from inseg_log.camera import (
    CALIBRATION,
    DEPTH,
    GT_CLASS,
    GT_POSE,
    decode_depth,
    intrinsics_of,
    pose_matrix,
)
from inseg_log.frame import Intrinsics

SLAM_POSE = "/slam/pose"
SLAM_SURFACE = "/slam/surface"
RENDERED = "/segmap/rendered"
SEGMENT_LABELS = "/segmap/labels"
CLUSTER_ASSIGNMENTS = "/cluster/assignments"
CLUSTER_IMAGE = "/cluster/image"
#: Every topic the map reads.
MAP_TOPICS = (
    CALIBRATION,
    DEPTH,
    GT_POSE,
    GT_CLASS,
    SLAM_POSE,
    SLAM_SURFACE,
    RENDERED,
    SEGMENT_LABELS,
    CLUSTER_ASSIGNMENTS,
    CLUSTER_IMAGE,
)

#: Offset that makes voxel coordinates non-negative before packing (21 bits per axis).
_KEY_OFFSET = 1 << 20
_KEY_BITS = 21


class PointMapConfig(BaseModel):
    """How the labelled point map is sampled and bounded."""

    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.02, gt=0, description="voxel edge length, metres")
    pixel_stride: int = Field(
        2, ge=1, description="use every n-th pixel in both directions of each frame"
    )
    max_points: int = Field(
        200_000, gt=0, description="voxels kept at most; the least recently seen are dropped"
    )
    max_depth: float = Field(6.0, gt=0, description="points farther from the camera are ignored, m")


@dataclass(frozen=True)
class MapSnapshot:
    """The map's voxels at one moment, sorted by voxel key.

    Attributes:
        positions: (N, 3) float32 world points, metres (latest point of each voxel).
        segment: (N,) uint32 3D segment label R (0 = none).
        cluster: (N,) uint32 cluster id (0 = none).
        gt_class: (N,) uint16 ground-truth class id (0 = unknown).
        last_seen: (N,) int64 frame index of the latest observation.
    """

    positions: np.ndarray
    segment: np.ndarray
    cluster: np.ndarray
    gt_class: np.ndarray
    last_seen: np.ndarray

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def subsample(self, count: int) -> MapSnapshot:
        """At most ``count`` voxels, evenly spaced in key order (deterministic)."""
        n = len(self)
        if n <= count:
            return self
        idx = np.linspace(0, n - 1, count).astype(np.int64)
        return MapSnapshot(*(a[idx] for a in self._arrays()))

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.positions, self.segment, self.cluster, self.gt_class, self.last_seen)


def backproject(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame vertex map of a depth image (pinhole model, OpenCV axes).

    Args:
        depth: (H, W) float32 metres, 0 = missing.
        intrinsics: camera intrinsics at the depth image's resolution.

    Returns:
        (vertex (H, W, 3) float32 metres, valid (H, W) bool).
    """
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
    v = (np.arange(h, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
    z = depth.astype(np.float32, copy=False)
    vertex = np.stack([z * u[None, :], z * v[:, None], z], axis=-1)
    return vertex, z > 0


def resample_nearest(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resampling of a label image (H', W') to (height, width)."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    rows = (np.arange(height) * h) // height
    cols = (np.arange(width) * w) // width
    return image[rows[:, None], cols[None, :]]


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) int64 keys packing the voxel coordinates floor(p / voxel_size) of (N, 3) points."""
    ijk = np.floor(points / voxel_size).astype(np.int64) + _KEY_OFFSET
    np.clip(ijk, 0, (1 << _KEY_BITS) - 1, out=ijk)
    return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]


def _latest_per_key(keys: np.ndarray) -> np.ndarray:
    """Indices of the last occurrence of each distinct key, in ascending key order."""
    reverse = keys[::-1]
    _, first = np.unique(reverse, return_index=True)
    return keys.shape[0] - 1 - first


class LabelledPointMap:
    """Accumulates frames into the bounded, voxel-downsampled labelled point map."""

    def __init__(self, config: PointMapConfig | None = None) -> None:
        self.config = config or PointMapConfig()
        self._keys = np.zeros(0, np.int64)
        self._positions = np.zeros((0, 3), np.float32)
        self._segment = np.zeros(0, np.uint32)
        self._cluster = np.zeros(0, np.uint32)
        self._class = np.zeros(0, np.uint16)
        self._seen = np.zeros(0, np.int64)
        self._assignment: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return int(self._keys.shape[0])

    def add_frame(
        self,
        frame: int,
        pose: np.ndarray,
        vertex: np.ndarray,
        valid: np.ndarray,
        segment: np.ndarray | None = None,
        cluster: np.ndarray | None = None,
        gt_class: np.ndarray | None = None,
    ) -> None:
        """Fuse one frame.

        Args:
            frame: frame index (recency for eviction).
            pose: (4, 4) float64 camera-to-world transform.
            vertex: (H, W, 3) float32 camera-frame points, metres.
            valid: (H, W) bool.
            segment, cluster, gt_class: (H', W') integer label images (any resolution; resampled
                to the vertex map's by nearest neighbour), or None when absent (stored as 0).
        """
        h, w = valid.shape
        if vertex.shape != (h, w, 3):
            raise ValueError(f"vertex map {vertex.shape} does not match valid mask {(h, w)}")
        s = self.config.pixel_stride
        vertex = vertex[::s, ::s]
        mask = valid[::s, ::s] & (vertex[..., 2] > 0) & (vertex[..., 2] < self.config.max_depth)
        mask &= np.isfinite(vertex).all(axis=-1)
        cam = vertex[mask].astype(np.float64)
        pose = np.asarray(pose, dtype=np.float64)
        world = (cam @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)

        def labels(image: np.ndarray | None, dtype: type) -> np.ndarray:
            if image is None:
                return np.zeros(world.shape[0], dtype)
            return resample_nearest(image, h, w)[::s, ::s][mask].astype(dtype)

        self._merge(
            voxel_keys(world, self.config.voxel_size),
            world,
            labels(segment, np.uint32),
            labels(cluster, np.uint32),
            labels(gt_class, np.uint16),
            np.full(world.shape[0], frame, np.int64),
        )

    def _merge(self, keys, positions, segment, cluster, gt_class, seen) -> None:
        # Latest point per voxel within the frame, then update hits in place and insert the
        # rest at their sorted positions (keys stay sorted; O(N) per frame, no full re-sort).
        pick = _latest_per_key(keys)
        keys = keys[pick]
        new = [a[pick] for a in (positions, segment, cluster, gt_class, seen)]
        names = ("_positions", "_segment", "_cluster", "_class", "_seen")
        pos = np.searchsorted(self._keys, keys)
        hit = pos < self._keys.shape[0]
        hit[hit] = self._keys[pos[hit]] == keys[hit]
        for name, values in zip(names, new, strict=True):
            getattr(self, name)[pos[hit]] = values[hit]
        miss = ~hit
        self._keys = np.insert(self._keys, pos[miss], keys[miss])
        for name, values in zip(names, new, strict=True):
            setattr(self, name, np.insert(getattr(self, name), pos[miss], values[miss], axis=0))
        if self._keys.shape[0] > self.config.max_points:
            # Keep the most recently seen (ties: by key), down to 90 % so that eviction runs
            # once every few frames rather than on every frame; then back to key order.
            keep = int(0.9 * self.config.max_points)
            order = np.lexsort((self._keys, -self._seen))[:keep]
            order.sort()
            self._keys = self._keys[order]
            for name in names:
                setattr(self, name, getattr(self, name)[order])

    def apply_merges(self, absorbed: np.ndarray, survivor: np.ndarray) -> None:
        """Relabel stored segments: each ``absorbed[i]`` now reads ``survivor[i]`` (chains ok)."""
        table = dict(zip(np.asarray(absorbed).tolist(), np.asarray(survivor).tolist(), strict=True))
        if not table or not len(self):
            return
        for a in list(table):  # resolve chains a -> b -> c to a -> c
            seen = {a}
            while table[a] in table and table[a] not in seen:
                seen.add(table[a])
                table[a] = table[table[a]]
        src = np.array(sorted(table), dtype=np.uint32)
        dst = np.array([table[k] for k in src.tolist()], dtype=np.uint32)
        pos = np.searchsorted(src, self._segment)
        pos = np.minimum(pos, src.shape[0] - 1)
        hit = src[pos] == self._segment
        self._segment = np.where(hit, dst[pos], self._segment).astype(np.uint32)

    def set_assignment(self, labels: np.ndarray, clusters: np.ndarray) -> None:
        """The latest segment label -> cluster id table ((L,) each); overrides stored clusters."""
        labels = np.asarray(labels, dtype=np.uint32)
        order = np.argsort(labels, kind="stable")
        self._assignment = (labels[order], np.asarray(clusters, dtype=np.uint32)[order])

    def clusters(self) -> np.ndarray:
        """(N,) uint32 cluster id of each voxel: through the latest assignment when known."""
        if self._assignment is None:
            return self._cluster.copy()
        labels, clusters = self._assignment
        if labels.shape[0] == 0:
            return np.zeros_like(self._cluster)
        pos = np.minimum(np.searchsorted(labels, self._segment), labels.shape[0] - 1)
        hit = (labels[pos] == self._segment) & (self._segment > 0)
        return np.where(hit, clusters[pos], 0).astype(np.uint32)

    def snapshot(self) -> MapSnapshot:
        """Copy of the current map (see ``MapSnapshot``)."""
        return MapSnapshot(
            positions=self._positions.copy(),
            segment=self._segment.copy(),
            cluster=self.clusters(),
            gt_class=self._class.copy(),
            last_seen=self._seen.copy(),
        )


def update_from_messages(
    point_map: LabelledPointMap, frame: int, messages: Mapping[str, Any]
) -> bool:
    """Fuse one frame of recording messages (topic -> decoded message) into ``point_map``.

    Applies the frame's label merges (``/segmap/labels``) and cluster assignment first, then adds
    the frame's points: pose from ``/slam/pose`` (else ``/gt/pose``), points from
    ``/slam/surface`` (else the depth image back-projected with the calibration).

    Returns:
        whether points were added (False without a pose or geometry).
    """
    labels_msg = messages.get(SEGMENT_LABELS)
    if labels_msg is not None and labels_msg.merges:
        point_map.apply_merges(
            np.array([m.absorbed for m in labels_msg.merges], np.uint32),
            np.array([m.survivor for m in labels_msg.merges], np.uint32),
        )
    assignment = messages.get(CLUSTER_ASSIGNMENTS)
    if assignment is not None:
        point_map.set_assignment(unpack_array(assignment.labels), unpack_array(assignment.clusters))
    pose_msg = messages.get(SLAM_POSE) or messages.get(GT_POSE)
    if pose_msg is None:
        return False
    if SLAM_SURFACE in messages:
        surface = messages[SLAM_SURFACE]
        vertex, valid = unpack_array(surface.vertex_map), unpack_array(surface.valid)
    elif DEPTH in messages and CALIBRATION in messages:
        depth = decode_depth(messages[DEPTH])
        k = intrinsics_of(messages[CALIBRATION])
        vertex, valid = backproject(depth, k.scaled(depth.shape[1], depth.shape[0]))
    else:
        return False

    def image(topic: str) -> np.ndarray | None:
        return unpack_image(messages[topic]) if topic in messages else None

    point_map.add_frame(
        frame,
        pose_matrix(pose_msg),
        vertex,
        valid,
        segment=image(RENDERED),
        cluster=image(CLUSTER_IMAGE),
        gt_class=image(GT_CLASS),
    )
    return True


def segment_stats(snapshot: MapSnapshot) -> tuple[np.ndarray, ...]:
    """Per segment label > 0 of the map: (labels (K,) uint32, voxel counts (K,) int64,
    centroids (K, 3) float32 metres, cluster (K,) uint32 = the cluster id most of the segment's
    voxels carry, ties to the smaller id)."""
    keep = snapshot.segment > 0
    seg = snapshot.segment[keep]
    if seg.size == 0:
        z = np.zeros(0, np.uint32)
        return z, np.zeros(0, np.int64), np.zeros((0, 3), np.float32), z
    labels, inverse, counts = np.unique(seg, return_inverse=True, return_counts=True)
    sums = np.zeros((labels.shape[0], 3), np.float64)
    np.add.at(sums, inverse, snapshot.positions[keep].astype(np.float64))
    centroids = (sums / counts[:, None]).astype(np.float32)
    # Majority cluster per segment: count (segment, cluster) pairs, keep the most frequent.
    pair = (inverse.astype(np.int64) << 32) | snapshot.cluster[keep].astype(np.int64)
    uniq, run_counts = np.unique(pair, return_counts=True)
    seg_of, clus_of = uniq >> 32, uniq & 0xFFFFFFFF
    best = np.lexsort((clus_of, -run_counts, seg_of))
    first = np.unique(seg_of[best], return_index=True)[1]
    cluster = np.zeros(labels.shape[0], np.uint32)
    cluster[seg_of[best[first]]] = clus_of[best[first]]
    return labels.astype(np.uint32), counts.astype(np.int64), centroids, cluster


def segment_centroids(snapshot: MapSnapshot, min_points: int = 20) -> tuple[np.ndarray, ...]:
    """Centroid of each segment label of the map with at least ``min_points`` voxels.

    Returns:
        (labels (K,) uint32, centroids (K, 3) float32 metres, cluster (K,) uint32 = the cluster id
        of the segment's voxels that most of them carry).
    """
    labels, counts, centroids, cluster = segment_stats(snapshot)
    big = counts >= min_points
    return labels[big], centroids[big], cluster[big]


# -- colours shared by the viewer and the exporter -------------------------------------------


def id_colors(ids: np.ndarray) -> np.ndarray:
    """Stable, hash-based colour of each segment or cluster id (same in every run and tool).

    Hue steps by the golden ratio per id (neighbouring ids differ strongly); saturation and value
    vary with a 32-bit integer hash of the id. Id 0 (no label) is black.

    Args:
        ids: (N,) non-negative integer ids.

    Returns:
        (N, 3) uint8 RGB.
    """
    ids = np.asarray(ids).astype(np.uint64).ravel()
    if ids.size and int(ids.max()) < _LUT_SIZE:
        return _id_color_table()[ids.astype(np.int64)]
    return _id_colors(ids)


_LUT_SIZE = 1 << 16


@functools.cache
def _id_color_table() -> np.ndarray:
    table = _id_colors(np.arange(_LUT_SIZE, dtype=np.uint64))
    table.setflags(write=False)
    return table


def _id_colors(ids: np.ndarray) -> np.ndarray:
    h = (ids * np.uint64(0x9E3779B1) + np.uint64(0x7F4A7C15)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x2C1B3C6D)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(12)
    hue = np.mod(ids.astype(np.float64) * 0.618033988749895, 1.0)
    sat = 0.55 + 0.4 * ((h & np.uint64(0xFF)).astype(np.float64) / 255.0)
    val = 0.75 + 0.25 * (((h >> np.uint64(8)) & np.uint64(0xFF)).astype(np.float64) / 255.0)
    rgb = _hsv_to_rgb(hue, sat, val)
    rgb[ids == 0] = 0
    return rgb


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack(
        [
            np.stack([v, t, p], -1),
            np.stack([q, v, p], -1),
            np.stack([p, v, t], -1),
            np.stack([p, q, v], -1),
            np.stack([t, p, v], -1),
            np.stack([v, p, q], -1),
        ],
        axis=0,
    )
    rgb = table[i, np.arange(h.shape[0])]
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def class_color_table() -> np.ndarray:
    """(14, 3) uint8 RGB of the class ids of ``inseg_log.classes`` (the paper's Table 1)."""
    from inseg_log.classes import CLASS_COLORS, CLASS_NAMES

    return np.array([CLASS_COLORS[name] for name in CLASS_NAMES], dtype=np.uint8)


def class_colors(ids: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB of class ids; ids outside the table read as unknown (black)."""
    table = class_color_table()
    ids = np.asarray(ids).astype(np.int64).ravel()
    ids = np.where((ids >= 0) & (ids < table.shape[0]), ids, 0)
    return table[ids]
