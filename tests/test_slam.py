"""Dense SLAM on a ray-cast box room with known poses."""

from __future__ import annotations

import numpy as np
import pytest
from slam_scene import OTHER, ROOM, SMALL, make_scene, render, trajectory

from inseg_log.algorithms.slam import DenseSlam, SlamConfig
from inseg_log.algorithms.slam_icp import icp_point_to_plane, se3_exp, vertex_normal_maps
from inseg_log.frame import Intrinsics

CFG = SlamConfig(voxel_size=0.02, block_count=4000, render_stride=1)


@pytest.fixture(scope="module")
def room_frames() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    scene = make_scene(ROOM)
    return [(*render(scene, p)[:2], p) for p in trajectory(14)]


def run(slam: DenseSlam, frames, gt_every: bool = True):
    return [slam.step(c, d, SMALL, p if gt_every else None) for c, d, p in frames]


def test_tracking_stays_within_2cm_of_ground_truth(room_frames):
    results = run(DenseSlam(CFG), room_frames)
    for r, (_, _, gt) in zip(results, room_frames, strict=True):
        assert r.tracking_ok, r.reason
        assert np.linalg.norm(r.pose[:3, 3] - gt[:3, 3]) < 0.02
        rel = np.linalg.inv(gt[:3, :3]) @ r.pose[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) < 1.0
    # GT is only used for frame 0: a moving camera means tracking did the work.
    assert np.linalg.norm(room_frames[-1][2][:3, 3] - room_frames[0][2][:3, 3]) > 0.1


def test_first_frame_without_ground_truth_is_identity(room_frames):
    r = DenseSlam(CFG).step(*room_frames[0][:2], SMALL)
    np.testing.assert_array_equal(r.pose, np.eye(4))


def test_ground_truth_pose_source_returns_ground_truth_exactly(room_frames):
    slam = DenseSlam(CFG.model_copy(update={"pose_source": "ground_truth"}))
    for r, (_, _, gt) in zip(run(slam, room_frames[:4]), room_frames[:4], strict=True):
        np.testing.assert_array_equal(r.pose, gt)
        assert r.tracking_ok and r.reason == "ground_truth"
    with pytest.raises(ValueError, match="gt_pose"):
        slam.step(*room_frames[4][:2], SMALL, None)


def test_model_render_matches_measured_depth(room_frames):
    # Regression for Open3D's biased zero crossing: the rendered surface must sit on the data.
    c, d, p = room_frames[0]
    r = DenseSlam(CFG).step(c, d, SMALL, p)
    ok = (r.model.depth > 0) & r.valid
    assert ok.mean() > 0.8
    assert np.median(np.abs(r.model.depth[ok] - d[ok])) < 1e-3
    assert np.median(np.sum(r.model.normal[ok] * r.normal_map[ok], axis=-1)) > 0.99
    assert r.map_size > 0 and np.all(r.model.element_index[r.model.depth > 0] >= 0)


def test_zero_depth_frame_fails_cleanly(room_frames):
    slam = DenseSlam(CFG)
    good = run(slam, room_frames[:3])
    c, d, p = room_frames[3]
    bad = slam.step(c, np.zeros_like(d), SMALL, p)
    assert not bad.tracking_ok and "valid depth" in bad.reason
    np.testing.assert_array_equal(bad.pose, good[-1].pose)
    assert bad.map_size == good[-1].map_size  # not fused
    assert slam.step(c, d, SMALL, p).tracking_ok  # recovers on the next good frame


def test_unrelated_scene_is_rejected(room_frames):
    slam = DenseSlam(CFG)
    good = run(slam, room_frames[:3])
    other = make_scene(OTHER)
    pose = room_frames[3][2]
    c, d, _ = render(other, pose @ se3_exp(np.array([0.3, 0.2, 0.0, 0.0, -0.8, 0.0])))
    bad = slam.step(c, d, SMALL, None)
    assert not bad.tracking_ok and bad.reason
    np.testing.assert_array_equal(bad.pose, good[-1].pose)


