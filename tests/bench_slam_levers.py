"""Tracking / fusion levers of issue 17, session 5, measured without changing the code base.

Run: .venv/bin/python tests/bench_slam_levers.py [--levers base symmetric ...]
       [--rooms 1000 1001 ...] [--frames 200] [--seven-scenes PATH]

Each lever is applied by a patch that exists only while this script runs (a copy of the ICP
kernel with the change, or a wrapper around the TSDF integration); the default code path is
untouched. Per lever it prints the aligned ATE (cm), the similarity-aligned ATE in brackets and
the similarity scale of our SLAM (``DenseSlam`` with the default ``SlamConfig``) on the 7-Scenes
sample's frames 0-99, 100-199 and 0-199 (each window alone, from its first GT pose) and on the
synthetic rooms (frames 0..N-1). Levers:

- ``base``: the defaults.
- ``symmetric``: symmetric point-to-plane ICP (Rusinkiewicz, SIGGRAPH 2019): the residual
  along the normalised sum of the model normal and the rotated frame normal, linearised with
  that normal held fixed per Gauss-Newton iteration.
- ``assoc1`` / ``assoc2``: ICP association distance proportional to the point's depth,
  ``icp_max_dist x z / z_ref`` with ``z_ref`` = 1 m / 2 m (far points are noisier).
- ``decay90`` / ``decay70``: a decaying TSDF: before each integration the weights of the voxels
  in the frustum blocks are multiplied by 0.9 / 0.7 (not below 3, the render's weight
  threshold), so old views stop dominating (an exponential window of ~10 / ~3 observations).
- ``A+B``: levers A and B together (e.g. ``decay90+assoc2``).
- ``nearmap_gt``: a diagnostic on the 7-Scenes sample only: the map of frames 0-99 is fused at
  their ground-truth poses, then frames 100-199 are tracked and fused by our SLAM from GT pose
  99; printed next to the same second half when our SLAM built the first half's map.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from inseg_log.algorithms import slam_icp, slam_map  # noqa: E402
from inseg_log.algorithms.slam import DenseSlam, SlamConfig  # noqa: E402
from inseg_log.algorithms.trajectory_metrics import ate_rmse, rigid_alignment  # noqa: E402
from inseg_log.sources.spec import open_source  # noqa: E402


@njit(cache=False, nogil=True)
def _normal_equations_variant(
    src_v, src_n, src_ok, stride, rot, trans, model_v, model_n, fx, fy, cx, cy, max_dist, min_cos,
    symmetric, z_ref,
):  # fmt: skip
    """``slam_icp._normal_equations`` with the two levers (same loop otherwise)."""
    hm, wm = model_v.shape[0], model_v.shape[1]
    ata = np.zeros((6, 6), np.float64)
    atb = np.zeros(6, np.float64)
    n_in = 0
    sse = 0.0
    h, w = src_v.shape[0], src_v.shape[1]
    j = np.zeros(6, np.float64)
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            if not src_ok[v, u]:
                continue
            sx, sy, sz = src_v[v, u, 0], src_v[v, u, 1], src_v[v, u, 2]
            px = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz + trans[0]
            py = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz + trans[1]
            pz = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz + trans[2]
            if pz <= 0.0:
                continue
            mu = int(np.floor(fx * px / pz + cx + 0.5))
            mv = int(np.floor(fy * py / pz + cy + 0.5))
            if mu < 0 or mv < 0 or mu >= wm or mv >= hm:
                continue
            mz = model_v[mv, mu, 2]
            if mz <= 0.0:
                continue
            nx, ny, nz = model_n[mv, mu, 0], model_n[mv, mu, 1], model_n[mv, mu, 2]
            dx = px - model_v[mv, mu, 0]
            dy = py - model_v[mv, mu, 1]
            dz = pz - mz
            lim = max_dist * pz / z_ref if z_ref > 0 else max_dist
            if dx * dx + dy * dy + dz * dz > lim * lim:
                continue
            n0, n1, n2 = src_n[v, u, 0], src_n[v, u, 1], src_n[v, u, 2]
            snx = rot[0, 0] * n0 + rot[0, 1] * n1 + rot[0, 2] * n2
            sny = rot[1, 0] * n0 + rot[1, 1] * n1 + rot[1, 2] * n2
            snz = rot[2, 0] * n0 + rot[2, 1] * n1 + rot[2, 2] * n2
            if snx * nx + sny * ny + snz * nz < min_cos:
                continue
            if symmetric:
                nx, ny, nz = nx + snx, ny + sny, nz + snz
                norm = np.sqrt(nx * nx + ny * ny + nz * nz)
                nx, ny, nz = nx / norm, ny / norm, nz / norm
            r = nx * dx + ny * dy + nz * dz
            j[0] = py * nz - pz * ny
            j[1] = pz * nx - px * nz
            j[2] = px * ny - py * nx
            j[3] = nx
            j[4] = ny
            j[5] = nz
            for a in range(6):
                atb[a] -= j[a] * r
                for b in range(a, 6):
                    ata[a, b] += j[a] * j[b]
            n_in += 1
            sse += r * r
    for a in range(6):
        for b in range(a):
            ata[a, b] = ata[b, a]
    return ata, atb, n_in, sse


@contextmanager
def icp_variant(symmetric: bool, z_ref: float) -> Iterator[None]:
    """Tracking and relocalisation ICP use the variant kernel inside the block."""
    orig = slam_icp._normal_equations

    def patched(*args):  # type: ignore[no-untyped-def]
        return _normal_equations_variant(*args, symmetric, z_ref)

    slam_icp._normal_equations = patched
    try:
        yield
    finally:
        slam_icp._normal_equations = orig


@contextmanager
def decaying_tsdf(gamma: float, floor: float = 3.0) -> Iterator[None]:
    """Weights of the voxels in the integrated blocks x ``gamma`` (not below ``floor``) first."""
    orig = slam_map.TsdfMap.integrate

    def integrate(self, blocks, depth, k, extrinsic, depth_max, trunc):  # type: ignore[no-untyped-def]
        buf, found = self.grid.hashmap().find(blocks)
        rows = buf.numpy()[found.numpy()].reshape(-1)
        weight = self._flat("weight").reshape(-1, slam_map.VOXELS_PER_BLOCK)
        sub = weight[rows]
        decayed = np.maximum(np.float32(floor), sub * np.float32(gamma))
        weight[rows] = np.where(sub > floor, decayed, sub)
        orig(self, blocks, depth, k, extrinsic, depth_max, trunc)

    slam_map.TsdfMap.integrate = integrate  # type: ignore[method-assign]
    try:
        yield
    finally:
        slam_map.TsdfMap.integrate = orig  # type: ignore[method-assign]


@contextmanager
def nothing() -> Iterator[None]:
    yield


LEVERS: dict[str, Callable[[], object]] = {
    "base": nothing,
    "symmetric": lambda: icp_variant(True, 0.0),
    "assoc1": lambda: icp_variant(False, 1.0),
    "assoc2": lambda: icp_variant(False, 2.0),
    "decay90": lambda: decaying_tsdf(0.9),
    "decay70": lambda: decaying_tsdf(0.7),
}


def lever(name: str) -> object:
    """A lever's patch: one of LEVERS, decayNN (gamma NN / 100) or assocZ (z_ref Z m)."""
    if name in LEVERS:
        return LEVERS[name]()
    if name.startswith("decay"):
        return decaying_tsdf(int(name[5:]) / 100)
    if name.startswith("assoc"):
        return icp_variant(False, float(name[5:]))
    raise SystemExit(f"unknown lever {name!r}")


