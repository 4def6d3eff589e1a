"""Viewer: recordings -> rerun .rrd with the expected entities on both timelines; missing stages
leave notes; live viewing; native MCAP import; the labelled point map and the palettes."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from inseg_log.arrays import header, pack_array, pack_image
from inseg_log.camera import CALIBRATION, COLOR, DEPTH, depth_of, pose_message
from inseg_log.recorder.record import Recorder
from inseg_log.replayer import viewer_blueprint as bp
from inseg_log.replayer.map_points import (
    LabelledPointMap,
    PointMapConfig,
    backproject,
    class_color_table,
    id_colors,
    segment_centroids,
)
from inseg_log.replayer.viewer import Sink, make_live_viewer, view_recording
from inseg_log.schemas.inseg.v1.geometry_pb2 import (
    LabelMerge,
    SegmentLabels,
    SlamStatus,
    SurfaceMaps,
)
from inseg_log.schemas.inseg.v1.learning_pb2 import ClusterAssignments, SegmentFeatures
from inseg_log.stage import Channel, FrameContext, Stage

from conftest import run_cli
from stages_for_tests import TEST_TABLE, MeanConfig, TinySource, make_config

RERUN = str(Path(sys.executable).with_name("rerun"))
FRAMES = 4
W, H = 32, 24


class FakePipeline(Stage):
    """Every real viewed channel with known contents: the camera moves 1 cm per frame along x,
    sees the plane z = 1 m; segment 5 on the left half, 9 on the right, merged into 5 at frame 2;
    segment 5 is cluster 1, segment 9 cluster 2."""

    name = "fake"
    config_model = MeanConfig
    inputs = (COLOR, DEPTH, CALIBRATION)
    outputs = (
        Channel("/slam/pose", FrameTransform, view="camera_pose"),
        Channel("/slam/status", SlamStatus, view="slam_status"),
        Channel("/slam/surface", SurfaceMaps),
        Channel("/slic/labels", RawImage, view="superpixels"),
        Channel("/merge/segments", RawImage, view="segments"),
        # Undeclared view kinds: the viewer falls back on its topic table.
        Channel("/segmap/rendered", RawImage, view="some_future_kind"),
        Channel("/segmap/labels", SegmentLabels),
        Channel("/unet/prediction", RawImage, view="class_image"),
        Channel("/entropy/image", RawImage, view="heatmap"),
        Channel("/features/segments", SegmentFeatures, view="feature_memory"),
        Channel("/cluster/assignments", ClusterAssignments, view="clusters"),
        Channel("/cluster/image", RawImage, view="cluster_image"),
    )

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        i, stamp = frame.index, frame.stamp_ns
        head = header(i, stamp)
        pose = np.eye(4)
        pose[0, 3] = 0.01 * i
        depth = np.ones((H, W), np.float32)
        k = TinySource().intrinsics
        vertex, valid = backproject(depth, k)
        merged = i >= 2
        rendered = np.full((H, W), 5, np.uint16)
        rendered[:, W // 2 :] = 5 if merged else 9
        labels = [5] if merged else [5, 9]
        clusters = [1] if merged else [1, 2]
        cluster_image = np.where(rendered == 5, 1, 2).astype(np.uint16)
        blocks = (np.arange(H)[:, None] // 4) * 8 + np.arange(W)[None, :] // 4
        return {
            "/slam/pose": pose_message(pose, stamp),
            "/slam/status": SlamStatus(
                header=head, tracking_ok=i != 3, failure_reason="test", map_size=100 * (i + 1)
            ),
            "/slam/surface": SurfaceMaps(
                header=head,
                vertex_map=pack_array(vertex),
                normal_map=pack_array(np.zeros_like(vertex)),
                valid=pack_array(valid),
            ),
            "/slic/labels": pack_image(blocks, "16UC1", stamp),
            "/merge/segments": pack_image(blocks // 2, "16UC1", stamp),
            "/segmap/rendered": pack_image(rendered, "16UC1", stamp),
            "/segmap/labels": SegmentLabels(
                header=head,
                labels=pack_array(np.array(labels, "<u4")),
                element_counts=pack_array(np.ones(len(labels), "<i8")),
                merges=[LabelMerge(absorbed=9, survivor=5)] if i == 2 else [],
                n_elements=1000 + i,
            ),
            "/unet/prediction": pack_image(np.full((H, W), 12, np.uint8), "8UC1", stamp),
            "/entropy/image": pack_image(depth_of(inputs) * 0.5, "32FC1", stamp),
            "/features/segments": SegmentFeatures(
                header=head, table_bytes=2048 * (i + 1), baseline_bytes=4096 * (i + 1)
            ),
            "/cluster/assignments": ClusterAssignments(
                header=head,
                labels=pack_array(np.array(labels, "<u4")),
                clusters=pack_array(np.array(clusters, "<u4")),
                n_clusters=len(clusters),
            ),
            "/cluster/image": pack_image(cluster_image, "16UC1", stamp),
        }


def record_fake(path: Path, frames: int = FRAMES, **kwargs: Any) -> Path:
    from inseg_log.config import build_config, pipeline_config_model

    config = build_config(model=pipeline_config_model((FakePipeline,)))
    Recorder(TinySource(frames), config, path, stage_classes=(FakePipeline,), **kwargs).run_all()
    return path


def read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """Entity -> {"frames": set of frame indices, "source_time": set, "columns": set, "batches"}
    of the temporal data (static data under "static").

    The map's blocks (``world/map/<colouring>/b<i>_<j>_<k>``) are also gathered under their
    colouring's entity."""
    out: dict[str, dict[str, Any]] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        names = [entity]
        parent, _, leaf = entity.rpartition("/")
        if parent in (bp.MAP_SEGMENT, bp.MAP_CLUSTER, bp.MAP_CLASS) and leaf.startswith("b"):
            names.append(parent)
        for name in names:
            entry = out.setdefault(
                name, {"frames": set(), "source_time": set(), "columns": set(), "batches": []}
            )
            entry["columns"] |= set(batch.schema.names)
            entry["batches"].append(batch)
            if "frame" in batch.schema.names:
                entry["frames"] |= set(batch.column("frame").to_pylist())
            if "source_time" in batch.schema.names:
                stamps = batch.column("source_time").cast("int64").to_pylist()
                entry["source_time"] |= set(stamps)
    return out


