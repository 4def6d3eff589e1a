"""Write a Foxglove layout with the rerun blueprint's views, generated from the stage table."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from inseg_log.errors import ConfigError, OutputExistsError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--foxglove",
        type=Path,
        required=True,
        metavar="OUT.json",
        help="the Foxglove layout to write (Foxglove: Layouts -> Import from file)",
    )
    parser.add_argument("--columns", type=int, default=3, help="columns of the image grid")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")


def run(args: argparse.Namespace) -> int:
    from inseg_log.replayer.viewer_foxglove import foxglove_layout, layout_topics, write_layout

    if args.columns < 1:
        raise ConfigError(f"--columns {args.columns}: expected >= 1")
    if args.foxglove.exists() and not args.force:
        raise OutputExistsError(f"{args.foxglove} exists; pass --force to overwrite it")
    if args.foxglove.suffix == ".mcap":
        raise ConfigError(f"{args.foxglove}: the layout is JSON, not a recording")
    layout = foxglove_layout(grid_columns=args.columns)
    write_layout(layout, args.foxglove)
    print(
        f"{len(layout['configById'])} panels, {len(layout_topics(layout))} topics "
        f"-> {args.foxglove}",
        file=sys.stderr,
    )
    return 0
