"""Per-frame wall time of a run: the warm-up (first frame) apart from the steady state.

The first frame of a process pays for one-off costs (numba kernels loaded or compiled, the
network's first call, memory growth), so a mean over a short run says little about either.
Summaries (``demo``, ``record``, ``info``) therefore report

* the **median** wall time per frame over the frames after the first (what ``inseg-log bench``
  reports as ``total_median_ms``: the same quantity, measured the same way), and
* the **warm-up**: the first frame's own time and, for a command, how long after the process
  started the first frame was done (imports, model loading, kernels, the frame).

Times are milliseconds of ``time.perf_counter``; a frame's time is the recorder's work on it
(pipeline, writing its messages), not the source's reading or rendering of it.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: Keys added to the recording's run-summary metadata (``inseg.summary``).
MEDIAN_KEY = "frame_median_ms"
P90_KEY = "frame_p90_ms"
FIRST_KEY = "first_frame_ms"

_IMPORTED = time.perf_counter()


def process_start() -> float:
    """``time.perf_counter()`` value of this process's start (Linux: from /proc; elsewhere the
    time this module was first imported, which the CLI does first). Computed once per process:
    /proc's uptime has 10 ms steps, so fresh estimates differ by a tick from call to call."""
    return _process_start(os.getpid())


@functools.cache
def _process_start(pid: int) -> float:
    """``process_start`` of process ``pid`` (the caller's; the key keeps a forked child's own)."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        started_ticks = int(fields[19])  # field 22 of stat(5): starttime, clock ticks after boot
        with open("/proc/uptime", encoding="ascii") as f:
            uptime_s = float(f.read().split()[0])
        age = uptime_s - started_ticks / os.sysconf("SC_CLK_TCK")
        if 0 <= age < 86400 * 365:
            return time.perf_counter() - age
    except (OSError, ValueError, IndexError):
        pass
    return _IMPORTED


@dataclass(frozen=True)
class FrameTiming:
    """Statistics of per-frame wall times (ms); None where there are too few frames.

    Attributes:
        frames: frames timed.
        first_ms: the first frame's time (the warm-up).
        median_ms, p90_ms: median and 90th percentile over the frames after the first.
    """

    frames: int
    first_ms: float | None
    median_ms: float | None
    p90_ms: float | None

    @classmethod
    def of(cls, frame_ms: Sequence[float]) -> FrameTiming:
        values = np.asarray(frame_ms, np.float64)
        rest = values[1:]
        return cls(
            frames=int(values.size),
            first_ms=float(values[0]) if values.size else None,
            median_ms=float(np.median(rest)) if rest.size else None,
            p90_ms=float(np.percentile(rest, 90)) if rest.size else None,
        )

    def to_metadata(self) -> dict[str, str]:
        """String entries for MCAP metadata (absent values are left out)."""
        pairs = ((FIRST_KEY, self.first_ms), (MEDIAN_KEY, self.median_ms), (P90_KEY, self.p90_ms))
        return {k: f"{v:.3f}" for k, v in pairs if v is not None}

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str]) -> FrameTiming | None:
        """Read back ``to_metadata``'s entries; None for recordings made without them."""
        if MEDIAN_KEY not in meta and FIRST_KEY not in meta:
            return None

        def num(key: str) -> float | None:
            try:
                return float(meta[key])
            except (KeyError, ValueError):
                return None

        try:
            frames = int(meta.get("processed", "0"))
        except ValueError:
            frames = 0
        return cls(frames, num(FIRST_KEY), num(MEDIAN_KEY), num(P90_KEY))

    def format_line(self, after_start_s: float | None = None) -> str:
        """One summary line, e.g. ``per frame: median 95.1 ms (10.5 Hz), p90 120.3 ms;
        warm-up: first frame 1.84 s (done 3.02 s after start)``."""
        if self.median_ms is not None:
            hz = 1e3 / max(self.median_ms, 1e-9)
            steady = f"median {self.median_ms:.1f} ms ({hz:.1f} Hz)"
            if self.p90_ms is not None:
                steady += f", p90 {self.p90_ms:.1f} ms"
        else:
            steady = "median n/a (one frame)" if self.frames else "no frames processed"
        parts = [f"per frame: {steady}"]
        if self.first_ms is not None:
            warm = f"warm-up: first frame {self.first_ms / 1e3:.2f} s"
            if after_start_s is not None:
                warm += f" (done {after_start_s:.2f} s after start)"
            parts.append(warm)
        return "; ".join(parts)


def frame_timing_metadata(frame_ms: Sequence[float]) -> dict[str, str]:
    """Run-summary metadata entries for per-frame wall times ``frame_ms`` (ms, in order)."""
    return FrameTiming.of(frame_ms).to_metadata()
