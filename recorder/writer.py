"""Writing recordings: an MCAP file of protobuf messages with their schemas embedded.

The file is written under ``<path>.partial`` and renamed to ``path`` when finished, so a final
name always holds a complete, indexed file. Chunks are flushed to the OS at least once a second,
so a killed recorder loses at most the last second; ``inseg-log recover`` indexes what is left.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, BinaryIO

from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType
from mcap_protobuf.schema import register_schema

from inseg_log.errors import OutputError, OutputExistsError, SameFileError, os_error_line
from inseg_log.manifest import FRAME_INDEX_METADATA
from inseg_log.mcap_chunks import GroupedWriter, RawChunk
from inseg_log.stage import Channel

PROFILE = "inseg-log"
#: The channel whose messages define a recording's frames (every source frame has a color image).
INDEX_TOPIC = "/camera/color"
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name the same file (after resolving links, or the same inode)."""
    a, b = Path(a), Path(b)
    try:
        if a.resolve() == b.resolve():
            return True
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output(
    path: Path, force: bool, inputs: Sequence[Path | str] = (), staging: Path | None = None
) -> None:
    """Refuse an output that is one of ``inputs`` (always, even with ``force``), a directory, or
    an existing file unless ``force``; all with one line. ``staging`` is the file the output is
    written to before it is renamed into place (a recording's ``partial_path``): it must not be
    an input either."""
    path = Path(path)
    for source in inputs:
        if source is None:
            continue
        if same_file(path, Path(source)):
            raise SameFileError(
                f"{path} is the input {source}: the output must not be the input (inputs are "
                "never overwritten, not even with --force)"
            )
        if staging is not None and same_file(Path(staging), Path(source)):
            raise SameFileError(staging_is_input(path, Path(staging), Path(source)))
    if path.is_dir():
        raise OutputExistsError(f"{path} is a directory; give a file name")
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass --force to overwrite it")
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"cannot write {path}: {parent} is not a directory")
    if parent.is_dir() and not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {path}: permission denied in {parent}")


def staging_is_input(path: Path, staging: Path, source: Path) -> str:
    """The one-line refusal of an output whose staging file is the input ``source``."""
    return (
        f"{path} is written through {staging}, which is the input {source}: choose another "
        "output name (inputs are never overwritten, not even with --force)"
    )


def temporary_path(path: Path) -> Path:
    """A sibling name for writing ``path`` before it is renamed into place."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def open_output(path: Path) -> BinaryIO:
    """Create ``path`` (and its folder) for writing; OutputError with one line on failure."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return open(path, "wb")
    except OSError as exc:
        raise OutputError(os_error_line(exc, "cannot write")) from None


