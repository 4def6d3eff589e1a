"""Is the Kinect's spatially varying depth distortion the 7-Scenes lever? (issue 17, session 11)

Run: .venv/bin/python tests/bench_slam_depth_oracle.py [SOURCE] [--block 16] [--bin 0.5]

A diagnostic that uses the ground truth, so nothing it prints is a result; it bounds what a
CLAMS-style self-calibration (Teichman et al., RSS 2013: a per-pixel, depth-dependent depth
multiplier learned from the map) could gain, since such a calibration can at best learn what
the ground truth shows.

1. The map of frames 0-99 is fused at their ground-truth poses. Every frame is then aligned to
   that map by our ICP, starting at its GT pose (so a GT pose error does not show up as a depth
   error), and its depth is compared with the map rendered at the aligned pose, pixel by pixel
   (``measured - rendered``, pairs within 5 cm).
2. The printed pattern is the median residual per 40 x 40 pixel block, for frames 0-99 and
   100-199 apart: a sensor distortion is the same in both.
3. A multiplier table, median ``rendered / measured`` per (``--block`` pixel block, ``--bin``
   metre depth bin) with linear interpolation in depth, is learnt from the residuals of some
   frames and applied to every frame's depth; our SLAM (the defaults) then runs on frames 0-99,
   100-199 and 0-199 (each window alone from its first GT pose), with the raw depth and with the
   corrected one. Tables: from all 200 frames (the oracle), and from frames 0-99 only.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from inseg_log.algorithms.slam import DenseSlam, SlamConfig  # noqa: E402
from inseg_log.algorithms.slam_icp import icp_point_to_plane, vertex_normal_maps  # noqa: E402
from inseg_log.sources.spec import open_source  # noqa: E402
from replayer.slam_benchmark import run_ours  # noqa: E402

_SEVEN_SCENES = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"


def residuals(frames: list, map_frames: range) -> np.ndarray:
    """(M, 5) float32 rows (frame, u, v, measured, rendered) in pixels and metres."""
    cfg = SlamConfig(pose_source="ground_truth", render_stride=1)
    slam = DenseSlam(cfg)
    for i in map_frames:
        f = frames[i]
        slam.step(f.color, f.depth, f.intrinsics, f.gt_pose)
    h, w = frames[0].depth.shape
    rows = []
    for i, f in enumerate(frames):
        k = f.intrinsics.matrix()
        d = np.where((f.depth >= cfg.depth_min) & (f.depth <= cfg.depth_max), f.depth, 0)
        d = d.astype(np.float32)
        model = slam._render(w, h, k, slam._view_blocks(d, k, f.gt_pose), f.gt_pose)
        vertex, normal, valid = vertex_normal_maps(d, k, cfg.normal_max_rel_jump)
        rel, *_ = icp_point_to_plane(
            vertex, normal, valid, model.vertex, model.normal, k, np.eye(4), cfg.icp_strides,
            cfg.icp_iterations, cfg.icp_max_dist, cfg.icp_min_cos, cfg.icp_min_step,
            cfg.icp_damping, None,
        )  # fmt: skip
        pose = f.gt_pose @ rel
        r = slam._render(w, h, k, slam._view_blocks(d, k, pose), pose).depth
        ok = (d > 0) & (r > 0) & (np.abs(d - r) < 0.05)
        v, u = np.nonzero(ok)
        rows.append(np.stack([np.full(len(u), i), u, v, d[ok], r[ok]], 1))
    return np.concatenate(rows).astype(np.float32)


def block_pattern(res: np.ndarray, first: int, stop: int) -> np.ndarray:
    """(6, 8) median measured - rendered (mm) per 40 x 40 pixel block over frames [first, stop)."""
    i, u, v, d, r = res.T
    s = (i >= first) & (i < stop)
    key = (v[s] // 40).astype(int) * 8 + (u[s] // 40).astype(int)
    diff = 1000.0 * (d[s] - r[s])
    out = np.full(48, np.nan)
    order = np.argsort(key, kind="stable")
    uniq, start, count = np.unique(key[order], return_index=True, return_counts=True)
    for kk, st, c in zip(uniq, start, count, strict=True):
        if c >= 500:
            out[kk] = np.median(diff[order][st : st + c])
    return out.reshape(6, 8)


@dataclasses.dataclass
class DepthTable:
    """Multipliers (rows, cols, bins) per pixel block and depth bin (centres ``z0 + j*step``)."""

    table: np.ndarray
    block: int
    z0: float
    step: float

    def apply(self, depth: np.ndarray) -> np.ndarray:
        h, w = depth.shape
        nz = self.table.shape[2]
        vv, uu = np.mgrid[0:h, 0:w]
        z = np.clip((depth - self.z0) / self.step, 0, nz - 1)
        j0 = np.floor(z).astype(int)
        j1 = np.minimum(j0 + 1, nz - 1)
        t = z - j0
        cells = self.table[vv // self.block, uu // self.block]
        m0 = np.take_along_axis(cells, j0[..., None], 2)[..., 0]
        m1 = np.take_along_axis(cells, j1[..., None], 2)[..., 0]
        return np.where(depth > 0, depth * (m0 * (1 - t) + m1 * t), 0).astype(np.float32)


def fit_table(
    res: np.ndarray, frames: range, size: tuple[int, int], block: int, step: float
) -> DepthTable:
    """Median rendered / measured per cell over ``frames``; 1 where a cell has < 50 pixels."""
    i, u, v, d, r = res.T
    s = (i >= frames.start) & (i < frames.stop)
    u, v, d, r = u[s], v[s], d[s], r[s]
    z0 = 0.75
    nz = round((3.5 - z0) / step) + 1
    nbv, nbu = -(-size[0] // block), -(-size[1] // block)
    j = np.clip(np.round((d - z0) / step), 0, nz - 1).astype(int)
    key = ((v // block).astype(int) * nbu + (u // block).astype(int)) * nz + j
    ratio = r / d
    order = np.argsort(key, kind="stable")
    uniq, start, count = np.unique(key[order], return_index=True, return_counts=True)
    table = np.ones(nbv * nbu * nz)
    for kk, st, c in zip(uniq, start, count, strict=True):
        if c >= 50:
            table[kk] = np.median(ratio[order][st : st + c])
    return DepthTable(table.reshape(nbv, nbu, nz), block, z0, step)


def slam_rows(frames: list, label: str) -> None:
    gt = np.array([f.gt_pose for f in frames])
    for first, stop in ((0, 100), (100, 200), (0, 200)):
        if stop > len(frames):
            continue
        s = run_ours(frames[first:stop], SlamConfig()).summary(gt[first:stop])
        print(
            f"  {label:<32} frames {first}-{stop - 1}: ATE {100 * s['ate_aligned_m']:.2f} cm "
            f"({100 * s['ate_sim3_aligned_m']:.2f}), scale {s['sim3_scale']:.3f}"
        )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", nargs="?", default=f"7scenes:{_SEVEN_SCENES}")
    p.add_argument("--block", type=int, default=16, help="pixel block of the table")
    p.add_argument("--bin", type=float, default=0.5, help="depth bin of the table (m)")
    args = p.parse_args()
    frames = list(open_source(args.source))[:200]
    if len(frames) < 200 or frames[0].gt_pose is None:
        print("needs 200 frames with ground-truth poses", file=sys.stderr)
        return 2
    res = residuals(frames, range(0, 100))
    for first, stop in ((0, 100), (100, 200)):
        print(f"median measured - rendered (mm) per 40 px block, frames {first}-{stop - 1}:")
        print(np.array2string(block_pattern(res, first, stop), precision=1, suppress_small=True))
    size = frames[0].depth.shape
    slam_rows(frames, "raw depth")
    for name, fit in (("oracle table (frames 0-199)", range(0, 200)),
                      ("table of frames 0-99", range(0, 100))):  # fmt: skip
        table = fit_table(res, fit, size, args.block, args.bin)
        spread = np.percentile(1000 * (table.table - 1), [1, 50, 99])
        print(f"{name}: multiplier - 1 (per mille) p1 / p50 / p99 {np.round(spread, 2)}")
        fixed = [dataclasses.replace(f, depth=table.apply(f.depth)) for f in frames]
        slam_rows(fixed, name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
