"""`inseg-log bench-slam`: our SLAM and Open3D's tensor SLAM side by side on the same frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from inseg_log.algorithms.slam import SlamConfig
from inseg_log.algorithms.trajectory_metrics import ate_rmse
from inseg_log.cli import main
from inseg_log.replayer.slam_benchmark import compare, run_open3d, run_ours
from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

SPEC = "synthetic:seed=1004,noise=false"


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSource(SyntheticConfig(seed=1004, frames=10, width=160, height=120,
                                                noise=False)))  # fmt: skip


def test_both_systems_track_exact_depth(frames):
    gt = np.array([f.gt_pose for f in frames])
    ours = run_ours(frames, SlamConfig())
    theirs = run_open3d(frames, 0.02, 0.1, 3.5)
    stuck = ate_rmse(np.repeat(gt[:1], len(gt), axis=0), gt, align=False)
    # Open3D drifts more at 160x120, and its multi-threaded ICP is not bit-reproducible (runs
    # here gave 3-5.3 cm against 6.7 cm for a camera that never moved): it must beat that.
    for run, bound in ((ours, 0.02), (theirs, stuck)):
        assert run.poses.shape == (10, 4, 4)
        np.testing.assert_allclose(run.poses[0], gt[0])  # both start at the GT first pose
        assert ate_rmse(run.poses, gt, align=False) < bound
        assert len(run.wall_ms) == len(run.cpu_ms) == 10 and np.all(run.wall_ms > 0)
    # The camera moved: a trajectory stuck at the first pose would fail the bound above.
    assert np.linalg.norm(gt[-1, :3, 3] - gt[0, :3, 3]) > 0.05


def test_compare_reports_both_and_the_ratio(frames):
    r = compare("room", frames, SlamConfig())
    ours, theirs = r["ours"], r["open3d"]
    assert r["ratio_ours_over_open3d"]["ate_aligned"] == pytest.approx(
        ours["ate_aligned_m"] / theirs["ate_aligned_m"]
    )
    assert ours["ate_sim3_aligned_m"] <= ours["ate_aligned_m"] + 1e-12  # scale is one more dof
    assert ours["keyframes"] >= 1 and ours["keyframe_store_bytes"] < ours["snapshot_bytes"]
    assert ours["states"] == {"tracking": 10}


def test_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "slam.json"
    args = ["bench-slam", SPEC, "--frames", "6", "--width", "160", "--height", "120"]
    assert main([*args, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    (seq,) = doc["sequences"]
    assert seq["frames"] == 6 and seq["width"] == 160 and "open3d" in seq
    assert doc["slam_config"]["voxel_size"] == 0.02 and len(doc["load_average"]) == 3
    assert "ours ATE" in capsys.readouterr().out


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    assert main(["bench-slam", SPEC, "--frames", "0"]) == 2
    assert main(["bench-slam", f"7scenes:{tmp_path / 'missing'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("inseg-log bench-slam: error:") for line in err)


def _crash(frames, **kwargs):
    import os

    os.abort()  # what a segmentation fault inside Open3D does to the process


def test_a_crashing_open3d_fails_cleanly(frames):
    from inseg_log.replayer.slam_benchmark import run_open3d_isolated

    with pytest.raises(RuntimeError, match="crashed"):
        run_open3d_isolated(frames[:2], target=_crash)


def test_blackout_cli_reports_when_tracking_came_back(tmp_path, capsys):
    """`--blackout 30:5:10`: 30 frames tracked, 5 dark, back at frame 10's view. The jump is
    the ground truth's; tracking comes back and the frames fused after it are near the GT."""
    from inseg_log.algorithms.slam_keyframes import pose_distance

    out = tmp_path / "blackout.json"
    args = ["bench-slam", "synthetic:seed=1000", "--frames", "40", "--width", "160",
            "--height", "120", "--blackout", "30:5:10", "--json", str(out)]  # fmt: skip
    assert main(args) == 0
    (run,) = json.loads(out.read_text())["blackouts"]
    gt = [f.gt_pose for f in SyntheticSource(SyntheticConfig(seed=1000, frames=40, width=160,
                                                                height=120))]  # fmt: skip
    jump = pose_distance(gt[29], gt[10])
    assert run["jump_m"] == pytest.approx(jump[0]) and run["jump_deg"] == pytest.approx(jump[1])
    assert run["blackout"] == {"start": 30, "length": 5, "resume": 10}
    assert run["frames_after"] == 30 and run["states_after"][0] == "lost"
    assert run["relocalised_after_frames"] is not None and "relocalised" in run["relocalised_how"]
    assert run["fused_again_after_frames"] > run["relocalised_after_frames"]
    assert run["error_vs_gt_rms_cm"] < 2.0 and run["error_vs_gt_max_cm"] < 3.0
    assert "re-localised" in capsys.readouterr().out


def test_blackout_bad_input_is_one_line(capsys):
    from inseg_log.replayer.slam_blackout import Blackout

    assert Blackout.parse("30:5") == Blackout(30, 5, 35)
    assert Blackout.parse("30:5:10") == Blackout(30, 5, 10)
    for bad in ("30", "0:5", "30:0", "a:b", "30:5:-1", "1:2:3:4"):
        with pytest.raises(ValueError, match="--blackout"):
            Blackout.parse(bad)
    assert main(["bench-slam", SPEC, "--blackout", "x"]) == 2
    assert main(["bench-slam", SPEC, "--frames", "6", "--width", "160", "--height", "120",
                 "--blackout", "4:5"]) == 2  # fmt: skip
    assert main(["bench-slam", SPEC, "--first", "2", "--blackout", "4:5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("inseg-log bench-slam: error:") for line in err)
    assert "raise --frames" in err[1] and "--first" in err[2]