class RecordingWriter:
    """Writes messages of declared channels to an MCAP file.

    Args:
        path: final file name; data goes to ``<path>.partial`` until ``finish``.
        channels: every channel that may be written (registered up front, in this order).
        compression: "zstd", "lz4" or "none".
        chunk_size: MCAP chunk size in bytes.
        flush_interval_s: longest time data may sit in an unwritten chunk.
    """

    def __init__(
        self,
        path: Path,
        channels: Sequence[Channel],
        compression: str = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        flush_interval_s: float = 1.0,
        force: bool = False,
    ) -> None:
        self.path = Path(path)
        check_output(self.path, force)
        self._tmp = partial_path(self.path)
        if self._tmp.exists() and not force:  # an earlier run's frames, waiting for `recover`
            raise OutputExistsError(
                f"{self._tmp} exists: a recording that did not finish; `inseg-log recover "
                f"{self._tmp} -o FIXED.mcap` keeps its frames, or pass --force to overwrite it"
            )
        self._file: BinaryIO = open_output(self._tmp)
        self._good_offset = 0  # end of the last record known to be written completely
        #: Set once a write failed: the file's tail is unknown, nothing more may be written.
        self.broken: OSError | None = None
        # one open chunk per stage's channels, so a replay copies untouched chunks as bytes
        self._mcap = GroupedWriter(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            enable_crcs=True,
        )
        with self._guard():
            self._mcap.start(profile=PROFILE, library=f"inseg-log {_version()}")
        self._channel_ids: dict[str, int] = {}
        self._schema_of: dict[str, str] = {}
        for channel in channels:
            self.register(channel.topic, channel.schema)
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.bytes_payload = 0
        self.messages = 0
        self._frames: dict[int, int] = {}  # frame -> stamp of the /camera/color messages
        self._open = True

    def register(self, topic: str, schema: type) -> None:
        """Register ``topic`` with the protobuf class ``schema`` (idempotent)."""
        name = schema.DESCRIPTOR.full_name
        if topic in self._channel_ids:
            if self._schema_of[topic] != name:
                raise ValueError(f"topic {topic} already registered as {self._schema_of[topic]}")
            return
        with self._guard():
            schema_id = register_schema(self._mcap, schema)
            self._channel_ids[topic] = self._mcap.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
            )
        self._schema_of[topic] = name

    def write(self, topic: str, frame: int, stamp_ns: int, message: Any) -> None:
        """Write one protobuf message; log_time = publish_time = ``stamp_ns``, sequence = frame."""
        if topic not in self._channel_ids:
            self.register(topic, type(message))
        elif type(message).DESCRIPTOR.full_name != self._schema_of[topic]:
            raise TypeError(
                f"topic {topic} has type {self._schema_of[topic]}, "
                f"got {type(message).DESCRIPTOR.full_name}"
            )
        self.write_bytes(topic, frame, stamp_ns, message.SerializeToString())

    def write_bytes(self, topic: str, frame: int, stamp_ns: int, data: bytes) -> None:
        """Write an already serialized message of a registered topic (used to copy channels)."""
        with self._guard():
            self._mcap.add_message(
                channel_id=self._channel_ids[topic],
                log_time=stamp_ns,
                publish_time=stamp_ns,
                sequence=frame & 0xFFFFFFFF,
                data=data,
            )
        if topic == INDEX_TOPIC:
            self._frames.setdefault(frame, stamp_ns)
        self.bytes_payload += len(data)
        self.messages += 1

    def channel_id(self, topic: str) -> int | None:
        """The MCAP channel id of a registered topic."""
        return self._channel_ids.get(topic)

    def copy_chunk(self, chunk: RawChunk, frames: dict[int, int]) -> None:
        """Copy a chunk of another recording as bytes (replay; its channel ids must be this
        file's, see inseg_log.mcap_chunks); ``frames``: frame -> stamp of its INDEX_TOPIC
        messages."""
        with self._guard():
            self._mcap.copy_chunk(chunk)
        for frame, stamp in frames.items():
            self._frames.setdefault(frame, stamp)
        self.bytes_payload += chunk.index.uncompressed_size
        self.messages += chunk.message_count

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._guard():
            self._mcap.add_metadata(name, data)

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """Turn an OSError of the file (disk full, I/O error) into one OutputError and mark the
        writer broken; refuse to write after a failure (the file's tail is unknown)."""
        if self.broken is not None:  # name the first failure: with the writer thread, the
            # first error can surface after another write has already hit this guard
            reason = self.broken.strerror or self.broken
            raise OutputError(f"cannot write {self._tmp}: an earlier write failed ({reason})")
        try:
            yield
        except OSError as exc:
            self.broken = exc
            raise OutputError(f"cannot write {self._tmp}: {exc.strerror or exc}") from None

    def end_frame(self) -> None:
        """Flush a pending chunk when it is older than the flush interval."""
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval_s:
            self.flush()
            self._last_flush = now

    def sync(self) -> None:
        """Write the bytes handed to the OS so far to the disk (a replay after its chunk copy,
        in its writer thread, so that ``finish``'s fsync has only the rest to wait for)."""
        with self._guard():
            self._file.flush()
            os.fsync(self._file.fileno())

    def flush(self) -> None:
        """Close the current chunk and hand the bytes to the OS."""
        with self._guard():
            self._mcap.flush()
            self._file.flush()
            self._good_offset = self._file.tell()

    def finish(self) -> Path:
        """Write the index and footer, and move the file to its final name."""
        if self._open:
            index = json.dumps(sorted(self._frames.items()), separators=(",", ":"))
            with self._guard():
                self._mcap.add_metadata(FRAME_INDEX_METADATA, {"json": index})
                self._mcap.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
                self._file.close()
                os.replace(self._tmp, self.path)
            self._open = False
        return self.path

    @property
    def partial(self) -> Path:
        """The file being written (``<path>.partial``)."""
        return self._tmp

    def keep_partial(self) -> Path:
        """After a failed write: close the file, cut it after the last completely written chunk
        (so ``inseg-log recover`` reads it all) and leave it in place. Never raises OSError."""
        if self._open:
            self._open = False
            with suppress(OSError):  # the buffered tail could not be written either
                self._file.close()
            with suppress(OSError):
                if self._good_offset:
                    os.truncate(self._tmp, self._good_offset)
        return self._tmp

    def abort(self) -> None:
        """Stop writing and delete the partial file (never raises OSError)."""
        if self._open:
            self._open = False
            with suppress(OSError):
                self._file.close()
            self._tmp.unlink(missing_ok=True)


def _version() -> str:
    try:
        import importlib.metadata

        return importlib.metadata.version("inseg-log")
    except Exception:  # pragma: no cover - not installed
        return "dev"
