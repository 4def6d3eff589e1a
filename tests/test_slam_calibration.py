"""`bench-slam` frame windows and the held-out depth-scale calibration (issue 17)."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from inseg_log.algorithms.slam import SlamConfig
from inseg_log.cli import main
from inseg_log.replayer.slam_benchmark import calibrate_depth_scale
from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

ROOM = dict(seed=1004, width=160, height=120, noise=False)
SPEC = "synthetic:seed=1004,noise=false"
SIZE = ["--width", "160", "--height", "120"]


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSource(SyntheticConfig(frames=20, **ROOM)))


def test_window_starts_at_its_first_frames_ground_truth(tmp_path):
    out = tmp_path / "w.json"
    args = ["bench-slam", SPEC, "--first", "6", "--frames", "5", "--no-open3d", *SIZE]
    assert main([*args, "--json", str(out)]) == 0
    (seq,) = json.loads(out.read_text())["sequences"]
    assert seq["first_frame"] == 6 and seq["frames"] == 5 and seq["ours"]["frames"] == 5
    assert seq["ours"]["states"] == {"tracking": 5}
    # Unaligned ATE in the GT world frame: the run started at frame 6's GT pose. Frame 0's pose
    # is 6-7 cm away (the room's own trajectory), so a start there could not pass this.
    gt = [f.gt_pose for f in SyntheticSource(SyntheticConfig(frames=11, **ROOM))]
    assert np.linalg.norm(gt[6][:3, 3] - gt[0][:3, 3]) > 0.05
    assert seq["ours"]["ate_unaligned_m"] < 0.01


def test_calibration_recovers_a_known_depth_bias(frames):
    """A sensor that measures 1.05 x the true depth needs depth_scale = 1 / 1.05 = 0.952.

    The estimate also absorbs our tracker's own scale error on these 20 exact-depth 160 x 120
    frames (its unbiased calibration comes out 0.98-0.99; 0.993 on 40 frames): stated
    tolerance 2.5 % absolute, and 0.5 % relative to the same room's unbiased calibration.
    """
    cal = {}
    for bias in (1.0, 1.05):
        biased = [dataclasses.replace(f, depth=f.depth * np.float32(bias)) for f in frames]
        cal[bias] = calibrate_depth_scale("room", biased, SlamConfig())
        assert cal[bias]["converged"] and cal[bias]["frames"] == 20
        assert cal[bias]["iterations"][0]["depth_scale"] == 1.0
    assert cal[1.05]["depth_scale"] == pytest.approx(1 / 1.05, abs=0.025)
    assert cal[1.0]["depth_scale"] == pytest.approx(1.0, abs=0.025)
    ratio = cal[1.05]["depth_scale"] / cal[1.0]["depth_scale"]
    assert ratio == pytest.approx(1 / 1.05, abs=0.005)
    # The uncorrected run saw the bias; the calibrated one does not.
    first, last = cal[1.05]["iterations"][0], cal[1.05]["iterations"][-1]
    assert abs(last["sim3_scale"] - 1) < 0.003 < abs(first["sim3_scale"] - 1) - 0.03


def test_cli_calibrates_on_its_frames_and_reports_held_out(tmp_path, capsys):
    out = tmp_path / "c.json"
    spec = f"{SPEC},frames=26"
    args = ["bench-slam", spec, "--first", "20", "--frames", "6", "--no-open3d", *SIZE]
    assert main([*args, "--calibrate-depth-scale", "20", "--also-raw", "--json", str(out)]) == 0
    (seq,) = json.loads(out.read_text())["sequences"]
    cal = seq["calibration"]
    assert (cal["first_frame"], cal["last_frame"], cal["held_out"]) == (0, 19, True)
    assert seq["depth_scale"] == cal["depth_scale"] == pytest.approx(1.0, abs=0.025)
    assert cal["frames"] == 20
    assert seq["first_frame"] == 20 and seq["frames"] == 6
    assert f"--set slam.depth_scale={cal['depth_scale']}" in capsys.readouterr().out
    # The raw-depth run is there exactly when the scale is not 1.
    assert ("ours_raw_depth" in seq) == (cal["depth_scale"] != 1.0)


def _write_sequence_without_poses(folder):
    folder.mkdir()
    for i in range(12):
        color = np.full((120, 160, 3), 40 + 10 * i, np.uint8)
        cv2.imwrite(str(folder / f"frame-{i:06d}.color.png"), color)
        cv2.imwrite(str(folder / f"frame-{i:06d}.depth.png"), np.full((120, 160), 1500, np.uint16))
    return folder


def test_bad_windows_and_calibrations_are_one_line_errors(tmp_path, capsys):
    short = f"{SPEC},frames=6"
    no_gt = f"7scenes:{_write_sequence_without_poses(tmp_path / 'seq')}"
    bad = [
        [short, "--first", "10", "--frames", "2"],  # window starts after the sequence
        [short, "--first", "3", "--frames", "5"],  # window runs past its end
        [short, "--calibrate-depth-scale", "10"],  # calibration frames past the end
        [short, "--calibrate-depth-scale", "4-2"],
        [short, "--calibrate-depth-scale", "x"],
        [short, "--calibrate-depth-scale", "5"],  # too few frames for a scale
        [no_gt, "--calibrate-depth-scale", "12"],  # no ground truth
        [short, "--first", "-1"],
    ]
    for args in bad:
        assert main(["bench-slam", *args, "--no-open3d", *SIZE]) == 2, args
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == len(bad), err
    assert all(line.startswith("inseg-log bench-slam: error:") for line in err)
    assert "ground-truth pose for a depth-scale calibration" in err[6]
    assert "outside the sequence (6 frames)" in err[0] and "outside" in err[1]


def test_calibration_refuses_a_camera_that_hardly_moves(frames):
    still = [dataclasses.replace(f, gt_pose=frames[0].gt_pose) for f in frames]
    with pytest.raises(ValueError, match="moves too little"):
        calibrate_depth_scale("room", still, SlamConfig())