def column(entry: dict[str, Any], name: str) -> list[Any]:
    values: list[Any] = []
    for batch in entry["batches"]:
        if name in batch.schema.names:
            values += batch.column(name).to_pylist()
    return values


def verify(path: Path) -> None:
    result = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


@pytest.fixture(scope="module")
def fake_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_fake(tmp_path_factory.mktemp("viewer") / "fake.mcap")


@pytest.fixture(scope="module")
def fake_rrd(fake_recording: Path) -> dict[str, dict[str, Any]]:
    out = fake_recording.with_suffix(".rrd")
    summary = view_recording(fake_recording, Sink(save=out))
    assert summary.frames == FRAMES
    verify(out)
    return read_rrd(out)


PER_FRAME_ENTITIES = (
    bp.CAMERA,
    bp.RGB,
    bp.DEPTH,
    f"{bp.OVERLAY}/slic/labels",
    f"{bp.IDS}/merge/segments",
    f"{bp.IDS}/segmap/rendered",
    f"{bp.CLASSES}/unet/prediction",
    f"{bp.HEAT}/entropy/image",
    f"{bp.IDS}/cluster/image",
    f"{bp.CLASSES}/gt/class",
    f"{bp.TIMING}/fake",
    f"{bp.TIMING}/total",
    f"{bp.RATE}/hz",
    f"{bp.COUNTS}/clusters",
    f"{bp.COUNTS}/segments_N_l",
    f"{bp.COUNTS}/map_elements_N_s",
    f"{bp.MEMORY}/segment_table_kib",
    f"{bp.MEMORY}/per_element_baseline_kib",
    f"{bp.SLAM}/fitness",
)


