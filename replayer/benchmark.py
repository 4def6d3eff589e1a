"""Benchmarks: the paper's Table 3 (per-stage time), throughput, recording overhead, memory,
trajectory error and replay speed-up (``inseg-log bench``), and the synthetic IoU benchmark
(``inseg-log eval --benchmark``, Tables 1 and 2 over the seeds of ``inseg_log.eval_seeds``).

Timings are wall-clock milliseconds from ``time.perf_counter``. The source frames are decoded or
rendered into memory first, so the per-frame time is the pipeline's (with or without writing the
recording), never the source's.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from inseg_log.frame import Frame

#: Our stage -> (the paper's Table 3 component, its average ms on an i7-5557U + GTX 1080).
#: The paper's "*" and "**" components run simultaneously; here SLAM, SLIC and the U-Net start
#: together in the pipeline's worker threads.
#: Stages that build the 3D segmentation map (the paper's "*" row of Table 3).
MAP_STAGES = ("surface", "slam", "slic", "merge", "segmap")
TABLE3_COMPONENTS: dict[str, tuple[str, float | None]] = {
    "surface": ("Building 3D segmentation map * (vertex and normal maps)", None),
    "slam": ("Building 3D segmentation map * (tracking, TSDF fusion)", 18.2),
    "slic": ("Building 3D segmentation map * (RGBD SLIC)", None),
    "merge": ("Building 3D segmentation map * (segment merging)", None),
    "segmap": ("Building 3D segmentation map * (label map update)", None),
    "unet": ("Deep feature extraction **", 35.9),
    "entropy": ("Entropy computation", 2.3),
    "pool": ("Feature/Entropy update (per-segment sums of the frame)", None),
    "good": ("Geometric feature extraction", 8.2),
    "features": ("Feature/Entropy update", 33.4),
    "cluster": ("3D segment clustering", 13.4),
}
PAPER_TOTAL_MS = 93.2


# -- statistics -------------------------------------------------------------------------------


def time_stats(ms: Sequence[float]) -> dict[str, float]:
    """{"median_ms", "p90_ms", "mean_ms", "max_ms"} of per-frame times in ms (NaN when empty)."""
    values = np.asarray(ms, np.float64)
    if values.size == 0:
        return {
            "median_ms": float("nan"),
            "p90_ms": float("nan"),
            "mean_ms": float("nan"),
            "max_ms": float("nan"),
        }
    return {
        "median_ms": float(np.median(values)),
        "p90_ms": float(np.percentile(values, 90)),
        "mean_ms": float(values.mean()),
        "max_ms": float(values.max()),
    }


def stage_levels(stage_classes: Sequence[Any]) -> dict[str, int]:
    """Stage -> its level in the dependency graph: stages of one level can run concurrently
    (level 0 = reads only source channels)."""
    produced_by: dict[str, str] = {}
    for cls in stage_classes:
        for channel in cls.outputs:
            produced_by[channel.topic] = cls.name
    levels: dict[str, int] = {}
    for cls in stage_classes:
        deps = [produced_by[t] for t in cls.inputs if t in produced_by]
        levels[cls.name] = 1 + max((levels[d] for d in deps), default=-1)
    return levels


def _stage_dependencies(stage_inputs: Mapping[str, Sequence[str]]) -> dict[str, set[str]]:
    """Stage -> the stages whose outputs it reads, from the stage table (table order kept)."""
    from inseg_log.stages.table import STAGE_TABLE

    produced_by = {c.topic: cls.name for cls in STAGE_TABLE for c in cls.outputs}
    table = {cls.name: tuple(cls.inputs) for cls in STAGE_TABLE}
    table.update({k: tuple(v) for k, v in stage_inputs.items() if k not in table})
    return {
        name: {produced_by[t] for t in inputs if t in produced_by and produced_by[t] != name}
        for name, inputs in table.items()
    }


def _rss_mb() -> float:
    """This process's resident memory now, MiB (Linux /proc; NaN elsewhere)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return float("nan")
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_mb() -> float | None:
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:  # pragma: no cover
        return float("nan")


# -- frames in memory -------------------------------------------------------------------------


class FrameList:
    """A source's frames held in memory, replayable as a source (``__iter__``, ``describe``)."""

    def __init__(self, frames: Sequence[Frame], description: Mapping[str, Any]) -> None:
        self.frames = list(frames)
        self._description = dict(description)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __len__(self) -> int:
        return len(self.frames)

    def describe(self) -> dict[str, Any]:
        return dict(self._description)


def ping_pong(frames: Sequence[Frame], count: int) -> list[Frame]:
    """``count`` frames played forward and back (0 .. n-1, n-2 .. 0, 1 .. n-1, ...): a sequence
    as long as needed from a short one, with continuous camera motion (a jump back to frame 0
    would be a tracking loss, not map growth).

    Frames are renumbered 0 .. count-1 and restamped at the sequence's median frame period
    (1/30 s for a single frame); their arrays, intrinsics and ground truth are shared, not
    copied. With ``count`` <= n the first ``count`` frames are returned as they are.
    """
    frames = list(frames)
    n = len(frames)
    if count <= n or n == 0:
        return frames[:count]
    if n == 1:
        order = [0] * count
    else:
        period = 2 * (n - 1)
        order = [p if p < n else period - p for p in (i % period for i in range(count))]
    stamps = np.diff([f.timestamp_ns for f in frames])
    step = int(np.median(stamps)) if stamps.size and np.median(stamps) > 0 else 33_333_333
    start = frames[0].timestamp_ns
    return [
        dataclasses.replace(frames[k], index=i, timestamp_ns=start + i * step)
        for i, k in enumerate(order)
    ]


