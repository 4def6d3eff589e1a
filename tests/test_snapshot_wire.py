"""The hand-spliced StateSnapshot bytes equal protobuf's own serialization, field for field."""

from __future__ import annotations

import numpy as np
import pytest

from inseg_log.arrays import header, pack_array, unpack_array
from inseg_log.recorder.writer import RecordingWriter
from inseg_log.replayer.reader import Recording
from inseg_log.schemas.inseg.v1.common_pb2 import NamedArray
from inseg_log.schemas.inseg.v1.pipeline_pb2 import StateSnapshot
from inseg_log.snapshot_wire import serialized_state_snapshot, state_snapshot_bytes
from inseg_log.stage import Channel


def _protobuf_bytes(frame: int, stamp: int, stage: str, state: dict) -> bytes:
    return StateSnapshot(
        header=header(frame, stamp),
        stage=stage,
        arrays=[NamedArray(name=k, array=pack_array(v)) for k, v in sorted(state.items())],
    ).SerializeToString()


def _state(rng: np.random.Generator) -> dict[str, np.ndarray]:
    big = rng.standard_normal((1100, 8, 8, 8)).astype(np.float32)  # > 2**21 B: 4-byte varint
    return {
        "map/tsdf": big,
        "scalar_i8": np.array(7, np.int64),
        "zero": np.array(0, np.int64),
        "flag": np.array(True),
        "empty": np.zeros((0, 3), np.int32),
        "pose": rng.standard_normal((4, 4)),
        "codes": rng.integers(-128, 127, (5, 2400), dtype=np.int8),
        "strided": big[:, 0, ::2, 1],  # not contiguous
        "big_endian": np.arange(6, dtype=">u2").reshape(2, 3),
        "": np.arange(3, dtype=np.uint8),  # an empty name: proto3 leaves the field out
    }


@pytest.mark.parametrize(("frame", "stamp"), [(0, 0), (249, 1_700_000_123_456_789), (2**40, 5)])
def test_bytes_equal_protobuf_serialization(frame: int, stamp: int) -> None:
    state = _state(np.random.default_rng(frame % 97))
    ours = state_snapshot_bytes(frame, stamp, "slam", state)
    assert ours == _protobuf_bytes(frame, stamp, "slam", state)
    back = StateSnapshot.FromString(ours)
    assert back.stage == "slam" and back.header.frame == frame
    for named in back.arrays:
        got = unpack_array(named.array)
        want = np.asarray(state[named.name])
        assert got.dtype == want.dtype.newbyteorder("<") or got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_empty_state_and_bad_dtype() -> None:
    assert state_snapshot_bytes(3, 4, "cluster", {}) == _protobuf_bytes(3, 4, "cluster", {})
    with pytest.raises(TypeError, match="cannot pack"):
        state_snapshot_bytes(0, 0, "x", {"s": np.array(["a"])})


def test_a_snapshot_over_protobufs_limit_is_refused(monkeypatch) -> None:
    import inseg_log.snapshot_wire as wire

    monkeypatch.setattr(wire, "_PROTOBUF_LIMIT", 1000)
    with pytest.raises(ValueError, match="limited to 1000 bytes"):
        state_snapshot_bytes(0, 0, "slam", {"a": np.zeros(300, np.float32)})
    assert state_snapshot_bytes(0, 0, "slam", {"a": np.zeros(10, np.float32)})


def test_writer_takes_the_serialized_message(tmp_path) -> None:
    state = _state(np.random.default_rng(1))
    message = serialized_state_snapshot(5, 99, "slam", state)
    assert message.stage == "slam" and len(message.arrays) == len(state)  # parsed on demand
    path = tmp_path / "s.mcap"
    writer = RecordingWriter(path, [Channel("/snapshot/slam", StateSnapshot)])
    writer.write("/snapshot/slam", 5, 99, message)
    writer.finish()
    with Recording.open(path) as rec:
        (recorded,) = list(rec.messages())
    assert recorded.data == _protobuf_bytes(5, 99, "slam", state)
