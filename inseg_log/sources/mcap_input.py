"""RGB-D input from MCAP files: ROS 2 bags and Foxglove-schema (protobuf) recordings.

Both readers index the file once (no image decoding), pair color and depth messages, and then
decode one frame at a time (``frame(i)`` seeks through the MCAP chunk index). Frames are
returned at the processing resolution exactly like the dataset readers (see
``inseg_log.sources.resize``).

ROS 2 (``Ros2BagSource``): ``sensor_msgs/msg/Image`` color (rgb8, bgr8, rgba8, bgra8, mono8) and
depth (16UC1/mono16 in ``depth_scale`` units per metre, default millimetres; 32FC1 in metres),
``sensor_msgs/msg/CameraInfo`` (K), optional ``tf2_msgs/msg/TFMessage`` on ``/tf`` (+
``/tf_static``). Color and depth are paired by nearest ``header.stamp`` (read straight from the
CDR bytes while indexing) within ``max_difference`` seconds; frame timestamps are the color
stamps. The camera pose is the composition of the TF chain from the color image's
``header.frame_id`` up to ``world_frame`` (default: the root of the chain); each dynamic edge
uses its sample nearest in time within ``max_difference``. The image frame is taken to be an
optical frame (x right, y down, z forward, REP 103 ``*_optical_frame``); no axis change is
applied. When the chain is not simple (a frame with several parents, a cycle, a missing or
stale edge) ``gt_pose`` is None.

Foxglove (``FoxgloveMcapSource``): ``foxglove.RawImage`` color/depth, ``foxglove.CameraCalibration``
and ``foxglove.FrameTransform(s)``, with the MCAP ``log_time`` taken as the source time and the
message ``sequence`` as the frame number. Our own recordings use ``/camera/color`` (rgb8),
``/camera/depth`` (16UC1 mm or 32FC1 m), ``/camera/calibration``, ``/gt/pose`` (world <- camera),
``/gt/class`` and ``/gt/instance`` (16UC1). When every color and depth message has a distinct,
not-all-zero sequence number, messages (including ground truth) are paired by equal sequence;
otherwise by nearest ``log_time`` within ``max_difference``. The camera frame of the pose
chain is ``camera_frame``, else the RawImage ``frame_id`` if transforms name it, else
``"camera"``, else the single leaf frame of the transform tree.

Any unreadable, truncated or non-MCAP file raises ``SourceError`` with a one-line message.
"""

from __future__ import annotations

import contextlib
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, ClassVar

import numpy as np
from mcap.reader import McapReader, make_reader
from mcap.records import Channel, Message, Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from inseg_log.frame import Frame, Intrinsics
from inseg_log.sources.datasets import (
    associate,
    fit_intrinsics,
    intrinsics_dict,
    pose_from_translation_quaternion,
)
from inseg_log.sources.errors import SourceError
from inseg_log.sources.indexed import IndexedFileSource
from inseg_log.sources.resize import DEFAULT_HEIGHT, DEFAULT_WIDTH, FrameResizer, clean_depth

COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
LABEL_ENCODINGS = ("16UC1", "mono16", "8UC1", "mono8")
_BYTES_PER_PIXEL = {
    "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1,
    "16UC1": 2, "mono16": 2, "32FC1": 4,
}  # fmt: skip
DEFAULT_MAX_DIFFERENCE_S = 0.02


# --------------------------------------------------------------------------- small helpers


@dataclass(frozen=True)
class TopicInfo:
    """One channel of the file: topic, schema name, schema encoding, message count."""

    topic: str
    schema: str
    schema_encoding: str
    messages: int


@dataclass(frozen=True)
class _MessageRef:
    """Where one message lives (to fetch it again) and its pairing key."""

    log_time: int
    ordinal: int  # position among this topic's messages with the same log_time
    sequence: int
    stamp_ns: int