def load_frames(
    spec: str, width: int, height: int, frames: int | None, loop: bool = False
) -> FrameList:
    """Read (or render) the first ``frames`` frames of the source ``spec`` into memory; with
    ``loop`` a shorter source is played forward and back up to ``frames`` (:func:`ping_pong`)."""
    from inseg_log.errors import InputError
    from inseg_log.sources.spec import open_source

    source = open_source(spec, width, height, frames=frames)
    if getattr(source, "live", False):
        raise InputError(f"{spec}: bench needs a recorded source, not a live camera")
    loaded = FrameList(list(source), source.describe())
    if not len(loaded):
        raise InputError(f"{spec}: the source has no frames")
    if loop and frames is not None and len(loaded) < frames:
        description = {**loaded.describe(), "ping_pong_of": len(loaded)}
        loaded = FrameList(ping_pong(loaded.frames, frames), description)
    return loaded


# -- PNG plots drawn with OpenCV --------------------------------------------------------------

_COLORS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
]  # RGB


def _nice_ticks(lo: float, hi: float, n: int = 6, min_step: float = 0.0) -> np.ndarray:
    span = max(hi - lo, 1e-9)
    raw = max(span / n, min_step)
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    return np.arange(np.ceil(lo / step) * step, hi + step * 1e-6, step)


