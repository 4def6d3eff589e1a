"""Notes on frames: a run says which frames lost tracking and why (record, replay, info), and
nothing when every frame was fine."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from inseg_log.frame_notes import FrameNotes, frame_ranges, parse_frame_ranges
from inseg_log.schemas.inseg.v1.geometry_pb2 import SlamStatus
from inseg_log.stages.slam import STATUS, SlamStage, reason_kind

from conftest import run_cli

W, H = 160, 120
SIZE = ("--set", f"camera.width={W}", "--set", f"camera.height={H}")
BLACKOUT = (3, 4, 5)  # frames whose depth is all zero


@pytest.mark.parametrize(
    ("frames", "text"),
    [
        ([], ""),
        ([7], "7"),
        ([4, 5, 6, 7, 8], "4-8"),
        ([20, 4, 5, 12, 21, 6, 5], "4-6, 12, 20-21"),
    ],
)
def test_frame_ranges_round_trip(frames: list[int], text: str) -> None:
    assert frame_ranges(frames) == text
    assert parse_frame_ranges(text) == sorted(set(frames))


def test_notes_group_by_text_count_each_frame_once_and_survive_metadata() -> None:
    notes = FrameNotes()
    assert not notes and notes.to_metadata() == {}
    notes.collect(4, {"slam": "tracking lost", "cluster": None})
    notes.collect(5, {"slam": "tracking lost"})
    notes.collect(5, {"slam": "tracking lost"})  # the same frame again (a rewind)
    notes.collect(9, {"good": "no segments"})
    assert notes.items() == [("slam: tracking lost", [4, 5]), ("good: no segments", [9])]
    assert notes.lines() == [
        "slam: tracking lost: 2 frames (4-5)",
        "good: no segments: 1 frame (9)",
    ]
    back = FrameNotes.from_metadata(notes.to_metadata())
    assert back.items() == notes.items()
    assert FrameNotes.from_metadata({"notes": "not json"}).items() == []
    damaged = {"notes": '{"slam: tracking lost": "0-2000000000"}'}  # a hand-edited file
    assert FrameNotes.from_metadata(damaged).items() == []

    kept = FrameNotes()
    kept.keep_stages(back, ["slam"], frames=[5, 6])
    assert kept.items() == [("slam: tracking lost", [5])]


@pytest.mark.parametrize(
    ("reason", "kind"),
    [
        ("too few valid depth pixels (12)", "too few valid depth pixels"),
        ("lost: too few valid depth pixels (0)", "too few valid depth pixels"),
        ("lost: no keyframe verified", "no keyframe verified"),
        ("inlier fraction 0.120 < 0.3", "inlier fraction"),
        ("translation jump 0.512 m", "translation jump"),
        ("", "no reason given"),
    ],
)
def test_reason_kind_drops_the_numbers(reason: str, kind: str) -> None:
    assert reason_kind(reason) == kind


def test_slam_note_says_which_frames_were_not_fused() -> None:
    stage = SlamStage.__new__(SlamStage)  # frame_note reads only the outputs
    ok = SlamStatus(tracking_ok=True, state="tracking")
    rejected = SlamStatus(
        tracking_ok=False, state="tracking", failure_reason="too few valid depth pixels (3)"
    )
    lost = SlamStatus(tracking_ok=False, state="lost", failure_reason="lost: no keyframe verified")
    found = SlamStatus(
        tracking_ok=False, state="relocalised", failure_reason="relocalised (keyframe 2)",
        keyframe=2,
    )
    from_last = SlamStatus(
        tracking_ok=False, state="relocalised", failure_reason="relocalised (keyframe -1)",
        keyframe=-1,
    )
    assert stage.frame_note({STATUS: ok}) is None
    assert stage.frame_note({}) is None
    assert stage.frame_note({STATUS: rejected}) == (
        "tracking rejected, not fused (too few valid depth pixels)"
    )
    assert stage.frame_note({STATUS: lost}) == "tracking lost, not fused (no keyframe verified)"
    at_gt = SlamStatus(tracking_ok=False, state="ground_truth", pose_source="ground_truth",
                       failure_reason="too few valid depth pixels (0)")  # fmt: skip
    assert stage.frame_note({STATUS: at_gt}) == "not fused (too few valid depth pixels)"
    assert stage.frame_note({STATUS: found}) == (
        "re-localised from a keyframe, not fused until verified"
    )
    assert stage.frame_note({STATUS: from_last}) == (
        "re-localised from the last pose, not fused until verified"
    )
    globally = SlamStatus(
        tracking_ok=False, state="relocalised", failure_reason="relocalised (global registration)",
        keyframe=-1,
    )
    assert "whole-map registration" in stage.frame_note({STATUS: globally})
    verifying = SlamStatus(
        tracking_ok=False, state="relocalised", keyframe=-1,
        failure_reason="relocalised, verifying (ICP moved 0.031 m, 1.2 deg)",
    )
    assert stage.frame_note({STATUS: verifying}) == (
        "re-localised, not fused until a tracked frame verifies it"
    )


@pytest.fixture(scope="module")
def blackout_room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An 8-frame synthetic room in the 7-Scenes layout whose depth is zero on BLACKOUT."""
    from inseg_log.sources.sequence_writer import write_sequence
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    folder = tmp_path_factory.mktemp("blackout") / "room"
    write_sequence(SyntheticSource(SyntheticConfig(seed=21, frames=8, width=W, height=H)), folder)
    for frame in BLACKOUT:
        path = folder / f"frame-{frame:06d}.depth.png"
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert depth is not None and depth.any()
        cv2.imwrite(str(path), np.zeros_like(depth))
    return folder