@dataclass
class _Edge:
    """A TF edge ``parent <- child``: a static transform or a time series keyed by int."""

    parent: str
    static: np.ndarray | None = None
    keys: list[int] = field(default_factory=list)
    matrices: list[np.ndarray] = field(default_factory=list)
    _sorted: tuple[np.ndarray, np.ndarray] | None = None

    def at(self, key: int, tolerance: int) -> np.ndarray | None:
        if self.static is not None:
            return self.static
        if not self.keys:
            return None
        if self._sorted is None or len(self._sorted[0]) != len(self.keys):
            order = np.argsort(np.asarray(self.keys, dtype=np.int64), kind="stable")
            self._sorted = (np.asarray(self.keys, dtype=np.int64)[order], order)
        keys, order = self._sorted
        right = min(int(np.searchsorted(keys, key)), len(keys) - 1)
        left = max(right - 1, 0)
        k = left if abs(int(keys[left]) - key) <= abs(int(keys[right]) - key) else right
        return self.matrices[order[k]] if abs(int(keys[k]) - key) <= tolerance else None


def decode_image_bytes(
    encoding: str, width: int, height: int, step: int, data: bytes, big_endian: bool, where: str
) -> np.ndarray:
    """Raw image buffer -> array.

    Args:
        encoding: ROS / Foxglove encoding name (see ``_BYTES_PER_PIXEL``).
        width, height: pixels. step: bytes per row (>= width * bytes per pixel; 0 = packed).
        data: at least ``step * height`` bytes. big_endian: byte order of 16/32-bit pixels.

    Returns:
        (H, W, 3) uint8 RGB for color encodings (mono8 replicated, alpha dropped),
        (H, W) uint16 for 16UC1/mono16, (H, W) uint8 for 8UC1, (H, W) float32 for 32FC1.
    """
    if encoding not in _BYTES_PER_PIXEL:
        raise SourceError(
            f"{where}: unsupported image encoding {encoding!r} (supported: "
            f"{', '.join(_BYTES_PER_PIXEL)})"
        )
    bpp = _BYTES_PER_PIXEL[encoding]
    step = step or width * bpp
    if width <= 0 or height <= 0 or step < width * bpp or len(data) < step * height:
        raise SourceError(
            f"{where}: image buffer of {len(data)} bytes does not fit {width}x{height} "
            f"{encoding} with step {step}"
        )
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height).reshape(height, step)
    pixels = rows[:, : width * bpp]
    if encoding in ("16UC1", "mono16", "32FC1"):
        base = np.float32 if encoding == "32FC1" else np.uint16
        dtype = np.dtype(base).newbyteorder(">" if big_endian else "<")
        return np.ascontiguousarray(pixels).view(dtype).reshape(height, width).astype(base)
    channels = pixels.reshape(height, width, bpp)
    if encoding in ("mono8", "8UC1"):
        return channels[..., 0].copy() if encoding == "8UC1" else np.repeat(channels, 3, axis=2)
    if encoding in ("bgr8", "bgra8"):
        return np.ascontiguousarray(channels[..., 2::-1])
    return np.ascontiguousarray(channels[..., :3])


def ros2_header_stamp_ns(data: bytes) -> int:
    """``header.stamp`` of a CDR-encoded ROS 2 message whose first field is a std_msgs/Header.

    Layout: 4-byte encapsulation header (byte 1 odd = little endian), int32 sec, uint32 nanosec.
    """
    if len(data) < 12:
        raise ValueError("CDR message shorter than a header stamp")
    sec, nanosec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nanosec


def _describe_topics(topics: Iterable[TopicInfo]) -> str:
    listed = [
        f"{t.topic} [{t.schema or 'no schema'}]" for t in sorted(topics, key=lambda t: t.topic)
    ]
    return ", ".join(listed) if listed else "none"


def _resolve_path(path: str | Path) -> Path:
    """The .mcap file for ``path`` (a ROS 2 bag folder with one .mcap inside is accepted)."""
    file = Path(path).expanduser()
    if not file.exists():
        raise SourceError(f"MCAP file {file} does not exist")
    if file.is_dir():
        inside = sorted(file.glob("*.mcap"))
        if len(inside) != 1:
            raise SourceError(f"{file}: expected one .mcap file in the folder, found {len(inside)}")
        file = inside[0]
    return file


@contextlib.contextmanager
def _mcap_errors(file: Path) -> Iterator[None]:
    """Turn whatever the mcap libraries raise on a damaged file into a one-line SourceError."""
    try:
        yield
    except SourceError:
        raise
    except Exception as error:  # mcap, zstd, lz4, struct, protobuf, CDR errors alike
        detail = str(error).splitlines()[0] if str(error) else ""
        raise SourceError(
            f"{file}: not a readable MCAP file (corrupt or truncated?): "
            f"{type(error).__name__}{': ' + detail if detail else ''}"
        ) from None


