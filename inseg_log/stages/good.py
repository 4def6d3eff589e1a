"""GOOD stage: a 75-d Global Orthographic Object Descriptor per segment of R (Kasaei et al. 2016;
paper eqs. 4-5 for the local reference frame)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numba
import numpy as np

from inseg_log.algorithms.good import GoodBatch, GoodConfig, good_descriptors
from inseg_log.arrays import header, pack_array, unpack_image
from inseg_log.schemas.inseg.v1.learning_pb2 import GeometricDescriptors
from inseg_log.stage import Channel, FrameContext, Stage
from inseg_log.stages.segmap import RENDERED
from inseg_log.stages.surface import MAPS as SURFACE
from inseg_log.stages.surface import surface_arrays

DESCRIPTORS = "/good/descriptors"


def frame_descriptors(
    rendered: np.ndarray, vertex: np.ndarray, valid: np.ndarray, config: GoodConfig
) -> tuple[np.ndarray, GoodBatch, np.ndarray]:
    """GOOD descriptors of every label of R with valid vertices.

    Args:
        rendered: (H, W) int rendered labels R, 0 = none.
        vertex: (H, W, 3) float32 vertex map, metres.
        valid: (H, W) bool vertex validity.

    Returns:
        labels (L,) uint32 ascending, their :class:`GoodBatch` (descriptors (L, 3 bins^2),
        valid, extents, normals, centroids), point counts (L,) int32. L may be 0.
    """
    if rendered.shape != valid.shape or vertex.shape != (*valid.shape, 3):
        raise ValueError(f"R {rendered.shape}, vertex {vertex.shape}, valid {valid.shape} differ")
    top = int(rendered.max(initial=0))
    # vertex[mask] and np.unique(rendered[mask], return_inverse=True), mask = valid & (R > 0),
    # in one pass without a sort (labels are small ints)
    points, labels, compact = _gather(
        np.ascontiguousarray(rendered, dtype=np.int64),
        np.ascontiguousarray(vertex, dtype=np.float32),
        np.ascontiguousarray(valid, dtype=np.bool_),
        max(top, 0) + 1,
    )
    batch = good_descriptors(
        points,
        compact,
        max(labels.size, 1),
        bins=config.bins,
        min_points=config.min_points,
        margin=config.margin,
        grid_center=config.grid_center,
    )
    batch = GoodBatch(*(field[: labels.size] for field in batch))
    counts = np.bincount(compact, minlength=labels.size).astype(np.int32)
    return labels.astype(np.uint32), batch, counts


@numba.njit(cache=True, nogil=True)
def _gather(
    rendered: np.ndarray, vertex: np.ndarray, valid: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (M, 3) float32 of the valid pixels with a label > 0 in raster order, the labels
    present (L,) int64 ascending and each point's index into them (M,) int64."""
    h, w = valid.shape
    present = np.zeros(n, np.bool_)
    m = 0
    for y in range(h):
        for x in range(w):
            if valid[y, x] and rendered[y, x] > 0:
                present[rendered[y, x]] = True
                m += 1
    index = np.full(n, -1, np.int64)
    k = 0
    for label in range(n):
        if present[label]:
            index[label] = k
            k += 1
    labels = np.empty(k, np.int64)
    for label in range(n):
        if present[label]:
            labels[index[label]] = label
    points = np.empty((m, 3), np.float32)
    compact = np.empty(m, np.int64)
    i = 0
    for y in range(h):
        for x in range(w):
            if valid[y, x] and rendered[y, x] > 0:
                for c in range(3):
                    points[i, c] = vertex[y, x, c]
                compact[i] = index[rendered[y, x]]
                i += 1
    return points, labels, compact


class GoodStage(Stage):
    name = "good"
    summary = "GOOD geometric descriptor per segment of the rendered label map"
    config_model = GoodConfig
    inputs = (RENDERED, SURFACE)
    outputs = (
        Channel(
            DESCRIPTORS,
            GeometricDescriptors,
            doc="per-segment 75-d GOOD, LRF extents, normal and centroid",
        ),
    )

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        vertex, _, valid = surface_arrays(inputs[SURFACE])
        rendered = unpack_image(inputs[RENDERED])
        labels, batch, counts = frame_descriptors(rendered, vertex, valid, self.config)
        return {
            DESCRIPTORS: GeometricDescriptors(
                header=header(frame.index, frame.stamp_ns),
                labels=pack_array(labels),
                descriptors=pack_array(batch.descriptors),
                valid=pack_array(batch.valid),
                point_counts=pack_array(counts),
                extents=pack_array(batch.extents),
                normals=pack_array(batch.normals),
                centroids=pack_array(batch.centroids),
            )
        }
