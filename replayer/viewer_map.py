"""Logging the labelled point map to rerun in bounded, incremental pieces, and its labels.

The map is cut into cubic blocks (1 m by default); each block of each colouring is its own entity
(``world/map/segment/b<i>_<j>_<k>``). A map update re-logs only the blocks whose points or colours
changed since the previous update (the ones the camera saw, and the ones a merge or re-clustering
recoloured) and clears the blocks that emptied, so a long recording's .rrd grows with what changes,
not with the map's size times the number of updates. In rerun every block shows its latest state,
so the view at any time is the whole map as of that time.

The point budget (``max_points`` per colouring) is kept by a decimation that depends on the voxel
only: a voxel is shown when a hash of its key is 0 modulo a power-of-two stride, the smallest stride
that fits the budget. The stride changes (doubling) only a few times in a recording, so a block is
not re-logged just because the map grew elsewhere.

Labels: one text label per cluster, at the centroid of the cluster's largest segment, for the
``label_budget`` largest clusters (others unlabelled); or, as an option, one per segment.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import rerun as rr

from inseg_log.replayer.map_points import MapSnapshot, segment_stats, voxel_keys

_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


def voxel_hash(keys: np.ndarray) -> np.ndarray:
    """(N,) uint64 well-mixed hash of (N,) int64 voxel keys (deterministic)."""
    h = keys.astype(np.uint64) * _HASH_MUL
    h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(32)
    return h


def decimation_stride(hashes: np.ndarray, budget: int) -> int:
    """Smallest power-of-two stride s with at most ``budget`` hashes = 0 (mod s)."""
    stride = 1
    while int(np.count_nonzero((hashes & np.uint64(stride - 1)) == 0)) > budget:
        stride *= 2
    return stride


def block_ids(positions: np.ndarray, block_size: float) -> np.ndarray:
    """(N, 3) int64 block coordinates floor(p / block_size) of (N, 3) points."""
    return np.floor(positions / block_size).astype(np.int64)


@dataclass
class MapUpdate:
    """What one ``MapLogger.log`` call sent: blocks logged and cleared, points logged."""

    blocks_logged: int = 0
    blocks_cleared: int = 0
    points_logged: int = 0


class MapLogger:
    """Logs map colourings block by block, only what changed since the last call.

    Args:
        rec: the rerun stream.
        entities: colouring name -> entity under which its blocks go.
        voxel_size: the map's voxel edge (m); points are drawn with half of it as radius.
        max_points: points shown per colouring at most.
        block_size: block edge, metres.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        entities: Mapping[str, str],
        voxel_size: float,
        max_points: int,
        block_size: float = 1.0,
    ) -> None:
        self.rec, self.entities = rec, dict(entities)
        self.voxel_size, self.max_points, self.block_size = voxel_size, max_points, block_size
        self.stride = 1
        self._digests: dict[tuple[str, str], int] = {}

    def log(
        self, snapshot: MapSnapshot, colours: Mapping[str, Callable[[MapSnapshot], np.ndarray]]
    ) -> MapUpdate:
        """Log the changed blocks of each colouring in ``colours`` (name -> (N, 3) uint8 RGB)."""
        update = MapUpdate()
        keys = voxel_keys(snapshot.positions, self.voxel_size)
        hashes = voxel_hash(keys)
        self.stride = max(self.stride, decimation_stride(hashes, self.max_points))
        shown = (hashes & np.uint64(self.stride - 1)) == 0
        snap = MapSnapshot(*(a[shown] for a in snapshot._arrays()))
        blocks = block_ids(snap.positions, self.block_size)
        order = np.lexsort((blocks[:, 2], blocks[:, 1], blocks[:, 0]))
        blocks = blocks[order]
        snap = MapSnapshot(*(a[order] for a in snap._arrays()))
        starts = np.flatnonzero(np.r_[True, np.any(blocks[1:] != blocks[:-1], axis=1)])
        ends = np.r_[starts[1:], blocks.shape[0]]
        radius = 0.5 * self.voxel_size
        for name, colour_of in colours.items():
            entity = self.entities[name]
            colors = colour_of(snap)
            present = set()
            for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
                i, j, k = blocks[a].tolist()
                path = f"{entity}/b{i}_{j}_{k}"
                present.add(path)
                pos, col = snap.positions[a:b], colors[a:b]
                digest = zlib.crc32(col.tobytes(), zlib.crc32(pos.tobytes()))
                if self._digests.get((name, path)) == digest:
                    continue
                self._digests[(name, path)] = digest
                self.rec.log(path, rr.Points3D(pos, colors=col, radii=radius))
                update.blocks_logged += 1
                update.points_logged += b - a
            for key in [k for k in self._digests if k[0] == name and k[1] not in present]:
                self.rec.log(key[1], rr.Clear(recursive=False))
                del self._digests[key]
                update.blocks_cleared += 1
        return update


@dataclass(frozen=True)
class MapLabels:
    """Label anchors: (K, 3) float32 positions, (K,) uint32 ids for colours, K texts."""

    positions: np.ndarray
    ids: np.ndarray
    texts: list[str]


def cluster_labels(snapshot: MapSnapshot, budget: int, min_points: int = 20) -> MapLabels:
    """One label per cluster, at the centroid of its largest segment (by voxels).

    Only segments with at least ``min_points`` voxels count; clusters are ranked by their total
    voxels and the ``budget`` largest are labelled (ties: smaller cluster id first).
    """
    labels, counts, centroids, cluster = segment_stats(snapshot)
    big = (counts >= min_points) & (cluster > 0)
    labels, counts, centroids, cluster = labels[big], counts[big], centroids[big], cluster[big]
    if labels.size == 0:
        return MapLabels(np.zeros((0, 3), np.float32), np.zeros(0, np.uint32), [])
    ids, inverse = np.unique(cluster, return_inverse=True)
    totals = np.bincount(inverse, weights=counts).astype(np.int64)
    # Largest segment of each cluster (ties: smaller segment label).
    order = np.lexsort((labels, -counts, inverse))
    first = order[np.unique(inverse[order], return_index=True)[1]]
    rank = np.lexsort((ids, -totals))[:budget]
    anchor = first[rank]
    return MapLabels(
        centroids[anchor], ids[rank].astype(np.uint32), [f"cluster {c}" for c in ids[rank].tolist()]
    )


def segment_labels(snapshot: MapSnapshot, budget: int, min_points: int = 20) -> MapLabels:
    """One label per segment (its centroid, "segment S / cluster C"), the ``budget`` largest."""
    labels, counts, centroids, cluster = segment_stats(snapshot)
    big = counts >= min_points
    labels, counts, centroids, cluster = labels[big], counts[big], centroids[big], cluster[big]
    rank = np.lexsort((labels, -counts))[:budget]
    return MapLabels(
        centroids[rank],
        cluster[rank].astype(np.uint32),
        [f"segment {s} / cluster {c}" for s, c in zip(labels[rank], cluster[rank], strict=True)],
    )
