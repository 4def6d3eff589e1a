"""Feature update stage: incremental per-segment means of f_CNN, f_GEO and entropy (eqs. 6-9).

Memory is O(N_l (S + G + 1)): one row per live segment, never per map element. Labels the map
merged are merged here by count; labels that left the map are dropped. The frame's per-label
sums of the network outputs come from the ``pool`` stage (``/pool/segments``), so this stage
never reads the per-pixel U-Net outputs: a replay from here runs without the network.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from inseg_log.algorithms.features import (
    FeatureConfig,
    FrameFeatureStats,
    SegmentFeatures,
)
from inseg_log.algorithms.shape_cues import CUE_NAMES, reference_frame, shape_cues
from inseg_log.arrays import header, pack_array, unpack_array
from inseg_log.camera import pose_matrix
from inseg_log.schemas.inseg.v1.learning_pb2 import SegmentFeatures as SegmentFeaturesMsg
from inseg_log.stage import Channel, FrameContext, Stage
from inseg_log.stages.good import DESCRIPTORS
from inseg_log.stages.pool import POOLED, unpack_pool
from inseg_log.stages.segmap import LABELS
from inseg_log.stages.slam import POSE

SEGMENTS = "/features/segments"


class FeatureUpdateStage(Stage):
    name = "features"
    summary = "incremental per-segment CNN, GOOD, entropy (eqs. 6-9) and shape-cue means"
    config_model = FeatureConfig
    inputs = (LABELS, POOLED, DESCRIPTORS, POSE)
    outputs = (
        Channel(
            SEGMENTS,
            SegmentFeaturesMsg,
            doc="the updated per-segment table (means, counts, mean softmax, shape cues)",
            view="feature_memory",
        ),
    )
    stateful = True

    def __init__(self, config: FeatureConfig, run: Any) -> None:
        super().__init__(config, run)
        self.store = SegmentFeatures(config)
        self.probs = SegmentFeatures(FeatureConfig(cnn_dim=_N_CLASSES, geo_dim=1))
        # Shape cues (inseg_log.algorithms.shape_cues) averaged like f_GEO, in the geo columns.
        self.shape = SegmentFeatures(FeatureConfig(cnn_dim=1, geo_dim=len(CUE_NAMES)))
        self.reference: np.ndarray | None = None  # first camera's up and position (2, 3)

    @property
    def _stores(self) -> tuple[SegmentFeatures, ...]:
        return (self.store, self.probs, self.shape)

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        labels_msg = inputs[LABELS]
        for merge in labels_msg.merges:
            for store in self._stores:
                store.merge(int(merge.absorbed), int(merge.survivor))
        pooled = unpack_pool(inputs[POOLED])
        dims = (pooled.cnn_sum.shape[1], pooled.prob_sum.shape[1])
        if dims != (self.config.cnn_dim, _N_CLASSES):
            raise ValueError(
                f"{POOLED} holds {pooled.cnn_sum.shape[1]} feature and "
                f"{pooled.prob_sum.shape[1]} class sums; expected {self.config.cnn_dim} and "
                f"{_N_CLASSES}"
            )
        geo_msg = inputs[DESCRIPTORS]
        geo_labels = unpack_array(geo_msg.labels).astype(np.int64)
        seen = pooled.labels
        geo, geo_valid = _descriptors_of(
            seen, geo_labels, unpack_array(geo_msg.descriptors), unpack_array(geo_msg.valid),
            self.config.geo_dim,
        )  # fmt: skip
        self.store.apply(pooled.stats(pooled.cnn_sum, geo, geo_valid))
        self.probs.apply(pooled.stats(pooled.prob_sum))
        self._update_shape(geo_msg, geo_labels, pose_matrix(inputs[POSE]))
        live = unpack_array(labels_msg.labels).astype(np.int64)
        for store in self._stores:
            held = store.sorted_labels()
            for label in held[~_member(held, live)].tolist():  # ascending, as before
                store.remove(int(label))
        table = self.store.table()
        _, mean_probs, _ = self.probs.means()
        shape_labels, _, shape_means = self.shape.means()
        shape = _rows_of(shape_labels, shape_means, table.labels)
        n_elements = int(labels_msg.n_elements)
        return {
            SEGMENTS: SegmentFeaturesMsg(
                header=header(frame.index, frame.stamp_ns),
                labels=pack_array(table.labels.astype("<u4")),
                cnn=pack_array(table.f_cnn),
                geo=pack_array(table.f_geo),
                entropy=pack_array(table.entropy),
                pixel_counts=pack_array(table.pixel_count),
                geo_counts=pack_array(table.geo_count),
                mean_probs=pack_array(mean_probs.astype(np.float32)),
                table_bytes=self.store.nbytes,
                baseline_bytes=self.store.baseline_bytes(n_elements),
                shape=pack_array(shape.astype(np.float32)),
            )
        }

    def _update_shape(self, geo_msg: Any, geo_labels: np.ndarray, pose: np.ndarray) -> None:
        """Fold this frame's shape cues of the segments with a valid GOOD into their means."""
        if self.reference is None:
            self.reference = reference_frame(pose)
        valid = unpack_array(geo_msg.valid).astype(bool)
        if not geo_msg.HasField("extents") or not valid.any():
            return
        cues = shape_cues(
            unpack_array(geo_msg.extents)[valid],
            unpack_array(geo_msg.normals)[valid],
            unpack_array(geo_msg.centroids)[valid],
            pose,
            self.reference,
        )
        k = cues.shape[0]
        self.shape.apply(
            FrameFeatureStats(
                labels=geo_labels[valid],
                pixel_count=np.ones(k, np.int64),
                cnn_sum=np.zeros((k, 1)),
                entropy_sum=np.zeros(k),
                geo=cues,
                geo_valid=np.ones(k, bool),
            )
        )

    def snapshot(self) -> dict[str, np.ndarray]:
        state = {f"features/{k}": v for k, v in self.store.snapshot().items()}
        state.update({f"probs/{k}": v for k, v in self.probs.snapshot().items()})
        state.update({f"shape/{k}": v for k, v in self.shape.snapshot().items()})
        if self.reference is not None:
            state["reference"] = self.reference.copy()
        return state

    def restore(self, state: Mapping[str, np.ndarray]) -> None:
        self.store.restore({k[9:]: v for k, v in state.items() if k.startswith("features/")})
        self.probs.restore({k[6:]: v for k, v in state.items() if k.startswith("probs/")})
        shape = {k[6:]: v for k, v in state.items() if k.startswith("shape/")}
        if shape:
            self.shape.restore(shape)
        else:  # a snapshot from before the shape cues: start them afresh
            self.shape = SegmentFeatures(FeatureConfig(cnn_dim=1, geo_dim=len(CUE_NAMES)))
        reference = state.get("reference")
        self.reference = None if reference is None else np.asarray(reference, np.float64)


