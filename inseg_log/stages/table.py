"""THE STAGE TABLE: the pipeline's rows, in topological order.

Adding a stage = writing its class (a thin wrapper over pure functions, see
``docs/architecture.md``) and adding it here. Recorder, replayer, diff and viewer are generic
over this table. Rows whose inputs are ready run concurrently (surface, SLAM, SLIC and the U-Net
start together).
"""

from __future__ import annotations

from inseg_log.stage import Stage
from inseg_log.stages.cluster import ClusterStage
from inseg_log.stages.entropy import EntropyStage
from inseg_log.stages.features import FeatureUpdateStage
from inseg_log.stages.good import GoodStage
from inseg_log.stages.merge import MergeStage
from inseg_log.stages.pool import PoolStage
from inseg_log.stages.segmap import SegmapStage
from inseg_log.stages.slam import SlamStage
from inseg_log.stages.slic import SlicStage
from inseg_log.stages.surface import SurfaceStage
from inseg_log.stages.unet import UNetStage

STAGE_TABLE: tuple[type[Stage], ...] = (
    SurfaceStage,
    SlamStage,
    SlicStage,
    MergeStage,
    SegmapStage,
    UNetStage,
    EntropyStage,
    PoolStage,
    GoodStage,
    FeatureUpdateStage,
    ClusterStage,
)