def test_record_replay_and_info_name_the_frames_without_depth(
    blackout_room: Path, tmp_path: Path, unet_checkpoint: str
) -> None:
    out = tmp_path / "run.mcap"
    ckpt = ("--set", f"unet.checkpoint={unet_checkpoint}")
    done = run_cli("record", f"7scenes:{blackout_room}", "-o", str(out), "--no-progress",
                   *SIZE, *ckpt)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "notes on frames:" in done.stdout
    assert "slam: tracking rejected, not fused (too few valid depth pixels)" in done.stdout

    shown = run_cli("info", str(out), "--json")
    assert shown.returncode == 0, shown.stderr
    notes = {k: parse_frame_ranges(v) for k, v in json.loads(shown.stdout)["notes"].items()}
    noted = sorted({f for frames in notes.values() for f in frames})
    # every blacked-out frame is named, and no frame before the blackout is
    assert set(BLACKOUT) <= set(noted) and min(noted) == BLACKOUT[0]
    depthless = [f for k, frames in notes.items() if "valid depth" in k for f in frames]
    assert sorted(depthless) == list(BLACKOUT)
    assert "notes on frames:" in run_cli("info", str(out)).stdout

    # a replay from a later stage keeps SLAM's notes on the frames it writes
    again = tmp_path / "again.mcap"
    done = run_cli("replay", str(out), "--from", "cluster", "--frames", "4:8", "-o", str(again))
    assert done.returncode == 0, done.stderr
    kept = json.loads(run_cli("info", str(again), "--json").stdout)["notes"]
    kept_frames = sorted({f for v in kept.values() for f in parse_frame_ranges(v)})
    assert kept_frames == [f for f in noted if 4 <= f < 8]


def test_a_clean_run_has_no_notes(tmp_path: Path, unet_checkpoint: str) -> None:
    out = tmp_path / "clean.mcap"
    ckpt = ("--set", f"unet.checkpoint={unet_checkpoint}")
    done = run_cli("record", "synthetic:seed=21", "--frames", "3", "-o", str(out),
                   "--no-progress", *SIZE, *ckpt)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "notes on frames" not in done.stdout
    shown = json.loads(run_cli("info", str(out), "--json").stdout)
    assert shown["notes"] == {} and "notes" not in shown["summary"]
