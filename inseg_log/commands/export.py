"""Export the labelled map of a recording as a coloured point cloud (PLY)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="an inseg-log .mcap recording")
    parser.add_argument("--ply", type=Path, required=True, metavar="OUT.ply", help="output file")
    parser.add_argument(
        "--color",
        choices=("segment", "cluster", "class"),
        default="segment",
        help="colour (and label) by 3D segment, cluster or ground-truth class",
    )
    parser.add_argument(
        "--frame", type=int, metavar="N", help="the map as of frame N (default: last)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")


def run(args: argparse.Namespace) -> int:
    from inseg_log.recorder.writer import check_output
    from inseg_log.replayer.map_export import export_map

    check_output(args.ply, args.force, inputs=[args.recording])  # never the recording itself
    summary = export_map(args.recording, args.ply, args.color, args.frame, args.force)
    print(
        f"{summary.points} points from {summary.frames} frames -> {summary.path}", file=sys.stderr
    )
    return 0
