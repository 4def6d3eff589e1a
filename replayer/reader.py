"""Reading recordings: channels, frames, stages, and typed messages with NumPy arrays.

    from inseg_log.replayer import Recording

    with Recording.open("runs/demo.mcap") as rec:
        print(rec.frames[:3], rec.stages)
        for msg in rec.messages(["/slic/superpixels"], frames=range(10, 20)):
            counts = unpack_array(msg.message.pixel_count)   # zero-copy numpy view

Messages decode into this version's generated classes (so stages can consume them); channels of
other types decode with their embedded schema through ``mcap_protobuf``.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from inseg_log.errors import RecordingError, SchemaMismatchError
from inseg_log.manifest import (
    FRAME_INDEX_METADATA,
    MANIFEST_METADATA,
    SUMMARY_METADATA,
    RunManifest,
)
from inseg_log.registry import known_classes, recorded_type, schema_difference

_READ_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    EOFError,
    ValueError,  # includes mcap's CRCValidationError
    OSError,
    KeyError,
    IndexError,
)
try:  # a corrupt zstd chunk raises zstandard's own error type
    import zstandard

    _READ_ERRORS += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - zstandard is a dependency
    pass
#: lz4 reports corrupt frames as RuntimeError; caught only around chunk reads
_CHUNK_ERRORS = (*_READ_ERRORS, RuntimeError)


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema_name: str
    message_count: int
    channel_id: int


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording."""

    topic: str
    frame: int
    log_time_ns: int
    message: Any
    data: bytes


