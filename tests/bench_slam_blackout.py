"""Relocalisation on the real 7-Scenes sample (docs/results.md, "Relocalisation on real
frames"): frames 0..A-1 tracked, the camera covered for B frames (colour and depth zero), then
the camera is at frame C and goes on to frame D-1 (C < A: back to a view it mapped).

    .venv/bin/python tests/bench_slam_blackout.py 100 15 0 20    # A B C [D]
    .venv/bin/python tests/bench_slam_blackout.py 80 15 120 --set reloc_global=true

Prints the camera's jump, the SLAM state of the frames after the blackout, the first frame
fused again, and the fused frames' position error against the ground truth and against an
uninterrupted run of the same frames. Ground truth seeds frame 0 only.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from inseg_log.algorithms.slam import DenseSlam, SlamConfig, SlamResult
from inseg_log.replayer.benchmark import load_frames

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"


def _run(
    seq: list[tuple[np.ndarray, np.ndarray]], k, first_gt: np.ndarray, config: SlamConfig
) -> list[SlamResult]:
    slam = DenseSlam(config)
    return [slam.step(c, d, k, first_gt if n == 0 else None) for n, (c, d) in enumerate(seq)]


def relocalised_at(results: list[SlamResult]) -> int | None:
    """Index of the first relocalised frame (its reason names how), None when none."""
    return next((n for n, r in enumerate(results) if r.state == "relocalised"), None)


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name in ("before", "blackout", "resume"):
        parser.add_argument(name, type=int)
    parser.add_argument("end", type=int, nargs="?", default=200)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a SlamConfig field for the interrupted run (repeatable)")  # fmt: skip
    args = parser.parse_args()
    config = SlamConfig.model_validate(dict(item.split("=", 1) for item in args.set))
    frames = list(load_frames(f"7scenes:{SAMPLE}", 320, 240, 200))
    k, first_gt = frames[0].intrinsics, frames[0].gt_pose
    dark = (np.zeros_like(frames[0].color), np.zeros_like(frames[0].depth))
    resumed = list(range(args.resume, args.end))
    seq = [(f.color, f.depth) for f in frames[: args.before]] + [dark] * args.blackout
    seq += [(frames[i].color, frames[i].depth) for i in resumed]
    t0 = time.perf_counter()
    results = _run(seq, k, first_gt, config)[args.before + args.blackout :]
    seconds = time.perf_counter() - t0
    reference = _run([(f.color, f.depth) for f in frames], k, first_gt, SlamConfig())

    a, b = frames[args.before - 1].gt_pose, frames[args.resume].gt_pose
    print(
        f"jump frame {args.before - 1} -> {args.resume}: "
        f"{np.linalg.norm(a[:3, 3] - b[:3, 3]) * 100:.1f} cm, {_rotation_deg(a, b):.1f} deg"
    )
    states = [f"{i}:{r.state}" for i, r in zip(resumed, results, strict=True)]
    print("after the blackout:", " ".join(states[:12]))
    found = relocalised_at(results)
    how = results[found].reason if found is not None else "never re-localised"
    print(f"interrupted run: {seconds:.1f} s for {len(seq)} frames; {how}")
    fused = [n for n, r in enumerate(results) if r.tracking_ok]
    if not fused:
        print(f"never fused again ({results[-1].reason})")
        return
    print(f"first fused frame: {resumed[fused[0]]} ({fused[0]} frames after the blackout)")
    gt_err = [np.linalg.norm(results[n].pose[:3, 3] - frames[resumed[n]].gt_pose[:3, 3])
              for n in fused]  # fmt: skip
    ref = [reference[resumed[n]].pose for n in fused]
    pairs = list(zip(fused, ref, strict=True))
    ref_err = [np.linalg.norm(results[n].pose[:3, 3] - p[:3, 3]) for n, p in pairs]
    ref_rot = [_rotation_deg(results[n].pose, p) for n, p in pairs]
    ref_gt = [np.linalg.norm(p[:3, 3] - frames[resumed[n]].gt_pose[:3, 3])
              for n, p in pairs]  # fmt: skip
    print(
        f"{len(fused)} frames fused after it: position error vs GT rms "
        f"{np.sqrt(np.mean(np.square(gt_err))) * 100:.2f} cm, max {max(gt_err) * 100:.2f} cm "
        f"(uninterrupted run, same frames: rms {np.sqrt(np.mean(np.square(ref_gt))) * 100:.2f} "
        f"cm); vs the uninterrupted run: max {max(ref_err) * 100:.2f} cm / {max(ref_rot):.2f} deg"
    )


if __name__ == "__main__":
    main()