def list_topics(reader: McapReader) -> list[TopicInfo]:
    """Channels of an open MCAP, from its summary or, when it has none, a full scan."""
    summary = reader.get_summary()
    counts: Counter[int] = Counter()
    if summary is not None and summary.channels:
        channels, schemas = summary.channels, summary.schemas
        if summary.statistics is not None:
            counts.update(summary.statistics.channel_message_counts)
    else:
        channels, schemas = {}, {}
        for schema, channel, _ in reader.iter_messages(log_time_order=False):
            channels[channel.id] = channel
            counts[channel.id] += 1
            if schema is not None:
                schemas[schema.id] = schema
    infos = []
    for channel in channels.values():
        schema = schemas.get(channel.schema_id)
        infos.append(
            TopicInfo(
                channel.topic,
                schema.name if schema else "",
                schema.encoding if schema else "",
                counts[channel.id],
            )
        )
    return sorted(infos, key=lambda t: t.topic)


def _segments(topic: str) -> list[str]:
    return [s for s in topic.lower().split("/") if s]


def _common_prefix(a: str, b: str) -> int:
    n = 0
    for x, y in zip(_segments(a), _segments(b), strict=False):
        if x != y:
            break
        n += 1
    return n


def _is_ground_truth(topic: str) -> bool:
    lowered = topic.lower()
    return lowered.startswith("/gt/") or any(
        w in lowered for w in ("class", "instance", "label", "mask", "segment")
    )


def _best(candidates: list[TopicInfo], score: Any) -> TopicInfo | None:
    """Highest score wins; ties go to the lexicographically first topic (deterministic)."""
    if not candidates:
        return None
    return sorted(candidates, key=lambda t: (-score(t), t.topic))[0]


# --------------------------------------------------------------------------- base reader