class Recording:
    """A finished (indexed) inseg-log or Foxglove-protobuf MCAP recording."""

    def __init__(
        self, path: Path, stream: IO[bytes], reader: SeekingReader, check_types: bool = True
    ) -> None:
        self.path = path
        self._stream = stream
        self._reader = reader
        self._summary = reader.get_summary()
        if self._summary is None:
            raise RecordingError(f"{path}: no summary section (unfinished recording?)")
        self._schemas: dict[int, Schema] = dict(self._summary.schemas)
        counts = self._summary.statistics.channel_message_counts if self._summary.statistics else {}
        self.channels: dict[str, ChannelInfo] = {}
        for cid, channel in sorted(self._summary.channels.items()):
            schema = self._schemas.get(channel.schema_id)
            self.channels[channel.topic] = ChannelInfo(
                topic=channel.topic,
                schema_name=schema.name if schema else "",
                message_count=counts.get(cid, 0),
                channel_id=cid,
            )
        self.metadata: dict[str, dict[str, str]] = {}
        for record in reader.iter_metadata():
            self.metadata[record.name] = dict(record.metadata)
        mismatches = self.channel_type_mismatches() if check_types else []
        if mismatches:
            raise SchemaMismatchError(mismatches[0])
        self._dynamic = DecoderFactory()
        self._frame_index: list[tuple[int, int]] | None = None

    # -- opening ---------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, check_types: bool = True) -> Recording:
        """Open ``path``; raise RecordingError with one line when it is not a usable recording
        (``check_types=False``: also one whose channels hold other message types than this
        version records there, see ``channel_type_mismatches``)."""
        path = Path(path)
        if not path.exists():
            raise RecordingError(f"{path}: no such file")
        if path.is_dir():
            raise RecordingError(f"{path}: is a directory, not an MCAP file")
        try:
            stream = open(path, "rb")  # noqa: SIM115 - owned by the Recording
        except OSError as exc:  # permission denied, I/O error
            raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
        try:
            magic = stream.read(8)
            if magic != b"\x89MCAP0\r\n":
                raise RecordingError(f"{path}: not an MCAP file")
            stream.seek(0)
            reader = make_reader(stream, validate_crcs=True)  # every chunk read is checked
            if not isinstance(reader, SeekingReader):  # pragma: no cover - files seek
                raise RecordingError(f"{path}: cannot seek")
            try:
                return cls(path, stream, reader, check_types)
            except RecordingError:
                raise
            except _READ_ERRORS as exc:
                raise RecordingError(
                    f"{path}: truncated or corrupt MCAP ({type(exc).__name__}); "
                    f"try `inseg-log recover {path} -o FIXED.mcap`"
                ) from None
        except BaseException:
            stream.close()
            raise

    @property
    def summary(self) -> Any:
        """The file's MCAP summary section (channels, statistics, chunk indexes)."""
        return self._summary

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what is in it ---------------------------------------------------------------------
    @property
    def manifest(self) -> RunManifest | None:
        raw = self.metadata.get(MANIFEST_METADATA, {}).get("json")
        return RunManifest.model_validate_json(raw) if raw else None

    @property
    def run_summary(self) -> dict[str, str]:
        return self.metadata.get(SUMMARY_METADATA, {})

    @property
    def stages(self) -> list[str]:
        """Stages that recorded timing messages, in table order when known."""
        present = [t.removeprefix("/timing/") for t in self.channels if t.startswith("/timing/")]
        manifest = self.manifest
        if manifest is not None:
            order = [s.name for s in manifest.stages]
            return [s for s in order if s in present] + [s for s in present if s not in order]
        return present

    @property
    def frame_index(self) -> list[tuple[int, int]]:
        """(frame, stamp_ns) of every source frame, ascending."""
        raw = self.metadata.get(FRAME_INDEX_METADATA, {}).get("json")
        if self._frame_index is None and raw:
            self._frame_index = [(int(f), int(s)) for f, s in json.loads(raw)]
        if self._frame_index is None:
            topic = next(
                (
                    t
                    for t in ("/camera/color", "/camera/depth", "/pipeline/frame")
                    if t in self.channels
                ),
                None,
            )
            if topic is None:
                self._frame_index = []
            else:
                seen: dict[int, int] = {}
                for _, _, message in self._iter_raw([topic]):
                    seen.setdefault(message.sequence, message.log_time)
                self._frame_index = sorted(seen.items())
        return self._frame_index

    @property
    def frames(self) -> list[int]:
        return [f for f, _ in self.frame_index]

    def stamp_of(self, frame: int) -> int:
        for f, stamp in self.frame_index:
            if f == frame:
                return stamp
        raise RecordingError(f"{self.path}: no frame {frame}")

    def processed_frames(self) -> list[int]:
        """Frames the pipeline processed (all frames when the recording has no frame status)."""
        if "/pipeline/frame" not in self.channels:
            return self.frames
        return [m.frame for m in self.messages(["/pipeline/frame"]) if m.message.processed]

    def channel_type_mismatches(self) -> list[str]:
        """One line per channel of an inseg-log recording (one with a run manifest) that holds
        another message type than this version records there; opening raises the first as a
        SchemaMismatchError (every reader would otherwise meet missing fields deep inside a
        command). Files of other tools may use these topics for their own types: [] for them."""
        if MANIFEST_METADATA not in self.metadata:
            return []
        return [
            f"{self.path}: channel {topic} holds {info.schema_name or 'schemaless'} "
            f"messages, expected {want} (a file rewritten by another tool?)"
            for topic, info in self.channels.items()
            if (want := recorded_type(topic)) is not None
            and info.message_count
            and info.schema_name != want
        ]

    # -- messages --------------------------------------------------------------------------
    def check_schemas(self, topics: Iterable[str]) -> None:
        """Raise SchemaMismatchError when a topic's embedded schema differs from this version's."""
        for topic in topics:
            info = self.channels.get(topic)
            if info is None:
                continue
            schema = self._schemas[self._channel_schema_id(topic)]
            difference = schema_difference(schema.name, schema.data)
            if difference:
                raise SchemaMismatchError(
                    f"{self.path}: channel {topic}: message type {schema.name} does not match "
                    f"this version: {difference}"
                )

    def _channel_schema_id(self, topic: str) -> int:
        return self._summary.channels[self.channels[topic].channel_id].schema_id

    def _iter_raw(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ):
        try:
            yield from self._reader.iter_messages(
                topics=list(topics) if topics is not None else None,
                starting_at=start_ns,
                ending_before=end_ns,
                log_time_order=True,
            )
        except _CHUNK_ERRORS as exc:
            raise RecordingError(self._corruption_line(exc)) from None

    def _corruption_line(self, exc: BaseException) -> str:
        """One line naming the first damaged chunk of the file (found by a scan)."""
        from inseg_log.recorder.scan import ScanState, open_input, scan

        state = ScanState()
        try:
            with open_input(self.path) as f:
                for _ in scan(f, state):
                    if state.bad_chunks:
                        break
        except Exception:  # the scan is only for the message
            pass
        where = (
            state.bad_chunks[0].describe()
            if state.bad_chunks
            else f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        )
        return (
            f"{self.path}: corrupt data: {where}; `inseg-log recover {self.path} -o FIXED.mcap` "
            "salvages the intact chunks"
        )

    def decode(self, schema: Schema | None, data: bytes) -> Any:
        if schema is None:
            return data
        cls = known_classes().get(schema.name)
        if cls is not None:
            return cls.FromString(data)
        decoder = self._dynamic.decoder_for("protobuf", schema)
        if decoder is None:
            return data
        return decoder(data)

    def messages(
        self,
        topics: Iterable[str] | None = None,
        frames: Iterable[int] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[RecordedMessage]:
        """Decoded messages in log-time order, filtered by topic, frame set or time range.

        ``end_ns`` is exclusive. Frame filters use the MCAP sequence number (= frame index).
        """
        wanted = set(frames) if frames is not None else None
        if wanted is not None and start_ns is None and end_ns is None and wanted:
            stamps = [s for f, s in self.frame_index if f in wanted]
            if stamps:
                start_ns, end_ns = min(stamps), max(stamps) + 1
        for schema, channel, message in self._iter_raw(topics, start_ns, end_ns):
            if wanted is not None and message.sequence not in wanted:
                continue
            try:
                decoded = self.decode(schema, message.data)
            except DecodeError:  # intact bytes (the CRC holds) that are not that message type
                raise RecordingError(
                    f"{self.path}: {channel.topic} frame {message.sequence}: the message does "
                    f"not decode as {schema.name if schema else 'its schema'} (corrupt data)"
                ) from None
            yield RecordedMessage(
                topic=channel.topic,
                frame=message.sequence,
                log_time_ns=message.log_time,
                message=decoded,
                data=message.data,
            )

    def iter_frames(
        self, topics: Iterable[str], frames: Iterable[int] | None = None
    ) -> Iterator[tuple[int, int, dict[str, RecordedMessage]]]:
        """Group messages of ``topics`` by frame: yields (frame, stamp_ns, {topic: message})."""
        current: int | None = None
        stamp = 0
        group: dict[str, RecordedMessage] = {}
        for msg in self.messages(topics, frames=frames):
            if current is not None and msg.frame != current:
                yield current, stamp, group
                group = {}
            current, stamp = msg.frame, msg.log_time_ns
            group[msg.topic] = msg
        if current is not None:
            yield current, stamp, group

    def schema_json(self) -> dict[str, Any]:
        """Channel table as JSON-able data."""
        return {
            t: {"schema": c.schema_name, "messages": c.message_count}
            for t, c in self.channels.items()
        }