def line_plot(
    path: str | Path,
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    title: str,
    xlabel: str,
    ylabel: str,
    log_y: bool = False,
    size: tuple[int, int] = (960, 540),
    hlines: Mapping[str, float] | None = None,
) -> Path:
    """Write a line plot as PNG with OpenCV drawing functions (no matplotlib).

    Args:
        path: output .png.
        series: legend name -> (x values, y values), drawn in order.
        title, xlabel, ylabel: texts.
        log_y: logarithmic y axis (values <= 0 are dropped).
        size: (width, height) pixels.
        hlines: legend name -> y of a dashed horizontal reference line (e.g. a target).
    """
    width, height = size
    left, right, top, bottom = 90, 20, 50, 60
    img = np.full((height, width, 3), 255, np.uint8)
    data = {
        k: (np.asarray(x, np.float64), np.asarray(y, np.float64)) for k, (x, y) in series.items()
    }
    if log_y:
        data = {k: (x[y > 0], np.log10(y[y > 0])) for k, (x, y) in data.items()}
    refs = {
        k: (np.log10(v) if log_y else v) for k, v in (hlines or {}).items() if not log_y or v > 0
    }
    xs = np.concatenate([x for x, _ in data.values()] + [np.zeros(0)])
    ys = np.concatenate([y for _, y in data.values()] + [np.asarray(list(refs.values()))])
    if xs.size == 0 or ys.size == 0:
        raise ValueError("nothing to plot")
    x0, x1 = float(xs.min()), float(max(xs.max(), xs.min() + 1))
    y0 = float(ys.min()) if log_y else min(0.0, float(ys.min()))
    y1 = float(ys.max())
    pad = 0.05 * max(y1 - y0, 1e-9)
    y0, y1 = (y0 - pad if log_y else y0), y1 + pad

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = left + (x - x0) / (x1 - x0) * (width - left - right)
        v = height - bottom - (y - y0) / (y1 - y0) * (height - top - bottom)
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    font = cv2.FONT_HERSHEY_SIMPLEX
    black, grey = (0, 0, 0), (225, 225, 225)
    for yt in np.arange(np.floor(y0), np.ceil(y1) + 1) if log_y else _nice_ticks(y0, y1):
        if not y0 <= yt <= y1:
            continue
        ((_, v),) = px(np.array([x0]), np.array([yt]))
        cv2.line(img, (left, int(v)), (width - right, int(v)), grey, 1)
        text = f"{10**yt:.0e}" if log_y else f"{yt:g}"
        cv2.putText(img, text, (5, int(v) + 5), font, 0.45, black, 1, cv2.LINE_AA)
    for xt in _nice_ticks(x0, x1, min_step=1.0):
        ((u, _),) = px(np.array([xt]), np.array([y0]))
        cv2.line(img, (int(u), height - bottom), (int(u), height - bottom + 5), black, 1)
        cv2.putText(
            img, f"{xt:g}", (int(u) - 10, height - bottom + 22), font, 0.45, black, 1, cv2.LINE_AA
        )
    cv2.rectangle(img, (left, top), (width - right, height - bottom), black, 1)
    for i, y in enumerate(refs.values()):
        color = _COLORS[(len(data) + i) % len(_COLORS)]
        ((_, v),) = px(np.array([x0]), np.array([y]))
        for u in range(left, width - right, 16):
            cv2.line(img, (u, int(v)), (min(u + 8, width - right), int(v)), color, 1)
    for i, (x, y) in enumerate(data.values()):
        if x.size:
            pts = px(x, y)
            cv2.polylines(
                img, [pts.reshape(-1, 1, 2)], False, _COLORS[i % len(_COLORS)], 2, cv2.LINE_AA
            )
    legend = list(data) + list(refs)
    box = (width - right - 258, top + 4)
    cv2.rectangle(img, box, (width - right - 4, top + 10 + 20 * len(legend)), (255, 255, 255), -1)
    cv2.rectangle(img, box, (width - right - 4, top + 10 + 20 * len(legend)), grey, 1)
    for i, name in enumerate(legend):
        y = top + 18 + 20 * i
        color = _COLORS[i % len(_COLORS)]
        cv2.line(img, (width - right - 250, y - 5), (width - right - 220, y - 5), color, 2)
        cv2.putText(img, name, (width - right - 212, y), font, 0.45, black, 1, cv2.LINE_AA)
    scale = 0.6
    while scale > 0.3 and cv2.getTextSize(title, font, scale, 1)[0][0] > width - left - right:
        scale -= 0.05
    cv2.putText(img, title, (left, 30), font, scale, black, 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (width // 2 - 40, height - 15), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (5, top - 10), font, 0.45, black, 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: cannot write the PNG")
    return path


# -- inseg-log bench --------------------------------------------------------------------------


@dataclass
class BenchResult:
    """What ``run_bench`` measured (see ``to_json`` for the keys)."""

    source: str
    frames: list[int]
    recorded_ms: list[float]
    unrecorded_ms: list[float]
    stage_ms: dict[str, list[float]]
    stage_levels: dict[str, int]
    recording: Path
    recording_bytes: int
    recorded_wall_s: float
    unrecorded_wall_s: float
    n_segments: int
    n_elements: int
    table_bytes: int
    baseline_bytes: int
    memory_curve: dict[str, list[float]] = field(default_factory=dict)
    unrecorded_runs_ms: list[list[float]] = field(default_factory=list)
    ate_rmse_m: float | None = None
    ate_rmse_unaligned_m: float | None = None
    replay_ms: float | None = None
    stage_cpu_ms: dict[str, list[float]] = field(default_factory=dict)
    process_cpu_ms: list[float] = field(default_factory=list)
    replays: dict[str, dict[str, Any]] = field(default_factory=dict)
    rss_mb: list[float] = field(default_factory=list)
    peak_rss_mb: float | None = None
    frames_in_memory_mb: float = 0.0
    load_average: list[float] = field(default_factory=list)
    unet_runtime: str | None = None
    stage_inputs: dict[str, list[str]] = field(default_factory=dict)
    device: str = "cpu"
    cuda_device: str | None = None
    machine: str = ""
    overrides: list[str] = field(default_factory=list)
    #: Per processed frame, ms from its submission to the pipeline to its end (frames overlap:
    #: the latency, against ``recorded_ms``, the time per frame).
    latency_ms: list[float] = field(default_factory=list)
    frames_in_flight: int = 1

    @property
    def total(self) -> dict[str, float]:
        return time_stats(self.recorded_ms)

    @property
    def recording_overhead(self) -> float:
        """Median wall time per frame with recording / without (same frames, same process;
        medians, so a burst of load from other processes during one run matters less)."""
        if not self.unrecorded_ms:
            return float("nan")
        return float(np.median(self.recorded_ms) / max(np.median(self.unrecorded_ms), 1e-9))

    @property
    def recording_overhead_mean(self) -> float:
        """The same ratio of mean times (total wall time with recording / without)."""
        if not self.unrecorded_ms:
            return float("nan")
        return float(np.sum(self.recorded_ms) / max(np.sum(self.unrecorded_ms), 1e-9))

    def map_building(self) -> dict[str, float | None]:
        """Issue 4's figure: per frame, the summed wall time of the stages that build the 3D
        segmentation map (surface, SLAM, SLIC, merge, label map update), its median over all
        frames and over frames 20-39 and 180-199, and their ratio (flatness as the map grows).
        The stages run concurrently with the U-Net, so each is slower than alone."""
        names = [n for n in MAP_STAGES if n in self.stage_ms]
        if not names:
            return {
                "median_ms": None,
                "frames_20_39_ms": None,
                "frames_180_199_ms": None,
                "growth_ratio": None,
            }
        per_frame = np.sum([np.asarray(self.stage_ms[n], np.float64) for n in names], axis=0)

        def window(a: int, b: int) -> float | None:
            return float(np.median(per_frame[a:b])) if per_frame.size >= b else None

        early, late = window(20, 40), window(180, 200)
        return {
            "median_ms": float(np.median(per_frame)),
            "frames_20_39_ms": early,
            "frames_180_199_ms": late,
            "growth_ratio": late / early if early and late else None,
        }

    def cpu_total(self) -> dict[str, float | None]:
        """CPU per frame: the summed thread CPU time of the stages (their own threads only) and
        the process's CPU time (every thread: library workers, writing, compression)."""
        stages = (
            np.sum([np.asarray(v, np.float64) for v in self.stage_cpu_ms.values()], axis=0)
            if self.stage_cpu_ms
            else np.zeros(0)
        )
        proc = np.asarray(self.process_cpu_ms, np.float64)
        return {
            "stages_median_ms": float(np.median(stages)) if stages.size else None,
            "stages_mean_ms": float(stages.mean()) if stages.size else None,
            "process_median_ms": float(np.median(proc)) if proc.size else None,
            "process_mean_ms": float(proc.mean()) if proc.size else None,
            "floor_ms_on_cores": float(proc.mean()) / max(os.cpu_count() or 1, 1)
            if proc.size
            else None,
        }

    def critical_path(self) -> dict[str, Any]:
        """The longest chain of dependent stages per frame (stages of a chain run one after the
        other; stages off it overlap it): its median length in wall and in thread CPU time, and
        the chain that is critical most often (by wall time)."""
        deps = _stage_dependencies(self.stage_inputs)
        names = [n for n in self.stage_ms if n in deps]
        if not names:
            return {"wall_median_ms": None, "cpu_median_ms": None, "stages": [], "share": None}
        frames = min(len(self.stage_ms[n]) for n in names)

        def longest(times: dict[str, list[float]], i: int) -> tuple[float, tuple[str, ...]]:
            finish: dict[str, tuple[float, tuple[str, ...]]] = {}
            for n in names:
                before = max(
                    (finish[d] for d in deps[n] if d in finish),
                    key=lambda f: f[0],
                    default=(0.0, ()),
                )
                finish[n] = (before[0] + times[n][i], (*before[1], n))
            return max(finish.values(), key=lambda f: f[0])

        walls = [longest(self.stage_ms, i) for i in range(frames)]
        chains = Counter(chain for _, chain in walls)
        chain, count = chains.most_common(1)[0] if chains else ((), 0)
        cpu = (
            [longest(self.stage_cpu_ms, i)[0] for i in range(frames)]
            if all(n in self.stage_cpu_ms for n in names)
            else []
        )
        return {
            "wall_median_ms": float(np.median([w for w, _ in walls])) if walls else None,
            "cpu_median_ms": float(np.median(cpu)) if cpu else None,
            "stages": list(chain),
            "share": count / max(frames, 1),
        }

    def growth(self) -> dict[str, float | None]:
        """Issue 15's flatness figure: median time per frame over frames 450-499 against 50-99
        (wall, recorded; and process CPU), target <= x1.3; None below 500 frames."""

        def ratio(values: Sequence[float]) -> tuple[float | None, float | None, float | None]:
            a = np.asarray(values, np.float64)
            if a.size < 500:
                return None, None, None
            early, late = float(np.median(a[50:100])), float(np.median(a[450:500]))
            return early, late, late / early if early > 0 else None

        wall = ratio(self.recorded_ms)
        cpu = ratio(self.process_cpu_ms)
        return {
            "frames_50_99_ms": wall[0],
            "frames_450_499_ms": wall[1],
            "ratio": wall[2],
            "cpu_frames_50_99_ms": cpu[0],
            "cpu_frames_450_499_ms": cpu[1],
            "cpu_ratio": cpu[2],
            "target": 1.3,
        }

    def memory(self) -> dict[str, Any]:
        """Resident memory during the recorded run: at frames 200 and 1000 (when reached), its
        peak, and the source frames held in memory by the bench (part of every figure)."""
        at = {str(n): (self.rss_mb[n - 1] if len(self.rss_mb) >= n else None) for n in (200, 1000)}
        return {
            "rss_mb_at_frame": at,
            "rss_mb_last": self.rss_mb[-1] if self.rss_mb else None,
            "peak_rss_mb": self.peak_rss_mb,
            "frames_in_memory_mb": self.frames_in_memory_mb,
        }

    @property
    def replay_speedup(self) -> float | None:
        if not self.replay_ms:
            return None
        return float(np.mean(self.recorded_ms) / self.replay_ms)

    def cluster_id_changes(self) -> dict[str, float] | None:
        """Cluster-id stability of the recorded run: per consecutive frame pair, the fraction of
        shared segments whose cluster id changed (mean, median, p90); None without clusters."""
        from inseg_log.algorithms.graph_stats import recording_id_changes

        if not Path(self.recording).is_file():
            return None
        stats = recording_id_changes(str(self.recording))
        return stats if stats["frames"] else None

    def to_json(self) -> dict[str, Any]:
        """Keys: stages {name: median_ms, p90_ms, mean_ms, max_ms, level, paper_component,
        paper_ms}, total_median_ms, total_p90_ms, total_mean_ms, hz, unrecorded_median_ms,
        unrecorded_hz, recording_overhead (ratio of medians), recording_overhead_mean,
        bytes_per_frame, n_segments, n_elements, feature_table_bytes, feature_baseline_bytes,
        ate_rmse_m, ate_rmse_unaligned_m, map_building {median_ms, frames_20_39_ms,
        frames_180_199_ms, growth_ratio}, cluster_id_changes {frames, mean, median, p90},
        replay_cluster_ms_per_frame, replay_cluster_speedup, machine, device, cuda_device,
        frames, source, overrides, frames_in_flight, latency_median_ms, latency_p90_ms,
        per_frame_ms {recorded, unrecorded}, memory_curve."""
        total = self.total
        unrec = time_stats(self.unrecorded_ms)
        stages = {}
        for name, ms in self.stage_ms.items():
            component, paper = TABLE3_COMPONENTS.get(name, (name, None))
            cpu = time_stats(self.stage_cpu_ms.get(name, []))
            stages[name] = {
                **time_stats(ms),
                "cpu_median_ms": cpu["median_ms"],
                "cpu_p90_ms": cpu["p90_ms"],
                "cpu_mean_ms": cpu["mean_ms"],
                "level": self.stage_levels.get(name),
                "paper_component": component,
                "paper_ms": paper,
            }
        return {
            "source": self.source,
            "frames": len(self.frames),
            "stages": stages,
            "total_median_ms": total["median_ms"],
            "total_p90_ms": total["p90_ms"],
            "total_mean_ms": total["mean_ms"],
            "hz": 1e3 / total["median_ms"],
            "frames_in_flight": self.frames_in_flight,
            "latency_median_ms": time_stats(self.latency_ms)["median_ms"],
            "latency_p90_ms": time_stats(self.latency_ms)["p90_ms"],
            "unrecorded_median_ms": unrec["median_ms"],
            "unrecorded_hz": 1e3 / unrec["median_ms"] if self.unrecorded_ms else float("nan"),
            "recording_overhead": self.recording_overhead,
            "recording_overhead_mean": self.recording_overhead_mean,
            "bytes_per_frame": self.recording_bytes / max(len(self.frames), 1),
            "recording_bytes": self.recording_bytes,
            "n_segments": self.n_segments,
            "n_elements": self.n_elements,
            "feature_table_bytes": self.table_bytes,
            "feature_baseline_bytes": self.baseline_bytes,
            "ate_rmse_m": self.ate_rmse_m,
            "ate_rmse_unaligned_m": self.ate_rmse_unaligned_m,
            "map_building": self.map_building(),
            "cluster_id_changes": self.cluster_id_changes(),
            "replay_cluster_ms_per_frame": self.replay_ms,
            "replay_cluster_speedup": self.replay_speedup,
            "replay": self.replays,
            "cpu_total": self.cpu_total(),
            "critical_path": self.critical_path(),
            "growth": self.growth(),
            "memory": self.memory(),
            "load_average": self.load_average,
            "unet_runtime": self.unet_runtime,
            "machine": self.machine,
            "device": self.device,
            "cuda_device": self.cuda_device,
            "overrides": self.overrides,
            "paper_total_ms": PAPER_TOTAL_MS,
            "per_frame_ms": {
                "recorded": self.recorded_ms,
                "unrecorded": self.unrecorded_ms,
                "unrecorded_runs": self.unrecorded_runs_ms,
                "process_cpu": self.process_cpu_ms,
            },
            "stage_cpu_ms": self.stage_cpu_ms,
            "rss_mb": self.rss_mb,
            "memory_curve": self.memory_curve,
        }


def format_table3(result: BenchResult) -> str:
    """Table 3 as text: per stage median and p90 ms, the paper's component and ms."""
    js = result.to_json()
    lines = [
        f"{'stage':<9} {'level':>5} {'median':>8} {'p90':>8} {'cpu med':>8} {'cpu p90':>8}"
        f"  {'paper':>6}  paper component",
        "-" * 104,
    ]
    for name, s in js["stages"].items():
        paper = f"{s['paper_ms']:.1f}" if s["paper_ms"] is not None else ""
        lines.append(
            f"{name:<9} {s['level']:>5} {s['median_ms']:>8.1f} {s['p90_ms']:>8.1f} "
            f"{s['cpu_median_ms']:>8.1f} {s['cpu_p90_ms']:>8.1f}  {paper:>6}  "
            f"{s['paper_component']}"
        )
    lines.append("-" * 104)
    cpu = js["cpu_total"]
    lines.append(
        f"{'total':<9} {'':>5} {js['total_median_ms']:>8.1f} {js['total_p90_ms']:>8.1f} "
        f"{_f(cpu['process_median_ms']):>8} {'':>8}  {PAPER_TOTAL_MS:>6.1f}  wall-clock per frame, "
        f"recorded ({js['hz']:.2f} Hz; paper 10.7 Hz); cpu: the process's CPU time per frame"
    )
    lines.append(
        "stages of one level may run concurrently (level 0: slam, slic, unet start "
        "together); stage times overlap, the total is not their sum; stage cpu = the CPU time "
        "of the thread that ran the stage (library worker threads not included)"
    )
    lines += summary_lines(js)
    return "\n".join(lines)


def _f(value: float | None, digits: int = 1) -> str:
    return "n/a" if value is None or value != value else f"{value:.{digits}f}"


def summary_lines(js: Mapping[str, Any]) -> list[str]:
    """CPU totals, critical path, growth window, memory, replay ratios and load, as text."""
    cpu, crit, growth, mem = js["cpu_total"], js["critical_path"], js["growth"], js["memory"]
    lines = [
        f"{js.get('frames_in_flight', 1)} frames in flight: latency (a frame's submission to its "
        f"end) median {_f(js.get('latency_median_ms'))} ms, p90 {_f(js.get('latency_p90_ms'))} ms",
        f"CPU per frame: stages {_f(cpu['stages_median_ms'])} ms (median of the summed stage "
        f"thread CPU), process {_f(cpu['process_median_ms'])} ms median, "
        f"{_f(cpu['process_mean_ms'])} mean (floor on {os.cpu_count()} cores: "
        f"{_f(cpu['floor_ms_on_cores'])} ms/frame)",
        f"critical path: {' -> '.join(crit['stages']) or 'n/a'} "
        f"({_f(None if crit['share'] is None else 100 * crit['share'], 0)} % of frames); "
        f"median {_f(crit['wall_median_ms'])} ms wall, {_f(crit['cpu_median_ms'])} ms thread CPU",
        "growth (frames 450-499 vs 50-99): "
        + (
            f"{_f(growth['frames_450_499_ms'])} vs {_f(growth['frames_50_99_ms'])} ms wall "
            f"(x{_f(growth['ratio'], 2)}), process CPU x{_f(growth['cpu_ratio'], 2)}; "
            f"target <= x{growth['target']}"
            if growth["ratio"] is not None
            else "needs 500 frames"
        ),
        "memory: RSS "
        + ", ".join(f"{_f(v, 0)} MiB at frame {k}" for k, v in mem["rss_mb_at_frame"].items())
        + f", {_f(mem['rss_mb_last'], 0)} MiB at the end, peak {_f(mem['peak_rss_mb'], 0)} MiB "
        f"(includes {_f(mem['frames_in_memory_mb'], 0)} MiB of source frames held by the bench)",
    ]
    for stage, r in js["replay"].items():
        lines.append(
            f"replay from {stage}: {r['ms_per_frame']:.1f} ms/frame (x{r['speedup']:.1f} the full "
            f"run), CPU {r['cpu_ms_per_frame']:.1f} ms/frame (x{r['cpu_speedup']:.1f}); "
            f"{r['chunks_copied']} chunks copied as bytes, {r['chunks_unpacked']} unpacked; "
            f"stages run: {', '.join(r['stages_run'])}"
            + (
                f"; {r['frames_in_flight']} frames in flight, load {r['load_1min'][0]:.1f}"
                if "load_1min" in r
                else ""
            )
        )
    load = js.get("load_average") or []
    lines.append(
        "load average (1 min) at start, end: "
        + ", ".join(f"{v:.1f}" for v in load)
        + f"; U-Net runtime: {js.get('unet_runtime') or 'n/a'}"
    )
    return lines


def markdown_table3(result: BenchResult) -> str:
    """Table 3 as GitHub markdown, with the figures below it (for docs/results.md)."""
    js = result.to_json()
    lines = [
        "| stage | paper component | level | median ms | p90 ms | CPU median ms | paper ms |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for name, s in js["stages"].items():
        paper = f"{s['paper_ms']:.1f}" if s["paper_ms"] is not None else ""
        lines.append(
            f"| `{name}` | {s['paper_component']} | {s['level']} | "
            f"{s['median_ms']:.1f} | {s['p90_ms']:.1f} | {_f(s['cpu_median_ms'])} | {paper} |"
        )
    lines.append(
        f"| **total** (wall-clock per frame, recorded; CPU: the process's) | | | "
        f"**{js['total_median_ms']:.1f}** | {js['total_p90_ms']:.1f} | "
        f"{_f(js['cpu_total']['process_median_ms'])} | {PAPER_TOTAL_MS:.1f} |"
    )
    ate = (
        "n/a (no ground-truth poses)"
        if js["ate_rmse_m"] is None
        else f"{100 * js['ate_rmse_m']:.2f} cm aligned, {100 * js['ate_rmse_unaligned_m']:.2f} cm "
        "unaligned"
    )
    speedup = (
        "not measured"
        if js["replay_cluster_speedup"] is None
        else f"{js['replay_cluster_ms_per_frame']:.1f} ms/frame, "
        f"x{js['replay_cluster_speedup']:.1f}"
    )
    ratio = js["feature_baseline_bytes"] / max(js["feature_table_bytes"], 1)
    lines += [
        "",
        f"- frames: {js['frames']}; machine: {js['machine']}; torch device: {js['device']}"
        + (f" ({js['cuda_device']})" if js["cuda_device"] else ""),
        f"- throughput: {js['hz']:.2f} Hz recorded (median), {js['unrecorded_hz']:.2f} Hz "
        f"without recording; recording overhead x{js['recording_overhead']:.3f}",
        f"- bytes per frame written: {js['bytes_per_frame'] / 1024:.1f} KiB",
        f"- feature memory at the end: N_l = {js['n_segments']} segments, N_s = "
        f"{js['n_elements']} elements; {js['feature_table_bytes'] / 1024:.1f} KiB per segment "
        f"vs {js['feature_baseline_bytes'] / 2**20:.1f} MiB per element (x{ratio:.0f})",
        f"- ATE RMSE: {ate}",
        f"- replay from `cluster`: {speedup} faster than the full recorded run",
    ]
    lines += [f"- {line}" for line in summary_lines(js)]
    return "\n".join(lines)


def _device_names(run_extras: Mapping[str, Any]) -> tuple[str, str | None]:
    device = str(run_extras.get("device", "cpu"))
    name = None
    if device.startswith("cuda"):
        import torch

        name = torch.cuda.get_device_name(torch.device(device))
    return device, name


def _unrecorded_run(frames: FrameList, config: Any, warmup: int) -> list[float]:
    """Per-frame wall ms of the pipeline without writing (after ``warmup`` unmeasured frames
    through a separate pipeline, so numba/torch first-call costs hit neither run)."""
    from inseg_log.camera import frame_messages
    from inseg_log.pipeline import Pipeline
    from inseg_log.stage import FrameContext
    from inseg_log.stages.context import make_run_context
    from inseg_log.stages.table import STAGE_TABLE

    def run(items: Sequence[Frame]) -> list[float]:
        """Time per frame as the recorder counts it: since the previous frame was done (frames
        overlap, ``recorder.frames_in_flight``)."""
        encoding = config.camera.depth_encoding
        frames = (
            (FrameContext(f.index, f.timestamp_ns), frame_messages(f, encoding)) for f in items
        )
        with Pipeline(STAGE_TABLE, config, run=make_run_context(config)) as pipeline:
            t0 = time.perf_counter()
            marks = [time.perf_counter() for _ in pipeline.stream(frames)]
        return [float(v) for v in np.diff([t0, *marks]) * 1e3]

    if warmup:
        run(frames.frames[:warmup])
    return run(frames.frames)


def _read_recording(path: Path) -> dict[str, Any]:
    """Final N_l, N_s, feature bytes, the memory curve and the trajectories of a recording."""
    from inseg_log.arrays import unpack_array
    from inseg_log.camera import pose_matrix
    from inseg_log.replayer.reader import Recording

    out: dict[str, Any] = {
        "n_segments": 0,
        "n_elements": 0,
        "table_bytes": 0,
        "baseline_bytes": 0,
        "est": {},
        "gt": {},
        "memory": {"frame": [], "table_bytes": [], "baseline_bytes": []},
        "stage_cpu_ms": {},
        "unet_runtime": None,
    }
    with Recording.open(path) as rec:
        manifest = rec.manifest
        out["unet_runtime"] = getattr(manifest, "unet_runtime", None)
        timing = [t for t in rec.channels if t.startswith("/timing/")]
        for msg in rec.messages(timing):
            out["stage_cpu_ms"].setdefault(msg.message.stage, []).append(float(msg.message.cpu_ms))
        topics = [
            t
            for t in ("/features/segments", "/segmap/labels", "/slam/pose", "/gt/pose")
            if t in rec.channels
        ]
        for msg in rec.messages(topics):
            m = msg.message
            if msg.topic == "/features/segments":
                out["n_segments"] = len(unpack_array(m.labels))
                out["table_bytes"], out["baseline_bytes"] = (
                    int(m.table_bytes),
                    int(m.baseline_bytes),
                )
                out["memory"]["frame"].append(msg.frame)
                out["memory"]["table_bytes"].append(int(m.table_bytes))
                out["memory"]["baseline_bytes"].append(int(m.baseline_bytes))
            elif msg.topic == "/segmap/labels":
                out["n_elements"] = int(m.n_elements)
            elif msg.topic == "/slam/pose":
                out["est"][msg.frame] = pose_matrix(m)
            else:
                out["gt"][msg.frame] = pose_matrix(m)
    return out


def _ate(est: Mapping[int, np.ndarray], gt: Mapping[int, np.ndarray]) -> tuple[float, float] | None:
    from inseg_log.algorithms.trajectory_metrics import ate_rmse

    common = sorted(set(est) & set(gt))
    if not common:
        return None
    e = np.stack([est[f] for f in common])
    g = np.stack([gt[f] for f in common])
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(g))):
        return None
    return ate_rmse(e, g, align=True), ate_rmse(e, g, align=False)


def run_bench(
    spec: str,
    config: Any,
    out_dir: Path,
    frames: int | None = None,
    overrides: Sequence[str] = (),
    warmup: int = 2,
    replay: bool = True,
    progress: Callable[[str], None] | None = None,
    unrecorded: bool = True,
    replay_from: Sequence[str] = ("cluster", "features"),
    loop: bool = False,
) -> BenchResult:
    """Measure the pipeline on ``spec`` (see the module docstring).

    Steps: load the frames into memory; warm up (``warmup`` frames, unmeasured); run them
    without recording; record them to ``out_dir/bench.mcap`` timing every frame; run them
    without recording again (the unrecorded time per frame is the mean of the two runs; both
    skipped with ``unrecorded=False``); replay the recording from each stage of ``replay_from``
    (wall and process CPU per frame); read N_l, N_s, the poses and the stages' thread CPU times
    back. The recorded run also samples the process's CPU time and resident memory per frame.
    """
    from inseg_log.manifest import machine_description
    from inseg_log.recorder.record import Recorder
    from inseg_log.stages.context import make_run_context
    from inseg_log.stages.table import STAGE_TABLE

    say = progress or (lambda _text: None)
    cam = config.camera
    loaded = load_frames(spec, cam.width, cam.height, frames, loop=loop)
    say(f"loaded {len(loaded)} frames of {spec}")
    out_dir.mkdir(parents=True, exist_ok=True)
    recording = out_dir / "bench.mcap"

    # Without recording both before and after the recorded run, so that drifting load from
    # other processes or late warm-up effects do not bias the overhead ratio one way.
    load = [_load()]
    held = {  # by identity: a looped source's frames share their arrays
        id(a): a
        for f in loaded.frames
        for a in (getattr(f, k.name) for k in dataclasses.fields(f))
        if isinstance(a, np.ndarray)
    }
    in_memory = sum(a.nbytes for a in held.values())
    if unrecorded:
        say(f"without recording: {len(loaded)} frames")
        before = _unrecorded_run(loaded, config, min(warmup, len(loaded)))
    elif warmup:
        _unrecorded_run(FrameList(loaded.frames[:warmup], {}), config, 0)
        before = []
    else:
        before = []

    say(f"recording: {len(loaded)} frames -> {recording}")
    marks: list[float] = []
    cpu_marks: list[float] = []
    rss: list[float] = []

    def on_frame(*_: Any) -> None:
        marks.append(time.perf_counter())
        cpu_marks.append(time.process_time())
        rss.append(_rss_mb())

    run = make_run_context(config)
    recorder = Recorder(
        loaded,
        config,
        recording,
        command=f"bench {spec}",
        force=True,
        run=run,
        on_frame=on_frame,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    summary = recorder.run_all()
    recorded_wall = time.perf_counter() - t0
    recorded = list(np.diff([t0, *marks]) * 1e3)
    process_cpu = [float(v) for v in np.diff([c0, *cpu_marks]) * 1e3]
    device, cuda_name = _device_names(run.extras)
    if unrecorded:
        say(f"without recording again: {len(loaded)} frames")
        after = _unrecorded_run(loaded, config, 0)
        unrecorded_ms = [float(v) for v in (np.asarray(before) + np.asarray(after)) / 2]
    else:
        after, unrecorded_ms = [], []

    info = _read_recording(recording)
    ate = _ate(info["est"], info["gt"])
    replay_ms = None
    replays: dict[str, dict[str, Any]] = {}
    if replay:
        from inseg_log.replayer.replay import replay as replay_recording
        from inseg_log.replayer.replay import replay_depth

        full_ms = float(np.mean(recorded))
        full_cpu = float(np.mean(process_cpu))
        for stage in replay_from:
            say(f"replaying from {stage}")
            load_before = _load()
            c1 = time.process_time()
            done = replay_recording(
                recording,
                out_dir / f"bench.replay-{stage}.mcap",
                stage,
                force=True,
                command=f"bench (replay --from {stage})",
            )
            cpu_ms = (time.process_time() - c1) * 1e3 / max(done.frames_replayed, 1)
            replays[stage] = {
                "ms_per_frame": done.ms_per_frame,
                "speedup": full_ms / max(done.ms_per_frame, 1e-9),
                "cpu_ms_per_frame": cpu_ms,
                "cpu_speedup": full_cpu / max(cpu_ms, 1e-9),
                "chunks_copied": done.chunks_copied,
                "chunks_unpacked": done.chunks_unpacked,
                "stages_run": list(done.plan.stages),
                "frames_in_flight": replay_depth(config),
                "load_1min": [load_before, _load()],  # parallel gains need a free second core
            }
        if "cluster" in replays:
            replay_ms = replays["cluster"]["ms_per_frame"]
    load.append(_load())
    mem = info["memory"]
    return BenchResult(
        source=spec,
        frames=[f.index for f in loaded],
        recorded_ms=[float(v) for v in recorded],
        unrecorded_ms=unrecorded_ms,
        unrecorded_runs_ms=[before, after],
        stage_ms={k: list(v) for k, v in summary.stage_ms.items()},
        stage_levels=stage_levels(STAGE_TABLE),
        recording=recording,
        recording_bytes=summary.bytes,
        recorded_wall_s=recorded_wall,
        unrecorded_wall_s=float(np.sum(unrecorded_ms)) / 1e3,
        n_segments=info["n_segments"],
        n_elements=info["n_elements"],
        table_bytes=info["table_bytes"],
        baseline_bytes=info["baseline_bytes"],
        memory_curve={k: [float(x) for x in v] for k, v in mem.items()},
        ate_rmse_m=ate[0] if ate else None,
        ate_rmse_unaligned_m=ate[1] if ate else None,
        replay_ms=replay_ms,
        stage_cpu_ms=info["stage_cpu_ms"],
        process_cpu_ms=process_cpu,
        replays=replays,
        rss_mb=rss,
        peak_rss_mb=_peak_rss_mb(),
        frames_in_memory_mb=in_memory / 2**20,
        load_average=load,
        unet_runtime=info["unet_runtime"],
        stage_inputs={cls.name: list(cls.inputs) for cls in STAGE_TABLE},
        device=device,
        cuda_device=cuda_name,
        machine=machine_description(),
        overrides=list(overrides),
        latency_ms=list(summary.latency_ms),
        frames_in_flight=config.recorder.frames_in_flight,
    )


def plot_times(result: BenchResult, path: str | Path) -> Path:
    """The time-per-frame curve (recorded and not recorded, and the two costliest stages)."""
    x = np.asarray(result.frames[: len(result.recorded_ms)], np.float64)
    series: dict[str, tuple[Sequence[float], Sequence[float]]] = {
        "total, recorded": (x, result.recorded_ms),
        "total, not recorded": (x[: len(result.unrecorded_ms)], result.unrecorded_ms),
    }
    medians = {k: float(np.median(v)) for k, v in result.stage_ms.items() if v}
    for name in sorted(medians, key=medians.__getitem__, reverse=True)[:3]:
        series[f"stage {name}"] = (x[: len(result.stage_ms[name])], result.stage_ms[name])
    return line_plot(
        path,
        series,
        f"time per frame: {result.source} ({result.machine})",
        "frame",
        "ms",
        hlines={"100 ms (10 Hz)": 100.0},
    )


def plot_memory(result: BenchResult, path: str | Path) -> Path:
    """Feature memory per frame: per-segment table vs the per-element baseline (log scale)."""
    mem = result.memory_curve
    return line_plot(
        path,
        {
            "per segment (ours)": (mem["frame"], mem["table_bytes"]),
            "per element (baseline)": (mem["frame"], mem["baseline_bytes"]),
        },
        f"feature memory: {result.source}",
        "frame",
        "bytes",
        log_y=True,
    )


# -- inseg-log eval --benchmark ---------------------------------------------------------------


@dataclass
class SequenceRun:
    """The recordings of one benchmark sequence and how long they took."""

    seed: int
    full: Path
    depth_only: Path
    ablation: dict[str, Path]
    record_s: dict[str, float] = field(default_factory=dict)


def _complete(path: Path, frames: int) -> bool:
    """An existing, finished recording of ``frames`` processed frames."""
    from inseg_log.errors import RecordingError
    from inseg_log.replayer.reader import Recording

    if not path.is_file():
        return False
    try:
        with Recording.open(path) as rec:
            return rec.run_summary.get("processed") == str(frames)
    except RecordingError:
        return False


def record_synthetic(
    seed: int, frames: int, out: Path, overrides: Sequence[str], config_path: Path | None = None
) -> float:
    """Record ``frames`` frames of the synthetic room ``seed`` into ``out``; returns seconds."""
    from inseg_log.config import build_config
    from inseg_log.recorder.record import Recorder
    from inseg_log.sources.spec import open_source
    from inseg_log.stages.context import make_run_context

    config = build_config(path=config_path, overrides=list(overrides))
    source = open_source(
        f"synthetic:seed={seed}", config.camera.width, config.camera.height, frames=frames
    )
    t0 = time.perf_counter()
    Recorder(
        source,
        config,
        out,
        command=f"eval --benchmark (seed {seed})",
        force=True,
        run=make_run_context(config),
    ).run_all()
    return time.perf_counter() - t0


def run_eval_benchmark(
    seeds: Sequence[int],
    frames: int,
    out_dir: Path,
    overrides: Sequence[str] = (),
    config_path: Path | None = None,
    reuse: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[SequenceRun]:
    """Record every seed with the full method and the depth-only variant and replay the
    clustering in the ablation modes, into ``out_dir``; with ``reuse``, finished recordings of
    the right length already there are kept."""
    from inseg_log.config import build_config
    from inseg_log.replayer.evaluate import DEPTH_ONLY_OVERRIDES, ablation_replays

    say = progress or (lambda _text: None)
    build_config(path=config_path, overrides=list(overrides))  # a bad setting fails before any run
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in seeds:
        full = out_dir / f"seed{seed:02d}.mcap"
        depth = out_dir / f"seed{seed:02d}.depth_only.mcap"
        run = SequenceRun(seed, full, depth, {})
        for path, extra, name in ((full, (), "full"), (depth, DEPTH_ONLY_OVERRIDES, "depth_only")):
            if reuse and _complete(path, frames):
                say(f"seed {seed}: reusing {path}")
                continue
            say(f"seed {seed}: recording {name} ({frames} frames)")
            run.record_s[name] = record_synthetic(
                seed, frames, path, [*overrides, *extra], config_path
            )
        say(f"seed {seed}: replaying the clustering in the ablation modes")
        t0 = time.perf_counter()
        run.ablation = {k: p for k, (p, _) in ablation_replays(full, out_dir).items()}
        run.record_s["ablation"] = time.perf_counter() - t0
        runs.append(run)
    return runs