class _McapSource(IndexedFileSource):
    """Shared indexing, pairing, pose and frame assembly for the two MCAP flavours."""

    kind: ClassVar[str]
    image_schemas: ClassVar[tuple[str, ...]]
    info_schemas: ClassVar[tuple[str, ...]]
    transform_schemas: ClassVar[tuple[str, ...]]
    schema_encoding: ClassVar[str]

    def __init__(
        self,
        path: str | Path,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        *,
        color_topic: str | None = None,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        pose_topic: str | None = None,
        class_topic: str | None = None,
        instance_topic: str | None = None,
        intrinsics: Intrinsics | None = None,
        depth_scale: float = 1000.0,
        max_difference: float = DEFAULT_MAX_DIFFERENCE_S,
        camera_frame: str | None = None,
        world_frame: str | None = None,
    ) -> None:
        if depth_scale <= 0 or max_difference < 0:
            raise SourceError("depth_scale must be > 0 and max_difference >= 0")
        self.path = _resolve_path(path)
        self.depth_scale = float(depth_scale)
        self.max_difference = float(max_difference)
        self._tolerance_ns = round(max_difference * 1e9)
        self._decoders = self._decoder_factory()
        with self._open() as reader:
            self.topics = list_topics(reader)
            self._choose_topics(
                color_topic, depth_topic, info_topic, pose_topic, class_topic, instance_topic
            )
            refs = self._index(reader)
            self._pair(refs)
            first_color = self._decode(reader, self.color_topic, self._color_refs[0])
            self.camera_frame = camera_frame or self._image_frame_id(first_color) or None
            native = self._native_intrinsics(reader, intrinsics, first_color)
        self.native_intrinsics = native
        self._resizer = FrameResizer(native, width, height)
        self.intrinsics = self._resizer.intrinsics
        self.world_frame = world_frame
        self._poses = self._resolve_poses()

    # ------------------------------------------------------------------ flavour hooks

    def _decoder_factory(self) -> Any:
        raise NotImplementedError

    def _stamp(self, message: Message) -> int:
        """Pairing time of an image message in ns."""
        raise NotImplementedError

    def _image_fields(self, msg: Any) -> tuple[str, int, int, int, bytes, bool]:
        """(encoding, width, height, step, data, big_endian) of a decoded image message."""
        raise NotImplementedError

    def _image_frame_id(self, msg: Any) -> str:
        raise NotImplementedError

    def _calibration(self, msg: Any) -> tuple[list[float], int, int]:
        """(K row-major 9 values, width, height) of a decoded calibration message."""
        raise NotImplementedError

    def _transforms(self, msg: Any, message: Message) -> list[tuple[str, str, int, np.ndarray]]:
        """(parent, child, key, 4x4 parent<-child) for each transform in a decoded message."""
        raise NotImplementedError

    def _use_sequence(self, color: list[_MessageRef], depth: list[_MessageRef]) -> bool:
        return False

    # ------------------------------------------------------------------ indexing

    def _open(self) -> contextlib.AbstractContextManager[McapReader]:
        @contextlib.contextmanager
        def opened() -> Iterator[McapReader]:
            with _mcap_errors(self.path):
                stream: IO[bytes]
                with open(self.path, "rb") as stream:
                    # every chunk read is CRC-checked: a damaged chunk is an error, not data
                    yield make_reader(
                        stream, decoder_factories=[self._decoders], validate_crcs=True
                    )

        return opened()

    def _choose_topics(
        self,
        color: str | None,
        depth: str | None,
        info: str | None,
        pose: str | None,
        klass: str | None,
        instance: str | None,
    ) -> None:
        by_name = {t.topic: t for t in self.topics}
        images = [t for t in self.topics if t.schema in self.image_schemas]
        found = _describe_topics(self.topics)

        def explicit(topic: str, role: str, schemas: tuple[str, ...]) -> str:
            if topic not in by_name:
                raise SourceError(f"{self.path}: {role} topic {topic} not found; topics: {found}")
            if by_name[topic].schema not in schemas:
                raise SourceError(
                    f"{self.path}: {role} topic {topic} has schema {by_name[topic].schema!r}, "
                    f"expected {' or '.join(schemas)}; topics: {found}"
                )
            return topic

        def pick(topic: str | None, role: str, schemas: tuple[str, ...], auto: Any) -> str | None:
            return explicit(topic, role, schemas) if topic else auto()

        def auto_color() -> str | None:
            cands = [t for t in images if "depth" not in t.topic.lower()]
            cands = [t for t in cands if not _is_ground_truth(t.topic)]
            hints = (("color", 2), ("rgb", 2), ("image_raw", 1), ("image_rect", 1))
            best = _best(cands, lambda t: sum(s for h, s in hints if h in t.topic.lower()))
            return best.topic if best else None

        def auto_depth() -> str | None:
            cands = [t for t in images if "depth" in t.topic.lower()]
            cands = [t for t in cands if not _is_ground_truth(t.topic)]
            hints = (("aligned", 2), ("registered", 2), ("image_raw", 1), ("image_rect", 1))
            best = _best(cands, lambda t: sum(s for h, s in hints if h in t.topic.lower()))
            return best.topic if best else None

        color_topic = pick(color, "color", self.image_schemas, auto_color)
        depth_topic = pick(depth, "depth", self.image_schemas, auto_depth)
        for role, topic in (("color", color_topic), ("depth", depth_topic)):
            if topic is None:
                raise SourceError(
                    f"{self.path}: no {role} image topic ({' or '.join(self.image_schemas)}); "
                    f"pass {role}_topic=...; topics: {found}"
                )
        assert color_topic is not None and depth_topic is not None
        if color_topic == depth_topic:
            raise SourceError(f"{self.path}: color and depth topic are both {color_topic}")
        self.color_topic, self.depth_topic = color_topic, depth_topic

        def auto_info() -> str | None:
            cands = [t for t in self.topics if t.schema in self.info_schemas]
            best = _best(
                cands,
                lambda t: 2 * _common_prefix(t.topic, color_topic) - ("depth" in t.topic.lower()),
            )
            return best.topic if best else None

        self.info_topic = pick(info, "camera info", self.info_schemas, auto_info)

        def auto_pose() -> str | None:
            cands = [t for t in self.topics if t.schema in self.transform_schemas]
            # an inseg-log recording's /slam/pose is its own estimate, never ground truth
            # (pose_topic=/slam/pose still picks it on purpose)
            cands = [t for t in cands if t.topic not in ("/tf_static", "/slam/pose")]
            hints = (("/gt/pose", 4), ("pose", 2), ("/tf", 1))
            best = _best(cands, lambda t: max([s for h, s in hints if h in t.topic] or [0]))
            return best.topic if best else None

        self.pose_topic = pick(pose, "pose", self.transform_schemas, auto_pose)
        self.static_pose_topic = (
            "/tf_static"
            if "/tf_static" in by_name and by_name["/tf_static"].schema in self.transform_schemas
            else None
        )

        def auto_named(name: str) -> Any:
            return lambda: name if name in by_name and by_name[name].schema in images_s else None

        images_s = self.image_schemas
        self.class_topic = pick(klass, "class", images_s, auto_named("/gt/class"))
        self.instance_topic = pick(instance, "instance", images_s, auto_named("/gt/instance"))

    def _index(self, reader: McapReader) -> dict[str, list[_MessageRef]]:
        image_topics = [
            t
            for t in (self.color_topic, self.depth_topic, self.class_topic, self.instance_topic)
            if t
        ]
        refs: dict[str, list[_MessageRef]] = {t: [] for t in image_topics}
        # (parent, child, stamp ns, MCAP sequence, 4x4 parent <- child, static)
        self._transform_samples: list[tuple[str, str, int, int, np.ndarray, bool]] = []
        pose_topics = {t for t in (self.pose_topic, self.static_pose_topic) if t}
        last: dict[str, tuple[int, int]] = {}
        for schema, channel, message in reader.iter_messages(
            topics=[*image_topics, *sorted(pose_topics)]
        ):
            topic = channel.topic
            if topic in refs:
                prev_time, prev_ordinal = last.get(topic, (-1, -1))
                ordinal = prev_ordinal + 1 if message.log_time == prev_time else 0
                last[topic] = (message.log_time, ordinal)
                refs[topic].append(
                    _MessageRef(message.log_time, ordinal, message.sequence, self._stamp(message))
                )
            else:
                decoded = self._decode_message(schema, channel, message)
                static = topic == self.static_pose_topic
                for parent, child, stamp, matrix in self._transforms(decoded, message):
                    self._transform_samples.append(
                        (parent, child, stamp, message.sequence, matrix, static)
                    )
        return refs

    def _pair(self, refs: dict[str, list[_MessageRef]]) -> None:
        color, depth = refs[self.color_topic], refs[self.depth_topic]
        self.pairing = "sequence" if self._use_sequence(color, depth) else "stamp"
        pairs = self._match(color, depth)
        pairs.sort(key=lambda p: (self._key(color[p[0]]), p[0]))
        kept: list[tuple[int, int]] = []
        for i, j in pairs:
            if kept and color[i].stamp_ns <= color[kept[-1][0]].stamp_ns:
                continue  # duplicate/non-increasing color stamp: a frame must be later in time
            kept.append((i, j))
        self.dropped_non_increasing = len(pairs) - len(kept)
        if not kept:
            raise SourceError(
                f"{self.path}: empty sequence: {len(color)} messages on {self.color_topic} and "
                f"{len(depth)} on {self.depth_topic}, none paired by {self.pairing} within "
                f"{self.max_difference} s"
            )
        self._color_refs = [color[i] for i, _ in kept]
        self._depth_refs = [depth[j] for _, j in kept]
        self._label_refs: dict[str, list[_MessageRef | None]] = {}
        for name, topic in (("class", self.class_topic), ("instance", self.instance_topic)):
            if topic is None:
                continue
            labels = refs[topic]
            found: list[_MessageRef | None] = [None] * len(kept)
            for i, j in self._match(self._color_refs, labels):
                found[i] = labels[j]
            self._label_refs[name] = found

    def _key(self, ref: _MessageRef) -> int:
        return ref.sequence if self.pairing == "sequence" else ref.stamp_ns

    def _match(self, first: list[_MessageRef], second: list[_MessageRef]) -> list[tuple[int, int]]:
        a = np.array([self._key(r) for r in first], dtype=np.int64)
        b = np.array([self._key(r) for r in second], dtype=np.int64)
        if a.size == 0 or b.size == 0:
            return []
        # Relative to the earliest key so float64 stays exact (ns since 1970 exceed 2**53).
        origin = min(int(a.min()), int(b.min()))
        a_rel, b_rel = (a - origin).astype(np.float64), (b - origin).astype(np.float64)
        if self.pairing == "sequence":
            return associate(a_rel, b_rel, 0.5)  # equal sequence numbers only
        return associate(a_rel, b_rel, self._tolerance_ns + 0.5)  # |dt| <= tolerance

    def _native_intrinsics(
        self, reader: McapReader, intrinsics: Intrinsics | None, first_color: Any
    ) -> Intrinsics:
        _, width, height, _, _, _ = self._image_fields(first_color)
        where = f"{self.path} {self.color_topic}"
        if intrinsics is not None:
            self.intrinsics_source = "argument"
            return fit_intrinsics(intrinsics, width, height, where)
        if self.info_topic is None:
            raise SourceError(
                f"{self.path}: no camera calibration topic ({' or '.join(self.info_schemas)}) "
                f"and no intrinsics given; topics: {_describe_topics(self.topics)}"
            )
        for schema, channel, message in reader.iter_messages(topics=[self.info_topic]):
            k, info_w, info_h = self._calibration(self._decode_message(schema, channel, message))
            break
        else:
            raise SourceError(f"{self.path}: camera info topic {self.info_topic} has no messages")
        if len(k) != 9 or k[0] <= 0 or k[4] <= 0:  # NaN: Intrinsics refuses it below
            raise SourceError(f"{self.path}: {self.info_topic} has an invalid K {list(k)}")
        self.intrinsics_source = self.info_topic
        try:
            native = Intrinsics(k[0], k[4], k[2], k[5], info_w or width, info_h or height)
        except SourceError as exc:
            raise SourceError(f"{self.path}: {self.info_topic}: {exc}") from None
        return fit_intrinsics(native, width, height, where)

    # ------------------------------------------------------------------ poses

    def _resolve_poses(self) -> list[np.ndarray | None]:
        self.pose_note = ""
        if not self._transform_samples:
            self.pose_note = "no transforms"
            return [None] * len(self)
        edges: dict[str, _Edge] = {}
        ambiguous: set[str] = set()
        sequence_keys = self.pairing == "sequence"
        for parent, child, stamp, sequence, matrix, static in self._transform_samples:
            key = sequence if sequence_keys else stamp
            edge = edges.setdefault(child, _Edge(parent))
            if edge.parent != parent:
                ambiguous.add(child)
            elif static:
                edge.static = matrix
            else:
                edge.keys.append(key)
                edge.matrices.append(matrix)
        for child in ambiguous:
            del edges[child]
        camera = self.camera_frame
        if camera is None or camera not in edges:
            children = sorted(set(edges) - {e.parent for e in edges.values()})
            camera = (
                "camera" if "camera" in edges else (children[0] if len(children) == 1 else None)
            )
        if camera is None:
            self.pose_note = f"camera frame {self.camera_frame!r} not in the transforms"
            return [None] * len(self)
        self.pose_camera_frame = camera
        if ambiguous:
            self.pose_note = f"frames with several parents ignored: {sorted(ambiguous)}"
        tolerance = 0 if self.pairing == "sequence" else self._tolerance_ns
        return [self._chain(edges, camera, self._key(ref), tolerance) for ref in self._color_refs]

    def _chain(
        self, edges: dict[str, _Edge], camera: str, key: int, tolerance: int
    ) -> np.ndarray | None:
        """world <- camera by composing parent <- child edges up the tree (None if broken)."""
        pose = np.eye(4)
        frame, seen = camera, {camera}
        while frame != self.world_frame and frame in edges:
            edge = edges[frame]
            matrix = edge.at(key, tolerance)
            if matrix is None:
                return None
            pose = matrix @ pose
            frame = edge.parent
            if frame in seen:
                return None
            seen.add(frame)
        if frame == camera or (self.world_frame is not None and frame != self.world_frame):
            return None
        return pose

    # ------------------------------------------------------------------ frames

    def _decode_message(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        decoder = self._decoders.decoder_for(channel.message_encoding, schema)
        if decoder is None:
            raise SourceError(
                f"{self.path}: cannot decode {channel.topic} "
                f"({channel.message_encoding} / {schema.encoding if schema else 'no schema'})"
            )
        return decoder(message.data)

    def _decode(self, reader: McapReader, topic: str, ref: _MessageRef) -> Any:
        messages = reader.iter_messages(
            topics=[topic], starting_at=ref.log_time, ending_before=ref.log_time + 1
        )
        for ordinal, (schema, channel, message) in enumerate(messages):
            if ordinal == ref.ordinal:
                return self._decode_message(schema, channel, message)
        raise SourceError(f"{self.path}: message at {ref.log_time} ns on {topic} vanished")

    def _image(
        self, reader: McapReader, topic: str, ref: _MessageRef, allowed: tuple[str, ...]
    ) -> tuple[str, np.ndarray]:
        msg = self._decode(reader, topic, ref)
        encoding, width, height, step, data, big_endian = self._image_fields(msg)
        where = f"{self.path} {topic} @ {ref.log_time}"
        if encoding not in allowed:
            raise SourceError(
                f"{where}: encoding {encoding!r} not supported here (use {', '.join(allowed)})"
            )
        return encoding, decode_image_bytes(encoding, width, height, step, data, big_endian, where)

    def __len__(self) -> int:
        return len(self._color_refs)

    def _load(self, reader: McapReader, i: int) -> Frame:
        color_ref, depth_ref = self._color_refs[i], self._depth_refs[i]
        where = f"{self.path} frame {i}"
        _, color = self._image(reader, self.color_topic, color_ref, COLOR_ENCODINGS)
        depth_encoding, raw = self._image(reader, self.depth_topic, depth_ref, DEPTH_ENCODINGS)
        self._resizer.check_size(color, f"color ({self.color_topic})", where)
        self._resizer.check_size(raw, f"depth ({self.depth_topic})", where)
        depth = clean_depth(raw, 1.0 if depth_encoding == "32FC1" else self.depth_scale)
        labels: dict[str, np.ndarray | None] = {"class": None, "instance": None}
        for name, refs in self._label_refs.items():
            ref = refs[i]
            if ref is not None:
                topic = self.class_topic if name == "class" else self.instance_topic
                assert topic is not None
                _, image = self._image(reader, topic, ref, LABEL_ENCODINGS)
                self._resizer.check_size(image, f"{name} ({topic})", where)
                labels[name] = self._resizer.labels(image.astype(np.uint16))
        pose = self._poses[i]
        return Frame(
            index=i,
            timestamp_ns=color_ref.stamp_ns,
            color=self._resizer.color(color),
            depth=self._resizer.depth(depth),
            intrinsics=self.intrinsics,
            gt_pose=None if pose is None else pose.copy(),
            gt_class=labels["class"],
            gt_instance=labels["instance"],
            extras={
                "sequence": color_ref.sequence,
                "log_time_ns": color_ref.log_time,
                "depth_stamp_ns": depth_ref.stamp_ns,
            },
        )

    def describe(self) -> dict[str, object]:
        """JSON-able summary of the recording and the choices made reading it."""
        return {
            "kind": self.kind,
            "path": str(self.path),
            "frames": len(self),
            "color_topic": self.color_topic,
            "depth_topic": self.depth_topic,
            "info_topic": self.info_topic,
            "pose_topic": self.pose_topic,
            "class_topic": self.class_topic,
            "instance_topic": self.instance_topic,
            "pairing": self.pairing,
            "max_difference_s": self.max_difference,
            "dropped_non_increasing": self.dropped_non_increasing,
            "native_width": self.native_intrinsics.width,
            "native_height": self.native_intrinsics.height,
            "width": self.intrinsics.width,
            "height": self.intrinsics.height,
            "depth_scale": self.depth_scale,
            "intrinsics_source": self.intrinsics_source,
            "native_intrinsics": intrinsics_dict(self.native_intrinsics),
            "intrinsics": intrinsics_dict(self.intrinsics),
            "camera_frame": self.camera_frame,
            "world_frame": self.world_frame,
            "frames_with_gt_pose": sum(p is not None for p in self._poses),
            "pose_note": self.pose_note,
            "topics": [t.__dict__ for t in self.topics],
        }


# --------------------------------------------------------------------------- flavours


def _transform_matrix(t: Any, q: Any) -> np.ndarray | None:
    return pose_from_translation_quaternion(
        np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w])
    )


