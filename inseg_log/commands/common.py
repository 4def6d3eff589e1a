"""Options shared by several subcommands."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any

from inseg_log.config import build_config, load_config_file

PRESETS = Path(__file__).resolve().parents[1] / "presets"


def preset_names() -> list[str]:
    """Names of the shipped config layers (``inseg_log/presets/*.toml``, ``_`` as ``-``)."""
    return sorted(p.stem.replace("_", "-") for p in PRESETS.glob("*.toml"))


def add_config_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", type=Path, metavar="FILE", help="pipeline config (TOML or YAML)"
    )
    parser.add_argument(
        "--preset",
        choices=preset_names(),
        help="a shipped config layer, applied before --config and --set",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="STAGE.PARAM=VALUE",
        help="override one config value (repeatable)",
    )
    parser.add_argument("--seed", type=int, help="pipeline seed (same as --set seed=N)")


def config_from_args(args: argparse.Namespace) -> Any:
    overrides = list(args.overrides)
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    base = None
    if getattr(args, "preset", None):
        base = load_config_file(PRESETS / f"{args.preset.replace('-', '_')}.toml")
    return build_config(base=base, path=args.config, overrides=overrides)


def command_line() -> str:
    return " ".join(shlex.quote(a) for a in ["inseg-log", *sys.argv[1:]])


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GiB"


def require_display(what: str = "a rerun viewer") -> None:
    """ConfigError (one line) when ``what`` cannot be opened: no display on Linux.

    ``INSEG_LOG_ASSUME_DISPLAY=1`` skips the check (a viewer reached some other way).
    """
    import os

    from inseg_log.errors import ConfigError

    if sys.platform != "linux" or os.environ.get("INSEG_LOG_ASSUME_DISPLAY"):
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError(
            f"no display to open {what} on (DISPLAY and WAYLAND_DISPLAY unset): "
            "use --save OUT.rrd, or --serve and connect a viewer from another machine"
        )
