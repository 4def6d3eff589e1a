"""Recover a truncated or damaged recording (kill -9, bad chunks) into a valid indexed MCAP file."""

from __future__ import annotations

import argparse
from pathlib import Path

EXIT_LOSSY = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="truncated or damaged .mcap or .mcap.partial")
    parser.add_argument("-o", "--output", type=Path, required=True, help="recovered .mcap")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")


def _frames_text(frames: list[int], limit: int = 12) -> str:
    shown = ", ".join(str(f) for f in frames[:limit])
    return shown + (f", ... ({len(frames)} frames)" if len(frames) > limit else "")


def run(args: argparse.Namespace) -> int:
    from inseg_log.recorder.recover import recover

    report = recover(args.input, args.output, force=args.force)
    last = "none" if report.last_frame is None else str(report.last_frame)
    print(
        f"recovered {report.messages} messages, {report.frames} frames (last frame {last}) "
        f"into {report.path}"
    )
    if report.complete:
        print("the recording was complete: nothing lost")
        return 0
    for problem in report.problems:
        print(f"  damaged: {problem}")
    if report.error:
        print(f"  damaged: {report.error}")
    if report.dropped_per_topic:
        per = ", ".join(f"{t} {n}" for t, n in sorted(report.dropped_per_topic.items()))
        print(f"  dropped {report.dropped_messages} messages: {per}")
    if report.dropped_frames:
        print(f"  frames with lost messages: {_frames_text(report.dropped_frames)}")
    if not report.finished:
        print("lossy: the recording never finished; data after the last complete chunk is lost")
    else:
        print("lossy: the damaged parts above were dropped; everything else is kept")
    return EXIT_LOSSY
