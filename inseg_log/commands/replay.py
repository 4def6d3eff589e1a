"""Replay a recording from a stage (and frame), optionally with changed parameters."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from inseg_log.commands.common import add_config_options, command_line, human_bytes
from inseg_log.commands.progress import print_notes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="the recording to replay (never modified)")
    parser.add_argument(
        "--from",
        dest="from_stage",
        required=True,
        metavar="STAGE",
        help="first stage to run again; the stages after it run too",
    )
    parser.add_argument(
        "--frames",
        metavar="A:B",
        help="replay frames A (inclusive) to B (exclusive); A: and :B allowed",
    )
    parser.add_argument("-o", "--output", type=Path, required=True, help="output .mcap")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")
    add_config_options(parser)


def run(args: argparse.Namespace) -> int:
    from inseg_log.replayer.replay import FrameRange, replay

    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    frames = FrameRange.parse(args.frames) if args.frames else None
    summary = replay(
        args.file,
        args.output,
        args.from_stage,
        frames=frames,
        overrides=overrides,
        config_path=args.config,
        force=args.force,
        command=command_line(),
    )
    for change in summary.changed:
        print(f"inseg-log replay: note: not as recorded, {change} (its outputs will differ)",
              file=sys.stderr)  # fmt: skip
    plan = summary.plan
    extra = f" (+ recomputed {', '.join(plan.recomputed)})" if plan.recomputed else ""
    print(f"replayed {', '.join(s for s in plan.stages if s not in plan.recomputed)}{extra}")
    restored = ", ".join(
        f"{name} from frame {k}" if k is not None else f"{name} from the start"
        for name, k in summary.restored.items()
    )
    if restored:
        print(f"restored {restored}; rolled forward over {summary.frames_rolled} frames")
    print(
        f"wrote {summary.path}: {summary.frames_written} frames, {summary.frames_replayed} "
        f"replayed, {summary.ms_per_frame:.1f} ms/frame, {human_bytes(summary.bytes)}"
    )
    print_notes(summary.notes)
    return 0
