"""Conversions between NumPy arrays and their wire messages (NdArray, foxglove.RawImage).

Arrays travel as raw little-endian bytes in C order with a dtype string and a shape. Decoding is
zero-copy: the returned array is a read-only view on the message's bytes.
"""

from __future__ import annotations

import math

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp

from inseg_log.schemas.inseg.v1.common_pb2 import Header, NdArray

#: foxglove.RawImage encodings used here -> (dtype, channels).
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("|u1", 3),
    "mono8": ("|u1", 1),
    "8UC1": ("|u1", 1),
    "16UC1": ("<u2", 1),
    "32FC1": ("<f4", 1),
}


def _little_endian(array: np.ndarray) -> np.ndarray:
    dtype = array.dtype
    if dtype.byteorder == ">" or (dtype.byteorder == "=" and np.little_endian is False):
        array = array.astype(dtype.newbyteorder("<"))
    # np.ascontiguousarray would turn a 0-d array into shape (1,): scalars must keep shape ().
    return array if array.flags.c_contiguous else np.ascontiguousarray(array)


def pack_array(array: np.ndarray) -> NdArray:
    """Encode ``array`` (any shape, numeric or bool dtype) as an NdArray message."""
    array = _little_endian(np.asarray(array))
    if array.dtype.kind not in "biuf":
        raise TypeError(f"cannot pack arrays of dtype {array.dtype}")
    return NdArray(dtype=array.dtype.str, shape=list(array.shape), data=array.tobytes())


def unpack_array(message: NdArray) -> np.ndarray:
    """Decode an NdArray message to a read-only array view on its bytes (no copy)."""
    dtype = np.dtype(message.dtype)
    shape = tuple(int(n) for n in message.shape)
    expected = math.prod(shape) * dtype.itemsize
    data = message.data  # each access of a bytes field copies it (upb): read it once
    if len(data) != expected:
        raise ValueError(
            f"array payload has {len(data)} bytes, expected {expected} for "
            f"{message.dtype} {shape}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def timestamp(ns: int) -> Timestamp:
    """A protobuf Timestamp for ``ns`` nanoseconds since the epoch."""
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def timestamp_ns(stamp: Timestamp) -> int:
    """Nanoseconds since the epoch of a protobuf Timestamp."""
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def header(frame: int, stamp_ns: int) -> Header:
    """The Header every inseg-log message carries."""
    return Header(frame=frame, stamp=timestamp(stamp_ns))


def pack_image(
    image: np.ndarray, encoding: str, stamp_ns: int, frame_id: str = "camera"
) -> RawImage:
    """Encode an (H, W) or (H, W, C) array as foxglove.RawImage with ``encoding``."""
    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {encoding!r}")
    dtype, channels = IMAGE_ENCODINGS[encoding]
    image = np.asarray(image)
    if (image.ndim == 2 and channels != 1) or (image.ndim == 3 and image.shape[2] != channels):
        raise ValueError(f"image of shape {image.shape} does not fit encoding {encoding}")
    if image.dtype != np.dtype(dtype):
        if (
            encoding == "16UC1"
            and image.dtype.kind in "iu"
            and image.size
            and (image.min() < 0 or image.max() > 0xFFFF)
        ):
            raise ValueError("label values do not fit 16UC1")
        image = image.astype(dtype)
    image = _little_endian(image)
    height, width = image.shape[:2]
    return RawImage(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        width=width,
        height=height,
        encoding=encoding,
        step=width * channels * image.dtype.itemsize,
        data=image.tobytes(),
    )


def unpack_image(message: RawImage) -> np.ndarray:
    """Decode a foxglove.RawImage to a read-only (H, W) or (H, W, C) array view."""
    if message.encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {message.encoding!r}")
    dtype, channels = IMAGE_ENCODINGS[message.encoding]
    dtype = np.dtype(dtype)
    row = message.width * channels * dtype.itemsize
    data = message.data  # each access of a bytes field copies it (upb): read it once
    if message.step != row or len(data) != row * message.height:
        raise ValueError(
            f"image payload of {len(data)} bytes does not match "
            f"{message.width}x{message.height} {message.encoding}"
        )
    array = np.frombuffer(data, dtype=dtype)
    shape = (
        (message.height, message.width)
        if channels == 1
        else (message.height, message.width, channels)
    )
    return array.reshape(shape)
