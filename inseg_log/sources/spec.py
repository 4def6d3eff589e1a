"""Source specifications as typed on the command line: ``KIND[:PATH][,key=value...]``.

synthetic                       the embedded default: a procedural room (seed 0)
synthetic:seed=3,frames=100     options of SyntheticConfig
tum:PATH  icl:PATH  7scenes:PATH
mcap:PATH                       a ROS 2 bag, a Foxglove recording, or our own recording
bag:PATH                        a ROS 1 bag (incl. RealSense SDK .bag) or ROS 2 bag (.mcap/.db3)
nyuv2:PATH.mat[,split=test]  sunrgbd:PATH  scannet:PATH   labelled datasets (sources/labelled.py)
realsense[:serial=...]          an Intel RealSense camera (live)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from inseg_log.errors import ConfigError, InputError
from inseg_log.sources.errors import SourceError

KINDS = ("synthetic", "tum", "icl", "7scenes", "mcap", "bag", "realsense")
KINDS += ("nyuv2", "sunrgbd", "scannet")  # labelled datasets: inseg_log.sources.labelled


def parse_spec(spec: str) -> tuple[str, str | None, dict[str, Any]]:
    """Split a source spec into (kind, path or None, options)."""
    kind, _, rest = spec.partition(":")
    kind = kind.strip().lower()
    if kind not in KINDS:
        raise ConfigError(f"unknown source kind {kind!r} in {spec!r}; known: {', '.join(KINDS)}")
    path: str | None = None
    options: dict[str, Any] = {}
    if kind in ("synthetic", "realsense"):
        parts = [p for p in rest.split(",") if p.strip()] if rest else []
    else:
        if not rest:
            raise ConfigError(f"source {kind!r} needs a path: {kind}:PATH")
        path, *parts = rest.split(",")
    for part in parts:
        key, sep, value = part.partition("=")
        if not sep:
            raise ConfigError(f"invalid source option {part!r} in {spec!r}: expected key=value")
        options[key.strip()] = yaml.safe_load(value)
    return kind, path, options


def open_source(
    spec: str,
    width: int = 320,
    height: int = 240,
    frames: int | None = None,
    paced: bool = False,
    speed: float = 1.0,
) -> Any:
    """Open the source named by ``spec`` at the processing resolution.

    ``frames`` limits the number of frames (first N). ``paced`` plays it in real time.
    """
    kind, path, options = parse_spec(spec)
    try:
        source = _open(kind, path, options, width, height, frames)
    except SourceError as exc:
        raise InputError(str(exc)) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid options for source {kind!r}: {exc}".splitlines()[0]) from None
    announce_skipped(spec, source)
    if frames is not None and kind not in ("synthetic", "realsense"):
        source = _Limited(source, frames)
    if paced and not getattr(source, "live", False):
        from inseg_log.sources.live import PacedSource

        source = PacedSource(source, speed=speed)
    return source


def _open(
    kind: str,
    path: str | None,
    options: dict[str, Any],
    width: int,
    height: int,
    frames: int | None,
) -> Any:
    if kind == "synthetic":
        from pydantic import ValidationError

        from inseg_log.config import format_validation_error
        from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

        if frames is not None:  # the first N frames: never more than the source has
            options["frames"] = min(frames, int(options.get("frames", frames)))
        try:
            config = SyntheticConfig(width=width, height=height, **options)
        except ValidationError as exc:
            raise ConfigError(format_validation_error(exc, "synthetic source: ")) from None
        return SyntheticSource(config)
    if kind == "realsense":
        from inseg_log.sources.live import RealSenseSource

        return RealSenseSource(width=width, height=height, frames=frames, **options)
    assert path is not None
    if kind == "bag":
        from inseg_log.sources.bag_input import open_bag_source

        return open_bag_source(Path(path), width=width, height=height, **options)
    if kind == "mcap":
        from inseg_log.sources.bag_input import BagSource, sniff_format
        from inseg_log.sources.mcap_input import open_mcap_source

        file = Path(path).expanduser()
        fmt = sniff_format(file) if file.exists() else "mcap"
        if fmt == "ros1" or (fmt == "ros2" and not (file.is_dir() and any(file.glob("*.mcap")))):
            return BagSource(file, width=width, height=height, **options)  # by content
        return open_mcap_source(Path(path), width=width, height=height, **options)
    if kind in ("nyuv2", "sunrgbd", "scannet"):
        from inseg_log.sources.labelled import open_labelled

        return open_labelled(kind, Path(path), width=width, height=height, **options)
    from inseg_log.sources import datasets

    cls = {
        "tum": datasets.TumRgbdSequence,
        "icl": datasets.IclNuimSequence,
        "7scenes": datasets.SevenScenesSequence,
    }[kind]
    return cls(Path(path), width=width, height=height, **options)


def announce_skipped(spec: str, source: Any) -> None:
    """Say on stderr, in one line, which input frames a source leaves out and why (and, one
    line each, the ``source.notes`` on choices it made that a user should know about).

    Sources list them in ``source.skipped`` (dicts with ``what``, ``reason`` and ``stamp_ns`` or
    ``file``); ``describe()`` (so the recording's manifest) carries the same list.
    """
    import sys
    from collections import Counter

    for note in getattr(source, "notes", None) or []:
        print(f"note: {spec}: {note}", file=sys.stderr)
    skipped = getattr(source, "skipped", None) or []
    if not skipped:
        return
    counts = Counter((s.get("what", "frame"), s.get("reason", "")) for s in skipped)
    parts = [f"{n} {what} ({reason})" for (what, reason), n in sorted(counts.items())]
    print(f"note: {spec}: skipped {'; '.join(parts)}", file=sys.stderr)


class _Limited:
    """The first ``n`` frames of a source."""

    def __init__(self, source: Any, n: int) -> None:
        self.source, self.n = source, n
        self.intrinsics = getattr(source, "intrinsics", None)

    def describe(self) -> dict[str, Any]:
        return {**self.source.describe(), "limit": self.n}

    def __len__(self) -> int:
        return min(self.n, len(self.source))

    def __iter__(self):
        for i, frame in enumerate(self.source):
            if i >= self.n:
                break
            yield frame
