"""Gravity from a frame's normals and the network's ``gravity`` inputs (issue 13).

Checked against ground truth: analytic scenes of planes seen by a tilted camera, and the
synthetic rooms' camera poses (world z is up).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from inseg_log.algorithms.gravity import (
    HEIGHT_SCALE_M,
    LEVEL_UP,
    estimate_up,
    gravity_axes,
    gravity_geometry,
)
from inseg_log.algorithms.slam_icp import vertex_normal_maps
from inseg_log.algorithms.unet import (
    DEPTH_SCALE_M,
    UNet,
    UNetConfig,
    add_geometry_inputs,
    network_geometry,
)
from inseg_log.training.geometry import crop_flip, frame_geometry

W, H = 160, 120
K = np.array([[140.0, 0, 79.5], [0, 140.0, 59.5], [0, 0, 1]])


def _rotation(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Camera-from-level rotation: a level camera (x right, y down, z forward) pitched down by
    ``pitch_deg`` about its x axis, then rolled by ``roll_deg`` about its z axis."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    pitch = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    roll = np.array([[np.cos(r), np.sin(r), 0], [-np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return roll @ pitch


def _room_depth(pitch_deg: float, roll_deg: float, camera_height: float = 1.4) -> tuple:
    """Depth (H, W) m of a floor, a box top 0.7 m high (x in [-0.6, 0.6], z in [1.5, 2.5] of
    the level frame) and a wall at z = 4 m seen by the tilted camera, and the true camera-frame
    up. Planes are intersected analytically, the nearest hit kept."""
    rot = _rotation(pitch_deg, roll_deg)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = rays_cam @ rot  # in the level frame (y down), camera at the origin
    t = np.full((H, W), np.inf)
    floor_t = camera_height / np.where(rays[..., 1] > 1e-6, rays[..., 1], np.nan)
    t = np.fmin(t, np.where(floor_t > 0, floor_t, np.inf))
    top_t = (camera_height - 0.7) / np.where(rays[..., 1] > 1e-6, rays[..., 1], np.nan)
    hit = rays * top_t[..., None]
    on_top = (np.abs(hit[..., 0]) < 0.6) & (hit[..., 2] > 1.5) & (hit[..., 2] < 2.5)
    t = np.where(on_top & (top_t < t), top_t, t)
    wall_t = 4.0 / np.where(rays[..., 2] > 1e-6, rays[..., 2], np.nan)
    t = np.fmin(t, np.where(wall_t > 0, wall_t, np.inf))
    depth = t * rays_cam[..., 2]
    depth[~np.isfinite(depth) | (depth > 6)] = 0
    return depth.astype(np.float32), rot @ LEVEL_UP


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


@pytest.mark.parametrize("pitch, roll", [(0, 0), (25, 0), (15, -12), (30, 10)])
def test_estimate_up_recovers_the_tilt_of_an_analytic_room(pitch: float, roll: float) -> None:
    depth, up = _room_depth(pitch, roll)
    _, normal, valid = vertex_normal_maps(depth, K, 0.05)
    assert _angle_deg(estimate_up(normal, valid), up) < 1.0


def test_a_wall_seen_alone_leaves_only_the_roll_free() -> None:
    """Pitched up, the camera sees the wall only: every up perpendicular to the wall fits, the
    estimate is one of them (and the level prior picks the roll)."""
    depth, up = _room_depth(-10, 8)
    _, normal, valid = vertex_normal_maps(depth, K, 0.05)
    wall_normal = np.median(normal[valid], axis=0)
    estimate = estimate_up(normal, valid)
    assert abs(_angle_deg(estimate, wall_normal) - 90.0) < 1.0
    assert _angle_deg(estimate, up) < 10.0


def test_estimate_up_on_synthetic_rooms_against_their_camera_poses() -> None:
    """Training rooms (world z up): the estimate is far closer to the true up than a level
    camera's (the rooms pitch by up to ~30 degrees). At 320 x 240 over rooms 1000-1005 (every
    9th of 200 frames) the error is 1.6 degrees median, 4.1 p90, 8.8 at most."""
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    errors, tilts = [], []
    for seed in (1000, 1001):
        source = SyntheticSource(SyntheticConfig(seed=seed, frames=60, width=W, height=H))
        for i in range(0, 60, 6):
            frame = source.frame(i)
            _, normal, valid = vertex_normal_maps(frame.depth, frame.intrinsics.matrix(), 0.05)
            true_up = frame.gt_pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
            errors.append(_angle_deg(estimate_up(normal, valid), true_up))
            tilts.append(_angle_deg(LEVEL_UP, true_up))
    # a view of one wall leaves the roll to the level prior (see the test above): a few frames
    assert np.median(errors) < 2.0 and np.mean(np.array(errors) < 5.0) >= 0.75
    assert np.median(errors) < 0.5 * np.median(tilts)


def test_estimate_up_without_normals_is_level() -> None:
    normal = np.zeros((H, W, 3), np.float32)
    np.testing.assert_array_equal(estimate_up(normal, np.zeros((H, W), bool)), LEVEL_UP)


def test_gravity_axes_are_a_right_handed_frame_with_down_second() -> None:
    np.testing.assert_allclose(gravity_axes(LEVEL_UP), np.eye(3), atol=1e-12)
    for pitch, roll in [(25, 0), (15, -12), (0, 89.99999)]:
        up = _rotation(pitch, roll) @ LEVEL_UP
        axes = gravity_axes(up)
        np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(axes) == pytest.approx(1.0)
        np.testing.assert_allclose(axes[1], -up, atol=1e-12)
        assert abs(axes[0] @ up) < 1e-9  # levelled x


def test_gravity_geometry_gives_heights_and_level_normals() -> None:
    depth, up = _room_depth(20, -8)
    vertex, normal, valid = vertex_normal_maps(depth, K, 0.05)
    geo = gravity_geometry(normal, vertex, valid, DEPTH_SCALE_M)
    assert geo.shape == (H, W, 5) and geo.dtype == np.float32
    assert not geo[~valid].any()
    np.testing.assert_allclose(geo[valid, 3] * DEPTH_SCALE_M, depth[valid], rtol=1e-6)
    true_height = (vertex @ up) + 1.4  # the camera is 1.4 m above the floor
    inner = valid & ((np.abs(true_height) < 0.02) | (np.abs(true_height - 0.7) < 0.02))
    assert inner.sum() > 500
    assert np.abs(geo[inner, 4] * HEIGHT_SCALE_M - true_height[inner]).max() < 0.05
    level_frame = vertex @ _rotation(20, -8)  # camera-frame points in the level frame
    level = valid & (np.abs(true_height - 0.7) < 0.02) & (level_frame[..., 2] < 3.5)
    assert level.sum() > 50  # the box top faces up: its normal's "down" component is -1
    assert np.percentile(geo[level, 1], 90) < -0.99
    # a level camera's gravity-frame normal is its camera-frame normal
    depth0, _ = _room_depth(0, 0)
    v0, n0, ok0 = vertex_normal_maps(depth0, K, 0.05)
    g0 = gravity_geometry(n0, v0, ok0, DEPTH_SCALE_M)
    np.testing.assert_allclose(g0[ok0, :3], n0[ok0], atol=2e-3)
    with pytest.raises(ValueError):
        gravity_geometry(normal[:, 1:], vertex, valid, DEPTH_SCALE_M)


def test_a_mirrored_frame_negates_only_the_first_channel_as_crop_flip_does() -> None:
    """Mirroring the depth left-right (a tilted camera, so gravity has an x component) gives
    the mirrored inputs with the levelled-x normal component negated: what ``crop_flip``
    applies to training crops."""
    depth, _ = _room_depth(18, 10)
    cx = np.array([[-1.0, 0, W - 1], [0, 1, 0], [0, 0, 1]]) @ K @ np.diag([-1.0, 1, 1])
    np.testing.assert_allclose(cx, K)  # K is symmetric about the image centre
    a = frame_geometry(depth, K, "gravity")
    b = frame_geometry(np.ascontiguousarray(depth[:, ::-1]), K, "gravity")
    np.testing.assert_allclose(b, crop_flip(a, 0, 0, H, W, True), atol=2e-3)


def test_a_normal_depth_network_becomes_gravity_with_a_silent_height() -> None:
    torch.manual_seed(0)
    base = UNet(UNetConfig(channels=(8, 16, 24), feature_dim=16, geometry="normal_depth")).eval()
    grav = add_geometry_inputs(base, "gravity").eval()
    assert grav.config.in_channels == 8
    x = torch.randn(1, 7, 48, 64)
    with torch.inference_mode():
        torch.testing.assert_close(grav(torch.cat([x, torch.randn(1, 1, 48, 64)], 1))[0],
                                   base(x)[0], atol=1e-5, rtol=1e-5)  # fmt: skip
    with pytest.raises(ValueError, match="already has"):
        add_geometry_inputs(grav, "normal_depth")
    with pytest.raises(ValueError, match="no geometry inputs"):
        network_geometry("hha", np.zeros((2, 2, 3)), np.zeros((2, 2, 3)), np.ones((2, 2), bool))


def test_clutter_keeps_depth_and_height_of_gravity_inputs_together() -> None:
    """A pasted clutter blob gets a new normal; with normal_depth inputs it also moves nearer,
    with gravity inputs its depth and height stay as they were (scaling the depth alone would
    leave the height of a point that is no longer there)."""
    from inseg_log.training.augment import _OBJECTS, DomainRandomConfig, _clutter

    depth, _ = _room_depth(20, 0)
    vertex, normal, valid = vertex_normal_maps(depth, K, 0.05)
    geo5 = gravity_geometry(normal, vertex, valid, DEPTH_SCALE_M)
    geo4 = frame_geometry(depth, K)
    from inseg_log.classes import TRAINED_CLASSES

    floor = np.full((H, W), TRAINED_CLASSES.index("floor"), np.uint8)  # a support surface
    cfg = DomainRandomConfig(clutter=(3, 3))
    for geo in (geo5, geo4):
        out, targets = geo.copy(), floor.copy()
        _clutter(np.zeros((H, W, 3), np.float32), targets, cfg, np.random.default_rng(1), None, out)
        blob = (targets == _OBJECTS) & (geo[..., 3] > 0)
        assert blob.sum() > 50
        assert not np.allclose(out[blob, :3], geo[blob, :3])
        if geo.shape[2] == 5:
            np.testing.assert_array_equal(out[..., 3:], geo[..., 3:])
        else:
            assert (out[blob, 3] < geo[blob, 3]).all()
    with pytest.raises(ValueError, match="no geometry inputs"):
        add_geometry_inputs(UNet(UNetConfig(channels=(8, 16), feature_dim=8)), "hha")
