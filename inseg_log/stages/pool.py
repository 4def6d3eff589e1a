"""Pooling stage: the U-Net's per-pixel features, softmax and entropy summed per label of R.

Stateless. It is the per-pixel half of the feature update (eqs. 7 and 9): the sums and counts
it records (per label seen in R, a few KiB a frame) are all the ``features`` stage needs of the
network, so a replay from ``features`` runs without the U-Net (a replay from ``pool`` still
recomputes it: ``/unet/outputs`` is never recorded). The sums are taken where the network
computes its features (every stride-th pixel of R at the default 1/2 feature resolution; counts
are in those pixels), so the 64-channel map is never upsampled.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from inseg_log.algorithms.features import FramePool, pool_frame
from inseg_log.arrays import header, pack_array, unpack_array, unpack_image
from inseg_log.config_model import StrictModel
from inseg_log.schemas.inseg.v1.learning_pb2 import SegmentPool
from inseg_log.stage import Channel, FrameContext, Stage
from inseg_log.stages.entropy import IMAGE as ENTROPY
from inseg_log.stages.segmap import RENDERED
from inseg_log.stages.unet import OUTPUTS

POOLED = "/pool/segments"


class PoolConfig(StrictModel):
    """The pooling stage has no parameters."""


class PoolStage(Stage):
    name = "pool"
    summary = "per-segment sums of the U-Net's features, softmax and entropy over R (eqs. 7, 9)"
    config_model = PoolConfig
    inputs = (RENDERED, OUTPUTS, ENTROPY)
    outputs = (
        Channel(
            POOLED,
            SegmentPool,
            doc="per label seen in R: pixel count, sums of the 64-d features, entropy, softmax",
        ),
    )

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        rendered = unpack_image(inputs[RENDERED])
        net = inputs[OUTPUTS]
        entropy = unpack_image(inputs[ENTROPY])
        probs = net.probs
        stride = -(-rendered.shape[0] // net.features.shape[1])
        if stride > 1:  # pool where the features are computed: every stride-th pixel of R
            rendered, entropy = rendered[::stride, ::stride], entropy[::stride, ::stride]
            probs = probs[:, ::stride, ::stride]
        if rendered.shape != net.features.shape[1:]:
            raise ValueError(
                f"feature map {net.features.shape[1:]} does not fit R {rendered.shape}"
            )
        pooled = pool_frame(rendered, net.features, probs, entropy)
        return {
            POOLED: SegmentPool(
                header=header(frame.index, frame.stamp_ns),
                labels=pack_array(pooled.labels.astype("<u4")),
                pixel_counts=pack_array(pooled.pixel_count),
                cnn_sums=pack_array(pooled.cnn_sum),
                entropy_sums=pack_array(pooled.entropy_sum),
                prob_sums=pack_array(pooled.prob_sum),
            )
        }


def unpack_pool(message: SegmentPool) -> FramePool:
    """The :class:`FramePool` of a ``/pool/segments`` message (arrays as read-only views)."""
    labels = unpack_array(message.labels).astype(np.int64)
    pool = FramePool(
        labels=labels,
        pixel_count=unpack_array(message.pixel_counts),
        cnn_sum=unpack_array(message.cnn_sums),
        entropy_sum=unpack_array(message.entropy_sums),
        prob_sum=unpack_array(message.prob_sums),
    )
    k = labels.shape[0]
    if (
        pool.pixel_count.shape != (k,)
        or pool.entropy_sum.shape != (k,)
        or pool.cnn_sum.ndim != 2
        or pool.cnn_sum.shape[0] != k
        or pool.prob_sum.ndim != 2
        or pool.prob_sum.shape[0] != k
    ):
        raise ValueError(f"{POOLED}: arrays disagree on the number of labels ({k})")
    return pool
