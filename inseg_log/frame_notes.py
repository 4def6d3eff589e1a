"""Notes on frames for a run's summary: which frames lost tracking, and why.

A stage says what a user should hear about a frame (``Stage.frame_note``); the recorder and the
replayer collect the notes here, print each distinct note once with its frames, and store them
in the recording's summary metadata, where ``inseg-log info`` finds them again. Nothing about
any single stage is known here.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

#: Key of the notes in the recording's summary metadata (a JSON object: note -> frame ranges).
NOTES_KEY = "notes"


def frame_ranges(frames: Iterable[int]) -> str:
    """``"4-8, 12, 20-21"`` for frames 4..8, 12, 20, 21 (sorted, duplicates dropped)."""
    runs: list[list[int]] = []
    for f in sorted(set(frames)):
        if runs and f == runs[-1][1] + 1:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


#: Most frames a notes string may name (a damaged "0-2000000000" must not fill the memory).
MAX_NOTED_FRAMES = 10_000_000


def parse_frame_ranges(text: str) -> list[int]:
    """The frames of a :func:`frame_ranges` string; ValueError when it is not one, or names
    more than ``MAX_NOTED_FRAMES`` frames."""
    frames: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        first, _, last = part.partition("-")
        a, b = int(first), int(last or first)
        if a < 0 or b < a or len(frames) + b - a >= MAX_NOTED_FRAMES:
            raise ValueError(f"not a frame range: {part!r}")
        frames.extend(range(a, b + 1))
    return frames


class FrameNotes:
    """Per distinct ``"stage: note"`` (in the order first said), the frames it was said of (a
    frame said twice, e.g. run again after a rewind, counts once)."""

    def __init__(self) -> None:
        self._frames: dict[str, set[int]] = {}

    def add(self, stage: str, note: str, frame: int) -> None:
        self._frames.setdefault(f"{stage}: {note}", set()).add(frame)

    def collect(self, frame: int, notes: Mapping[str, str | None]) -> None:
        """Add ``stage -> note`` of one frame (None: the stage had nothing to say)."""
        for stage, note in notes.items():
            if note:
                self.add(stage, note, frame)

    def frames(self, note: str) -> list[int]:
        return sorted(self._frames.get(note, ()))

    def items(self) -> list[tuple[str, list[int]]]:
        return [(note, sorted(frames)) for note, frames in self._frames.items()]

    def __bool__(self) -> bool:
        return bool(self._frames)

    def keep_stages(self, other: FrameNotes, stages: Iterable[str], frames: Iterable[int]) -> None:
        """Take ``other``'s notes of ``stages`` on ``frames`` (e.g. a replay keeps the recording's
        notes of the stages it did not run again, on the frames it wrote)."""
        prefixes = tuple(f"{s}: " for s in stages)
        wanted = set(frames)
        for note, said in other.items():
            kept = wanted.intersection(said)
            if note.startswith(prefixes) and kept:
                self._frames.setdefault(note, set()).update(kept)

    def lines(self, limit: int = 8) -> list[str]:
        """One line per note, ``"slam: tracking lost (...): 5 frames (4-8)"``; at most ``limit``
        notes (the rest counted on a last line)."""
        rows = [
            f"{note}: {len(frames)} frame{'s' if len(frames) != 1 else ''} ({frame_ranges(frames)})"
            for note, frames in self.items()[:limit]
        ]
        if len(self._frames) > limit:
            rows.append(f"(+{len(self._frames) - limit} more notes: `inseg-log info --json`)")
        return rows

    def ranges(self) -> dict[str, str]:
        """Note -> its frames as :func:`frame_ranges` text (JSON-able)."""
        return {note: frame_ranges(frames) for note, frames in self.items()}

    def to_metadata(self) -> dict[str, str]:
        """``{NOTES_KEY: json}`` for the summary metadata; {} without notes."""
        if not self._frames:
            return {}
        return {NOTES_KEY: json.dumps(self.ranges(), separators=(",", ":"))}

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, Any]) -> FrameNotes:
        """The notes of a recording's summary metadata (none when absent or unreadable)."""
        notes = cls()
        try:
            data = json.loads(metadata.get(NOTES_KEY) or "{}")
            for note, ranges in data.items():
                notes._frames[str(note)] = set(parse_frame_ranges(str(ranges)))
        except (ValueError, TypeError, AttributeError):
            return cls()
        return notes
