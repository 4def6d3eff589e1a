"""Check a recording: read every record, verify every CRC and decode every message of a known
type (like `mcap doctor`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

EXIT_DAMAGED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an .mcap file (any writer's)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def run(args: argparse.Namespace) -> int:
    from inseg_log.recorder.check import check_file

    report = check_file(args.file)
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print(
            f"{args.file}: {report.chunks} chunks, {report.messages} messages on "
            f"{report.channels} channels, {report.bytes} bytes"
        )
        for problem in report.problems:
            print(f"  damaged: {problem}")
        for line in report.wrong_types:
            print(f"  wrong type: {line}")
        for line in report.undecodable:
            print(f"  undecodable: {line}")
        if report.ok:
            print("ok: every CRC checks out, the file is complete")
        elif report.problems:
            print(f"damaged: try `inseg-log recover {args.file} -o FIXED.mcap`")
        elif report.wrong_types:
            print(
                "intact, but not readable by inseg-log: channels hold other message types than "
                "it records there"
            )
        else:
            print("intact CRCs, but messages that do not decode: rewritten by a faulty tool?")
    return 0 if report.ok else EXIT_DAMAGED
