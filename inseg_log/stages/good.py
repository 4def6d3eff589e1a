"""GOOD stage: a 75-d Global Orthographic Object Descriptor per segment of R (Kasaei et al. 2016;
paper eqs. 4-5 for the local reference frame)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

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
    mask = valid & (rendered > 0)
    point_labels = rendered[mask].astype(np.int64)
    # np.unique(point_labels, return_inverse=True) without its sort: labels are small ints
    present = np.bincount(point_labels) > 0 if point_labels.size else np.zeros(0, bool)
    labels = np.flatnonzero(present)
    compact = (np.cumsum(present) - 1)[point_labels]
    batch = good_descriptors(
        vertex[mask],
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
