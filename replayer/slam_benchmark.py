"""Side-by-side SLAM benchmark: our SLAM stage alone against Open3D's tensor SLAM pipeline.

Both run on the same frames (the source's, at the processing resolution), the same voxel size and
depth range, both start at the first frame's ground-truth pose. Reported per system: aligned ATE
(TUM, rigid Horn alignment), similarity-aligned ATE (with scale; a diagnostic for biased sensor
depth), unaligned ATE, wall and CPU time per frame (median), tracking failures; and the ratios
ours / Open3D. Open3D's pipeline is the one of its ``examples/python/t_reconstruction_system/
dense_slam.py``: ``o3d.t.pipelines.slam.Model`` frame-to-model point-to-plane odometry against
its ray-cast model, integrate, ray-cast.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from inseg_log.algorithms.slam import DenseSlam, SlamConfig
from inseg_log.algorithms.trajectory_metrics import ate_rmse, rigid_alignment
from inseg_log.frame import Frame


@dataclass
class SystemRun:
    """One system's trajectory and timings over a sequence.

    Attributes:
        poses: (N, 4, 4) float64 estimated camera-to-world poses.
        wall_ms, cpu_ms: (N,) per-frame wall time and process CPU time (all threads), ms.
        failures: frames whose tracking was rejected.
        extra: system-specific counters (e.g. relocalisations).
    """

    poses: np.ndarray
    wall_ms: np.ndarray
    cpu_ms: np.ndarray
    failures: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self, gt: np.ndarray) -> dict[str, Any]:
        """JSON-able figures against ground truth ``gt`` (N, 4, 4)."""
        ok = np.all(np.isfinite(self.poses.reshape(len(self.poses), -1)), axis=1)
        est, ref = self.poses[ok], gt[ok]
        return {
            "ate_aligned_m": ate_rmse(est, ref),
            "ate_sim3_aligned_m": ate_rmse(est, ref, with_scale=True),
            "ate_unaligned_m": ate_rmse(est, ref, align=False),
            # Scale of the similarity alignment: ~1 / depth bias; a depth_scale to try.
            "sim3_scale": rigid_alignment(est[:, :3, 3], ref[:, :3, 3], with_scale=True)[2],
            "median_wall_ms": float(np.median(self.wall_ms)),
            "median_cpu_ms": float(np.median(self.cpu_ms)),
            "mean_wall_ms": float(np.mean(self.wall_ms)),
            "failures": int(self.failures),
            "frames": len(self.poses),
            **self.extra,
        }


def run_ours(frames: Sequence[Frame], config: SlamConfig) -> SystemRun:
    """Our SLAM (``DenseSlam``, the SLAM stage's algorithm) over ``frames``; GT seeds frame 0."""
    slam = DenseSlam(config)
    poses, wall, cpu, fails = [], [], [], 0
    states: dict[str, int] = {}
    for f in frames:
        c0, t0 = time.process_time(), time.perf_counter()
        res = slam.step(f.color, f.depth, f.intrinsics, f.gt_pose)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        poses.append(res.pose)
        fails += not res.tracking_ok
        state = getattr(res, "state", "tracking" if res.tracking_ok else "lost")
        states[state] = states.get(state, 0) + 1
    return SystemRun(
        np.array(poses), 1e3 * np.array(wall), 1e3 * np.array(cpu), fails,
        {
            "states": states,
            "keyframes": len(slam.keyframes),
            "keyframe_store_bytes": slam.keyframes.nbytes,
            "snapshot_bytes": int(sum(v.nbytes for v in slam.snapshot().values())),
        },
    )  # fmt: skip


def run_open3d(
    frames: Sequence[Frame],
    voxel_size: float,
    depth_min: float,
    depth_max: float,
    trunc_voxels: float = 8.0,
    depth_diff: float = 0.07,
    block_count: int = 40000,
    depth_scale: float = 1.0,
) -> SystemRun:
    """Open3D's tensor dense SLAM (``o3d.t.pipelines.slam``) on CPU over ``frames``.

    Defaults (truncation 8 voxels, association distance 0.07 m, 16^3 blocks) are those of
    Open3D's ``dense_slam.py`` example; voxel size, depth range and depth scale (applied to
    the input depth, as ours does) follow ours.
    """
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    k = o3c.Tensor(frames[0].intrinsics.matrix(), o3c.float64)
    t_cur = np.array(frames[0].gt_pose if frames[0].gt_pose is not None else np.eye(4))
    model = o3d.t.pipelines.slam.Model(
        voxel_size, 16, block_count, o3c.Tensor(t_cur), device
    )
    h, w = frames[0].depth.shape
    input_frame = o3d.t.pipelines.slam.Frame(h, w, k, device)
    raycast_frame = o3d.t.pipelines.slam.Frame(h, w, k, device)
    poses, wall, cpu, fails = [], [], [], 0
    for i, f in enumerate(frames):
        c0, t0 = time.process_time(), time.perf_counter()
        depth = f.depth * np.float32(depth_scale) if depth_scale != 1.0 else f.depth
        depth = np.where((depth >= depth_min) & (depth <= depth_max), depth, 0)
        input_frame.set_data_from_image(
            "depth", o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, np.float32)))
        )
        input_frame.set_data_from_image(
            "color", o3d.t.geometry.Image(o3c.Tensor((f.color / 255.0).astype(np.float32)))
        )
        if i > 0:
            try:
                result = model.track_frame_to_model(
                    input_frame, raycast_frame, 1.0, depth_max, depth_diff
                )
                t_cur = t_cur @ result.transformation.numpy()
            except RuntimeError:  # Open3D raises when odometry finds too few correspondences
                fails += 1
        poses.append(t_cur.copy())
        model.update_frame_pose(i, o3c.Tensor(t_cur))
        model.integrate(input_frame, 1.0, depth_max, trunc_voxels)
        model.synthesize_model_frame(
            raycast_frame, 1.0, depth_min, depth_max, trunc_voxels, False
        )
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return SystemRun(np.array(poses), 1e3 * np.array(wall), 1e3 * np.array(cpu), fails)


