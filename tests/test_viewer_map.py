"""The 3D map in rerun: one label per cluster at its largest segment, label budget, per-segment
option, blocks re-logged only when they change, the point budget, --every, the timeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from test_viewer import FRAMES, column, read_rrd, record_fake, verify

from inseg_log.arrays import pack_array
from inseg_log.replayer import viewer_blueprint as bp
from inseg_log.replayer.map_points import LabelledPointMap, MapSnapshot, PointMapConfig
from inseg_log.replayer.viewer import (
    ABSOLUTE_TIME_NS,
    Sink,
    ViewerConfig,
    initial_timeline,
    skip_frame,
    view_recording,
)
from inseg_log.replayer.viewer_map import MapLogger, cluster_labels, segment_labels
from inseg_log.schemas.inseg.v1.geometry_pb2 import LabelMerge, SegmentLabels


def _snapshot(groups: list[tuple[int, int, int, float]]) -> MapSnapshot:
    """Voxels of (segment, cluster, count, x): ``count`` points on a line at x, 1 mm apart."""
    pos, seg, clu = [], [], []
    for segment, cluster, count, x in groups:
        p = np.zeros((count, 3), np.float32)
        p[:, 0] = x
        p[:, 1] = np.arange(count) * 1e-3
        pos.append(p)
        seg.append(np.full(count, segment, np.uint32))
        clu.append(np.full(count, cluster, np.uint32))
    n = sum(g[2] for g in groups)
    return MapSnapshot(
        np.concatenate(pos),
        np.concatenate(seg),
        np.concatenate(clu),
        np.zeros(n, np.uint16),
        np.zeros(n, np.int64),
    )


MAP = [(1, 7, 30, 0.0), (2, 7, 50, 1.0), (3, 8, 25, 2.0), (4, 9, 5, 3.0), (5, 0, 40, 4.0)]


def test_one_label_per_cluster_at_its_largest_segment() -> None:
    labels = cluster_labels(_snapshot(MAP), budget=10, min_points=20)
    # Cluster 7 (80 voxels) at segment 2 (x = 1), cluster 8 at segment 3; segment 4 is too small
    # and segment 5 has no cluster.
    assert labels.texts == ["cluster 7", "cluster 8"]
    assert labels.ids.tolist() == [7, 8]
    np.testing.assert_allclose(labels.positions[:, 0], [1.0, 2.0])
    np.testing.assert_allclose(labels.positions[0, 1], np.arange(50).mean() * 1e-3, rtol=1e-5)
    assert cluster_labels(_snapshot(MAP), budget=1).texts == ["cluster 7"]
    assert cluster_labels(_snapshot(MAP), budget=0).texts == []


def test_segment_labels_option_and_budget() -> None:
    labels = segment_labels(_snapshot(MAP), budget=3, min_points=20)
    assert labels.texts == [
        "segment 2 / cluster 7",
        "segment 5 / cluster 0",
        "segment 1 / cluster 7",
    ]


def _logger(tmp_path: Path, max_points: int = 10_000) -> MapLogger:
    rec = rr.RecordingStream("test", recording_id="map")
    rec.set_sinks(rr.FileSink(str(tmp_path / "map.rrd")))
    return MapLogger(rec, {"segment": "world/map/segment"}, 0.01, max_points, block_size=1.0)


def _colour(snap: MapSnapshot) -> np.ndarray:
    return np.repeat(snap.segment[:, None], 3, axis=1).astype(np.uint8)


def test_blocks_are_relogged_only_when_they_change(tmp_path: Path) -> None:
    logger = _logger(tmp_path)
    snap = _snapshot([(1, 1, 30, 0.5), (2, 1, 30, 1.5), (3, 1, 30, 2.5)])
    first = logger.log(snap, {"segment": _colour})
    assert (first.blocks_logged, first.points_logged) == (3, 90)
    again = logger.log(snap, {"segment": _colour})
    assert (again.blocks_logged, again.blocks_cleared) == (0, 0)
    relabelled = _snapshot([(1, 1, 30, 0.5), (9, 1, 30, 1.5), (3, 1, 30, 2.5)])
    update = logger.log(relabelled, {"segment": _colour})
    assert (update.blocks_logged, update.points_logged) == (1, 30)
    shrunk = _snapshot([(1, 1, 30, 0.5)])
    update = logger.log(shrunk, {"segment": _colour})
    assert (update.blocks_logged, update.blocks_cleared) == (0, 2)


def test_point_budget_is_kept_and_stable(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 20_000
    snap = MapSnapshot(
        (rng.random((n, 3)) * 3).astype(np.float32),
        np.ones(n, np.uint32),
        np.ones(n, np.uint32),
        np.zeros(n, np.uint16),
        np.zeros(n, np.int64),
    )
    logger = _logger(tmp_path, max_points=1_000)
    update = logger.log(snap, {"segment": _colour})
    assert 250 <= update.points_logged <= 1_000
    # The same voxels are shown again: nothing to re-log.
    assert logger.log(snap, {"segment": _colour}).blocks_logged == 0


def test_skipped_frames_still_apply_merges() -> None:
    m = LabelledPointMap(PointMapConfig(voxel_size=0.5, pixel_stride=1))
    vertex = np.zeros((2, 2, 3), np.float32)
    vertex[..., 2] = 1.0
    m.add_frame(0, np.eye(4), vertex, np.ones((2, 2), bool), segment=np.full((2, 2), 9, np.uint16))
    msg = SegmentLabels(
        labels=pack_array(np.array([5], "<u4")), merges=[LabelMerge(absorbed=9, survivor=5)]
    )
    skip_frame(m, {"/segmap/labels": msg})
    assert m.snapshot().segment.tolist() == [5]


def test_every_logs_every_nth_frame_and_the_last(tmp_path: Path) -> None:
    mcap = record_fake(tmp_path / "fake.mcap")
    out = tmp_path / "every.rrd"
    view_recording(mcap, Sink(save=out), config=ViewerConfig(every=3, map_every=1))
    verify(out)
    data = read_rrd(out)
    assert data[bp.RGB]["frames"] == {0, FRAMES - 1}
    assert data[bp.MAP_SEGMENT]["frames"] == {0, FRAMES - 1}
    assert column(data[bp.CENTROIDS], "Points3D:labels")[-1] == ["cluster 1"]


def test_timeline_choice() -> None:
    auto = ViewerConfig()
    assert initial_timeline(auto, 0) == "frame"
    assert initial_timeline(auto, ABSOLUTE_TIME_NS + 1) is None
    assert initial_timeline(ViewerConfig(timeline="source_time"), 0) == "source_time"
    with pytest.raises(ValueError):
        ViewerConfig(timeline="wall")
