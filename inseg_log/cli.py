"""inseg-log: record, replay, compare and view the incremental class discovery pipeline.

Exit codes: 0 success, 1 a comparison found differences or a run failed, 2 bad input or usage,
3 a recovery that lost data, 130 interrupted (Ctrl-C), 143 terminated (SIGTERM).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from inseg_log.errors import InsegError
from inseg_log.sources.errors import SourceError

COMMANDS = (
    "demo",
    "record",
    "info",
    "synth",
    "recover",
    "check",
    "replay",
    "diff",
    "view",
    "layout",
    "export",
    "train",
    "adapt",
    "eval",
    "bench",
    "batch",
    "bench_slam",
    "inspect-graph",
)


#: One example per command, shown at the end of its ``--help``; each runs as written from the
#: repository root (those reading runs/demo.mcap or runs/eta3.mcap after the demo and replay
#: examples). tests/test_cli_help.py parses every one.
EXAMPLES = {
    "demo": "inseg-log demo",
    "record": "inseg-log record synthetic:seed=3,frames=20 -o runs/room3.mcap",
    "info": "inseg-log info runs/demo.mcap",
    "synth": "inseg-log synth --seed 3 --frames 20 --out data/room3",
    "recover": "inseg-log recover runs/demo.mcap -o runs/demo-recovered.mcap",
    "check": "inseg-log check runs/demo.mcap",
    "replay": "inseg-log replay runs/demo.mcap --from cluster --set cluster.eta=3.0 "
    "-o runs/eta3.mcap",
    "diff": "inseg-log diff runs/eta3.mcap runs/demo.mcap --tol /cluster/image=partition",
    "view": "inseg-log view runs/demo.mcap --save runs/demo.rrd",
    "layout": "inseg-log layout --foxglove runs/layout.json",
    "export": "inseg-log export runs/demo.mcap --ply runs/map.ply --color cluster",
    "train": "inseg-log train -o runs/unet.pt --rooms 2 --frames 8 --epochs 1",
    "adapt": "inseg-log adapt mcap:runs/demo.mcap -o runs/adapted.pt",
    "eval": "inseg-log eval runs/demo.mcap",
    "bench": "inseg-log bench synthetic --frames 20 --json runs/bench.json",
    "batch": "inseg-log batch eval --inputs 'runs/*.mcap' --out runs/report",
    "bench-slam": "inseg-log bench-slam synthetic:seed=1 --frames 20 --no-open3d",
    "inspect-graph": "inseg-log inspect-graph runs/demo.mcap",
}
#: What ``inseg-log`` without arguments lists: the commands a new user needs first.
FIRST_COMMANDS = (
    ("demo", "the whole pipeline on a synthetic room -> runs/demo.mcap"),
    ("info", "what a recording holds: channels, frames, stages, timings"),
    ("view", "the recording on rerun's timeline (or --spawn a viewer)"),
    ("record", "your own data: tum:, icl:, 7scenes:, mcap:/bags, realsense"),
    ("replay", "re-run from a stage with other settings (then `inseg-log diff`)"),
)
_NEEDS_DEMO = ("runs/demo.mcap", "runs/eta3.mcap", "runs/*.mcap")


def example_epilog(name: str) -> str | None:
    """The ``--help`` epilog of command ``name``: its example line (None when it has none)."""
    line = EXAMPLES.get(name)
    if line is None:
        return None
    after = ""
    if any(p in line for p in _NEEDS_DEMO):
        after = " (after `inseg-log demo`" + (
            " and the replay example)" if "eta3" in line and name != "replay" else ")"
        )
    return f"example{after}:\n  {line}"


def first_steps() -> str:
    """The text ``inseg-log`` prints without arguments."""
    lines = [__doc__.splitlines()[0], "", "Start here:"]
    for name, what in FIRST_COMMANDS:
        lines.append(f"  {EXAMPLES[name]}")
        lines.append(f"      {what}")
    lines += [
        "",
        f"All {len(COMMANDS)} commands: inseg-log --help.  One command: inseg-log COMMAND --help "
        "(each ends with an example).",
    ]
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other error
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="inseg-log", description=__doc__.splitlines()[0])
    from inseg_log import __version__

    parser.add_argument("--version", action="version", version=f"inseg-log {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    import importlib

    for name in COMMANDS:
        try:
            module = importlib.import_module(f"inseg_log.commands.{name.replace('-', '_')}")
        except ModuleNotFoundError as exc:
            if exc.name == f"inseg_log.commands.{name.replace('-', '_')}":
                continue
            raise
        doc = (module.__doc__ or name).strip().splitlines()[0]
        shown = name.replace("_", "-")
        command = sub.add_parser(
            shown,
            help=doc,
            description=doc,
            epilog=example_epilog(shown),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(command)
        command.set_defaults(handler=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if not (sys.argv[1:] if argv is None else list(argv)):
        print(first_steps())
        return 0
    try:  # building the parser imports every command (torch among them): seconds
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("inseg-log: interrupted", file=sys.stderr)
        return 130
    try:
        refuse_output_over_input(args)
        code = args.handler(args)
    except InsegError as exc:
        print(f"inseg-log {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except SourceError as exc:  # a source that cannot be read: bad input, not a bug
        _traceback_if_asked()
        print(f"inseg-log {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except ValidationError as exc:  # a config model built from options: bad input
        _traceback_if_asked()
        from inseg_log.config import format_validation_error

        print(f"inseg-log {args.command}: error: {format_validation_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"inseg-log {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as exc:  # permissions, full or read-only disks, I/O errors: a failed run
        from inseg_log.errors import os_error_line

        print(f"inseg-log {args.command}: error: {os_error_line(exc)}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: still one line (INSEG_LOG_TRACEBACK=1 shows where)
        _traceback_if_asked()
        print(
            f"inseg-log {args.command}: internal error: {type(exc).__name__}: {_one_line(exc)} "
            "(set INSEG_LOG_TRACEBACK=1 for the traceback)",
            file=sys.stderr,
        )
        return 1
    return int(code or 0)


#: Options that name files a command writes, and files (or source specs) it reads.
OUTPUT_OPTIONS = ("output", "ply", "save", "json", "markdown", "plot", "memory_plot", "rerun")
INPUT_OPTIONS = (
    "recording", "file", "input", "a", "b", "depth_only", "config", "source", "sources",
    "init", "data", "data_specs", "val_specs",
)  # fmt: skip
#: Commands whose ``--output`` is a recording, written to ``X.partial`` until it is complete.
RECORDING_COMMANDS = ("record", "replay", "demo")
#: Input options whose values are source specs (kind:PATH[,options]), not plain paths.
SPEC_OPTIONS = ("source", "sources", "data", "data_specs", "val_specs")


def refuse_output_over_input(args: argparse.Namespace) -> None:
    """Every command: an output that is one of its inputs (same file after resolving links), or
    whose staging ``X.partial`` is, is refused before anything runs, whatever ``--force`` says
    (SameFileError, exit 2); so is an output that is a folder or lies under a file."""
    from inseg_log.errors import SameFileError
    from inseg_log.recorder.writer import (
        check_output,
        partial_path,
        same_file,
        staging_is_input,
    )

    inputs: list[Path] = []
    for name in INPUT_OPTIONS:
        value = getattr(args, name, None)
        for item in value if isinstance(value, list | tuple) else [value]:
            if isinstance(item, str) and name in SPEC_OPTIONS:  # kind:PATH[,options]
                from inseg_log.sources.spec import parse_spec

                try:
                    item = parse_spec(item)[1]
                except InsegError:
                    item = None
            if isinstance(item, str | Path) and str(item):
                inputs.append(Path(item))
    written: dict[Path, str] = {}
    for name in OUTPUT_OPTIONS:
        value = getattr(args, name, None)
        if not isinstance(value, str | Path) or str(value) in ("", "spawn", "serve", "-"):
            continue
        option = "--" + name.replace("_", "-")
        if _special_file(Path(value)):  # /dev/stdout, /dev/null, a pipe: nothing to lose
            continue
        for other_path, other in written.items():  # e.g. record -o X --rerun X lost the .rrd
            if same_file(Path(value), other_path):
                raise SameFileError(f"{other} and {option} are the same file {value}: one would "
                                    "overwrite the other")
        written[Path(value)] = option
        # A recording is written to X.partial first (recover stages elsewhere: its documented
        # use is `recover X.partial -o X`; other outputs are written to hidden temporary names).
        staged = name == "output" and args.command in RECORDING_COMMANDS
        staging = partial_path(Path(value)) if staged else None
        for source in inputs:
            if same_file(Path(value), source):
                raise SameFileError(
                    f"{option} {value} is the input {source}: the output must not be the input "
                    "(inputs are never overwritten, not even with --force)"
                )
            if staging is not None and same_file(staging, source):
                raise SameFileError(f"{option} " + staging_is_input(Path(value), staging, source))
        # A folder, or a path under a file, fails only when written: after the whole run.
        check_output(Path(value), force=True)


def _special_file(path: Path) -> bool:
    """A path that exists and is neither a regular file nor a folder (a device, a pipe)."""
    try:
        return path.exists() and not path.is_file() and not path.is_dir()
    except OSError:
        return False


def _traceback_if_asked() -> None:
    """Re-raise the exception being handled when INSEG_LOG_TRACEBACK is set (bug reports)."""
    import os

    if os.environ.get("INSEG_LOG_TRACEBACK"):
        raise  # the exception being handled: called from except blocks only


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:500] if text else type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
