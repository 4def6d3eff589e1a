"""Clustering stage: Markov clustering of the segments with the entropy-weighted similarity of
eq. 11; cluster ids kept stable from frame to frame."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from inseg_log.algorithms.mcl import (
    ClusterTracker,
    DistanceCache,
    MclConfig,
    MclResult,
    cluster_image_u16,
    cluster_segments,
)
from inseg_log.arrays import header, pack_array, pack_image, unpack_array, unpack_image
from inseg_log.schemas.inseg.v1.learning_pb2 import ClusterAssignments
from inseg_log.stage import Channel, FrameContext, Stage
from inseg_log.stages.features import SEGMENTS
from inseg_log.stages.segmap import RENDERED

ASSIGNMENTS = "/cluster/assignments"
IMAGE = "/cluster/image"


class ClusterStage(Stage):
    name = "cluster"
    summary = "Markov clustering of segments (eqs. 10-11), stable cluster ids"
    config_model = MclConfig
    inputs = (SEGMENTS, RENDERED)
    outputs = (
        Channel(ASSIGNMENTS, ClusterAssignments, doc="segment -> cluster", view="clusters"),
        Channel(
            IMAGE, RawImage, doc="cluster id per pixel, 16UC1 (0 = none)", view="cluster_image"
        ),
    )
    stateful = True

    def __init__(self, config: MclConfig, run: Any) -> None:
        super().__init__(config, run)
        self.tracker = ClusterTracker()
        # Derived: rows of unchanged segments are reused. One cache per concurrent ``prepare``
        # (any cache gives the same distances bit for bit; the last frame's saves the most).
        self._caches: list[DistanceCache] = [DistanceCache()]
        self._lock = threading.Lock()

    def prepare(
        self, frame: FrameContext, inputs: Mapping[str, Any]
    ) -> tuple[np.ndarray, MclResult]:
        """The pure part of the step: the segment labels (L,) int64 and the distances, graph
        and Markov clustering of this frame's features (no tracker state; may run for several
        frames at once, see ``inseg_log.pipeline.has_prepare``)."""
        features = inputs[SEGMENTS]
        labels = unpack_array(features.labels).astype(np.int64)
        shape = unpack_array(features.shape) if features.HasField("shape") else None
        with self._lock:
            cache = self._caches.pop() if self._caches else DistanceCache()
        try:
            return labels, cluster_segments(
                unpack_array(features.cnn),
                unpack_array(features.geo),
                unpack_array(features.entropy),
                self.config,
                shape if shape is not None and shape.shape[0] == labels.size else None,
                cache=cache,
                labels=labels,
            )
        finally:
            with self._lock:
                self._caches.append(cache)

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        return self.step_prepared(frame, inputs, self.prepare(frame, inputs))

    def step_prepared(
        self, frame: FrameContext, inputs: Mapping[str, Any], prepared: tuple[np.ndarray, MclResult]
    ) -> dict[str, Any]:
        """The step from :meth:`prepare`'s result: stable ids (the state), image, messages."""
        labels, result = prepared
        ids = self.tracker.update(labels, result.assignment)
        image = cluster_image_u16(unpack_image(inputs[RENDERED]), labels, ids)  # 16UC1 R
        return {
            ASSIGNMENTS: ClusterAssignments(
                header=header(frame.index, frame.stamp_ns),
                labels=pack_array(labels.astype("<u4")),
                clusters=pack_array(ids.astype("<u4")),
                n_clusters=result.n_clusters,
                iterations=result.n_iter,
                converged=result.converged,
                mode=self.config.mode,
            ),
            IMAGE: pack_image(image, "16UC1", frame.stamp_ns),
        }

    def snapshot(self) -> dict[str, np.ndarray]:
        return self.tracker.snapshot()

    def restore(self, state: Mapping[str, np.ndarray]) -> None:
        self.tracker.restore(dict(state))
        with self._lock:
            self._caches = [DistanceCache()]
