"""ROS 1 and ROS 2 bags as RGB-D sources (``bag:PATH``), read with ``rosbags`` (no ROS install).

The format is chosen by content, not by extension (``sniff_format``): a ROS 1 bag starts with
``#ROSBAG V2.0``, a ROS 2 bag is a folder with ``metadata.yaml`` or a single ``.db3`` (SQLite) or
``.mcap`` file. RealSense SDK recordings (``rs-record``, the RealSense Viewer) are ROS 1 bags.

Topics are chosen by content: among ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage``
topics, the first message's encoding says colour (rgb8, bgr8, rgba8, bgra8; a compressed jpeg or
png) or depth (16UC1, mono16, 32FC1; ``compressedDepth``). Names break ties: ``color``/``rgb``
for colour, ``aligned``/``registered`` for depth, uncompressed before compressed; infrared
streams are never taken as colour. Explicit ``color_topic=``/``depth_topic=`` override.

* **Depth units**: 32FC1 is metres; 16UC1/mono16 is ``depth_scale`` units per metre: the
  argument if given, else ``1 / value`` of a RealSense ``.../option/Depth Units/value`` topic of
  the depth sensor, else 1000 (millimetres, the ROS convention).
* **Intrinsics**: K of the ``sensor_msgs/CameraInfo`` topic sharing the longest topic prefix
  with each image (distortion is ignored: RealSense streams are recorded with zero
  coefficients, ROS ``image_rect`` topics are rectified; non-zero coefficients are noted in
  ``describe()``).
* **Depth-to-colour extrinsics**: RealSense ``<stream>/tf/<ref>`` ``geometry_msgs/Transform``
  topics (the transform from the reference stream to that stream, ``p_stream = R p_ref + t``);
  otherwise the TF tree (``/tf_static``, ``/tf``) between the two images' ``frame_id``s;
  otherwise identity. Empty frame ids are fine.
* **Registration** (``register="auto"``, the default): when the depth camera differs from the
  colour camera (other intrinsics, image size or a non-identity extrinsic) every depth frame
  is reprojected into the colour camera at the processing resolution, see
  ``inseg_log.sources.depth_registration.register_depth``. ``register=false`` never does
  (sizes must then match), ``register=true`` always does.
* **Pairing**: colour and depth by nearest ``header.stamp``, one-to-one (TUM ``associate.py``
  rule), within ``max_difference`` seconds; by default one frame period of the slower stream
  (``1/fps`` of the RealSense ``StreamInfo``, else the median stamp spacing, else 0.02 s).
  Frames left unpaired and colour frames whose stamp does not increase are listed in
  ``skipped`` (and counted in ``describe()``); frame timestamps are the colour stamps.
* **Pose**: ``gt_pose`` is the TF chain from the colour ``frame_id`` to ``world_frame`` (default
  the root of the chain), each dynamic edge sampled nearest in time within ``max_difference``;
  None when there is no chain (RealSense recordings have none).
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from inseg_log.frame import Frame, Intrinsics
from inseg_log.sources.datasets import fit_intrinsics, intrinsics_dict
from inseg_log.sources.depth_registration import register_depth
from inseg_log.sources.errors import SourceError
from inseg_log.sources.indexed import IndexedFileSource
from inseg_log.sources.mcap_input import (
    _Edge,
    decode_image_bytes,
    pose_from_translation_quaternion,
    ros2_header_stamp_ns,
)
from inseg_log.sources.resize import DEFAULT_HEIGHT, DEFAULT_WIDTH, FrameResizer, clean_depth

ROS1_MAGIC = b"#ROSBAG V2.0"
MCAP_MAGIC = b"\x89MCAP"
SQLITE_MAGIC = b"SQLite format 3\x00"

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TRANSFORM = "geometry_msgs/msg/Transform"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
STREAM_INFO = "realsense_msgs/msg/StreamInfo"
DEPTH_UNITS_SUFFIX = "/option/Depth Units/value"

COLOR_RAW = ("rgb8", "bgr8", "rgba8", "bgra8")
DEPTH_RAW = ("16UC1", "mono16", "32FC1")
FALLBACK_MAX_DIFFERENCE_S = 0.02
DEFAULT_DEPTH_SCALE = 1000.0  # ROS convention: 16UC1 depth in millimetres


# --------------------------------------------------------------------------- format sniffing


def sniff_format(path: str | Path) -> str:
    """What a path holds, by content: ``"ros1"``, ``"ros2"`` (bag folder, .db3 or ROS 2 .mcap
    storage), ``"mcap"`` (an MCAP file; ROS 2 or Foxglove decided by its schemas) or ``""``.

    Raises SourceError when the path does not exist.
    """
    file = Path(path).expanduser()
    if not file.exists():
        raise SourceError(f"bag {file} does not exist")
    if file.is_dir():
        if (file / "metadata.yaml").is_file():
            return "ros2"
        bags = sorted(file.glob("*.bag"))
        return "ros1" if len(bags) == 1 and _magic(bags[0]).startswith(ROS1_MAGIC) else ""
    head = _magic(file)
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC):
        return "ros2"
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    return ""


def _magic(file: Path) -> bytes:
    try:
        with open(file, "rb") as stream:
            return stream.read(16)
    except OSError as error:
        raise SourceError(f"cannot read {file}: {error.strerror or error}") from None


def mcap_is_ros2(file: Path) -> bool:
    """Whether an MCAP file holds ROS 2 (``ros2msg``/``cdr``) image channels."""
    from mcap.reader import make_reader

    from inseg_log.sources.mcap_input import _mcap_errors, list_topics

    with _mcap_errors(file), open(file, "rb") as stream:
        topics = list_topics(make_reader(stream))
    return any(
        t.schema in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage") for t in topics
    )


# --------------------------------------------------------------------------- decoding


def decode_compressed(fmt: str, data: bytes, where: str) -> tuple[str, np.ndarray]:
    """A ``sensor_msgs/CompressedImage`` payload -> ("color", (H, W, 3) uint8 RGB) or
    ("depth16", (H, W) uint16 units) or ("depth32", (H, W) float32 metres).

    ``compressedDepth`` (image_transport): a 12-byte header (int32 format, float32
    depthQuantA, depthQuantB) then a PNG; 16UC1 is stored as is, 32FC1 as inverse depth
    ``q``, ``depth = depthQuantA / (q - depthQuantB)`` (q = 0: no reading).
    """
    buffer = np.frombuffer(data, dtype=np.uint8)
    if "compresseddepth" in fmt.lower():
        start = bytes(data[:64]).find(b"\x89PNG")
        if start < 0:
            raise SourceError(f"{where}: compressedDepth {fmt!r} without a PNG (only png is read)")
        image = cv2.imdecode(buffer[start:], cv2.IMREAD_UNCHANGED)
        if image is None or image.ndim != 2:
            raise SourceError(f"{where}: cannot decode compressedDepth image")
        if fmt.split(";")[0].strip().upper() == "32FC1":
            if start < 12:
                raise SourceError(f"{where}: compressedDepth 32FC1 without quantisation header")
            quant_a, quant_b = struct.unpack_from("<ff", data, start - 8)
            q = image.astype(np.float32)
            with np.errstate(divide="ignore"):
                depth = np.where(q > 0, np.float32(quant_a) / (q - np.float32(quant_b)), 0)
            return "depth32", depth.astype(np.float32)
        return "depth16", image.astype(np.uint16)
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR)
    if image is None:
        raise SourceError(f"{where}: cannot decode compressed image ({fmt or 'no format'})")
    return "color", cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _k_of(msg: Any) -> list[float]:
    k = getattr(msg, "k", None)
    if k is None:
        k = getattr(msg, "K", None)
    return [float(x) for x in (k if k is not None else [])]


def _d_of(msg: Any) -> list[float]:
    d = getattr(msg, "d", None)
    if d is None:
        d = getattr(msg, "D", None)
    return [float(x) for x in (d if d is not None else [])]


def _matrix(transform: Any) -> np.ndarray | None:
    t, q = transform.translation, transform.rotation
    return pose_from_translation_quaternion(
        np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w])
    )


# --------------------------------------------------------------------------- the source


@dataclass(frozen=True)
class _Ref:
    """One image message: its bag time, position among equal bag times, and header stamp."""

    log_time: int
    ordinal: int
    stamp_ns: int


@dataclass(frozen=True)
class _Stream:
    topic: str
    msgtype: str
    kind: str  # "color" | "depth" | "mono"
    encoding: str
    frame_id: str
    width: int
    height: int


def _segments(topic: str) -> list[str]:
    return [s for s in topic.lower().split("/") if s]


def _common_prefix(a: str, b: str) -> int:
    n = 0
    for x, y in zip(_segments(a), _segments(b), strict=False):
        if x != y:
            break
        n += 1
    return n


def _stream_prefix(topic: str) -> str:
    """``/device_0/sensor_1/Color_0/image/data`` -> ``/device_0/sensor_1/Color_0``."""
    return topic[: -len("/image/data")] if topic.endswith("/image/data") else topic


@contextlib.contextmanager
def _bag_errors(path: Path) -> Iterator[None]:
    try:
        yield
    except SourceError:
        raise
    except Exception as error:  # rosbags, lz4, zstd, sqlite, struct errors alike
        detail = str(error).splitlines()[0] if str(error) else ""
        raise SourceError(
            f"{path}: not a readable bag (corrupt or truncated?): "
            f"{type(error).__name__}{': ' + detail if detail else ''}"
        ) from None


class BagSource(IndexedFileSource):
    """RGB-D frames from a ROS 1 or ROS 2 bag; see the module docstring.

    Args:
        path: a ``.bag`` file, a ROS 2 bag folder, or a ``.db3`` / ``.mcap`` storage file.
        width, height: processing resolution.
        color_topic, depth_topic: override the automatic choice.
        intrinsics: colour intrinsics (overrides CameraInfo).
        depth_scale: 16UC1 units per metre (default: RealSense option topic, else 1000).
        max_difference: pairing tolerance in seconds (default: one frame period).
        register: "auto" | True | False, see the module docstring.
        world_frame: root of the TF chain for ``gt_pose``.
    """

    kind = "bag"
    live = False

    def __init__(
        self,
        path: str | Path,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        *,
        color_topic: str | None = None,
        depth_topic: str | None = None,
        intrinsics: Intrinsics | None = None,
        depth_scale: float | None = None,
        max_difference: float | None = None,
        register: bool | str = "auto",
        world_frame: str | None = None,
    ) -> None:
        self.path = Path(path).expanduser()
        self.format = sniff_format(self.path)
        if self.format not in ("ros1", "ros2", "mcap"):
            raise SourceError(f"{self.path}: not a ROS 1 bag, ROS 2 bag folder, .db3 or .mcap")
        if depth_scale is not None and depth_scale <= 0:
            raise SourceError("depth_scale must be > 0")
        if max_difference is not None and max_difference < 0:
            raise SourceError("max_difference must be >= 0")
        if register not in ("auto", True, False):
            raise SourceError(f"register must be auto, true or false, got {register!r}")
        self.world_frame = world_frame
        self._register_mode = register
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._reader_path = self._path_for_rosbags()
        self.skipped: list[dict[str, Any]] = []
        self.notes: list[str] = []
        with self._open() as reader:
            self._conns: dict[str, list[Any]] = {}
            for conn in reader.connections:
                self._conns.setdefault(conn.topic, []).append(conn)
            self.topics = {
                t: (c[0].msgtype, sum(x.msgcount for x in c))
                for t, c in sorted(self._conns.items())
            }
            streams = self._probe_streams(reader)
            self.color = self._choose(streams, "color", color_topic)
            self.depth = self._choose(streams, "depth", depth_topic)
            if self.color.topic == self.depth.topic:
                raise SourceError(f"{self.path}: color and depth topic are both {self.color.topic}")
            side = self._read_side_topics(reader)
            refs = self._index(reader)
        self._setup_calibration(side, intrinsics, depth_scale, width, height)
        self._pair(refs, side, max_difference)
        self._poses = self._resolve_poses(side)

    # ------------------------------------------------------------------ opening

    def _path_for_rosbags(self) -> Path:
        """rosbags picks its reader by extension; give it one that matches the content."""
        want = {"ros1": ".bag", "mcap": ".mcap"}.get(self.format, ".db3")
        path = self.path
        if path.is_dir():
            if self.format == "ros1":
                return sorted(path.glob("*.bag"))[0]
            return path
        if path.suffix == want:
            return path
        self._tmp = tempfile.TemporaryDirectory(prefix="inseg-bag-")
        link = Path(self._tmp.name) / f"bag{want}"
        os.symlink(path.resolve(), link)
        return link

    @contextlib.contextmanager
    def _open(self) -> Iterator[Any]:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        store = Stores.ROS1_NOETIC if self.format == "ros1" else Stores.ROS2_HUMBLE
        with _bag_errors(self.path):
            reader = AnyReader([self._reader_path], default_typestore=get_typestore(store))
            reader.open()
            by_topic: dict[str, list[Any]] = {}
            for conn in reader.connections:  # connections belong to this opened reader
                by_topic.setdefault(conn.topic, []).append(conn)
            reader.inseg_connections = by_topic
            try:
                yield reader
            finally:
                reader.close()

    def _messages(self, reader: Any, topics: list[str]) -> Iterator[tuple[str, int, bytes]]:
        conns = [c for t in topics for c in reader.inseg_connections.get(t, [])]
        if not conns:
            return
        for conn, log_time, raw in reader.messages(connections=conns):
            yield conn.topic, log_time, raw

    def _deserialize(self, reader: Any, raw: bytes, topic: str) -> Any:
        return reader.deserialize(raw, self._conns[topic][0].msgtype)

    # ------------------------------------------------------------------ topics

    def _probe_streams(self, reader: Any) -> list[_Stream]:
        """Classify every image topic by its first message's encoding."""
        streams = []
        for topic, conns in sorted(self._conns.items()):
            msgtype = conns[0].msgtype
            if msgtype not in (IMAGE, COMPRESSED):
                continue
            for _, _, raw in self._messages(reader, [topic]):
                msg = self._deserialize(reader, raw, topic)
                frame_id = str(msg.header.frame_id).lstrip("/")
                if msgtype == IMAGE:
                    enc = str(msg.encoding)
                    kind = "color" if enc in COLOR_RAW else "depth" if enc in DEPTH_RAW else "mono"
                    size = (int(msg.width), int(msg.height))
                else:
                    enc = str(msg.format)
                    kind = "depth" if "compresseddepth" in enc.lower() else "color"
                    size = (0, 0)
                lowered = topic.lower()
                if "infra" in lowered or "/ir/" in lowered or lowered.endswith("/ir"):
                    kind = "mono"
                if kind == "depth" and enc == "mono16" and "depth" not in lowered:
                    kind = "mono"  # a 16-bit infrared or other mono stream
                streams.append(_Stream(topic, msgtype, kind, enc, frame_id, *size))
                break
        return streams

    def _choose(self, streams: list[_Stream], kind: str, explicit: str | None) -> _Stream:
        listed = ", ".join(f"{s.topic} [{s.encoding}]" for s in streams) or "none"
        if explicit:
            found = [s for s in streams if s.topic == explicit]
            if not found:
                raise SourceError(
                    f"{self.path}: {kind} topic {explicit} not found or empty; image topics: "
                    f"{listed}"
                )
            return found[0]
        cands = [s for s in streams if s.kind == kind]
        if not cands:
            raise SourceError(
                f"{self.path}: no {kind} image topic (sensor_msgs/Image or CompressedImage); "
                f"pass {kind}_topic=...; image topics: {listed}"
            )
        hints = ("color", "rgb") if kind == "color" else ("aligned", "registered")

        def score(s: _Stream) -> tuple[int, int, str]:
            named = any(h in s.topic.lower() for h in hints)
            return (-int(named), int(s.msgtype == COMPRESSED), s.topic)

        return sorted(cands, key=score)[0]

    def _read_side_topics(self, reader: Any) -> dict[str, Any]:
        """Camera infos, RealSense options/extrinsics/stream infos and TF samples."""
        side: dict[str, Any] = {"info": {}, "transform": {}, "fps": {}, "units": {}, "tf": []}
        wanted = [
            t
            for t, (msgtype, _) in self.topics.items()
            if msgtype in (CAMERA_INFO, TRANSFORM, STREAM_INFO, *TF_TYPES)
            or t.endswith(DEPTH_UNITS_SUFFIX)
        ]
        for topic, _, raw in self._messages(reader, wanted):
            msgtype = self.topics[topic][0]
            msg = self._deserialize(reader, raw, topic)
            if msgtype == CAMERA_INFO:
                side["info"].setdefault(topic, msg)
            elif msgtype == TRANSFORM:
                side["transform"].setdefault(topic, msg)
            elif msgtype == STREAM_INFO:
                side["fps"].setdefault(topic, float(msg.fps))
            elif topic.endswith(DEPTH_UNITS_SUFFIX):
                side["units"].setdefault(topic, float(msg.data))
            else:
                static = topic.rstrip("/").endswith("tf_static")
                for ts in msg.transforms:
                    matrix = _matrix(ts.transform)
                    if matrix is not None:
                        stamp = ts.header.stamp.sec * 1_000_000_000 + ts.header.stamp.nanosec
                        parent = str(ts.header.frame_id).lstrip("/")
                        child = str(ts.child_frame_id).lstrip("/")
                        side["tf"].append((parent, child, stamp, matrix, static))
        return side

    def _index(self, reader: Any) -> dict[str, list[_Ref]]:
        refs: dict[str, list[_Ref]] = {self.color.topic: [], self.depth.topic: []}
        last: dict[str, tuple[int, int]] = {}
        for topic, log_time, raw in self._messages(reader, list(refs)):
            prev_time, prev_ordinal = last.get(topic, (-1, -1))
            ordinal = prev_ordinal + 1 if log_time == prev_time else 0
            last[topic] = (log_time, ordinal)
            refs[topic].append(_Ref(log_time, ordinal, self._stamp(raw)))
        return refs

    def _stamp(self, raw: bytes) -> int:
        """header.stamp in ns straight from the serialized bytes (header is the first field)."""
        if self.format == "ros1":  # uint32 seq, uint32 sec, uint32 nsec
            _, sec, nsec = struct.unpack_from("<III", raw, 0)
            return sec * 1_000_000_000 + nsec
        return ros2_header_stamp_ns(raw)

    # ------------------------------------------------------------------ calibration

    def _info_for(self, stream: _Stream, infos: dict[str, Any]) -> tuple[str | None, Any]:
        if not infos:
            return None, None
        topic = sorted(infos, key=lambda t: (-_common_prefix(t, stream.topic), t))[0]
        if _common_prefix(topic, stream.topic) == 0 and len(infos) > 1:
            return None, None
        return topic, infos[topic]

    def _intrinsics_of(self, msg: Any, topic: str, width: int, height: int) -> Intrinsics:
        k = _k_of(msg)
        if len(k) != 9 or k[0] <= 0 or k[4] <= 0:
            raise SourceError(f"{self.path}: {topic} has an invalid K {k}")
        if any(abs(x) > 1e-9 for x in _d_of(msg)):
            self.notes.append(f"{topic}: non-zero distortion ignored")
        info_w, info_h = int(msg.width) or width, int(msg.height) or height
        return fit_intrinsics(
            Intrinsics(k[0], k[4], k[2], k[5], info_w, info_h),
            width,
            height,
            f"{self.path} {topic}",
        )

    def _setup_calibration(
        self,
        side: dict[str, Any],
        intrinsics: Intrinsics | None,
        depth_scale: float | None,
        width: int,
        height: int,
    ) -> None:
        with self._open() as reader:
            color_img = self._image(reader, self.color, self._first_ref(reader, self.color))
            depth_img = self._image(reader, self.depth, self._first_ref(reader, self.depth))
        color_h, color_w = color_img[1].shape[:2]
        depth_h, depth_w = depth_img[1].shape[:2]
        self.color_info_topic, color_info = self._info_for(self.color, side["info"])
        depth_infos = {t: m for t, m in side["info"].items() if t != self.color_info_topic}
        self.depth_info_topic, depth_info = self._info_for(self.depth, depth_infos)
        if intrinsics is not None:
            native = fit_intrinsics(intrinsics, color_w, color_h, str(self.path))
            self.intrinsics_source = "argument"
        elif color_info is not None:
            native = self._intrinsics_of(color_info, self.color_info_topic, color_w, color_h)
            self.intrinsics_source = self.color_info_topic
        else:
            raise SourceError(
                f"{self.path}: no sensor_msgs/CameraInfo for {self.color.topic} and no intrinsics "
                f"given; topics: {', '.join(self.topics)}"
            )
        self.native_intrinsics = native
        self._resizer = FrameResizer(native, width, height)
        self.intrinsics = self._resizer.intrinsics
        self.depth_intrinsics = (
            self._intrinsics_of(depth_info, self.depth_info_topic, depth_w, depth_h)
            if depth_info is not None
            else None
        )
        # Depth units.
        self.depth_scale_source = "argument"
        if depth_scale is None:
            sensor = "/".join(self.depth.topic.split("/")[:3])  # /device_0/sensor_0
            units = {t: v for t, v in side["units"].items() if v > 0}
            mine = [t for t in units if t.startswith(sensor + "/")] or (
                list(units) if len(units) == 1 else []
            )
            if mine:  # metres per unit, a float32: 7 significant digits (0.001 -> 1000)
                depth_scale = float(f"{1.0 / units[mine[0]]:.7g}")
                self.depth_scale_source = mine[0]
            else:
                depth_scale = DEFAULT_DEPTH_SCALE
                self.depth_scale_source = "default (millimetres)"
        self.depth_scale = float(depth_scale)
        # Extrinsics colour <- depth.
        self.extrinsics, self.extrinsics_source = self._extrinsics(side)
        self.registered = self._decide_registration((depth_w, depth_h))

    def _extrinsics(self, side: dict[str, Any]) -> tuple[np.ndarray, str]:
        transforms = side["transform"]

        def rs_tf(stream: _Stream) -> tuple[str, str, np.ndarray] | None:
            prefix = _stream_prefix(stream.topic) + "/tf/"
            for topic, msg in sorted(transforms.items()):
                if topic.startswith(prefix):
                    matrix = _matrix(msg)
                    if matrix is not None:
                        return topic, topic[len(prefix) :], matrix
            return None

        color_tf, depth_tf = rs_tf(self.color), rs_tf(self.depth)
        if color_tf and depth_tf and color_tf[1] == depth_tf[1]:
            # p_stream = T_stream<-ref p_ref for both: colour <- depth = T_c<-ref (T_d<-ref)^-1
            matrix = color_tf[2] @ np.linalg.inv(depth_tf[2])
            return matrix, f"{color_tf[0]} and {depth_tf[0]}"
        a, b = self.color.frame_id, self.depth.frame_id
        if a and b and a != b and side["tf"]:
            edges = self._edges(side["tf"])
            to_a, to_b = self._to_root(edges, a), self._to_root(edges, b)
            if to_a and to_b and to_a[0] == to_b[0]:
                return np.linalg.inv(to_a[1]) @ to_b[1], f"tf {a} <- {b}"
        return np.eye(4), "identity (none recorded)"

    def _decide_registration(self, depth_size: tuple[int, int]) -> bool:
        same_size = depth_size == (self.native_intrinsics.width, self.native_intrinsics.height)
        if self._register_mode is False:
            if not same_size:
                raise SourceError(
                    f"{self.path}: depth is {depth_size[0]}x{depth_size[1]} and colour "
                    f"{self.native_intrinsics.width}x{self.native_intrinsics.height}; "
                    "register=false needs equal sizes"
                )
            return False
        if self.depth_intrinsics is None:
            if self._register_mode is True or not same_size:
                raise SourceError(
                    f"{self.path}: no sensor_msgs/CameraInfo for depth {self.depth.topic}, so "
                    "depth cannot be registered to colour"
                    + ("" if same_size else " (their sizes differ)")
                )
            return False
        if self._register_mode is True:
            return True
        k_d, k_c = self.depth_intrinsics, self.native_intrinsics
        differs = (
            (k_d.width, k_d.height) != (k_c.width, k_c.height)
            or not np.allclose(
                [k_d.fx, k_d.fy, k_d.cx, k_d.cy], [k_c.fx, k_c.fy, k_c.cx, k_c.cy], atol=1e-3
            )
            or not np.allclose(self.extrinsics, np.eye(4), atol=1e-6)
        )
        return bool(differs)

    # ------------------------------------------------------------------ pairing

    def _first_ref(self, reader: Any, stream: _Stream) -> _Ref:
        for _, log_time, raw in self._messages(reader, [stream.topic]):
            return _Ref(log_time, 0, self._stamp(raw))
        raise SourceError(f"{self.path}: topic {stream.topic} has no messages")

    def _default_tolerance(
        self, refs: dict[str, list[_Ref]], side: dict[str, Any]
    ) -> tuple[float, str]:
        periods = []
        for stream in (self.color, self.depth):
            fps = side["fps"].get(_stream_prefix(stream.topic) + "/info")
            if fps and fps > 0:
                periods.append((1.0 / fps, "1/fps of the stream info"))
                continue
            stamps = np.array(sorted(r.stamp_ns for r in refs[stream.topic]), dtype=np.int64)
            steps = np.diff(stamps)
            steps = steps[steps > 0]
            if steps.size:
                periods.append((float(np.median(steps)) * 1e-9, "median stamp spacing"))
        if not periods:
            return FALLBACK_MAX_DIFFERENCE_S, "fallback"
        return max(periods)

    def _pair(
        self, refs: dict[str, list[_Ref]], side: dict[str, Any], max_difference: float | None
    ) -> None:
        from inseg_log.sources.datasets import associate

        if max_difference is None:
            self.max_difference, self.tolerance_rule = self._default_tolerance(refs, side)
        else:
            self.max_difference, self.tolerance_rule = float(max_difference), "argument"
        color, depth = refs[self.color.topic], refs[self.depth.topic]
        a = np.array([r.stamp_ns for r in color], dtype=np.int64)
        b = np.array([r.stamp_ns for r in depth], dtype=np.int64)
        pairs: list[tuple[int, int]] = []
        if a.size and b.size:
            origin = min(int(a.min()), int(b.min()))  # float64 stays exact relative to this
            tolerance_ns = round(self.max_difference * 1e9) + 0.5
            pairs = associate((a - origin).astype(float), (b - origin).astype(float), tolerance_ns)
        pairs.sort(key=lambda p: (color[p[0]].stamp_ns, p[0]))
        kept: list[tuple[int, int]] = []
        for i, j in pairs:
            if kept and color[i].stamp_ns <= color[kept[-1][0]].stamp_ns:
                self.skipped.append(
                    {
                        "what": "color",
                        "stamp_ns": color[i].stamp_ns,
                        "reason": "stamp not later than the previous frame",
                    }
                )
                continue
            kept.append((i, j))
        paired_c = {i for i, _ in pairs}
        paired_d = {j for _, j in pairs}
        within = f"within {self.max_difference:.4g} s"
        for name, items, used in (("color", color, paired_c), ("depth", depth, paired_d)):
            other = "depth" if name == "color" else "color"
            for k, ref in enumerate(items):
                if k not in used:
                    self.skipped.append(
                        {
                            "what": name,
                            "stamp_ns": ref.stamp_ns,
                            "reason": f"unpaired: no {other} frame {within}",
                        }
                    )
        if not kept:
            nearest = ""
            if a.size and b.size:
                gap = np.abs(a[:, None] - b[None, :]).min() if a.size * b.size < 10**7 else None
                nearest = "" if gap is None else f"; the closest pair is {gap * 1e-9:.4g} s apart"
            raise SourceError(
                f"{self.path}: empty sequence: {len(color)} messages on {self.color.topic} and "
                f"{len(depth)} on {self.depth.topic}, none paired by header stamp {within}"
                f"{nearest} (pass max_difference=SECONDS)"
            )
        self._color_refs = [color[i] for i, _ in kept]
        self._depth_refs = [depth[j] for _, j in kept]

    # ------------------------------------------------------------------ poses

    @staticmethod
    def _edges(samples: list[tuple[str, str, int, np.ndarray, bool]]) -> dict[str, _Edge]:
        edges: dict[str, _Edge] = {}
        ambiguous: set[str] = set()
        for parent, child, stamp, matrix, static in samples:
            edge = edges.setdefault(child, _Edge(parent))
            if edge.parent != parent:
                ambiguous.add(child)
            elif static:
                edge.static = matrix
            else:
                edge.keys.append(stamp)
                edge.matrices.append(matrix)
        for child in ambiguous:
            del edges[child]
        return edges

    def _to_root(
        self, edges: dict[str, _Edge], frame: str, key: int | None = None, tolerance: int = 0
    ) -> tuple[str, np.ndarray] | None:
        """(root frame, root <- frame) composing edges upwards; dynamic edges at ``key``
        (their first sample when None). None when an edge is missing or there is a cycle."""
        pose, seen = np.eye(4), {frame}
        while frame in edges and frame != self.world_frame:
            edge = edges[frame]
            if key is None:
                matrix = (
                    edge.static
                    if edge.static is not None
                    else (edge.matrices[0] if edge.matrices else None)
                )
            else:
                matrix = edge.at(key, tolerance)
            if matrix is None:
                return None
            pose = matrix @ pose
            frame = edge.parent
            if frame in seen:
                return None
            seen.add(frame)
        return frame, pose

    def _resolve_poses(self, side: dict[str, Any]) -> list[np.ndarray | None]:
        camera = self.color.frame_id
        none: list[np.ndarray | None] = [None] * len(self)
        if not side["tf"] or not camera:
            self.pose_note = "no TF" if not side["tf"] else "colour frame_id is empty"
            return none
        edges = self._edges(side["tf"])
        if camera not in edges:
            self.pose_note = f"colour frame {camera!r} not in the TF tree"
            return none
        self.pose_note = ""
        tolerance = round(self.max_difference * 1e9)
        poses: list[np.ndarray | None] = []
        for ref in self._color_refs:
            found = self._to_root(edges, camera, ref.stamp_ns, tolerance)
            ok = found is not None and (self.world_frame is None or found[0] == self.world_frame)
            poses.append(found[1] if ok and found is not None else None)
        return poses

    # ------------------------------------------------------------------ frames

    def _fetch(self, reader: Any, stream: _Stream, ref: _Ref) -> Any:
        conns = reader.inseg_connections[stream.topic]
        messages = reader.messages(connections=conns, start=ref.log_time, stop=ref.log_time + 1)
        for ordinal, (_, _, raw) in enumerate(messages):
            if ordinal == ref.ordinal:
                return reader.deserialize(raw, stream.msgtype)
        raise SourceError(f"{self.path}: message at {ref.log_time} ns on {stream.topic} vanished")

    def _image(self, reader: Any, stream: _Stream, ref: _Ref) -> tuple[str, np.ndarray]:
        """("color", RGB uint8) | ("depth16", uint16 units) | ("depth32", float32 metres)."""
        msg = self._fetch(reader, stream, ref)
        where = f"{self.path} {stream.topic} @ {ref.stamp_ns}"
        if stream.msgtype == COMPRESSED:
            kind, image = decode_compressed(str(msg.format), bytes(msg.data), where)
        else:
            encoding = str(msg.encoding)
            image = decode_image_bytes(
                encoding,
                int(msg.width),
                int(msg.height),
                int(msg.step),
                bytes(msg.data),
                bool(msg.is_bigendian),
                where,
            )
            kind = "depth32" if encoding == "32FC1" else "depth16" if image.ndim == 2 else "color"
        want = ("color",) if stream is self.color else ("depth16", "depth32")
        if kind not in want:
            raise SourceError(f"{where}: expected a {stream.kind} image, got {kind}")
        return kind, image

    def __len__(self) -> int:
        return len(self._color_refs)

    def _load(self, reader: Any, i: int) -> Frame:
        color_ref, depth_ref = self._color_refs[i], self._depth_refs[i]
        where = f"{self.path} frame {i}"
        _, color = self._image(reader, self.color, color_ref)
        kind, raw = self._image(reader, self.depth, depth_ref)
        self._resizer.check_size(color, f"color ({self.color.topic})", where)
        depth_m = clean_depth(raw, 1.0 if kind == "depth32" else self.depth_scale)
        if self.registered:
            assert self.depth_intrinsics is not None
            depth = register_depth(depth_m, self.depth_intrinsics, self.intrinsics, self.extrinsics)
        else:
            self._resizer.check_size(depth_m, f"depth ({self.depth.topic})", where)
            depth = self._resizer.depth(depth_m)
        pose = self._poses[i]
        return Frame(
            index=i,
            timestamp_ns=color_ref.stamp_ns,
            color=self._resizer.color(color),
            depth=depth,
            intrinsics=self.intrinsics,
            gt_pose=None if pose is None else pose.copy(),
            extras={"log_time_ns": color_ref.log_time, "depth_stamp_ns": depth_ref.stamp_ns},
        )

    def describe(self) -> dict[str, object]:
        """JSON-able summary of the bag and the choices made reading it."""
        return {
            "kind": self.kind,
            "path": str(self.path),
            "format": self.format,
            "frames": len(self),
            "color_topic": self.color.topic,
            "color_encoding": self.color.encoding,
            "depth_topic": self.depth.topic,
            "depth_encoding": self.depth.encoding,
            "color_info_topic": self.color_info_topic,
            "depth_info_topic": self.depth_info_topic,
            "depth_scale": self.depth_scale,
            "depth_scale_source": self.depth_scale_source,
            "max_difference_s": self.max_difference,
            "max_difference_rule": self.tolerance_rule,
            "registered": self.registered,
            "extrinsics_source": self.extrinsics_source,
            "color_from_depth": self.extrinsics.tolist(),
            "native_width": self.native_intrinsics.width,
            "native_height": self.native_intrinsics.height,
            "width": self.intrinsics.width,
            "height": self.intrinsics.height,
            "intrinsics_source": self.intrinsics_source,
            "native_intrinsics": intrinsics_dict(self.native_intrinsics),
            "depth_intrinsics": None
            if self.depth_intrinsics is None
            else intrinsics_dict(self.depth_intrinsics),
            "intrinsics": intrinsics_dict(self.intrinsics),
            "frames_with_gt_pose": sum(p is not None for p in self._poses),
            "pose_note": self.pose_note,
            "skipped": len(self.skipped),
            "skipped_frames": self.skipped[:100],
            "notes": self.notes,
            "topics": {t: {"type": m, "messages": n} for t, (m, n) in self.topics.items()},
        }


def open_bag_source(
    path: str | Path, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, **options: Any
) -> Any:
    """Open ``path`` by its content: a ROS 1 bag or ROS 2 bag (folder, .db3, or an MCAP with
    ROS 2 images) as ``BagSource``; any other MCAP (Foxglove schemas, inseg-log recordings)
    through ``inseg_log.sources.mcap_input``."""
    file = Path(path).expanduser()
    fmt = sniff_format(file)
    if fmt == "mcap" and not mcap_is_ros2(file):
        from inseg_log.sources.mcap_input import open_mcap_source

        return open_mcap_source(file, width=width, height=height, **options)
    if not fmt:
        raise SourceError(
            f"{file}: not a ROS 1 bag, ROS 2 bag (folder with metadata.yaml, .db3) or MCAP file"
        )
    return BagSource(file, width, height, **options)
