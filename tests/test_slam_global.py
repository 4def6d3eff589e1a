"""Global registration for relocalisation (inseg_log.algorithms.slam_global): the transform of
a known motion is found again from FPFH matches, the same inputs give the same pose, and the
matching equals an exhaustive search done independently."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from inseg_log.algorithms.slam_global import (
    PointFeatures,
    mutual_matches,
    point_features,
    register,
    rigid_fits,
)

VOXEL = 0.03


def bumpy_surface(seed: int = 0, n: int = 40000) -> np.ndarray:
    """(n, 3) points of a 2 m x 2 m terrain with a dozen smooth bumps (no symmetry)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1.0, 1.0, size=(n, 2))
    centres = rng.uniform(-1.0, 1.0, size=(12, 2))
    heights, widths = rng.uniform(0.05, 0.25, 12), rng.uniform(0.08, 0.3, 12)
    z = sum(h * np.exp(-np.sum((xy - c) ** 2, axis=1) / (2 * w * w))
            for c, h, w in zip(centres, heights, widths, strict=True))  # fmt: skip
    return np.c_[xy, 2.0 + z]


def motion(deg: float, shift: tuple[float, float, float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("zyx", [deg, deg / 2, -deg / 3], degrees=True).as_matrix()
    t[:3, 3] = shift
    return t


def test_rigid_fits_recover_known_motions() -> None:
    rng = np.random.default_rng(1)
    truths = [motion(d, (0.1 * d, -0.02 * d, 0.3)) for d in (5.0, 40.0, 170.0)]
    p = rng.normal(size=(3, 6, 3))
    q = np.stack([pts @ t[:3, :3].T + t[:3, 3] for pts, t in zip(p, truths, strict=True)])
    r, t = rigid_fits(p, q)
    for k, truth in enumerate(truths):
        np.testing.assert_allclose(r[k], truth[:3, :3], atol=1e-9)
        np.testing.assert_allclose(t[k], truth[:3, 3], atol=1e-9)
        assert np.linalg.det(r[k]) == pytest.approx(1.0)


def test_mutual_matches_equal_an_exhaustive_search() -> None:
    rng = np.random.default_rng(2)
    a = PointFeatures(np.zeros((300, 3)), rng.random((300, 33)).astype(np.float32).astype(float))
    b = PointFeatures(np.zeros((500, 3)), rng.random((500, 33)).astype(np.float32).astype(float))
    src, dst = mutual_matches(a, b)
    _, ab = cKDTree(b.features).query(a.features)
    _, ba = cKDTree(a.features).query(b.features)
    want = np.flatnonzero(ba[ab] == np.arange(300))
    np.testing.assert_array_equal(src, want)
    np.testing.assert_array_equal(dst, ab[want])


def test_register_finds_a_large_motion_and_is_reproducible() -> None:
    world = bumpy_surface()
    truth = motion(35.0, (0.4, -0.3, 0.2))  # source (camera) -> world
    inv = np.linalg.inv(truth)
    view = world[(world[:, 0] > -0.6) & (world[:, 1] < 0.5)]  # a part of the surface
    rng = np.random.default_rng(3)
    camera = view @ inv[:3, :3].T + inv[:3, 3] + rng.normal(0, 0.002, size=view.shape)
    target = point_features(world, VOXEL, facing=np.tile([0.0, 0.0, -1.0], (len(world), 1)))
    source = point_features(camera, VOXEL)  # normals towards the camera at the origin
    found = register(source, target, 2 * VOXEL, 2000, seed=7)
    assert found is not None
    pose, inliers = found
    assert inliers > 50
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.03
    cos = (np.trace(pose[:3, :3].T @ truth[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    again = register(source, target, 2 * VOXEL, 2000, seed=7)
    assert again is not None and np.array_equal(again[0], pose) and again[1] == inliers


def test_register_gives_up_without_agreeing_matches() -> None:
    rng = np.random.default_rng(4)
    noise = PointFeatures(rng.uniform(-1, 1, (400, 3)), rng.random((400, 33)))
    other = PointFeatures(rng.uniform(-1, 1, (400, 3)), rng.random((400, 33)))
    assert register(noise, other, 2 * VOXEL, 500, seed=0, min_inliers=30) is None
    empty = PointFeatures(np.zeros((0, 3)), np.zeros((0, 33)))
    assert register(empty, other, 2 * VOXEL, 500, seed=0) is None


def test_the_order_of_the_points_does_not_matter() -> None:
    """Open3D hands the map's surface points out in a thread-dependent order (and another one
    after a snapshot is restored): the same point set must give the same descriptors and the
    same pose, bit for bit."""
    world = bumpy_surface(seed=5, n=20000)
    facing = np.tile([0.0, 0.0, -1.0], (len(world), 1))
    truth = motion(20.0, (0.2, 0.1, -0.1))
    inv = np.linalg.inv(truth)
    source = point_features(world[world[:, 0] > 0] @ inv[:3, :3].T + inv[:3, 3], VOXEL)
    a = point_features(world, VOXEL, facing=facing)
    shuffled = np.random.default_rng(6).permutation(len(world))
    b = point_features(world[shuffled], VOXEL, facing=facing[shuffled])
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.features, b.features)
    pa = register(source, a, 2 * VOXEL, 1000, seed=3)
    pb = register(source, b, 2 * VOXEL, 1000, seed=3)
    assert pa is not None and pb is not None
    assert np.array_equal(pa[0], pb[0]) and pa[1] == pb[1]
