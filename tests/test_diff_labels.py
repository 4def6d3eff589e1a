"""Label-aware diff: label images and id arrays as partitions (renumbering passes, a change fails
with its changed fraction, ARI against an independent contingency-table computation), poses by
translation and rotation error, the golden fixture's ``tol``; foreign MCAP files without a frame
index compared message by message in log-time order."""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap_protobuf.writer import Writer as ProtobufWriter
from recording_edits import rewrite

from inseg_log import cli
from inseg_log.arrays import pack_array, pack_image, unpack_array, unpack_image
from inseg_log.camera import DEPTH, depth_of
from inseg_log.errors import ConfigError
from inseg_log.replayer.diff import (
    DiffOptions,
    PartitionTolerance,
    PoseTolerance,
    Tolerance,
    compare_messages,
    compare_partitions,
    diff_recordings,
    parse_tolerance,
    pose_error,
)
from inseg_log.schemas.inseg.v1.learning_pb2 import ClusterAssignments
from inseg_log.stage import Channel, FrameContext, Stage

from conftest import ROOT
from stages_for_tests import MeanConfig, TinySource

GOLDEN = ROOT / "tests" / "goldens" / "pipeline.mcap"
LABEL_IMAGES = ("/slic/labels", "/merge/segments", "/segmap/rendered", "/cluster/image")
CHANGED_FRAME = 2
CHANGED_PIXELS = 37


