"""Tracking loss and relocalisation on a real sequence with ground truth (``inseg-log bench-slam
--blackout``): the camera is covered for a while and comes back somewhere else.

The frames ``0 .. start-1`` are tracked, the next ``length`` are dark (colour and depth zero),
then the sequence goes on from frame ``resume`` (before ``start``: back to a view the map holds;
after it: carried on). Reported: the camera's jump, how many frames after the blackout tracking
was re-localised and fused again and how, and the fused frames' position error against the
ground truth (unaligned) and against an uninterrupted run of the same frames. Ground truth seeds
frame 0 only; our SLAM alone (Open3D's pipeline has no relocalisation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from inseg_log.algorithms.slam import DenseSlam, SlamConfig, SlamResult
from inseg_log.algorithms.slam_keyframes import pose_distance
from inseg_log.frame import Frame


@dataclass(frozen=True)
class Blackout:
    """Frames ``start .. start+length-1`` dark; the sequence goes on from frame ``resume``."""

    start: int
    length: int
    resume: int

    @classmethod
    def parse(cls, text: str) -> Blackout:
        """``START:LENGTH`` (resume where the dark frames end) or ``START:LENGTH:RESUME``;
        ValueError with one line when malformed."""
        try:
            parts = [int(p) for p in text.split(":")]
        except ValueError:
            parts = []
        if len(parts) not in (2, 3) or parts[0] < 1 or parts[1] < 1 or min(parts) < 0:
            raise ValueError(
                f"--blackout {text!r}: give START:LENGTH or START:LENGTH:RESUME "
                "(START >= 1 frames tracked first, LENGTH >= 1 dark frames)"
            )
        start, length = parts[0], parts[1]
        return cls(start, length, parts[2] if len(parts) == 3 else start + length)


def _run(frames: Sequence[tuple[np.ndarray, np.ndarray]], first: Frame,
         config: SlamConfig) -> list[SlamResult]:  # fmt: skip
    slam = DenseSlam(config)
    return [
        slam.step(color, depth, first.intrinsics, first.gt_pose if n == 0 else None)
        for n, (color, depth) in enumerate(frames)
    ]


def _rms_cm(values: Sequence[float]) -> float:
    return float(100 * np.sqrt(np.mean(np.square(values))))


def blackout_run(
    name: str, frames: Sequence[Frame], config: SlamConfig, blackout: Blackout
) -> dict[str, Any]:
    """Run the blackout on ``frames`` (which need ground-truth poses) and report (JSON-able)."""
    n = len(frames)
    if blackout.start >= n or blackout.resume >= n:
        b = blackout
        raise ValueError(
            f"{name}: --blackout {b.start}:{b.length}:{b.resume} needs more than "
            f"{max(b.start, b.resume)} frames, the sequence has {n} (raise --frames?)"
        )
    if any(f.gt_pose is None for f in frames):
        raise ValueError(f"{name}: --blackout needs ground-truth poses for every frame")
    first = frames[0]
    dark = (np.zeros_like(first.color), np.zeros_like(first.depth))
    resumed = list(range(blackout.resume, n))
    seq = [(f.color, f.depth) for f in frames[: blackout.start]] + [dark] * blackout.length
    seq += [(frames[i].color, frames[i].depth) for i in resumed]
    after = _run(seq, first, config)[blackout.start + blackout.length :]
    reference = _run([(f.color, f.depth) for f in frames], first, config)  # never lost

    before, back = frames[blackout.start - 1].gt_pose, frames[blackout.resume].gt_pose
    jump_m, jump_deg = pose_distance(before, back)
    found = next((k for k, r in enumerate(after) if r.state == "relocalised"), None)
    fused = [k for k, r in enumerate(after) if r.tracking_ok]
    out: dict[str, Any] = {
        "sequence": name,
        "blackout": {
            "start": blackout.start, "length": blackout.length, "resume": blackout.resume
        },
        "jump_m": jump_m,
        "jump_deg": jump_deg,
        "relocalised_after_frames": found,  # frames after the blackout; None: never
        "relocalised_how": after[found].reason if found is not None else None,
        "fused_again_after_frames": fused[0] if fused else None,
        "frames_after": len(after),
        "frames_fused_after": len(fused),
        "states_after": [r.state for r in after[:20]],
    }
    if fused:
        truth = [frames[resumed[k]].gt_pose for k in fused]
        ours = [after[k].pose for k in fused]
        ref = [reference[resumed[k]].pose for k in fused]
        gt_err = [pose_distance(p, g)[0] for p, g in zip(ours, truth, strict=True)]
        ref_gt = [pose_distance(p, g)[0] for p, g in zip(ref, truth, strict=True)]
        vs_ref = [pose_distance(p, q) for p, q in zip(ours, ref, strict=True)]
        out.update(
            error_vs_gt_rms_cm=_rms_cm(gt_err),
            error_vs_gt_max_cm=float(100 * max(gt_err)),
            uninterrupted_error_vs_gt_rms_cm=_rms_cm(ref_gt),
            vs_uninterrupted_max_cm=float(100 * max(t for t, _ in vs_ref)),
            vs_uninterrupted_max_deg=float(max(r for _, r in vs_ref)),
        )
    return out


def format_blackout(result: dict[str, Any]) -> str:
    """A few lines of one :func:`blackout_run` result."""
    b = result["blackout"]
    lines = [
        f"{result['sequence']}: frames 0-{b['start'] - 1} tracked, {b['length']} dark, then from "
        f"frame {b['resume']} (the camera moved {100 * result['jump_m']:.1f} cm, "
        f"{result['jump_deg']:.1f} deg)",
    ]
    if result["relocalised_after_frames"] is None:
        lines.append(f"  never re-localised ({result['frames_after']} frames after the blackout)")
        return "\n".join(lines)
    lines.append(
        f"  re-localised {result['relocalised_after_frames']} frames after the blackout "
        f"({result['relocalised_how']}), fused again after {result['fused_again_after_frames']}"
    )
    if "error_vs_gt_rms_cm" in result:
        lines.append(
            f"  {result['frames_fused_after']} frames fused after it: error vs GT rms "
            f"{result['error_vs_gt_rms_cm']:.2f} cm, max {result['error_vs_gt_max_cm']:.2f} cm "
            f"(uninterrupted run: rms {result['uninterrupted_error_vs_gt_rms_cm']:.2f} cm); "
            f"vs the uninterrupted run max {result['vs_uninterrupted_max_cm']:.2f} cm / "
            f"{result['vs_uninterrupted_max_deg']:.2f} deg"
        )
    return "\n".join(lines)
