"""Tests for the NYU Depth v2 / SUN RGB-D / ScanNet readers (inseg_log.sources.labelled).

Every fixture is a tiny file set written here in the dataset's published layout; nothing needs
the real data sets. The class-map expectations are written out by class name from the published
tables (NYU raw names, NYU40, the 13 classes of inseg_log.classes), not read from the package.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from scipy.io import savemat

from inseg_log.classes import CLASS_ID
from inseg_log.errors import InputError
from inseg_log.sources.datasets import SevenScenesSequence
from inseg_log.sources.errors import SourceError
from inseg_log.sources.labelled import (
    NYU_INTRINSICS,
    NyuV2Labelled,
    SunRgbdFrames,
    decode_sun_depth,
    nyu40_to_13,
    nyu894_to_40,
)
from inseg_log.sources.spec import open_source

NYU8 = Path(__file__).resolve().parents[1].parent / "shared/data/nyuv2-test-8"

# Raw NYU Depth v2 class ids (index in the labelled .mat's ``names``), their NYU40 class and our
# 13-class name: from the NYU name list, Gupta et al.'s 40 classes and the 13-class table.
RAW_KNOWN = {
    21: ("wall", 1, "wall"),
    11: ("floor", 2, "floor"),
    3: ("cabinet", 3, "furniture"),
    157: ("bed", 4, "bed"),
    5: ("chair", 5, "chair"),
    83: ("sofa", 6, "sofa"),
    19: ("table", 7, "table"),
    28: ("door", 8, "wall"),
    59: ("window", 9, "window"),
    88: ("bookshelf", 10, "furniture"),
    64: ("picture", 11, "picture"),
    80: ("blinds", 13, "window"),
    36: ("desk", 14, "table"),
    4: ("ceiling", 22, "ceiling"),
    85: ("books", 23, "books"),
    172: ("television", 25, "tv"),
    119: ("pillow", 18, "objects"),
    1: ("book", 40, "objects"),
    331: ("person", 31, "objects"),
}


def _mat_userblock(path: Path) -> h5py.File:
    """An HDF5 file with the 512-byte MATLAB v7.3 header block, as MATLAB writes it."""
    f = h5py.File(path, "w", userblock_size=512)
    return f


def _finish_matlab_header(path: Path) -> None:
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 ."
    with path.open("r+b") as handle:
        handle.write(header.ljust(116, b" "))


def write_nyu_mat(path: Path, colors: np.ndarray, depths: np.ndarray, labels: np.ndarray) -> None:
    """Write (N, H, W, 3) colours, (N, H, W) depths (m) and raw labels as MATLAB v7.3 would:
    column-major, so the HDF5 datasets have the axes reversed per frame."""
    with _mat_userblock(path) as f:
        f["images"] = colors.transpose(0, 3, 2, 1)  # (N, 3, W, H)
        f["depths"] = depths.transpose(0, 2, 1).astype(np.float32)
        f["labels"] = labels.transpose(0, 2, 1).astype(np.uint16)
        f["instances"] = np.zeros_like(f["labels"])
        raw = f["depths"][()].copy()
        raw[:, ::3] = 0  # the sensor's holes
        f["rawDepths"] = raw
    _finish_matlab_header(path)


@pytest.fixture
def nyu_mat(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    n, h, w = 4, 24, 32
    colors = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    depths = rng.uniform(0.5, 9.0, (n, h, w)).astype(np.float32)
    raw_ids = np.array([0, *RAW_KNOWN])
    labels = raw_ids[rng.integers(0, raw_ids.size, (n, h, w))]
    path = tmp_path / "nyu_depth_v2_labeled.mat"
    write_nyu_mat(path, colors, depths, labels)
    # MATLAB v5 like the published splits.mat: 1-based column vectors of doubles
    savemat(tmp_path / "splits.mat", {"trainNdxs": np.array([[1.0], [3.0]]),
                                      "testNdxs": np.array([[4.0], [2.0]])})
    return path, colors, depths, labels


def expected_13(raw: np.ndarray) -> np.ndarray:
    out = np.zeros(raw.shape, np.uint16)
    for raw_id, (_, _, name) in RAW_KNOWN.items():
        out[raw == raw_id] = CLASS_ID[name]
    return out


def test_class_maps_on_known_ids() -> None:
    to40, to13 = nyu894_to_40(), nyu40_to_13()
    assert to40.shape == (895,) and to13.shape == (41,)
    assert to40[0] == 0 and to13[0] == 0
    for raw_id, (_, nyu40, name) in RAW_KNOWN.items():
        assert to40[raw_id] == nyu40, raw_id
        assert to13[nyu40] == CLASS_ID[name], raw_id
    assert set(np.unique(to40[1:])) == set(range(1, 41))  # every NYU40 class is reached
    assert set(np.unique(to13[1:])) == set(range(1, 14))  # and every one of the 13


def test_nyu_reads_every_field(nyu_mat) -> None:
    path, colors, depths, labels = nyu_mat
    source = NyuV2Labelled(path, width=32, height=24)
    assert len(source) == 4
    assert source.intrinsics.width == 32 and source.intrinsics.height == 24
    assert source.intrinsics.fx == pytest.approx(NYU_INTRINSICS.fx * 32 / 640)
    for i, frame in enumerate(source):
        assert frame.index == i and frame.extras["nyu_index"] == i + 1
        np.testing.assert_array_equal(frame.color, colors[i])
        np.testing.assert_array_equal(frame.depth, depths[i])
        assert frame.gt_class.dtype == np.uint16
        np.testing.assert_array_equal(frame.gt_class, expected_13(labels[i]))
        assert frame.gt_pose is None
    stamps = [f.timestamp_ns for f in source]
    assert all(b > a for a, b in itertools.pairwise(stamps))


def test_nyu_split_and_resize(nyu_mat) -> None:
    path, _, _, labels = nyu_mat
    test = NyuV2Labelled(path, width=16, height=12, split="test")
    assert [f.extras["nyu_index"] for f in test] == [2, 4]
    frame = test.frame(1)
    assert frame.color.shape == (12, 16, 3) and frame.gt_class.shape == (12, 16)
    # nearest-neighbour labels: every output id is an id of the full-size frame
    assert set(np.unique(frame.gt_class)) <= set(np.unique(expected_13(labels[3])))
    raw = NyuV2Labelled(path, width=32, height=24, depth="raw").frame(1)
    expected = nyu_mat[2][1].copy()
    expected[:, ::3] = 0  # rawDepths[:, ::3] is (N, W, H): every third image column
    np.testing.assert_array_equal(raw.depth, expected)
    train = open_source(f"nyuv2:{path},split=train", width=16, height=12)
    assert [f.extras["nyu_index"] for f in train] == [1, 3]
    assert train.describe()["split"] == "train"


def test_nyu_label_sets_40_and_13(tmp_path: Path) -> None:
    labels = np.array([[[0, 1, 22, 25], [40, 9, 4, 23], [5, 6, 7, 11]]])  # NYU40 ids
    colors = np.zeros((1, 3, 4, 3), np.uint8)
    path = tmp_path / "nyu40.mat"
    write_nyu_mat(path, colors, np.ones((1, 3, 4)), labels)
    frame = NyuV2Labelled(path, 4, 3, classes=40).frame(0)
    names = [["unknown", "wall", "ceiling", "tv"], ["objects", "window", "bed", "books"],
             ["chair", "sofa", "table", "picture"]]
    np.testing.assert_array_equal(frame.gt_class, [[CLASS_ID[n] for n in r] for r in names])
    with pytest.raises(SourceError, match="label id 40 is not a NYU 13-class"):
        NyuV2Labelled(path, 4, 3, classes=13).frame(0)


def test_nyu_errors_are_one_line(nyu_mat, tmp_path: Path) -> None:
    path = nyu_mat[0]
    not_hdf5 = tmp_path / "v5.mat"
    savemat(not_hdf5, {"images": np.zeros((2, 2))})
    cases = [
        (f"nyuv2:{tmp_path / 'absent.mat'}", "does not exist"),
        (f"nyuv2:{not_hdf5}", "not a MATLAB v7.3"),
        (f"nyuv2:{path},split=test,splits={tmp_path / 'none.mat'}", "split file"),
        (f"nyuv2:{path},split=val", "split must be"),
    ]
    partial = tmp_path / "partial.mat"
    with h5py.File(partial, "w") as f:
        f["images"] = np.zeros((1, 3, 4, 3), np.uint8)
        f["depths"] = np.zeros((1, 4, 3), np.float32)
    cases.append((f"nyuv2:{partial}", "missing dataset 'labels'"))
    bad_shape = tmp_path / "shape.mat"
    with h5py.File(bad_shape, "w") as f:
        f["images"] = np.zeros((1, 3, 4, 3), np.uint8)
        f["depths"] = np.zeros((1, 4, 3), np.float32)
        f["labels"] = np.zeros((2, 4, 3), np.uint16)
    cases.append((f"nyuv2:{bad_shape}", "labels has shape"))
    bad_split = tmp_path / "bad_splits.mat"
    savemat(bad_split, {"trainNdxs": np.array([[1.0]])})
    cases.append((f"nyuv2:{path},split=test,splits={bad_split}", "missing variable testNdxs"))
    for spec, message in cases:
        with pytest.raises(InputError, match=message) as info:
            open_source(spec)
        assert "\n" not in str(info.value)
    high = tmp_path / "high.mat"
    write_nyu_mat(high, np.zeros((1, 3, 4, 3), np.uint8), np.ones((1, 3, 4)),
                  np.full((1, 3, 4), 895))
    with pytest.raises(SourceError, match="label id 895 is not a NYU 894-class"):
        NyuV2Labelled(high, 4, 3).frame(0)


# --------------------------------------------------------------------------- SUN RGB-D


def encode_sun_depth(mm: np.ndarray) -> np.ndarray:
    """The inverse of SUN RGB-D's bit rotation: raw = (mm << 3 | mm >> 13) & 0xFFFF."""
    mm = mm.astype(np.uint32)
    return (((mm << 3) | (mm >> 13)) & 0xFFFF).astype(np.uint16)


