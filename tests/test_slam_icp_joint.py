"""Joint point-to-plane ICP against several views (the keyframe-anchor lever of issue 17)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from slam_scene import ROOM, SMALL, make_scene, render, trajectory

from inseg_log.algorithms.slam_icp import (
    icp_point_to_plane,
    icp_point_to_plane_joint,
    se3_adjoint,
    se3_exp,
    vertex_normal_maps,
)

ICP = ((4, 2, 1), (10, 5, 5), (0.1, 0.05, 0.03), 0.8)


def _hat(xi: np.ndarray) -> np.ndarray:
    w, v = xi[:3], xi[3:]
    out = np.zeros((4, 4))
    out[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    out[:3, 3] = v
    return out


def test_adjoint_conjugates_twists():
    # Independent of se3_exp: matrix exponentials of the twists' 4x4 generators.
    rng = np.random.default_rng(3)
    for _ in range(5):
        t = expm(_hat(rng.normal(size=6)))
        xi = 0.3 * rng.normal(size=6)
        np.testing.assert_allclose(
            t @ expm(_hat(xi)) @ np.linalg.inv(t), expm(_hat(se3_adjoint(t) @ xi)), atol=1e-9
        )


@pytest.fixture(scope="module")
def views():
    scene = make_scene(ROOM)
    k = SMALL.matrix()
    p0 = trajectory(1)[0]
    motion = se3_exp(np.array([0.01, -0.02, 0.015, 0.02, -0.01, 0.03]))
    other = p0 @ se3_exp(np.array([-0.02, 0.03, 0.0, -0.05, 0.02, 0.02]))
    maps = [vertex_normal_maps(render(scene, p)[1], k) for p in (p0, p0 @ motion, other)]
    return k, p0, motion, other, maps


def test_single_target_matches_plain_icp(views):
    k, _, motion, _, ((v0, n0, _), (v1, n1, ok1), _) = views
    plain = icp_point_to_plane(v1, n1, ok1, v0, n0, k, np.eye(4), *ICP)
    joint = icp_point_to_plane_joint(v1, n1, ok1, [(v0, n0, k, np.eye(4), 1.0)], np.eye(4), *ICP)
    np.testing.assert_allclose(joint[0], motion, atol=2e-3)
    np.testing.assert_allclose(joint[0], plain[0], atol=1e-4)
    assert joint[1:3] == plain[1:3]


def test_second_view_through_offset_recovers_ground_truth(views):
    # The primary target carries (almost) no weight: the pose comes from the second view,
    # seen from another camera, through the offset between the two cameras.
    k, p0, motion, other, ((v0, n0, _), (v1, n1, ok1), (v2, n2, _)) = views
    offset = np.linalg.inv(other) @ p0
    targets = [(v0, n0, k, np.eye(4), 1e-9), (v2, n2, k, offset, 1.0)]
    rel, n_in, n_src, rmse, _ = icp_point_to_plane_joint(v1, n1, ok1, targets, np.eye(4), *ICP)
    np.testing.assert_allclose(rel, motion, atol=2e-3)
    # Statistics are the primary target's, at the pose found.
    assert n_in > 0.8 * n_src and rmse < 1e-3


def test_bad_levels_raise(views):
    k, _, _, _, ((v0, n0, ok0), _, _) = views
    with pytest.raises(ValueError, match="one entry per level"):
        icp_point_to_plane_joint(
            v0, n0, ok0, [(v0, n0, k, np.eye(4), 1.0)], np.eye(4), (4, 2), (5,), (0.1,), 0.8
        )
