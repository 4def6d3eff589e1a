"""A stage's state as a serialized ``inseg.v1.StateSnapshot``, written straight to wire bytes.

A snapshot of a grown map holds tens of MB of arrays (a 250-frame synthetic room: 57 MB). Built
as protobuf messages, every array is copied four times before it reaches the writer
(``tobytes``, into its ``NdArray``, into the ``NamedArray``, into the ``StateSnapshot``) and once
more by ``SerializeToString``, each copy a fresh allocation the kernel must fault in: ~0.2 s of
CPU a snapshot on two cores that are already busy with the frames. Here the small fields are
serialized by protobuf itself and only the array payloads are spliced in, in one ``join``: one
copy. The bytes are exactly ``StateSnapshot(...).SerializeToString()``'s (protobuf writes fields
in field-number order and proto3 packs repeated scalars; tested against it), so readers,
checksums and the goldens cannot tell the difference.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from inseg_log.arrays import _little_endian, header
from inseg_log.schemas.inseg.v1.common_pb2 import NamedArray, NdArray
from inseg_log.schemas.inseg.v1.pipeline_pb2 import StateSnapshot

# Wire tags: (field number << 3) | 2 (length-delimited).
_SNAPSHOT_ARRAYS = bytes([(3 << 3) | 2])  # StateSnapshot.arrays = 3
_NAMED_ARRAY = bytes([(2 << 3) | 2])  # NamedArray.array = 2
_NDARRAY_DATA = bytes([(3 << 3) | 2])  # NdArray.data = 3
_PROTOBUF_LIMIT = 2**31 - 1  # bytes: the largest message protobuf serializes or parses


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low = value & 0x7F
        value >>= 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _size(parts: list[Any]) -> int:
    return sum(len(p) for p in parts)


class SerializedStateSnapshot:
    """An already serialized ``StateSnapshot`` that the recording writer takes like the message
    (class ``DESCRIPTOR`` and ``SerializeToString``); other attributes parse it on first use."""

    DESCRIPTOR = StateSnapshot.DESCRIPTOR

    def __init__(self, data: bytes) -> None:
        self.data = data
        self._parsed: StateSnapshot | None = None

    def SerializeToString(self) -> bytes:
        return self.data

    def parsed(self) -> StateSnapshot:
        """The message itself (parsed once)."""
        if self._parsed is None:
            self._parsed = StateSnapshot.FromString(self.data)
        return self._parsed

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.parsed(), name)


def state_snapshot_bytes(
    frame: int, stamp_ns: int, stage: str, state: Mapping[str, np.ndarray]
) -> bytes:
    """``StateSnapshot(header, stage, arrays sorted by name).SerializeToString()`` with each
    array's payload copied once.

    Args:
        frame: source frame index of the state (the header's frame).
        stamp_ns: its timestamp in ns.
        stage: the stage's name.
        state: name -> array (any shape, numeric or bool dtype; non-contiguous or big-endian
            arrays are converted as :func:`inseg_log.arrays.pack_array` does).
    """
    parts: list[Any] = [
        StateSnapshot(header=header(frame, stamp_ns), stage=stage).SerializeToString()
    ]
    for name, value in sorted(state.items()):
        array = _little_endian(np.asarray(value))  # a copy only when pack_array makes one
        if array.dtype.kind not in "biuf":
            raise TypeError(f"cannot pack arrays of dtype {array.dtype}")
        payload = memoryview(array.reshape(-1).view(np.uint8))
        nd = [NdArray(dtype=array.dtype.str, shape=list(array.shape)).SerializeToString()]
        if len(payload):  # proto3 leaves an empty bytes field out
            nd += [_NDARRAY_DATA, _varint(len(payload)), payload]
        named = [NamedArray(name=name).SerializeToString(), _NAMED_ARRAY, _varint(_size(nd)), *nd]
        parts += [_SNAPSHOT_ARRAYS, _varint(_size(named)), *named]
    size = _size(parts)
    if size > _PROTOBUF_LIMIT:  # protobuf's own serializer refuses such a message too
        raise ValueError(
            f"the state snapshot of stage {stage} is {size} bytes: protobuf messages are "
            f"limited to {_PROTOBUF_LIMIT} bytes"
        )
    return b"".join(parts)


def serialized_state_snapshot(
    frame: int, stamp_ns: int, stage: str, state: Mapping[str, np.ndarray]
) -> SerializedStateSnapshot:
    """:func:`state_snapshot_bytes` as a message the recording writer takes."""
    return SerializedStateSnapshot(state_snapshot_bytes(frame, stamp_ns, stage, state))