def ari_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index from the contingency table, exact integer arithmetic (Hubert and
    Arabie 1985), written without the code under test."""
    pairs = Counter(zip(a.ravel().tolist(), b.ravel().tolist(), strict=True))
    rows, cols = Counter(a.ravel().tolist()), Counter(b.ravel().tolist())
    n = a.size
    index = sum(math.comb(v, 2) for v in pairs.values())
    sum_rows = sum(math.comb(v, 2) for v in rows.values())
    sum_cols = sum(math.comb(v, 2) for v in cols.values())
    expected = sum_rows * sum_cols / math.comb(n, 2)
    return (index - expected) / ((sum_rows + sum_cols) / 2 - expected)


# -- partitions --------------------------------------------------------------------------------


def test_renumbered_partition_is_equal_and_a_changed_one_is_measured() -> None:
    rng = np.random.default_rng(5)
    a = rng.integers(0, 6, size=(12, 16)).astype(np.uint16)
    perm = np.array([40, 7, 3, 1000, 9, 0], np.uint16)
    same = compare_partitions(a, perm[a])
    assert (same.changed, same.ari, same.ids_a, same.ids_b) == (0, 1.0, 6, 6)
    b = a.copy()
    b[:2, :5] = 77  # 10 elements move to a new id
    changed = compare_partitions(b, a)
    assert changed.changed == 10 and changed.changed_fraction == pytest.approx(10 / a.size)
    assert changed.ari == pytest.approx(ari_reference(b, a), abs=1e-12)
    assert changed.ari < 1.0
    merged = np.where(a == 5, 4, a)  # two ids merged: one of them is left unmatched
    two = compare_partitions(merged, a)
    assert two.changed == min(np.sum(a == 5), np.sum(a == 4))
    assert two.ari == pytest.approx(ari_reference(merged, a), abs=1e-12)
    random = rng.integers(0, 9, size=400)
    other = rng.integers(0, 4, size=400)
    assert compare_partitions(random, other).ari == pytest.approx(
        ari_reference(random, other), abs=1e-12
    )


def test_partition_and_pose_tolerance_parsing() -> None:
    assert parse_tolerance("/cluster/image=partition") == ("/cluster/image", PartitionTolerance())
    assert parse_tolerance("/x=partition:0.99") == ("/x", PartitionTolerance(0.99, 1.0))
    assert parse_tolerance("/x=partition:0.9,0.01") == ("/x", PartitionTolerance(0.9, 0.01))
    key, pose = parse_tolerance("/slam/pose=pose:0.001,0.1deg")
    assert key == "/slam/pose" and pose.translation_m == 0.001
    assert pose.rotation_rad == pytest.approx(math.radians(0.1))
    assert parse_tolerance("/p=pose:0.5,0.2rad")[1] == PoseTolerance(0.5, 0.2)
    assert parse_tolerance("/p=pose:0.5")[1] == PoseTolerance(0.5, 0.0)
    assert parse_tolerance("/a.b=1e-6,0")[1] == Tolerance(1e-6, 0.0)
    for bad in ("/x=partition:", "/x=partition:2", "/x=pose:", "/x=pose:a", "/x=pose:1,2,3"):
        with pytest.raises(ConfigError, match="invalid --tol"):
            parse_tolerance(bad)


def test_partition_mode_on_messages_and_id_arrays() -> None:
    a = np.zeros((6, 8), np.uint16)
    a[:, 4:] = 3
    renumbered = np.where(a == 3, 9, 5).astype(np.uint16)
    options = DiffOptions(tolerances={"/cluster/image": PartitionTolerance()})
    img_a, img_b = pack_image(a, "16UC1", 0), pack_image(renumbered, "16UC1", 0)
    assert compare_messages("/cluster/image", img_a, img_b)[0].field == "data"
    assert compare_messages("/cluster/image", img_a, img_b, options) == []
    moved = renumbered.copy()
    moved[0, 0] = 9
    (diff,) = compare_messages("/cluster/image", pack_image(moved, "16UC1", 0), img_a, options)
    assert diff.count == 1 and diff.total == 48 and "ARI" in diff.reason
    assert diff.measures["changed_fraction"] == pytest.approx(1 / 48)
    assign_a = ClusterAssignments(
        labels=pack_array(np.array([1, 2, 3, 4], np.uint32)),
        clusters=pack_array(np.array([1, 1, 2, 2], np.uint32)),
        n_clusters=2,
    )
    assign_b = ClusterAssignments(
        labels=pack_array(np.array([1, 2, 3, 4], np.uint32)),
        clusters=pack_array(np.array([8, 8, 5, 5], np.uint32)),
        n_clusters=2,
    )
    aware = DiffOptions(tolerances={"/cluster/assignments": PartitionTolerance()})
    assert compare_messages("/cluster/assignments", assign_a, assign_b)
    assert compare_messages("/cluster/assignments", assign_a, assign_b, aware) == []


# -- poses -------------------------------------------------------------------------------------


def _rotation_z(angle: float) -> list[float]:
    return [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)]


def test_pose_error_against_rotation_matrices() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    for _ in range(5):
        qa, qb = Rotation.random(random_state=rng), Rotation.random(random_state=rng)
        ta, tb = rng.normal(size=3), rng.normal(size=3)
        dt, dr = pose_error(ta, qa.as_quat(), tb, qb.as_quat())
        relative = qa.as_matrix().T @ qb.as_matrix()
        angle = math.acos(np.clip((np.trace(relative) - 1) / 2, -1, 1))
        assert dt == pytest.approx(np.linalg.norm(ta - tb))
        assert dr == pytest.approx(angle, abs=1e-9)
    q = _rotation_z(0.3)
    assert pose_error([0, 0, 0], q, [0, 0, 0], [-x for x in q])[1] == pytest.approx(0, abs=1e-12)


# -- recordings: the golden pipeline recording, edited -----------------------------------------


def _permuted(frame: int) -> np.ndarray:
    """A bijection of uint16 ids, different per frame (0 moves too)."""
    return np.random.default_rng(frame).permutation(1 << 16).astype(np.uint16)


def _renumber(topic: str, frame: int, data: bytes) -> bytes:
    if topic in LABEL_IMAGES:
        msg = RawImage.FromString(data)
        ids = unpack_image(msg)
        msg.data = _permuted(frame)[ids].astype("<u2").tobytes()
        return msg.SerializeToString()
    if topic == "/cluster/assignments":
        msg = ClusterAssignments.FromString(data)
        clusters = unpack_array(msg.clusters)
        msg.clusters.CopyFrom(pack_array(_permuted(frame)[clusters].astype(clusters.dtype)))
        return msg.SerializeToString()
    return data


def _change_cluster_image(topic: str, frame: int, data: bytes) -> bytes:
    if topic != "/cluster/image" or frame != CHANGED_FRAME:
        return data
    msg = RawImage.FromString(data)
    ids = unpack_image(msg).copy()
    ids.reshape(-1)[:CHANGED_PIXELS] = 65000  # an id the frame does not use
    msg.data = ids.astype("<u2").tobytes()
    return msg.SerializeToString()


POSE_SHIFT_M = 0.0005
POSE_TURN_DEG = 0.05


def _move_pose(topic: str, frame: int, data: bytes) -> bytes:
    if topic != "/slam/pose" or frame != 1:
        return data
    msg = FrameTransform.FromString(data)
    msg.translation.x += POSE_SHIFT_M
    q = np.array([msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w])
    turn = np.array(_rotation_z(math.radians(POSE_TURN_DEG)))
    x1, y1, z1, w1 = q
    x2, y2, z2, w2 = turn
    msg.rotation.x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    msg.rotation.y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    msg.rotation.z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    msg.rotation.w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    return msg.SerializeToString()


@pytest.fixture(scope="module")
def edited(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if not GOLDEN.is_file():
        pytest.skip("tests/goldens/pipeline.mcap is missing")
    folder = tmp_path_factory.mktemp("labels")
    return {
        "golden": GOLDEN,
        "renumbered": rewrite(GOLDEN, folder / "renumbered.mcap", payload=_renumber),
        "changed": rewrite(GOLDEN, folder / "changed.mcap", payload=_change_cluster_image),
        "moved": rewrite(GOLDEN, folder / "moved.mcap", payload=_move_pose),
    }


def _cli(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


PARTITION_TOLS = [
    arg
    for topic in (*LABEL_IMAGES, "/cluster/assignments")
    for arg in ("--tol", f"{topic}=partition")
]


def test_renumbered_recording_passes_only_with_partition_tolerances(edited, capsys) -> None:
    code, out, _ = _cli(capsys, "diff", edited["renumbered"], edited["golden"])
    assert code == 1 and "first divergence" in out
    code, out, _ = _cli(
        capsys, "diff", edited["renumbered"], edited["golden"], *PARTITION_TOLS, "--json"
    )
    report = json.loads(out)
    assert code == 0 and report["equal"], out
    aware = {c["topic"]: c for c in report["channels"] if c["mode"]}
    assert set(aware) == {*LABEL_IMAGES, "/cluster/assignments"}
    assert all(c["measures"] == {"ari": 1.0, "changed_fraction": 0.0} for c in aware.values())


def test_changed_partition_fails_with_its_fraction_and_ari(edited, capsys) -> None:
    with_tol = ("--tol", "/cluster/image=partition")
    code, out, _ = _cli(capsys, "diff", edited["changed"], edited["golden"], *with_tol, "--json")
    report = json.loads(out)
    first = report["first_divergence"]
    assert code == 1 and (first["frame"], first["channel"]) == (CHANGED_FRAME, "/cluster/image")
    golden_ids = _image(edited["golden"], "/cluster/image", CHANGED_FRAME)
    changed_ids = _image(edited["changed"], "/cluster/image", CHANGED_FRAME)
    assert first["count"] == CHANGED_PIXELS and first["total"] == golden_ids.size
    assert first["measures"]["changed_fraction"] == pytest.approx(CHANGED_PIXELS / golden_ids.size)
    reference = ari_reference(changed_ids, golden_ids)
    assert first["measures"]["ari"] == pytest.approx(reference, abs=1e-9)
    loose = f"/cluster/image=partition:{reference - 1e-6}"
    assert _cli(capsys, "diff", edited["changed"], edited["golden"], "--tol", loose)[0] == 0
    strict = f"/cluster/image=partition:{reference - 1e-6},{CHANGED_PIXELS / golden_ids.size / 2}"
    code, text, _ = _cli(capsys, "diff", edited["changed"], edited["golden"], "--tol", strict)
    assert code == 1 and "partition differs" in text and "ARI" in text


def _image(path: Path, topic: str, frame: int) -> np.ndarray:
    from inseg_log.replayer.reader import Recording

    with Recording.open(path) as rec:
        (msg,) = [m for m in rec.messages([topic]) if m.frame == frame]
        return np.array(unpack_image(msg.message))


def test_pose_tolerance_in_metres_and_degrees(edited, capsys) -> None:
    a, b = edited["moved"], edited["golden"]
    assert _cli(capsys, "diff", a, b)[0] == 1
    assert _cli(capsys, "diff", a, b, "--tol", "/slam/pose=pose:0.001,0.1deg")[0] == 0
    code, out, _ = _cli(capsys, "diff", a, b, "--tol", "/slam/pose=pose:0.0001,0.1deg", "--json")
    measures = json.loads(out)["first_divergence"]["measures"]
    assert code == 1
    assert measures["translation_m"] == pytest.approx(POSE_SHIFT_M, rel=1e-6)
    assert measures["rotation_deg"] == pytest.approx(POSE_TURN_DEG, rel=1e-4)
    assert _cli(capsys, "diff", a, b, "--tol", "/slam/pose=pose:0.001,0.01deg")[0] == 1


class DepthBands(Stage):
    """Label image: 0.5 m depth bands numbered from 1 (a stand-in for a segmentation)."""

    name = "bands"
    config_model = MeanConfig
    inputs = (DEPTH,)
    outputs = (Channel("/test/bands", RawImage),)

    def step(self, frame: FrameContext, inputs: Mapping[str, Any]) -> dict[str, Any]:
        bands = (np.floor(depth_of(inputs) * 2) + 1).astype(np.uint16)
        return {"/test/bands": pack_image(bands, "16UC1", frame.stamp_ns)}


def _bands_renumbered(topic: str, frame: int, data: bytes) -> bytes:
    if topic != "/test/bands":
        return data
    msg = RawImage.FromString(data)
    msg.data = _permuted(frame)[unpack_image(msg)].astype("<u2").tobytes()
    return msg.SerializeToString()


def test_golden_fixture_takes_label_aware_tolerances(request, tmp_path: Path) -> None:
    """A golden whose label ids were renumbered: its replay (the original ids) fails bit for
    bit and passes as a partition."""
    from inseg_log.config import build_config, pipeline_config_model
    from inseg_log.recorder.record import Recorder
    from inseg_log.replayer.pytest_plugin import GoldenReplay

    table = (DepthBands,)
    config = build_config(model=pipeline_config_model(table))
    folder = tmp_path / "goldens"
    folder.mkdir()
    original = tmp_path / "original.mcap"
    Recorder(TinySource(4), config, original, stage_classes=table, command="t").run_all()
    rewrite(original, folder / "ids.mcap", payload=_bands_renumbered)
    fixture = GoldenReplay(request.config, tmp_path)
    fixture.folder, fixture.updating = folder, False
    report = fixture("ids", "bands", tol=["/test/bands=partition"], stage_classes=table)
    assert report.equal
    (aware,) = [c for c in report.channels if c.mode]
    assert aware.topic == "/test/bands" and aware.frames == 4
    assert aware.measures == {"ari": 1.0, "changed_fraction": 0.0}
    with pytest.raises(pytest.fail.Exception, match="diverges"):
        fixture("ids", "bands", stage_classes=table)


# -- foreign files: no frame index -------------------------------------------------------------


def _foreign(path: Path, values: list[float], extra: bool = False) -> Path:
    """A plain mcap-protobuf file: no metadata, every sequence number 0, two channels."""
    with open(path, "wb") as stream:
        writer = ProtobufWriter(stream)
        for n, value in enumerate(values):
            t = 1_000_000_000 + n * 33_000_000
            pose = FrameTransform(parent_frame_id="world", child_frame_id="cam")
            pose.translation.x = value
            writer.write_message("/tf", pose, log_time=t, publish_time=t)
            image = pack_image(np.full((2, 3), n, np.uint16), "16UC1", t)
            writer.write_message("/img", image, log_time=t, publish_time=t)
        if extra:
            t = 1_000_000_000 + len(values) * 33_000_000
            writer.write_message("/tf", FrameTransform(), log_time=t, publish_time=t)
        writer.finish()
    return path


def test_foreign_files_compare_every_message_in_log_time_order(tmp_path: Path, capsys) -> None:
    a = _foreign(tmp_path / "a.mcap", [0.0, 1.0, 2.0, 3.0])
    same = _foreign(tmp_path / "same.mcap", [0.0, 1.0, 2.0, 3.0])
    third = _foreign(tmp_path / "third.mcap", [0.0, 1.0, 2.5, 3.0])
    longer = _foreign(tmp_path / "longer.mcap", [0.0, 1.0, 2.0, 3.0], extra=True)
    report = diff_recordings(a, same)
    assert report.equal and report.matched_by == "message"
    assert {c.topic: c.frames for c in report.channels} == {"/tf": 4, "/img": 4}
    report = diff_recordings(third, a)
    assert not report.equal
    assert (report.first.channel, report.first.frame) == ("/tf", 2)
    assert report.first.field == "translation.x"
    assert report.first.log_time_ns == 1_000_000_000 + 2 * 33_000_000
    assert {c.topic: c.frames_differing for c in report.channels} == {"/tf": 1, "/img": 0}
    report = diff_recordings(a, longer)
    assert (report.first.reason, report.first.frame) == ("message in B only", 4)
    code, out, _ = _cli(capsys, "diff", third, a)
    assert code == 1 and "no frame index" in out and "first divergence: message 2" in out
    code, _, err = _cli(capsys, "diff", third, a, "--frames", "0:2")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "frame index" in err