def run_open3d_isolated(
    frames: Sequence[Frame], target: Callable[..., SystemRun] | None = None, **kwargs: Any
) -> SystemRun:
    """:func:`run_open3d` in a child process: Open3D's SLAM pipeline has been seen to die of a
    segmentation fault on a loaded machine; that must fail the comparison, not kill the caller.

    ``target`` (default :func:`run_open3d`, a module-level function) is called with ``frames``
    and ``kwargs``. Raises RuntimeError when the child dies.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        try:
            return pool.submit(target or run_open3d, list(frames), **kwargs).result()
        except BrokenProcessPool:
            raise RuntimeError("Open3D's SLAM pipeline crashed (its process died)") from None


def _ground_truth(name: str, frames: Sequence[Frame], what: str = "the ATE") -> np.ndarray:
    """(N, 4, 4) ground-truth poses of ``frames``; ValueError when a frame has none."""
    if not frames:
        raise ValueError(f"{name}: no frames")
    if any(f.gt_pose is None for f in frames):
        raise ValueError(f"{name}: every frame needs a ground-truth pose for {what}")
    return np.array([f.gt_pose for f in frames], np.float64)


# Calibration: fewer frames or a camera that hardly moves do not show a trajectory's scale.
MIN_CALIBRATION_FRAMES = 10
MIN_CALIBRATION_SPREAD_M = 0.05


def calibrate_depth_scale(
    name: str,
    frames: Sequence[Frame],
    config: SlamConfig,
    tolerance: float = 0.002,
    max_iterations: int = 4,
    decimals: int = 3,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Estimate ``slam.depth_scale`` on calibration frames with ground truth.

    Depth biased by a factor ``c`` (measured = c x true) makes the tracked trajectory ``c``
    times too long (rotations are unaffected), so the scale ``k`` of the similarity (Sim(3),
    Umeyama) alignment of our trajectory to the ground truth is ``1 / c``. Fixed-point
    iteration: track ``frames`` with depth scale ``s`` (starting at ``config.depth_scale``),
    measure ``k``, set ``s <- s k``, until ``|k - 1| <= tolerance`` or ``max_iterations``
    tracking runs. The result is rounded to ``decimals`` (so ``--set slam.depth_scale=`` with
    the printed value reproduces it). Only ``frames`` are used: choose them disjoint from the
    frames you report on.

    Returns a JSON-able dict: ``depth_scale`` (the estimate), ``frames``, ``converged``,
    ``gt_spread_m`` (RMS distance of the GT camera positions from their centroid) and
    ``iterations`` (per tracking run: ``depth_scale`` tried, ``sim3_scale``, ``ate_aligned_m``,
    ``ate_sim3_aligned_m``, ``failures``). Raises ValueError (one line) for frames without
    ground truth, fewer than ``MIN_CALIBRATION_FRAMES`` frames or a camera whose GT positions
    spread less than ``MIN_CALIBRATION_SPREAD_M``.
    """
    gt = _ground_truth(name, frames, "a depth-scale calibration")
    if len(frames) < MIN_CALIBRATION_FRAMES:
        raise ValueError(
            f"{name}: a depth-scale calibration needs >= {MIN_CALIBRATION_FRAMES} frames, "
            f"got {len(frames)}"
        )
    p = gt[:, :3, 3]
    spread = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
    if spread < MIN_CALIBRATION_SPREAD_M:
        raise ValueError(
            f"{name}: the camera moves too little in the calibration frames for a scale "
            f"(GT positions spread {100 * spread:.1f} cm RMS, >= "
            f"{100 * MIN_CALIBRATION_SPREAD_M:.0f} cm needed)"
        )
    scale = float(config.depth_scale)
    iterations: list[dict[str, Any]] = []
    converged = False
    for _ in range(max_iterations):
        run = run_ours(frames, config.model_copy(update={"depth_scale": scale}))
        s = run.summary(gt)
        iterations.append({
            "depth_scale": scale, "sim3_scale": s["sim3_scale"],
            "ate_aligned_m": s["ate_aligned_m"], "ate_sim3_aligned_m": s["ate_sim3_aligned_m"],
            "failures": s["failures"],
        })  # fmt: skip
        if log:
            log(
                f"{name}: calibration, depth_scale {scale:.4f}: sim3 scale "
                f"{s['sim3_scale']:.4f}, ATE {100 * s['ate_aligned_m']:.2f} cm"
            )
        new = round(scale * s["sim3_scale"], decimals)
        if abs(s["sim3_scale"] - 1.0) <= tolerance or new == scale:
            converged = True
            break
        if not 0.5 < new < 2.0:  # slam.depth_scale's bounds: tracking failed, not a bias
            raise ValueError(
                f"{name}: the depth-scale calibration left (0.5, 2) ({new:.3f}): check the "
                "tracking of the calibration frames"
            )
        scale = new
    return {
        "method": "sim3_fixed_point",
        "depth_scale": round(scale if converged else new, decimals),
        "frames": len(frames),
        "converged": converged,
        "tolerance": tolerance,
        "gt_spread_m": spread,
        "iterations": iterations,
    }