class Ros2BagSource(_McapSource):
    """RGB-D frames from a ROS 2 bag in MCAP format (see the module docstring).

    ``path`` is the .mcap file or the bag folder holding it. ``depth_scale`` is the number of
    16UC1 depth units per metre (1000 = millimetres); 32FC1 depth is in metres.
    """

    kind = "ros2"
    schema_encoding = "ros2msg"
    image_schemas = ("sensor_msgs/msg/Image",)
    info_schemas = ("sensor_msgs/msg/CameraInfo",)
    transform_schemas = ("tf2_msgs/msg/TFMessage",)

    def _decoder_factory(self) -> Any:
        return Ros2DecoderFactory()

    def _stamp(self, message: Message) -> int:
        return ros2_header_stamp_ns(message.data)

    def _image_fields(self, msg: Any) -> tuple[str, int, int, int, bytes, bool]:
        return (
            msg.encoding,
            int(msg.width),
            int(msg.height),
            int(msg.step),
            bytes(msg.data),
            bool(msg.is_bigendian),
        )

    def _image_frame_id(self, msg: Any) -> str:
        return str(msg.header.frame_id).lstrip("/")

    def _calibration(self, msg: Any) -> tuple[list[float], int, int]:
        return [float(v) for v in msg.k], int(msg.width), int(msg.height)

    def _transforms(self, msg: Any, message: Message) -> list[tuple[str, str, int, np.ndarray]]:
        out = []
        for ts in msg.transforms:
            matrix = _transform_matrix(ts.transform.translation, ts.transform.rotation)
            if matrix is not None:
                stamp = ts.header.stamp.sec * 1_000_000_000 + ts.header.stamp.nanosec
                parent = str(ts.header.frame_id).lstrip("/")
                out.append((parent, str(ts.child_frame_id).lstrip("/"), stamp, matrix))
        return out


