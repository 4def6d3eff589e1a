"""Forgiving dataset folders, loudly: order=listed, skip_missing, ./ paths, header-less lists."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from inseg_log.errors import InputError
from inseg_log.sources.datasets import (
    LISTED_FRAME_PERIOD_NS,
    SevenScenesSequence,
    TumRgbdSequence,
)
from inseg_log.sources.errors import SourceError
from inseg_log.sources.spec import open_source

W, H = 16, 12


def _color(k: int) -> np.ndarray:
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = 10 * k + 5  # frame k is recognisable by its red value
    return image


def _write_frame(folder: Path, k: int) -> None:
    assert cv2.imwrite(str(folder / f"rgb/{k}.png"), cv2.cvtColor(_color(k), cv2.COLOR_RGB2BGR))
    assert cv2.imwrite(str(folder / f"depth/{k}.png"), np.full((H, W), 5000 + k, np.uint16))


def _folder(tmp_path: Path, rgb_stamps: list[str], depth_stamps: list[str] | None = None,
            prefix: str = "", header: str = "# timestamp filename") -> Path:  # fmt: skip
    """A TUM-style folder listing frame k at rgb_stamps[k] (files rgb/k.png, depth/k.png)."""
    folder = tmp_path / "dump"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    for k in range(len(rgb_stamps)):
        _write_frame(folder, k)
    depth_stamps = rgb_stamps if depth_stamps is None else depth_stamps
    rgb = [f"{t} {prefix}rgb/{k}.png" for k, t in enumerate(rgb_stamps)]
    depth = [f"{t} {prefix}depth/{k}.png" for k, t in enumerate(depth_stamps)]
    (folder / "rgb.txt").write_text("\n".join(([header] if header else []) + rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(([header] if header else []) + depth) + "\n")
    return folder


def _reds(seq) -> list[int]:
    return [int(frame.color[0, 0, 0]) for frame in seq]


def test_order_listed_for_relative_non_monotonic_stamps(tmp_path: Path) -> None:
    stamps = ["0.000", "0.033", "0.000", "0.016"]  # relative, reset: equal stamps (dump script)
    folder = _folder(tmp_path, stamps)
    with pytest.raises(SourceError) as err:
        TumRgbdSequence(folder, W, H)
    message = str(err.value)
    assert "not strictly increasing" in message and "order=listed" in message
    assert "\n" not in message
    seq = open_source(f"tum:{folder},order=listed", W, H)
    assert seq.describe()["pairing"] == "line by line" and seq.describe()["restamped"] is True
    frames = list(seq)
    assert [int(f.color[0, 0, 0]) for f in frames] == [5, 15, 25, 35]  # the listed order
    assert [f.timestamp_ns for f in frames] == [k * LISTED_FRAME_PERIOD_NS for k in range(4)]
    assert [f.extras["listed_stamp_ns"] for f in frames] == [0, 33_000_000, 0, 16_000_000]
    np.testing.assert_allclose(frames[2].depth, (5000 + 2) / 5000)


def test_time_order_says_when_it_reorders_the_lists(tmp_path: Path, capsys) -> None:
    folder = _folder(tmp_path, ["0.000", "0.033", "0.016"])
    assert _reds(open_source(f"tum:{folder}", W, H)) == [5, 25, 15]  # by time
    err = capsys.readouterr().err
    assert "not the order the lists give" in err and "order=listed" in err
    assert _reds(open_source(f"tum:{folder},order=listed", W, H)) == [5, 15, 25]
    seq = TumRgbdSequence(folder, W, H, order="listed")
    assert seq.restamped  # listed stamps do not increase in the listed order: re-stamped


def test_order_listed_with_unequal_lists_pairs_by_stamp(tmp_path: Path) -> None:
    folder = _folder(tmp_path, ["3.0", "1.0", "2.0"], ["1.004", "2.003", "3.001"])
    depth_txt = folder / "depth.txt"
    depth_txt.write_text(depth_txt.read_text() + "9.0 depth/0.png\n")  # one more depth entry
    seq = TumRgbdSequence(folder, W, H, order="listed")
    assert seq.pairing == "nearest stamp"
    # rgb line order 3.0, 1.0, 2.0; each paired with the depth file listed nearest in time.
    assert _reds(seq) == [5, 15, 25]
    assert [seq.frame(i).depth[0, 0] * 5000 for i in range(3)] == pytest.approx([5002, 5000, 5001])


def test_skip_missing_records_each_frame_and_reason(tmp_path: Path, capsys) -> None:
    folder = _folder(tmp_path, [f"{100 + 0.1 * k:.1f}" for k in range(5)])
    (folder / "depth/1.png").unlink()
    (folder / "rgb/2.png").write_bytes(b"")
    (folder / "rgb/3.png").write_bytes(b"not a png")
    with pytest.raises(SourceError) as err:
        TumRgbdSequence(folder, W, H)
    assert "missing file depth/1.png" in str(err.value) and "skip_missing=true" in str(err.value)
    with pytest.raises(InputError):
        open_source(f"tum:{folder}", W, H)
    seq = open_source(f"tum:{folder},skip_missing=true", W, H)
    assert len(seq) == 2 and _reds(seq) == [5, 45]
    assert [f.index for f in seq] == [0, 4]
    reasons = {s["file"]: s["reason"] for s in seq.describe()["skipped_frames"]}
    assert reasons == {
        "rgb/1.png": "missing file depth/1.png",
        "rgb/2.png": "empty file rgb/2.png",
        "rgb/3.png": "unreadable file (not an image) rgb/3.png",
    }
    note = capsys.readouterr().err.strip().splitlines()
    assert len(note) == 1 and "skipped" in note[0] and "missing file depth/1.png" in note[0]


def test_skip_missing_truncated_and_damaged_files(tmp_path: Path) -> None:
    folder = _folder(tmp_path, ["1.0", "2.0", "3.0", "4.0"])
    data = (folder / "depth/1.png").read_bytes()
    (folder / "depth/1.png").write_bytes(data[: len(data) // 2])  # truncated: seen up front
    data = bytearray((folder / "rgb/2.png").read_bytes())
    data[40:60] = bytes(20)  # damaged inside, complete file: only decoding finds it
    (folder / "rgb/2.png").write_bytes(bytes(data))
    seq = TumRgbdSequence(folder, W, H, skip_missing=True)
    assert seq.skipped == [
        {"what": "frame", "file": "rgb/1.png", "reason": "unreadable file (truncated) depth/1.png"}
    ]
    assert _reds(seq) == [5, 35]
    assert seq.skipped[1]["file"] == "rgb/2.png" and "cannot read color" in seq.skipped[1]["reason"]
    with pytest.raises(SourceError, match="cannot read depth image"):
        _reds(TumRgbdSequence(folder, W, H))


@pytest.mark.parametrize(
    "header", ["", "timestamp filename", "# color images", "timestamp,filename"]
)
def test_dot_slash_paths_and_header_less_lists(tmp_path: Path, header: str) -> None:
    folder = _folder(tmp_path, ["1.0", "2.0"], prefix="./", header=header)
    seq = TumRgbdSequence(folder, W, H)
    assert _reds(seq) == [5, 15]
    assert [f.timestamp_ns for f in seq] == [1_000_000_000, 2_000_000_000]


def test_seven_scenes_skip_missing(tmp_path: Path) -> None:
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.color.png"), _color(k))
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.depth.png"), np.full((H, W), 1000, np.uint16))
    (tmp_path / "frame-000001.depth.png").unlink()
    with pytest.raises(SourceError, match="skip_missing=true"):
        SevenScenesSequence(tmp_path, W, H)
    seq = SevenScenesSequence(tmp_path, W, H, skip_missing=True)
    assert len(seq) == 2 and seq.skipped[0]["reason"] == "missing file frame-000001.depth.png"


def test_skipped_frames_and_reasons_are_in_the_recording(tmp_path: Path) -> None:
    from inseg_log.recorder.record import Recorder
    from inseg_log.replayer.reader import Recording

    from stages_for_tests import TEST_TABLE, make_config

    folder = _folder(tmp_path, ["1.0", "2.0", "3.0"])
    (folder / "rgb/1.png").unlink()
    source = open_source(f"tum:{folder},skip_missing=true", W, H)
    out = tmp_path / "run.mcap"
    Recorder(source, make_config(), out, stage_classes=TEST_TABLE).run_all()
    with Recording.open(out) as rec:
        assert rec.frames == [0, 2]  # frame numbers are the lists' positions
        assert rec.manifest is not None
        described = rec.manifest.source
    assert described["skipped"] == 1
    assert described["skipped_frames"] == [
        {"what": "frame", "file": "rgb/1.png", "reason": "missing file rgb/1.png"}
    ]