def test_full_recording_has_every_view_on_both_timelines(fake_rrd: dict[str, Any]) -> None:
    # TinySource's stamps start at 1 s (no real clock): source_time counts from the first frame.
    raw = [f.timestamp_ns for f in TinySource(FRAMES)]
    stamps = {t - raw[0] for t in raw}
    for entity in PER_FRAME_ENTITIES:
        assert entity in fake_rrd, entity
        assert fake_rrd[entity]["frames"] == set(range(FRAMES)), entity
        assert fake_rrd[entity]["source_time"] == stamps, entity
    # Trajectories from the second frame on; the map on the last frame (map_every = 10).
    assert fake_rrd[bp.TRAJECTORY]["frames"] == set(range(1, FRAMES))
    assert fake_rrd[bp.GT_TRAJECTORY]["frames"] == set(range(1, FRAMES))
    for entity in (bp.MAP_SEGMENT, bp.MAP_CLUSTER, bp.MAP_CLASS, bp.CENTROIDS):
        assert fake_rrd[entity]["frames"] == {FRAMES - 1}, entity
    assert "Pinhole:image_from_camera" in fake_rrd[bp.IMAGE]["columns"]
    assert "AnnotationContext:context" in fake_rrd[bp.CLASSES]["columns"]
    assert "AnnotationContext:context" in fake_rrd[bp.IDS]["columns"]
    assert "DepthImage:meter" in fake_rrd[bp.DEPTH]["columns"]
    assert "SegmentationImage:buffer" in fake_rrd[f"{bp.IDS}/segmap/rendered"]["columns"]


def test_series_values_match_the_messages(fake_rrd: dict[str, Any]) -> None:
    def series(entity: str) -> list[float]:
        return [v[0] for v in column(fake_rrd[entity], "Scalars:scalars")]

    assert series(f"{bp.MEMORY}/segment_table_kib") == [2.0, 4.0, 6.0, 8.0]
    assert series(f"{bp.MEMORY}/per_element_baseline_kib") == [4.0, 8.0, 12.0, 16.0]
    assert series(f"{bp.COUNTS}/clusters") == [2, 2, 1, 1]
    assert series(f"{bp.COUNTS}/map_elements_N_s") == [1000, 1001, 1002, 1003]
    total = series(f"{bp.TIMING}/total")
    hz = series(f"{bp.RATE}/hz")
    np.testing.assert_allclose(hz, 1000.0 / np.array(total))
    notes = " ".join(str(t) for t in column(fake_rrd[bp.NOTES], "TextLog:text"))
    assert "tracking failed" in notes


def test_map_follows_merges_and_clusters(fake_rrd: dict[str, Any]) -> None:
    # After the merge at frame 2 every voxel reads segment 5 -> cluster 1.
    seg_colors = np.array(column(fake_rrd[bp.MAP_SEGMENT], "Points3D:colors")[0], np.uint32)
    five = id_colors(np.array([5]))[0].astype(np.uint32)
    packed = (five[0] << 24) | (five[1] << 16) | (five[2] << 8) | 255
    assert seg_colors.size > 0 and np.all(seg_colors == packed)
    labels = column(fake_rrd[bp.CENTROIDS], "Points3D:labels")[0]
    assert labels == ["cluster 1"]
    positions = np.array(column(fake_rrd[bp.MAP_SEGMENT], "Points3D:positions")[0])
    np.testing.assert_allclose(positions[:, 2], 1.0, atol=1e-6)  # the plane z = 1 m