class FoxgloveMcapSource(_McapSource):
    """RGB-D frames from a Foxglove-schema protobuf MCAP, e.g. one of our own recordings.

    ``depth_scale`` is the number of 16UC1 depth units per metre (1000 = millimetres); 32FC1
    depth is in metres. See the module docstring for pairing by ``sequence``.
    """

    kind = "foxglove"
    schema_encoding = "protobuf"
    image_schemas = ("foxglove.RawImage",)
    info_schemas = ("foxglove.CameraCalibration",)
    transform_schemas = ("foxglove.FrameTransform", "foxglove.FrameTransforms")

    def _decoder_factory(self) -> Any:
        return ProtobufDecoderFactory()

    def _stamp(self, message: Message) -> int:
        return int(message.log_time)

    def _use_sequence(self, color: list[_MessageRef], depth: list[_MessageRef]) -> bool:
        def distinct(refs: list[_MessageRef]) -> bool:
            seqs = [r.sequence for r in refs]
            return len(set(seqs)) == len(seqs) and any(seqs)

        return distinct(color) and distinct(depth)

    def _image_fields(self, msg: Any) -> tuple[str, int, int, int, bytes, bool]:
        return msg.encoding, int(msg.width), int(msg.height), int(msg.step), msg.data, False

    def _image_frame_id(self, msg: Any) -> str:
        return str(msg.frame_id)

    def _calibration(self, msg: Any) -> tuple[list[float], int, int]:
        return [float(v) for v in msg.K], int(msg.width), int(msg.height)

    def _transforms(self, msg: Any, message: Message) -> list[tuple[str, str, int, np.ndarray]]:
        items = msg.transforms if hasattr(msg, "transforms") else [msg]
        out = []
        for tf in items:
            matrix = _transform_matrix(tf.translation, tf.rotation)
            if matrix is not None:
                out.append((tf.parent_frame_id, tf.child_frame_id, int(message.log_time), matrix))
        return out


def open_mcap_source(
    path: str | Path, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, **options: Any
) -> Ros2BagSource | FoxgloveMcapSource:
    """Open an MCAP recording as ``Ros2BagSource`` or ``FoxgloveMcapSource``.

    The flavour follows the schema encoding of the color topic when ``color_topic`` is given,
    otherwise of the image channels in the file (ROS 2 ``ros2msg`` Image channels win over
    protobuf RawImage ones). ``options`` are the readers' keyword arguments.
    """
    file = _resolve_path(path)
    with _mcap_errors(file), open(file, "rb") as stream:
        topics = list_topics(make_reader(stream))
    color = options.get("color_topic")
    chosen = [t for t in topics if t.topic == color] if color else topics
    for cls in (Ros2BagSource, FoxgloveMcapSource):
        if any(t.schema in cls.image_schemas for t in chosen):
            return cls(file, width, height, **options)
    raise SourceError(
        f"{file}: no ROS 2 sensor_msgs/msg/Image or foxglove.RawImage channels"
        f"{' named ' + color if color else ''}; topics: {_describe_topics(topics)}"
    )