def compare(
    name: str,
    frames: Sequence[Frame],
    config: SlamConfig,
    open3d: bool = True,
    log: Callable[[str], None] | None = None,
    also_raw: bool = False,
) -> dict[str, Any]:
    """Run both systems on ``frames`` (which need ground-truth poses) and compare them.

    Both start at the first frame's ground-truth pose (a window of a sequence starts at its
    own first frame's). ``also_raw``: where ``config.depth_scale`` is not 1, both systems also
    run on the unscaled depth (``ours_raw_depth``, ``open3d_raw_depth``).
    """
    gt = _ground_truth(name, frames)
    out: dict[str, Any] = {
        "sequence": name,
        "frames": len(frames),
        "first_frame": int(frames[0].index),  # the window's first frame (its GT pose seeds both)
        "width": int(frames[0].depth.shape[1]),
        "height": int(frames[0].depth.shape[0]),
        "voxel_size_m": config.voxel_size,
        "depth_scale": config.depth_scale,
    }
    ours = run_ours(frames, config).summary(gt)
    out["ours"] = ours
    if log:
        ate, ms = 100 * ours["ate_aligned_m"], ours["median_wall_ms"]
        log(f"{name}: ours ATE {ate:.2f} cm, {ms:.1f} ms")
    if open3d:
        o3 = run_open3d_isolated(
            frames, voxel_size=config.voxel_size, depth_min=config.depth_min,
            depth_max=config.depth_max, depth_scale=config.depth_scale,
        ).summary(gt)  # fmt: skip
        out["open3d"] = o3
        out["ratio_ours_over_open3d"] = {
            "ate_aligned": ours["ate_aligned_m"] / o3["ate_aligned_m"],
            "ate_sim3_aligned": ours["ate_sim3_aligned_m"] / o3["ate_sim3_aligned_m"],
            "median_wall_ms": ours["median_wall_ms"] / o3["median_wall_ms"],
            "median_cpu_ms": ours["median_cpu_ms"] / o3["median_cpu_ms"],
        }
        if log:
            log(
                f"{name}: Open3D ATE {100 * o3['ate_aligned_m']:.2f} cm, "
                f"{o3['median_wall_ms']:.1f} ms"
            )
    if also_raw and config.depth_scale != 1.0:
        raw = config.model_copy(update={"depth_scale": 1.0})
        out["ours_raw_depth"] = run_ours(frames, raw).summary(gt)
        if open3d:
            out["open3d_raw_depth"] = run_open3d_isolated(
                frames, voxel_size=config.voxel_size, depth_min=config.depth_min,
                depth_max=config.depth_max, depth_scale=1.0,
            ).summary(gt)  # fmt: skip
            out["ratio_ours_over_open3d_raw_depth"] = {
                "ate_aligned": ours["ate_aligned_m"] / out["open3d_raw_depth"]["ate_aligned_m"]
            }
        if log:
            line = f"{name}: raw depth: ours ATE {100 * out['ours_raw_depth']['ate_aligned_m']:.2f}"
            if open3d:
                line += f", Open3D {100 * out['open3d_raw_depth']['ate_aligned_m']:.2f}"
            log(line + " cm")
    return out


