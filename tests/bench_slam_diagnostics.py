"""Diagnostics behind docs/results.md "Why the 7-Scenes figure stays" (issue 17).

Run: .venv/bin/python tests/bench_slam_diagnostics.py [SOURCE] [--frames 200]
       [--depth-scales 1.0 0.95]

On a source with ground-truth poses (default: the 7-Scenes sample at 320x240):
1. render bias: the map fused at the GT poses, rendered at the GT pose of frames 20, 25, ...,
   75 before they are fused; median signed (render - measured) depth, with our zero-crossing
   correction and with Open3D's plain ray cast (the one its SLAM pipeline renders with);
2. frozen map: every frame tracked (our ICP, constant velocity) against the map fused at all
   GT poses, never fused itself: aligned / similarity-aligned ATE and the similarity scale, per
   depth scale. Tracking that is consistent with the ground truth gives scale ~1.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from inseg_log.algorithms import slam_map  # noqa: E402
from inseg_log.algorithms.slam import DenseSlam, SlamConfig  # noqa: E402
from inseg_log.algorithms.slam_icp import vertex_normal_maps  # noqa: E402
from inseg_log.algorithms.trajectory_metrics import ate_rmse, rigid_alignment  # noqa: E402
from inseg_log.sources.spec import open_source  # noqa: E402


def plain_ray_cast_depth(slam: DenseSlam, depth: np.ndarray, k: np.ndarray, pose: np.ndarray):
    """Open3D's ray-cast depth (no zero-crossing correction) at the render resolution."""
    cfg, s = slam.config, slam.config.render_stride
    from inseg_log.algorithms.slam import render_intrinsics

    blocks = slam._view_blocks(depth, k, pose)
    h, w = depth.shape
    out = slam.map.grid.ray_cast(
        slam_map.o3c.Tensor(blocks), slam_map.o3c.Tensor(render_intrinsics(k, s)),
        slam_map.o3c.Tensor(np.linalg.inv(pose)), -(-w // s), -(-h // s),
        render_attributes=["depth"], depth_scale=1.0, depth_min=cfg.depth_min,
        depth_max=cfg.depth_max, weight_threshold=3.0, trunc_voxel_multiplier=cfg.trunc_voxels,
        range_map_down_factor=slam_map._range_factor(-(-w // s), -(-h // s)),
    )  # fmt: skip
    return out["depth"].numpy()[..., 0]


def render_bias(frames) -> None:
    slam = DenseSlam(SlamConfig(pose_source="ground_truth"))
    ours, plain = [], []
    for i, f in enumerate(frames[:80]):
        k = f.intrinsics.matrix()
        if i >= 20 and i % 5 == 0:
            meas = f.depth[::2, ::2]
            m = slam._render(f.depth.shape[1], f.depth.shape[0], k,
                             slam._view_blocks(f.depth, k, f.gt_pose), f.gt_pose)  # fmt: skip
            for render, acc in ((m.depth, ours), (plain_ray_cast_depth(slam, f.depth, k,
                                                                       f.gt_pose), plain)):
                ok = (render > 0) & (meas > 0) & (np.abs(render - meas) < 0.05)
                acc.append(np.median((render - meas)[ok]))
        slam.step(f.color, f.depth, f.intrinsics, f.gt_pose)
    print("render - measured depth, median per frame (mm), GT-fused map:")
    print("  ours (zero-crossing corrected):", np.round(1e3 * np.array(ours), 1))
    print("  Open3D ray cast (uncorrected):  ", np.round(1e3 * np.array(plain), 1))


def frozen_map(frames, depth_scale: float) -> None:
    slam = DenseSlam(SlamConfig(pose_source="ground_truth", depth_scale=depth_scale))
    for f in frames:
        slam.step(f.color, f.depth, f.intrinsics, f.gt_pose)
    slam.config = SlamConfig(depth_scale=depth_scale)  # track, but never fuse below
    k = frames[0].intrinsics.matrix()
    h, w = frames[0].depth.shape
    pose = frames[0].gt_pose
    slam._pose, slam._velocity = pose, np.eye(4)
    scaled = [f.depth * np.float32(depth_scale) for f in frames]
    slam._model = slam._render(w, h, k, slam._view_blocks(scaled[0], k, pose), pose)
    poses = [pose]
    for depth in scaled[1:]:
        v, n, ok = vertex_normal_maps(depth, k, slam.config.normal_max_rel_jump)
        pose = slam._track(v, n, ok, int(ok.sum()), k)[0]
        slam._pose = pose
        slam._model = slam._render(w, h, k, slam._view_blocks(depth, k, pose), pose)
        poses.append(pose)
    est, gt = np.array(poses), np.array([f.gt_pose for f in frames])
    scale = rigid_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=True)[2]
    print(f"frozen GT-fused map, depth scale {depth_scale}: ATE {100 * ate_rmse(est, gt):.2f} cm, "
          f"similarity-aligned {100 * ate_rmse(est, gt, with_scale=True):.2f} cm, "
          f"scale {scale:.4f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("source", nargs="?", default="7scenes:../shared/data/7scenes-redkitchen")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--depth-scales", type=float, nargs="*", default=[1.0, 0.95])
    args = ap.parse_args()
    os.chdir(ROOT)
    frames = list(open_source(args.source, 320, 240, frames=args.frames))
    render_bias(frames)
    for ds in args.depth_scales:
        frozen_map(frames, ds)


if __name__ == "__main__":
    main()
