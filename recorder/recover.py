"""Salvage a truncated or damaged recording into a valid indexed one.

Every intact record is kept: schemas, channels, metadata and the messages of every chunk whose
CRC checks out; damaged chunks (CRC mismatch, undecodable zstd/lz4 data) are skipped and what they
held is reported (messages per channel, frames). A truncated file (a killed recorder's
``.partial``) keeps everything before the damage. A file is complete when it reached its footer
with every chunk and the data section intact: whatever wrote it, recovering it loses nothing.
The input is only read.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from inseg_log.errors import OutputError, os_error_line
from inseg_log.manifest import FRAME_INDEX_METADATA
from inseg_log.recorder.scan import ScanState, open_input, scan
from inseg_log.recorder.writer import (
    INDEX_TOPIC,
    PROFILE,
    check_output,
    open_output,
    temporary_path,
)

RECOVERY_METADATA = "inseg_log.recovery"
_FRAME_TOPICS = ("/pipeline/frame", INDEX_TOPIC)


@dataclass
class RecoveryReport:
    path: Path
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    last_frame: int | None = None
    finished: bool = False
    error: str | None = None
    #: what was dropped: messages per channel topic, frames with at least one message lost
    dropped_per_topic: dict[str, int] = field(default_factory=dict)
    dropped_frames: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.finished and self.error is None and not self.problems

    @property
    def dropped_messages(self) -> int:
        return sum(self.dropped_per_topic.values())


def recover(source: Path, out: Path, force: bool = False) -> RecoveryReport:
    """Copy every intact record of ``source`` into a new indexed MCAP at ``out``."""
    source, out = Path(source), Path(out)
    # Not out's ".partial": that is where a killed recording of ``out`` waits for this command
    # (``recover X.partial -o X`` is the documented use), and it may be the source itself.
    tmp = temporary_path(out)
    check_output(out, force, inputs=[source], staging=tmp)
    report = RecoveryReport(path=out)
    state = ScanState()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    channels_seen: dict[int, Channel] = {}
    frame_stamps: dict[int, int] = {}  # kept INDEX_TOPIC frames -> stamp
    stamp_to_frame: dict[int, int] = {}
    kept_frames: set[int] = set()
    stream = open_input(source)
    sink = open_output(tmp)
    try:
        writer = McapWriter(sink, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="inseg-log recover")

        def schema_id(sid: int) -> int | None:
            if sid == 0:
                return 0
            if sid not in schema_ids and sid in state.summary_schemas:
                s = state.summary_schemas[sid]
                schema_ids[sid] = writer.register_schema(s.name, s.encoding, s.data)
            return schema_ids.get(sid)

        def channel_id(cid: int) -> int | None:
            if cid not in channel_ids:
                channel = channels_seen.get(cid) or state.summary_channels.get(cid)
                if channel is None:
                    return None
                sid = schema_id(channel.schema_id)
                if sid is None:
                    return None
                channel_ids[cid] = writer.register_channel(
                    channel.topic, channel.message_encoding, sid, dict(channel.metadata)
                )
                topics[cid] = channel.topic
            return channel_ids[cid]

        try:
            for event in scan(stream, state):
                record = event.record
                if isinstance(record, Schema) and record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel):
                    channels_seen.setdefault(record.id, record)
                    channel_id(record.id)  # kept even when none of its messages survive
                elif isinstance(record, Message):
                    cid = channel_id(record.channel_id)
                    if cid is None:
                        report.dropped_per_topic["(unknown channel)"] = (
                            report.dropped_per_topic.get("(unknown channel)", 0) + 1
                        )
                        continue
                    writer.add_message(
                        cid, record.log_time, record.data, record.publish_time, record.sequence
                    )
                    topic = topics[record.channel_id]
                    report.messages += 1
                    report.per_topic[topic] = report.per_topic.get(topic, 0) + 1
                    if topic in _FRAME_TOPICS:
                        kept_frames.add(record.sequence)
                        stamp_to_frame.setdefault(record.log_time, record.sequence)
                        if topic == INDEX_TOPIC:
                            frame_stamps.setdefault(record.sequence, record.log_time)
                elif isinstance(record, Metadata):
                    if record.name == FRAME_INDEX_METADATA:
                        _learn_frame_index(record, stamp_to_frame)
                        continue  # rebuilt below from the frames actually kept
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
        except OSError as exc:
            report.error = os_error_line(exc, "read error")
        _account_drops(state, report, stamp_to_frame, channels_seen)
        report.finished = state.saw_footer
        report.problems = state.problems
        if frame_stamps:
            index = json.dumps(sorted(frame_stamps.items()), separators=(",", ":"))
            writer.add_metadata(FRAME_INDEX_METADATA, {"json": index})
        if not report.complete:
            writer.add_metadata(
                RECOVERY_METADATA,
                {
                    "source": str(source),
                    "problems": json.dumps(report.problems),
                    "dropped_messages": json.dumps(report.dropped_per_topic),
                    "dropped_frames": json.dumps(report.dropped_frames),
                },
            )
        writer.finish()
        sink.close()
        tmp.replace(out)
    except OSError as exc:
        sink.close()
        tmp.unlink(missing_ok=True)
        raise OutputError(os_error_line(exc, "cannot write")) from None
    except BaseException:
        sink.close()
        tmp.unlink(missing_ok=True)
        raise
    finally:
        stream.close()
    frames = sorted(frame_stamps) or sorted(kept_frames)
    report.frames = len(frames)
    report.last_frame = frames[-1] if frames else None
    return report


def _learn_frame_index(record: Metadata, stamp_to_frame: dict[int, int]) -> None:
    try:
        for frame, stamp in json.loads(record.metadata.get("json", "[]")):
            stamp_to_frame.setdefault(int(stamp), int(frame))
    except (ValueError, TypeError):
        pass


def _account_drops(
    state: ScanState, report: RecoveryReport, stamps: dict[int, int], seen: dict[int, Channel]
) -> None:
    """Messages and frames of the damaged chunks (from the message indexes that follow them)."""
    names = {cid: c.topic for cid, c in {**state.summary_channels, **seen}.items()}
    frames: set[int] = set()
    for bad in state.bad_chunks:
        for cid, times in bad.lost.items():
            topic = names.get(cid, f"(channel {cid})")
            report.dropped_per_topic[topic] = report.dropped_per_topic.get(topic, 0) + len(times)
            frames.update(stamps[t] for t in times if t in stamps)
        if not bad.lost and bad.end_ns:  # no index: the frames of the chunk's time range
            frames.update(f for t, f in stamps.items() if bad.start_ns <= t <= bad.end_ns)
    report.dropped_frames = sorted(frames)