def _rows_of(held: np.ndarray, geo_mean: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(L, C) float32 rows of ``geo_mean`` (rows of the ascending ``held`` labels) for
    ``labels`` (zero rows for labels not held)."""
    out = np.zeros((labels.size, geo_mean.shape[1]), np.float32)
    _, mine, theirs = np.intersect1d(labels, held, return_indices=True)
    out[mine] = geo_mean[theirs]
    return out


def _member(values: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the non-negative int ``values`` are in ``pool`` (``np.isin``, by a
    lookup table instead of a sort: labels are small integers)."""
    top = int(max(values.max(initial=-1), pool.max(initial=-1)))
    if top < 0:
        return np.zeros(values.shape, bool)
    mark = np.zeros(top + 1, bool)
    mark[pool[pool >= 0]] = True
    return mark[values]


def _descriptors_of(
    seen: np.ndarray, labels: np.ndarray, descriptors: np.ndarray, valid: np.ndarray, dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """GOOD rows (K, dim) float32 and validity (K,) bool of the ``seen`` labels, from a
    descriptor message's ``labels`` (M,), ``descriptors`` (M, dim) and ``valid`` (M,); a label
    without a descriptor gets a zero, invalid row. The last row of a repeated label wins.

    Raises:
        ValueError: when the message's arrays disagree on the number of descriptors or ``dim``.
    """
    if descriptors.shape != (labels.size, dim) or valid.shape != (labels.size,):
        raise ValueError(
            f"{DESCRIPTORS}: {labels.size} labels, descriptors {descriptors.shape} and valid "
            f"{valid.shape}; expected ({labels.size}, {dim}) and ({labels.size},)"
        )
    order = np.argsort(labels, kind="stable")  # already ascending, as GOOD writes them
    ordered = labels[order]
    last = np.ones(ordered.size, bool)  # of a repeated label, its last row in the message
    last[:-1] = ordered[1:] != ordered[:-1]
    keys, rows = ordered[last], order[last]
    geo = np.zeros((seen.size, dim), np.float32)
    geo_valid = np.zeros(seen.size, bool)
    if keys.size:
        at = np.minimum(np.searchsorted(keys, seen), keys.size - 1)
        hit = keys[at] == seen
        geo[hit] = descriptors[rows[at[hit]]]
        geo_valid[hit] = valid[rows[at[hit]]]
    return geo, geo_valid

_N_CLASSES = 9