def format_results(results: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of :func:`compare` results."""
    lines = [
        "sequence                            frames   ours ATE (sim3)   Open3D ATE (sim3)  "
        "ours ms (cpu)   Open3D ms (cpu)",
    ]
    for r in results:
        o = r["ours"]
        first = r.get("first_frame", 0)
        window = f"{first}-{first + r['frames'] - 1}"
        row = (
            f"{r['sequence'][:32]:<32} {window:>9}   {100 * o['ate_aligned_m']:5.2f} "
            f"({100 * o['ate_sim3_aligned_m']:4.2f}) cm"
        )
        if "open3d" in r:
            p = r["open3d"]
            row += (
                f"   {100 * p['ate_aligned_m']:5.2f} ({100 * p['ate_sim3_aligned_m']:4.2f}) cm"
                f"   {o['median_wall_ms']:5.1f} ({o['median_cpu_ms']:5.1f})"
                f"   {p['median_wall_ms']:5.1f} ({p['median_cpu_ms']:5.1f})"
            )
        else:
            row += f"   {'-':>21}   {o['median_wall_ms']:5.1f} ({o['median_cpu_ms']:5.1f})"
        if r.get("depth_scale", 1.0) != 1.0:
            row += f"   depth_scale {r['depth_scale']:.3f}"
        lines.append(row)
        if "ours_raw_depth" in r:
            o, p = r["ours_raw_depth"], r.get("open3d_raw_depth")
            row = (
                f"{'  raw depth (depth_scale 1)':<32} {window:>9}   "
                f"{100 * o['ate_aligned_m']:5.2f} ({100 * o['ate_sim3_aligned_m']:4.2f}) cm"
            )
            if p:
                a, b = 100 * p["ate_aligned_m"], 100 * p["ate_sim3_aligned_m"]
                row += f"   {a:5.2f} ({b:4.2f}) cm"
            lines.append(row)
    return "\n".join(lines)