def test_recording_without_stages_views_with_notes(tmp_path: Path) -> None:
    mcap = tmp_path / "tiny.mcap"
    Recorder(TinySource(3), make_config(), mcap, stage_classes=TEST_TABLE).run_all()
    out = tmp_path / "tiny.rrd"
    summary = view_recording(mcap, Sink(save=out))
    verify(out)
    data = read_rrd(out)
    for entity in (bp.RGB, bp.DEPTH, f"{bp.CLASSES}/gt/class", bp.CAMERA, f"{bp.TIMING}/depthsum"):
        assert data[entity]["frames"] == {0, 1, 2}, entity
    for absent in (f"{bp.IDS}/segmap/rendered", f"{bp.IDS}/cluster/image", bp.MAP_SEGMENT):
        assert absent not in data
    # Ground-truth pose + depth back-projection still give a map coloured by class.
    colors = np.array(column(data[bp.MAP_CLASS], "Points3D:colors")[0], np.uint32)
    table = class_color_table().astype(np.uint32)
    allowed = {(r << 24) | (g << 16) | (b << 8) | 255 for r, g, b in table[1:]}
    assert colors.size > 0 and set(colors.tolist()) <= allowed
    notes = [t[0] for t in column(data[bp.NOTES], "TextLog:text")]
    assert any("/segmap/rendered" in n and "empty" in n for n in notes)
    assert any("/slam/pose" in n for n in notes)
    assert summary.notes == notes


