"""The photometric term of tracking: texture constrains what planar geometry leaves free."""

from __future__ import annotations

import numpy as np
import pytest

from inseg_log.algorithms.slam import DenseSlam, SlamConfig
from inseg_log.algorithms.slam_icp import (
    PhotometricTerm,
    icp_point_to_plane,
    intensity,
    intensity_gradients,
    se3_exp,
    smooth_surface_mask,
    vertex_normal_maps,
)
from inseg_log.frame import Intrinsics

INTR = Intrinsics(fx=120.0, fy=120.0, cx=63.5, cy=47.5, width=128, height=96)
PLANE_Z = 1.5  # a wall facing the camera at z = 1.5 m (camera at the world origin, frame 0)
ICP = ((4, 2, 1), (10, 6, 6), (0.1, 0.05, 0.03), 0.8)


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth intensity pattern on the wall, in [0.1, 0.9], of world coordinates (m)."""
    return 0.5 + 0.2 * np.sin(2 * np.pi * x / 0.31) + 0.2 * np.cos(2 * np.pi * (x + 2 * y) / 0.43)


def view(cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour (H, W, 3) uint8 and depth (H, W) float32 of the wall from ``cam_to_world``
    (rays intersected with the plane z = PLANE_Z analytically)."""
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    ray = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1)
    d = ray @ cam_to_world[:3, :3].T
    o = cam_to_world[:3, 3]
    t = (PLANE_Z - o[2]) / d[..., 2]  # ray parameter = camera-frame depth (ray z = 1)
    hit = o + t[..., None] * d
    gray = np.clip(texture(hit[..., 0], hit[..., 1]), 0, 1)
    color = np.repeat(np.rint(gray * 255)[..., None], 3, -1).astype(np.uint8)
    return color, t.astype(np.float32)


@pytest.fixture(scope="module")
def wall():
    motion = se3_exp(np.array([0.0, 0.0, 0.01, 0.025, -0.015, 0.0]))  # slide along the wall
    c0, d0 = view(np.eye(4))
    c1, d1 = view(motion)
    k = INTR.matrix()
    v0, n0, _ = vertex_normal_maps(d0, k)
    v1, n1, ok1 = vertex_normal_maps(d1, k)
    term = PhotometricTerm(v0, intensity(c0), intensity(c1), k, weight=1.0, levels=2)
    return motion, (v0, n0), (v1, n1, ok1), term


def test_geometry_alone_cannot_see_a_slide_along_a_wall(wall):
    motion, (v0, n0), (v1, n1, ok1), _ = wall
    est = icp_point_to_plane(v1, n1, ok1, v0, n0, INTR.matrix(), np.eye(4), *ICP)[0]
    # The in-plane translation (2.5 cm, 1.5 cm) is unobservable: it stays at the start.
    assert np.linalg.norm(est[:2, 3] - motion[:2, 3]) > 0.02


def test_photometric_term_recovers_the_slide(wall):
    motion, (v0, n0), (v1, n1, ok1), term = wall
    est, n_in, n_src, rmse, _ = icp_point_to_plane(
        v1, n1, ok1, v0, n0, INTR.matrix(), np.eye(4), *ICP, photometric=term
    )
    np.testing.assert_allclose(est[:3, 3], motion[:3, 3], atol=1e-3)
    np.testing.assert_allclose(est[:3, :3], motion[:3, :3], atol=2e-3)
    assert n_in > 0.8 * n_src and rmse < 1e-3


def test_gated_term_steps_in_on_the_wall_only(wall):
    motion, (v0, n0), (v1, n1, ok1), term = wall
    gated = term.replace(below_eig=1e-2)
    est = icp_point_to_plane(
        v1, n1, ok1, v0, n0, INTR.matrix(), np.eye(4), *ICP, photometric=gated
    )[0]
    np.testing.assert_allclose(est[:3, 3], motion[:3, 3], atol=1e-3)
    # Gate factor: 1 - (smallest eigenvalue / n) / below_eig, clipped at 0.
    ata = np.diag([4.0, 5.0, 6.0, 7.0, 8.0, 9.0]) * 100
    assert gated.gate(ata, 100) == 0.0  # smallest eigenvalue 4 per inlier: well constrained
    assert gated.gate(ata * 1e-3, 100) == pytest.approx(1 - 4e-3 / 1e-2)