def write_sun_frame(
    folder: Path, size: tuple[int, int], k: tuple[float, float, float, float], seed: int,
    labels: np.ndarray | None = None, bfx: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    rng = np.random.default_rng(seed)
    (folder / "image").mkdir(parents=True)
    color = np.zeros((h, w, 3), np.uint8)
    color[:, : w // 2] = (200, 40, 10)
    color[:, w // 2 :] = (20, 90, 240)
    cv2.imwrite(str(folder / "image" / f"{folder.name}.jpg"), color[..., ::-1])
    mm = rng.integers(300, 7000, (h, w)).astype(np.uint16)
    mm[0, 0] = 0
    depth_dir = folder / ("depth_bfx" if bfx else "depth")
    depth_dir.mkdir()
    cv2.imwrite(str(depth_dir / f"{folder.name}.png"), encode_sun_depth(mm))
    fx, fy, cx, cy = k
    (folder / "intrinsics.txt").write_text(f"{fx} 0 {cx}\n0 {fy} {cy}\n0 0 1\n")
    if labels is not None:
        (folder / "label37").mkdir()
        cv2.imwrite(str(folder / "label37" / "seg.png"), labels.astype(np.uint16))
    return color, mm


def test_sun_depth_bit_rotation() -> None:
    mm = np.array([[0, 1, 1000, 8000, 8001, 65535 >> 3]], np.uint16)
    metres = decode_sun_depth(encode_sun_depth(mm))
    np.testing.assert_allclose(metres, [[0, 0.001, 1.0, 8.0, 0.0, 0.0]], atol=1e-6)


def test_sun_reads_frames_labels_and_intrinsics(tmp_path: Path) -> None:
    root = tmp_path / "SUNRGBD"
    sun37 = np.array([[0, 1, 4, 22], [25, 37, 5, 11]])  # seg37list ids (NYU40 1..37)
    names = [["unknown", "wall", "bed", "ceiling"], ["tv", "objects", "chair", "picture"]]
    labels = np.kron(sun37, np.ones((6, 8), int))  # 32x12 image
    _, mm0 = write_sun_frame(root / "kv1" / "NYU0001", (32, 12), (30.0, 31.0, 15.5, 5.5), 0, labels)
    source = SunRgbdFrames(root / "kv1" / "NYU0001", width=32, height=12)
    assert len(source) == 1
    frame = source.frame(0)
    np.testing.assert_allclose(frame.depth, np.where(mm0 > 8000, 0, mm0) / 1000.0, atol=1e-6)
    expected = np.kron([[CLASS_ID[n] for n in r] for r in names], np.ones((6, 8), int))
    np.testing.assert_array_equal(frame.gt_class, expected)
    k = frame.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (30.0, 31.0, 15.5, 5.5, 32, 12)
    independent = cv2.cvtColor(cv2.imread(str(root / "kv1/NYU0001/image/NYU0001.jpg")),
                               cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(frame.color, independent)
    # a root with frames of two sizes: each gets its own intrinsics at the processing size
    write_sun_frame(root / "kv2" / "A", (40, 30), (40.0, 40.0, 19.5, 14.5), 1,
                    np.ones((30, 40), int))
    both = open_source(f"sunrgbd:{root}", width=20, height=15)
    assert len(both) == 2 and both.describe()["has_class_labels"]
    frames = list(both)
    assert [f.extras["frame_folder"] for f in frames] == ["NYU0001", "A"]
    assert frames[1].intrinsics.fx == pytest.approx(20.0)
    assert frames[0].intrinsics.fx == pytest.approx(30.0 * 20 / 32)
    assert all(f.color.shape == (15, 20, 3) for f in frames)
    np.testing.assert_array_equal(frames[1].gt_class, CLASS_ID["wall"])


def test_sun_depth_folder_choice_and_errors(tmp_path: Path) -> None:
    _, mm = write_sun_frame(tmp_path / "raw_only", (8, 6), (5, 5, 3.5, 2.5), 2, bfx=False)
    frame = SunRgbdFrames(tmp_path / "raw_only", 8, 6).frame(0)
    np.testing.assert_allclose(frame.depth, mm / 1000.0, atol=1e-6)
    assert frame.gt_class is None
    cases = []
    bad = tmp_path / "no_k"
    write_sun_frame(bad, (8, 6), (5, 5, 3.5, 2.5), 3)
    (bad / "intrinsics.txt").unlink()
    cases.append((f"sunrgbd:{bad}", "missing file intrinsics.txt"))
    no_depth = tmp_path / "no_depth"
    write_sun_frame(no_depth, (8, 6), (5, 5, 3.5, 2.5), 4)
    cases.append((f"sunrgbd:{no_depth},depth=raw", "missing folder depth/"))
    cases.append((f"sunrgbd:{tmp_path / 'empty_dir'}", "does not exist"))
    (tmp_path / "plain").mkdir()
    cases.append((f"sunrgbd:{tmp_path / 'plain'}", "no SUN RGB-D frame folder"))
    mixed = tmp_path / "mixed"
    write_sun_frame(mixed / "a", (8, 6), (5, 5, 3.5, 2.5), 5, np.ones((6, 8), int))
    write_sun_frame(mixed / "b", (8, 6), (5, 5, 3.5, 2.5), 6)
    cases.append((f"sunrgbd:{mixed}", "missing folder label37/"))
    for spec, message in cases:
        with pytest.raises(InputError, match=message) as info:
            open_source(spec)
        assert "\n" not in str(info.value)
    high = tmp_path / "high"
    write_sun_frame(high, (8, 6), (5, 5, 3.5, 2.5), 7, np.full((6, 8), 38))
    with pytest.raises(SourceError, match="label id 38 is not a SUN RGB-D 37-class"):
        SunRgbdFrames(high, 8, 6).frame(0)


# --------------------------------------------------------------------------- ScanNet

# the columns of the published scannetv2-labels.combined.tsv
TSV_HEADER = ("id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\t"
              "eigen13class\tModelNet40\tModelNet10\tShapeNetCore55\tsynsetoffset\twnsynsetid\t"
              "wnsynsetkey\tmpcat40\tmpcat40index\n")
# (ScanNet id, category, nyu40id, expected 13-class name)
TSV_ROWS = [(1, "wall", 1, "wall"), (2, "chair", 5, "chair"), (3, "floor", 2, "floor"),
            (7, "door", 8, "wall"), (40, "ceiling", 22, "ceiling"), (57, "tv", 25, "tv"),
            (1163, "stuffed animal", 40, "objects"), (99, "unmapped thing", 0, "unknown")]


def write_scannet_scene(root: Path, frames: int = 3, labels: bool = True) -> Path:
    scene = root / "scene0000_00"
    for name in ("color", "depth", "pose", "intrinsic") + (("label-filt",) if labels else ()):
        (scene / name).mkdir(parents=True)
    (scene / "intrinsic" / "intrinsic_depth.txt").write_text(
        "20 0 9.5 0\n0 21 7.5 0\n0 0 1 0\n0 0 0 1\n")
    (scene / "intrinsic" / "intrinsic_color.txt").write_text(
        "40 0 19.5 0\n0 42 15.5 0\n0 0 1 0\n0 0 0 1\n")
    ids = np.array([r[0] for r in TSV_ROWS] + [0] * 4).reshape(3, 4)
    for k in range(frames):
        color = np.full((30, 40, 3), (10 * k, 100, 200), np.uint8)
        cv2.imwrite(str(scene / "color" / f"{k}.jpg"), color[..., ::-1])
        depth = np.full((15, 20), 1000 + 100 * k, np.uint16)
        depth[0, :] = 0
        cv2.imwrite(str(scene / "depth" / f"{k}.png"), depth)
        pose = np.eye(4)
        pose[:3, 3] = (k, 0, 0)
        text = "\n".join(" ".join(str(v) for v in row) for row in pose)
        if k == 1:
            text = "\n".join(["-inf -inf -inf -inf"] * 4)
        (scene / "pose" / f"{k}.txt").write_text(text)
        if labels:
            cv2.imwrite(str(scene / "label-filt" / f"{k}.png"),
                        np.kron(ids, np.ones((10, 10), int)).astype(np.uint16))
    (root / "scannetv2-labels.combined.tsv").write_text(TSV_HEADER + "".join(
        f"{i}\t{c}\t{c}\t1\t{n}\t0\t{c}\t{c}\t{c}\t\t\t\t\tn0\t{c}.n.01\t{c}\t0\n"
        for i, c, n, _ in TSV_ROWS))
    return scene


def test_scannet_reads_frames_poses_and_labels(tmp_path: Path) -> None:
    scene = write_scannet_scene(tmp_path)
    source = open_source(f"scannet:{scene}", width=20, height=15)
    assert len(source) == 3
    k = source.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (20, 21, 9.5, 7.5, 20, 15)
    frames = list(source)
    np.testing.assert_allclose(frames[2].depth[1:], 1.2, atol=1e-6)
    assert np.all(frames[2].depth[0] == 0)
    assert frames[1].gt_pose is None
    np.testing.assert_allclose(frames[2].gt_pose[:3, 3], (2, 0, 0))
    assert frames[0].color.shape == (15, 20, 3)
    np.testing.assert_allclose(frames[1].color[7, 10], (10, 100, 200), atol=3)  # jpeg
    names = [r[3] for r in TSV_ROWS] + ["unknown"] * 4
    expected = np.kron(np.array([CLASS_ID[n] for n in names]).reshape(3, 4), np.ones((5, 5)))
    np.testing.assert_array_equal(frames[0].gt_class, expected)
    assert [f.timestamp_ns for f in frames] == [0, 33_333_333, 66_666_666]
    stepped = open_source(f"scannet:{scene},step=2", width=20, height=15)
    assert len(stepped) == 2 and stepped.frame(1).timestamp_ns == 2 * 33_333_333


def test_scannet_partial_layouts_fail_in_one_line(tmp_path: Path) -> None:
    scene = write_scannet_scene(tmp_path / "a")
    (scene / "depth" / "2.png").unlink()
    no_tsv = write_scannet_scene(tmp_path / "b")
    (tmp_path / "b" / "scannetv2-labels.combined.tsv").unlink()
    no_pose = write_scannet_scene(tmp_path / "c")
    for f in (no_pose / "pose").iterdir():
        f.unlink()
    (no_pose / "pose").rmdir()
    bad_tsv = write_scannet_scene(tmp_path / "d")
    (tmp_path / "d" / "scannetv2-labels.combined.tsv").write_text("id\tname\n1\twall\n")
    cases = [
        (scene, "missing file depth/2.png"),
        (no_tsv, "needs scannetv2-labels.combined.tsv"),
        (no_pose, "missing folder pose/"),
        (bad_tsv, "columns 'id' and 'nyu40id'"),
    ]
    for folder, message in cases:
        with pytest.raises(InputError, match=message) as info:
            open_source(f"scannet:{folder}")
        assert "\n" not in str(info.value)
    unlabelled = write_scannet_scene(tmp_path / "e", frames=1, labels=False)
    assert open_source(f"scannet:{unlabelled}").frame(0).gt_class is None


# --------------------------------------------------------------------------- the 8 real frames


@pytest.mark.skipif(not NYU8.is_dir(), reason="../shared/data/nyuv2-test-8 not present")
def test_real_nyu_frames_take_the_same_13_class_path(tmp_path: Path) -> None:
    """The 8 real frames (7-Scenes layout, 13-class .class.png) and the same frames written as a
    NYU labelled .mat with raw ids yield the same Frame: colour, depth, intrinsics and
    ``gt_class`` (what ``/gt/class`` and the training targets are made from)."""
    folders = sorted(NYU8.glob("nyu-*"))[:2]
    sequences = [SevenScenesSequence(f, 80, 60) for f in folders]
    # one raw NYU id per 13-class id, from the published names (RAW_KNOWN)
    raw_for = {0: 0}
    for raw_id, (_, _, name) in RAW_KNOWN.items():
        raw_for.setdefault(CLASS_ID[name], raw_id)
    native = [SevenScenesSequence(f, 640, 480).frame(0) for f in folders]
    to_raw = np.zeros(14, np.int64)
    for cls, raw_id in raw_for.items():
        to_raw[cls] = raw_id
    colors = np.stack([f.color for f in native])
    depths = np.stack([f.depth for f in native])
    labels = np.stack([to_raw[f.gt_class] for f in native])
    path = tmp_path / "nyu8.mat"
    write_nyu_mat(path, colors, depths, labels)
    mat = NyuV2Labelled(path, 80, 60)
    for i, seq in enumerate(sequences):
        a, b = seq.frame(0), mat.frame(i)
        k = seq.intrinsics
        assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx(
            (b.intrinsics.fx, b.intrinsics.fy, b.intrinsics.cx, b.intrinsics.cy), abs=1e-5)
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.gt_class, b.gt_class)
        assert a.gt_class.dtype == b.gt_class.dtype == np.uint16
        assert 0 < a.gt_class.max() <= 13