def test_cli_view_frame_range(fake_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "range.rrd"
    result = run_cli("view", str(fake_recording), "--save", str(out), "--frames", "1:3")
    assert result.returncode == 0, result.stderr
    verify(out)
    data = read_rrd(out)
    assert data[bp.RGB]["frames"] == {1, 2}
    assert data[bp.MAP_SEGMENT]["frames"] == {2}
    again = run_cli("view", str(fake_recording), "--save", str(out))
    assert again.returncode == 2 and "--force" in again.stderr


@pytest.mark.parametrize("kind", ["missing", "not_mcap", "bad_range"])
def test_cli_view_bad_input(kind: str, tmp_path: Path, fake_recording: Path) -> None:
    path = tmp_path / "x.mcap"
    args = ["view", str(path), "--save", str(tmp_path / "o.rrd")]
    if kind == "not_mcap":
        path.write_text("hello")
    if kind == "bad_range":
        args = ["view", str(fake_recording), "--save", str(tmp_path / "o.rrd"), "--frames", "a:b"]
    result = run_cli(*args)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert not (tmp_path / "o.rrd").exists()


def test_live_viewer_writes_rrd_alongside(tmp_path: Path) -> None:
    out = tmp_path / "live.rrd"
    viewer = make_live_viewer(out)
    record_fake(tmp_path / "live.mcap", frames=3, on_frame=viewer)
    viewer.close()
    verify(out)
    data = read_rrd(out)
    assert data[f"{bp.IDS}/segmap/rendered"]["frames"] == {0, 1, 2}
    assert data[f"{bp.TIMING}/fake"]["frames"] == {0, 1, 2}
    assert bp.MAP_SEGMENT in data


def test_rerun_imports_camera_channels_natively(fake_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "native.rrd"
    result = subprocess.run(
        [RERUN, "mcap", "convert", str(fake_recording), "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    data = read_rrd(out)
    for topic in ("camera/color", "camera/depth", "gt/class"):
        assert "Image:buffer" in data[topic]["columns"], topic
    assert "Pinhole:image_from_camera" in data["camera/calibration"]["columns"]
    assert "Transform3D:translation" in data["slam/pose"]["columns"]


# -- the point map and the palettes -------------------------------------------------------------


def test_backproject_matches_pinhole_formula() -> None:
    k = TinySource().intrinsics
    depth = np.zeros((H, W), np.float32)
    depth[3, 7] = 2.0
    vertex, valid = backproject(depth, k)
    assert valid.sum() == 1
    np.testing.assert_allclose(
        vertex[3, 7], [(7 - k.cx) * 2.0 / k.fx, (3 - k.cy) * 2.0 / k.fy, 2.0], rtol=1e-6
    )


def _plane(x: float, label: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertex = np.zeros((2, 2, 3), np.float32)
    vertex[..., 0] = x
    vertex[..., 2] = 1.0
    return vertex, np.ones((2, 2), bool), np.full((2, 2), label, np.uint16)


def test_voxels_keep_latest_labels_and_evict_oldest() -> None:
    m = LabelledPointMap(PointMapConfig(voxel_size=0.5, pixel_stride=1, max_points=2))
    v, ok, lab = _plane(0.1, 3)
    m.add_frame(0, np.eye(4), v, ok, segment=lab)
    assert len(m) == 1  # four points, one voxel
    v, ok, lab = _plane(0.2, 4)
    m.add_frame(1, np.eye(4), v, ok, segment=lab)
    snap = m.snapshot()
    assert len(snap) == 1 and snap.segment.tolist() == [4] and snap.last_seen.tolist() == [1]
    for frame, x in ((2, 2.1), (3, 5.1)):  # a third voxel: eviction down to 90 % of 2
        v, ok, lab = _plane(x, 10 + frame)
        m.add_frame(frame, np.eye(4), v, ok, segment=lab)
    snap = m.snapshot()
    assert snap.segment.tolist() == [13] and snap.last_seen.tolist() == [3]
    np.testing.assert_allclose(snap.positions[:, 0], [5.1], rtol=1e-6)


def test_pose_moves_points_to_world() -> None:
    m = LabelledPointMap(PointMapConfig(voxel_size=0.01, pixel_stride=1))
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # camera z -> world x
    pose[:3, 3] = [1.0, 2.0, 3.0]
    v, ok, _ = _plane(0.0, 1)
    m.add_frame(0, pose, v, ok)
    np.testing.assert_allclose(m.snapshot().positions[0], [2.0, 2.0, 3.0], atol=1e-6)


def test_merges_chain_and_assignment_relabels() -> None:
    m = LabelledPointMap(PointMapConfig(voxel_size=0.5, pixel_stride=1))
    for frame, (x, label) in enumerate(((0.1, 7), (1.1, 8), (2.1, 9))):
        v, ok, lab = _plane(x, label)
        m.add_frame(frame, np.eye(4), v, ok, segment=lab)
    m.apply_merges(np.array([9, 8]), np.array([8, 7]))  # 9 -> 8 -> 7
    assert m.snapshot().segment.tolist() == [7, 7, 7]
    m.set_assignment(np.array([7]), np.array([4]))
    assert m.snapshot().cluster.tolist() == [4, 4, 4]
    labels, centroids, clusters = segment_centroids(m.snapshot(), min_points=1)
    assert labels.tolist() == [7] and clusters.tolist() == [4]
    np.testing.assert_allclose(centroids[0], [1.1, 0.0, 1.0], rtol=1e-5)


def test_palettes() -> None:
    colors = id_colors(np.arange(1000))
    assert colors.dtype == np.uint8 and colors.shape == (1000, 3)
    assert colors[0].tolist() == [0, 0, 0]
    step = np.abs(colors[1:].astype(int) - colors[:-1].astype(int)).sum(axis=1)
    assert step[1:].min() > 60  # neighbouring ids are far apart
    code = "from inseg_log.replayer.map_points import id_colors; print(id_colors(range(50)).sum())"
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert int(other.stdout) == int(colors[:50].astype(np.int64).sum())
    table = class_color_table()  # the paper's \definecolor values
    assert table[12].tolist() == [150, 150, 150]  # wall
    assert table[10].tolist() == [65, 248, 68]  # table
    assert table[0].tolist() == [0, 0, 0]


@pytest.mark.slow
def test_synthetic_recording_through_the_cli(tmp_path: Path) -> None:
    from inseg_log.stages.table import STAGE_TABLE

    if not STAGE_TABLE:
        pytest.skip("stage table not populated yet")
    mcap, out = tmp_path / "syn.mcap", tmp_path / "syn.rrd"
    result = run_cli("record", "synthetic:frames=3", "-o", str(mcap), "--no-progress")
    if "no checkpoint" in result.stderr:
        pytest.skip("no U-Net checkpoint (inseg-log train)")
    assert result.returncode == 0, result.stderr
    result = run_cli("view", str(mcap), "--save", str(out))
    assert result.returncode == 0, result.stderr
    verify(out)
    data = read_rrd(out)
    assert data[bp.RGB]["frames"] == {0, 1, 2}
    for stage in (s.name for s in STAGE_TABLE):
        assert data[f"{bp.TIMING}/{stage}"]["frames"] == {0, 1, 2}, stage