def test_snapshot_restore_continues_bit_for_bit(room_frames):
    frames = room_frames[:6]
    full = DenseSlam(CFG)
    first = run(full, frames[:3], gt_every=False)
    state = full.snapshot()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    rest_a = run(full, frames[3:], gt_every=False)
    resumed = DenseSlam(CFG)
    resumed.restore(state)
    rest_b = run(resumed, frames[3:], gt_every=False)
    assert first[-1].map_size > 0
    for a, b in zip(rest_a, rest_b, strict=True):
        np.testing.assert_array_equal(a.pose, b.pose)
        for f in ("vertex", "normal", "depth"):
            np.testing.assert_array_equal(getattr(a.model, f), getattr(b.model, f))
        assert (a.map_size, a.fitness, a.inlier_rmse) == (b.map_size, b.fitness, b.inlier_rmse)
    sa, sb = full.snapshot(), resumed.snapshot()
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def test_restore_takes_snapshots_that_still_hold_voxel_label_buffers(room_frames):
    """Recordings made before session 7 stored per-voxel ``map/label`` and ``map/label_conf``
    arrays (nothing read them); such a snapshot restores and continues bit for bit."""
    frames = room_frames[:5]
    full = DenseSlam(CFG)
    run(full, frames[:3], gt_every=False)
    state = full.snapshot()
    assert "map/label" not in state and {"map/tsdf", "map/weight"} <= state.keys()
    old = dict(state)
    old["map/label"] = np.zeros(state["map/tsdf"].shape, np.int32)
    old["map/label_conf"] = np.zeros(state["map/tsdf"].shape, np.float32)
    resumed = DenseSlam(CFG)
    resumed.restore(old)
    for a, b in zip(
        run(full, frames[3:], gt_every=False), run(resumed, frames[3:], gt_every=False), strict=True
    ):
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.model.depth, b.model.depth)


def test_runs_are_deterministic(room_frames):
    a = run(DenseSlam(CFG), room_frames[:5], gt_every=False)
    b = run(DenseSlam(CFG), room_frames[:5], gt_every=False)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.pose, y.pose)
        np.testing.assert_array_equal(x.model.vertex, y.model.vertex)


def test_icp_recovers_known_motion(room_frames):
    _, d, p = room_frames[0]
    k = SMALL.matrix()
    v, n, _ = vertex_normal_maps(d, k)
    motion = se3_exp(np.array([0.01, -0.02, 0.015, 0.02, -0.01, 0.03]))
    scene = make_scene(ROOM)
    _, d2, _ = render(scene, p @ motion)
    v2, n2, ok2 = vertex_normal_maps(d2, k)
    est, n_in, n_src, rmse, _ = icp_point_to_plane(
        v2, n2, ok2, v, n, k, np.eye(4), (4, 2, 1), (10, 5, 5), (0.1, 0.05, 0.03), 0.8
    )
    np.testing.assert_allclose(est, motion, atol=2e-3)
    assert n_in > 0.8 * n_src and rmse < 1e-3


def test_vertex_normal_maps_of_a_tilted_plane():
    intr = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)
    normal = np.array([0.0, -np.sin(0.3), -np.cos(0.3)])  # faces the camera
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    ray = np.stack([(u - 31.5) / 100, (v - 23.5) / 100, np.ones((48, 64))], -1)
    depth = (-2.0 / (ray @ normal)).astype(np.float32)  # plane n . X = -2
    vert, nrm, ok = vertex_normal_maps(depth, intr.matrix())
    assert ok[1:-1, 1:-1].all() and not ok[0].any()
    np.testing.assert_allclose(nrm[ok], np.broadcast_to(normal, nrm[ok].shape), atol=1e-4)
    np.testing.assert_allclose(vert[..., 2], depth, rtol=1e-6)


def test_bad_input_raises():
    slam = DenseSlam(CFG)
    c = np.zeros((120, 160, 3), np.uint8)
    with pytest.raises(ValueError, match="depth"):
        slam.step(c, np.zeros((120, 160), np.float64), SMALL)
    with pytest.raises(ValueError, match="color"):
        slam.step(c[:10], np.zeros((120, 160), np.float32), SMALL)
    with pytest.raises(ValueError, match="intrinsics"):
        slam.step(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10), np.float32), SMALL)
    with pytest.raises(ValueError):
        SlamConfig(icp_strides=(4, 2), icp_iterations=(1,), icp_max_dist=(0.1, 0.1))
