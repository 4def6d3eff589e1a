"""Verify a recording end to end: every record read, every CRC checked, the index consistent."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from google.protobuf.message import DecodeError
from mcap.records import Channel, Message, Schema

from inseg_log.recorder.scan import ScanState, open_input, scan
from inseg_log.registry import known_classes


@dataclass
class CheckReport:
    path: Path
    bytes: int = 0
    chunks: int = 0
    messages: int = 0
    channels: int = 0
    problems: list[str] = field(default_factory=list)
    #: Channels of an inseg-log recording holding other message types than this version records
    #: there (intact bytes, but no command can read them; ``recover`` cannot fix that).
    wrong_types: list[str] = field(default_factory=list)
    #: Messages of a known protobuf type whose intact bytes do not decode as it (one line per
    #: channel: the first such frame and how many).
    undecodable: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems and not self.wrong_types and not self.undecodable

    def to_json(self) -> dict[str, Any]:
        return {
            "file": str(self.path),
            "bytes": self.bytes,
            "chunks": self.chunks,
            "messages": self.messages,
            "channels": self.channels,
            "ok": self.ok,
            "problems": self.problems,
            "wrong_types": self.wrong_types,
            "undecodable": self.undecodable,
        }


def check_file(path: Path) -> CheckReport:
    """Read all of ``path``; the report lists every damaged part (empty when intact).

    Checks: chunk CRCs and decompression, the data section CRC, the summary CRC, a footer, and
    that the summary's message counts match the messages actually read; that every message of
    a protobuf type this version knows decodes as it; for an intact inseg-log recording also
    that every channel holds the message type this version records there.
    """
    path = Path(path)
    report = CheckReport(path=path)
    state = ScanState()
    per_channel: dict[int, int] = {}
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    types: dict[int, type | None] = {}  # channel -> its protobuf class (None: not one we know)
    bad: dict[int, tuple[int, int]] = {}  # channel -> (first bad frame, count)
    with open_input(path) as f:
        for event in scan(f, state):
            record = event.record
            if isinstance(record, Message):
                report.messages += 1
                per_channel[record.channel_id] = per_channel.get(record.channel_id, 0) + 1
                cid = record.channel_id
                if cid not in types and cid in channels:
                    types[cid] = _message_class(channels[cid], schemas)
                cls = types.get(cid)
                if cls is not None and not _decodes(cls, record.data):
                    first, count = bad.get(cid, (record.sequence, 0))
                    bad[cid] = (first, count + 1)
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
        summary = _statistics(f)
    channel_ids = set(channels)
    for cid, (first, count) in sorted(bad.items()):
        channel = channels[cid]
        name = schemas[channel.schema_id].name
        report.undecodable.append(
            f"{channel.topic}: {count} message{'s do' if count > 1 else ' does'} not decode as "
            f"{name} (first: frame {first})"
        )
    report.bytes = state.size
    report.chunks = state.chunks
    report.channels = len(channel_ids | set(state.summary_channels))
    report.problems = state.problems
    if summary is not None and not state.bad_chunks and not state.breaks:
        for cid, count in sorted(summary.items()):
            if per_channel.get(cid, 0) != count:
                report.problems.append(
                    f"channel {cid}: the index counts {count} messages, "
                    f"the file holds {per_channel.get(cid, 0)}"
                )
    if report.ok:
        report.wrong_types = _wrong_types(path)
    return report


def _message_class(channel: Channel, schemas: dict[int, Schema]) -> type | None:
    """The protobuf class of ``channel``'s messages, if it is one this version knows."""
    schema = schemas.get(channel.schema_id)
    if schema is None or schema.encoding != "protobuf":
        return None
    return known_classes().get(schema.name)


def _decodes(cls: type, data: bytes) -> bool:
    try:
        cls.FromString(data)  # type: ignore[attr-defined]
    except DecodeError:
        return False
    return True


def _wrong_types(path: Path) -> list[str]:
    from inseg_log.errors import RecordingError
    from inseg_log.replayer.reader import Recording

    try:
        with Recording.open(path, check_types=False) as rec:
            return [line.removeprefix(f"{path}: ") for line in rec.channel_type_mismatches()]
    except RecordingError:  # pragma: no cover - an intact file opens; the scan says otherwise
        return []


def _statistics(f: Any) -> dict[int, int] | None:
    from mcap.reader import SeekingReader

    try:
        f.seek(0)
        summary = SeekingReader(f).get_summary()
    except Exception:  # the scan reports a damaged summary
        return None
    if summary is None or summary.statistics is None:
        return None
    return dict(summary.statistics.channel_message_counts)
