"""Progress bar and end-of-run summary for recording commands."""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
from tqdm import tqdm

from inseg_log.commands.common import human_bytes


class FrameProgress:
    """A tqdm bar advanced once per processed frame (on stderr)."""

    def __init__(self, total: int | None, enabled: bool = True, desc: str = "frames") -> None:
        self._bar = tqdm(
            total=total,
            unit="frame",
            desc=desc,
            disable=not enabled,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        #: ``time.perf_counter()`` when the first frame was done (None before).
        self.first_done: float | None = None

    def update(self, frame: Any, inputs: Any, result: Any) -> None:
        if self.first_done is None:
            self.first_done = time.perf_counter()
        self._bar.update(1)

    def __enter__(self) -> FrameProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.close()


def print_summary(summary: Any, first_done: float | None = None) -> None:
    """What was recorded, in a few lines: frames, the median time per frame (frames after the
    first; what ``inseg-log bench`` reports) and the warm-up (the first frame) apart.

    ``first_done``: ``time.perf_counter()`` when the first frame was done (e.g.
    ``FrameProgress.first_done``), to say how long after the process started that was.
    """
    from inseg_log.frame_timing import FrameTiming, process_start

    print(f"wrote {summary.path} ({human_bytes(summary.bytes)})")
    status = " (interrupted)" if summary.interrupted else ""
    print(
        f"  frames: {summary.frames} ({summary.processed} processed, {summary.skipped} "
        f"skipped){status}, {summary.wall_s:.1f} s in all"
    )
    timing = FrameTiming.of(getattr(summary, "frame_ms", []))
    after = None if first_done is None else first_done - process_start()
    print(f"  {timing.format_line(after)}")
    if summary.frames:
        print(f"  bytes per frame: {human_bytes(summary.bytes / summary.frames)}")
    if summary.stage_ms:
        parts = [
            f"{name} {np.median(ms[1:] if len(ms) > 1 else ms):.1f}"
            for name, ms in summary.stage_ms.items()
        ]
        print(f"  stage median ms (after the first frame): {', '.join(parts)}")
    topics = [t for t in summary.channels if not t.startswith(("/timing/", "/snapshot/"))]
    print(f"  channels: {', '.join(topics)} + timing and snapshots")
    print_notes(getattr(summary, "notes", None))


def print_notes(notes: Any) -> None:
    """The stages' notes on frames (``inseg_log.frame_notes``), one line each, if any."""
    if notes:
        print("  notes on frames:")
        for line in notes.lines():
            print(f"    {line}")