def track(frames: list, slam: DenseSlam | None = None) -> np.ndarray:
    """Poses (N, 4, 4) of our SLAM over ``frames`` (a fresh default one unless given)."""
    slam = slam or DenseSlam(SlamConfig())
    return np.array([slam.step(f.color, f.depth, f.intrinsics, f.gt_pose).pose for f in frames])


def figure(est: np.ndarray, frames: list) -> str:
    gt = np.array([f.gt_pose for f in frames])
    scale = rigid_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=True)[2]
    return (f"{100 * ate_rmse(est, gt):.2f} ({100 * ate_rmse(est, gt, with_scale=True):.2f}) "
            f"s={scale:.3f}")  # fmt: skip


def near_map_gt(frames: list) -> None:
    """Frames 100-199 tracked against the map of frames 0-99 fused at GT / at our poses."""
    half = len(frames) // 2
    slam = DenseSlam(SlamConfig(pose_source="ground_truth"))
    for f in frames[:half]:
        slam.step(f.color, f.depth, f.intrinsics, f.gt_pose)
    slam.config = SlamConfig()  # from here on: track and fuse with the defaults
    est_gt_map = track(frames[half:], slam)
    ours = DenseSlam(SlamConfig())
    track(frames[:half], ours)
    est_our_map = track(frames[half:], ours)
    print(f"7-Scenes frames {half}-{len(frames) - 1} tracked after frames 0-{half - 1}:")
    print(f"  first half's map fused at GT poses:   {figure(est_gt_map, frames[half:])}")
    print(f"  first half's map fused by our SLAM:   {figure(est_our_map, frames[half:])}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--levers", nargs="*", default=[*LEVERS, "nearmap_gt"])
    ap.add_argument("--rooms", nargs="*", type=int, default=list(range(1000, 1008)))
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seven-scenes", default="7scenes:../shared/data/7scenes-redkitchen")
    args = ap.parse_args()
    os.chdir(ROOT)
    seven = list(open_source(args.seven_scenes, 320, 240, frames=200))
    rooms = {s: list(open_source(f"synthetic:seed={s}", 320, 240, frames=args.frames))
             for s in args.rooms}  # fmt: skip
    for name in args.levers:
        if name == "nearmap_gt":
            near_map_gt(seven)
            continue
        with ExitStack() as stack:
            for part in name.split("+"):  # "decay90+assoc2": both patches at once
                stack.enter_context(lever(part))  # type: ignore[arg-type]
            cells = [f"7S {a}-{b - 1}: {figure(track(seven[a:b]), seven[a:b])}"
                     for a, b in ((0, 100), (100, 200), (0, 200))]  # fmt: skip
            cells += [f"{s}: {figure(track(fr), fr)}" for s, fr in rooms.items()]
        print(f"{name:10s} " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
