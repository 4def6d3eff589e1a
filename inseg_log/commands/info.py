"""Show what a recording holds: channels, frames, stages, config, manifest, timings."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from inseg_log.commands.progress import print_notes
from inseg_log.frame_notes import FrameNotes
from inseg_log.replayer.reader import Recording


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an .mcap recording")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument("--config", action="store_true", help="print the full config")


def timing_summary(rec: Recording) -> dict[str, dict[str, float]]:
    """Per stage: median and p90 of wall and CPU ms over the recorded frames."""
    walls: dict[str, list[float]] = {}
    cpus: dict[str, list[float]] = {}
    topics = [t for t in rec.channels if t.startswith("/timing/")]
    for msg in rec.messages(topics):
        walls.setdefault(msg.message.stage, []).append(msg.message.wall_ms)
        cpus.setdefault(msg.message.stage, []).append(msg.message.cpu_ms)
    order = rec.stages
    return {
        stage: {
            "frames": len(walls[stage]),
            "median_ms": float(np.median(walls[stage])),
            "p90_ms": float(np.percentile(walls[stage], 90)),
            "cpu_median_ms": float(np.median(cpus[stage])),
        }
        for stage in order
        if stage in walls
    }


def describe(rec: Recording) -> dict[str, Any]:
    manifest = rec.manifest
    frames = rec.frames
    return {
        "file": str(rec.path),
        "bytes": rec.path.stat().st_size,
        "frames": len(frames),
        "frame_range": [frames[0], frames[-1]] if frames else None,
        "processed_frames": len(rec.processed_frames()),
        "stages": rec.stages,
        "channels": rec.schema_json(),
        "timing": timing_summary(rec),
        "manifest": json.loads(manifest.model_dump_json()) if manifest else None,
        "summary": rec.run_summary,
        "frame_timing": _frame_timing(rec),
        # what the stages said about frames (e.g. tracking lost): note -> frame ranges
        "notes": FrameNotes.from_metadata(rec.run_summary).ranges(),
    }


def _frame_timing(rec: Recording) -> dict[str, float | None] | None:
    """The recorder's per-frame wall time: median over the frames after the first, p90, and the
    first frame (the warm-up); None for recordings made before these were recorded."""
    from inseg_log.frame_timing import FrameTiming

    timing = FrameTiming.from_metadata(rec.run_summary)
    if timing is None:
        return None
    return {"median_ms": timing.median_ms, "p90_ms": timing.p90_ms, "first_ms": timing.first_ms}


def run(args: argparse.Namespace) -> int:
    from inseg_log.errors import RecordingError
    from inseg_log.recorder.check import check_file

    with Recording.open(args.file) as rec:
        info = describe(rec)
    damage = check_file(args.file).problems  # every chunk's CRC, not only the ones read above
    if damage:
        raise RecordingError(
            f"{args.file}: damaged: {damage[0]}"
            + (f" (+{len(damage) - 1} more)" if len(damage) > 1 else "")
            + f"; `inseg-log recover {args.file} -o FIXED.mcap` salvages the intact chunks"
        )
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(
        f"{info['file']}: {info['bytes'] / 1e6:.1f} MB, {info['frames']} frames "
        f"({info['processed_frames']} processed)"
    )
    manifest = info["manifest"]
    if manifest:
        src = manifest["source"]
        print(f"  source: {src.get('kind', '?')} {json.dumps(src, sort_keys=True)[:160]}")
        version = manifest["versions"].get("inseg-log")
        git = manifest["git_revision"] or "n/a"
        print(f"  made by: {manifest['command']}  (inseg-log {version}, git {git})")
        print(f"  host: {manifest['host']['cpu']}, {manifest['host']['cpu_count']} cores")
        print(
            f"  seed: {manifest['seed']}, config sha256 {manifest['config_sha256'][:12]}, "
            f"checkpoint {(manifest['checkpoint_sha256'] or 'none')[:12]}"
        )
        if manifest.get("replay"):
            r = manifest["replay"]
            print(
                f"  replayed from {r['input']} at stage {r['from_stage']}, "
                f"overrides {r['overrides']}"
            )
    print(f"  stages: {', '.join(info['stages']) or '(none)'}")
    print("  channels:")
    width = max((len(t) for t in info["channels"]), default=10)
    for topic, c in info["channels"].items():
        print(f"    {topic:<{width}}  {c['schema']:<32} {c['messages']:>6}")
    if info["timing"]:
        print("  timing (wall ms per frame):")
        for stage, t in info["timing"].items():
            print(
                f"    {stage:<12} median {t['median_ms']:7.2f}  p90 {t['p90_ms']:7.2f}  "
                f"(cpu median {t['cpu_median_ms']:.2f})"
            )
        total = sum(t["median_ms"] for t in info["timing"].values())
        print(f"    {'sum':<12} median {total:7.2f}  (stages overlap: not the frame's time)")
    frame = info["frame_timing"]
    if frame:
        from inseg_log.frame_timing import FrameTiming

        timing = FrameTiming(
            info["processed_frames"], frame["first_ms"], frame["median_ms"], frame["p90_ms"]
        )
        print(f"  {timing.format_line()}")
    print_notes(FrameNotes.from_metadata(info["summary"]))
    if args.config and manifest:
        print(json.dumps(manifest["config"], indent=2))
    return 0
