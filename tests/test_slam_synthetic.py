"""SLAM on the synthetic rooms (Kinect-noise depth) against their ground-truth trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from inseg_log.algorithms.slam import DenseSlam, SlamConfig
from inseg_log.algorithms.trajectory_metrics import ate_rmse
from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource


def _track(seed: int, frames: int, **config) -> tuple[np.ndarray, np.ndarray, int]:
    slam = DenseSlam(SlamConfig(**config))
    est, gt, failures = [], [], 0
    for f in SyntheticSource(SyntheticConfig(seed=seed, frames=frames)):
        r = slam.step(f.color, f.depth, f.intrinsics, f.gt_pose if f.index == 0 else None)
        est.append(r.pose)
        gt.append(f.gt_pose)
        failures += not r.tracking_ok
    return np.array(est), np.array(gt), failures


@pytest.mark.parametrize("seed", [0, 3])
def test_tracking_stays_within_2cm_of_ground_truth(seed: int) -> None:
    est, gt, failures = _track(seed, 40)
    error = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert failures == 0
    assert error.max() < 0.02, f"max position error {error.max():.3f} m at frame {error.argmax()}"
    assert ate_rmse(est, gt, align=False) < 0.01


def test_static_motion_model_drifts_where_the_view_is_planar() -> None:
    """Seed 0 looks at a wall meeting the floor around frame 10: translation along that edge is
    unconstrained, and geometric ICP started from 'no motion' slides (why constant velocity is
    default); the photometric term, which steps in where the geometry is weak, holds it."""
    est, gt, _ = _track(0, 16, motion_model="static", icp_damping=0.0, photometric_weight=0.0)
    error = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert error.max() > 0.05
    est, gt, failures = _track(0, 16, motion_model="static", icp_damping=0.0)
    error = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert failures == 0 and error.max() < 0.02