def test_zero_weight_is_the_geometric_icp_bit_for_bit(wall):
    _, (v0, n0), (v1, n1, ok1), term = wall
    off = term.replace(weight=0.0)
    a = icp_point_to_plane(v1, n1, ok1, v0, n0, INTR.matrix(), np.eye(4), *ICP)
    b = icp_point_to_plane(v1, n1, ok1, v0, n0, INTR.matrix(), np.eye(4), *ICP, photometric=off)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]


def test_intensity_gradients_of_a_ramp():
    x = np.arange(20, dtype=np.float32)
    gray = np.tile(0.01 * x, (10, 1))  # intensity rises 0.01 per pixel to the right
    color = np.repeat(np.rint(gray * 255)[..., None], 3, -1).astype(np.uint8)
    g = intensity(color)
    gx, gy = intensity_gradients(g)
    np.testing.assert_allclose(g, np.rint(gray * 255) / 255, atol=1e-6)
    inner = (slice(1, -1), slice(2, -2))
    np.testing.assert_allclose(gx[inner], 0.01, atol=2.5e-3)  # 8-bit rounding of the ramp
    np.testing.assert_allclose(gy[inner], 0.0, atol=1e-6)


def test_smooth_surface_mask_drops_occlusion_boundaries_and_holes():
    depth = np.full((7, 9), 2.0, np.float32)
    depth[:, 6:] = 1.0  # a foreground object: a depth step between columns 5 and 6
    depth[2, 2] = 0.0  # a hole
    expect = np.zeros((7, 9), bool)
    expect[1:-1, 1:-1] = True  # the border has no full neighbourhood
    expect[:, 5:7] = False  # both sides of the step
    expect[1:4, 1:4] = False  # the hole and its neighbours
    np.testing.assert_array_equal(smooth_surface_mask(depth, 0.05), expect)
    # radius 1: one more pixel away from everything dropped (a 3x3 erosion)
    grown = np.zeros_like(expect)
    grown[1:-1, 1:-1] = [[all(expect[v + a, u + b] for a in (-1, 0, 1) for b in (-1, 0, 1))
                          for u in range(1, 8)] for v in range(1, 6)]  # fmt: skip
    np.testing.assert_array_equal(smooth_surface_mask(depth, 0.05, radius=1), grown)


SLIDE_CFG = SlamConfig(voxel_size=0.02, block_count=4000, render_stride=1, min_hessian_eig=0.0)


def slide(n: int = 8) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Frames of the wall from a camera sliding 1 cm a frame sideways (and a little down)."""
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = [0.01 * i, 0.004 * i, 0.0]
        out.append((*view(pose), pose))
    return out


def test_slam_tracks_a_slide_along_a_textured_wall_and_restores_bit_for_bit():
    frames = slide()
    geometric = DenseSlam(SLIDE_CFG.model_copy(update={"photometric_weight": 0.0}))
    flat = [geometric.step(c, d, INTR, p if i == 0 else None) for i, (c, d, p) in enumerate(frames)]
    assert np.linalg.norm(flat[-1].pose[:3, 3] - frames[-1][2][:3, 3]) > 0.05  # it slid unseen

    slam = DenseSlam(SLIDE_CFG)
    results = [slam.step(c, d, INTR, p if i == 0 else None) for i, (c, d, p) in enumerate(frames)]
    for r, (_, _, gt) in zip(results, frames, strict=True):
        assert r.tracking_ok, r.reason
        assert np.linalg.norm(r.pose[:3, 3] - gt[:3, 3]) < 0.005

    # Snapshot after frame 3 (the photometric reference is part of the state), continue.
    first = DenseSlam(SLIDE_CFG)
    for i, (c, d, p) in enumerate(frames[:4]):
        first.step(c, d, INTR, p if i == 0 else None)
    state = first.snapshot()
    assert state["ref_intensity"].shape == (INTR.height, INTR.width)
    restored = DenseSlam(SLIDE_CFG)
    restored.restore(state)
    for (c, d, _), expect in zip(frames[4:], results[4:], strict=True):
        np.testing.assert_array_equal(restored.step(c, d, INTR).pose, expect.pose)
