"""Recording -> rerun: the frame and source-time timelines, 3D map, images, time series.

The viewer is generic over the stage table. Every channel declares a ``view`` kind
(``inseg_log.stage.Channel.view``); ``VIEWS`` maps each kind to a logging function, so a stage
added later appears in the viewer with one entry here (and, for a new 2D image, a line in
``PANELS``). Channels that recordings hold but no stage table declares (yet) are resolved through
``TOPIC_VIEWS``. Expected channels that a recording lacks leave their view empty and a note on
``notes``.

Recordings are streamed frame by frame (``Recording.iter_frames``); the only state is the bounded
labelled point map, the trajectories and the palette size, so large recordings convert in
constant memory.

    from inseg_log.replayer.viewer import view_recording
    view_recording("runs/demo.mcap", Sink(save="runs/demo.rrd"))
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
from pydantic import BaseModel, ConfigDict, Field

from inseg_log.arrays import unpack_array, unpack_image
from inseg_log.camera import (
    CALIBRATION,
    COLOR,
    DEPTH,
    GT_CLASS,
    GT_POSE,
    SOURCE_CHANNELS,
    decode_depth,
    intrinsics_of,
    pose_matrix,
)
from inseg_log.classes import CLASS_NAMES
from inseg_log.errors import InputError
from inseg_log.replayer import viewer_blueprint as bp
from inseg_log.replayer.map_points import (
    CLUSTER_ASSIGNMENTS,
    CLUSTER_IMAGE,
    MAP_TOPICS,
    RENDERED,
    SEGMENT_LABELS,
    SLAM_POSE,
    LabelledPointMap,
    PointMapConfig,
    class_color_table,
    class_colors,
    id_colors,
    update_from_messages,
)
from inseg_log.replayer.reader import Recording
from inseg_log.replayer.viewer_map import MapLogger, cluster_labels, segment_labels
from inseg_log.replayer.viewer_serve import (
    ServeOptions,
    StartedServer,
    confirm_listening,
    make_server_sink,
    resolve_port,
    wait_for_stop,
)

#: Entropy heat map range: 0 .. ln(9) nats (uniform over the 9 trained classes).
ENTROPY_MAX = float(np.log(9.0))


class ViewerConfig(BaseModel):
    """What the viewer logs and how often."""

    model_config = ConfigDict(extra="forbid")

    map: PointMapConfig = Field(default_factory=PointMapConfig)
    every: int = Field(
        1, ge=1, description="log every n-th frame (merges and assignments of all frames apply)"
    )
    map_every: int = Field(10, ge=1, description="log the map every n-th logged frame (and last)")
    map_points: int = Field(
        60_000, gt=0, description="points of each map colouring logged at most (viewer fluidity)"
    )
    map_block: float = Field(
        1.0, gt=0, description="edge of the map blocks re-logged only when they change, metres"
    )
    trajectory_points: int = Field(
        2_000, ge=2, description="vertices of a logged trajectory at most (evenly decimated)"
    )
    centroid_min_points: int = Field(
        20, ge=1, description="voxels a segment needs for its centroid to be labelled"
    )
    label_budget: int = Field(
        30, ge=0, description="text labels in the 3D view at most (largest clusters first)"
    )
    segment_labels: bool = Field(
        False, description="label every segment centroid instead of one label per cluster"
    )
    timeline: str = Field(
        "auto",
        pattern="^(auto|frame|source_time)$",
        description="timeline shown first; auto: frame when the source has no real timestamps",
    )


#: Stamps before 2000-01-01 are relative (a source without timestamps, counting from 0 or from
#: boot): the viewer then logs ``source_time`` as a duration from the first frame.
ABSOLUTE_TIME_NS = 946_684_800 * 10**9


# -- the mapping table -------------------------------------------------------------------------

ViewFn = Callable[["FrameLogger", str, Any], None]


@dataclass(frozen=True)
class ViewKind:
    """How one view kind is logged.

    Attributes:
        log: ``log(logger, topic, message)``, called once per frame and channel.
        entity: for image kinds, the entity the image goes to: a fixed path, or a group under
            which the topic's path is appended (ending in "/").
    """

    log: ViewFn
    entity: str = ""

    def entity_of(self, topic: str) -> str:
        return self.entity + topic.strip("/") if self.entity.endswith("/") else self.entity


def _log_color(v: FrameLogger, topic: str, msg: Any) -> None:
    v.rec.log(bp.RGB, rr.Image(unpack_image(msg)))


def _log_depth(v: FrameLogger, topic: str, msg: Any) -> None:
    raw = unpack_image(msg)
    if msg.encoding == "16UC1":
        v.rec.log(bp.DEPTH, rr.DepthImage(np.where(raw == 0xFFFF, 0, raw), meter=1000.0))
    else:
        v.rec.log(bp.DEPTH, rr.DepthImage(decode_depth(msg), meter=1.0))


def _log_class_image(v: FrameLogger, topic: str, msg: Any) -> None:
    v.rec.log(VIEWS["class_image"].entity_of(topic), rr.SegmentationImage(unpack_image(msg)))


def _id_image_logger(kind: str) -> ViewFn:
    def log(v: FrameLogger, topic: str, msg: Any) -> None:
        ids = unpack_image(msg)
        v.palette.cover(int(ids.max(initial=0)))
        v.rec.log(VIEWS[kind].entity_of(topic), rr.SegmentationImage(ids))

    return log


def superpixel_boundaries(labels: np.ndarray) -> np.ndarray:
    """(H, W) uint8 mask, 1 where a pixel's label differs from its right or lower neighbour."""
    edge = np.zeros(labels.shape, dtype=bool)
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    edge[:-1, :] |= labels[:-1, :] != labels[1:, :]
    return edge.astype(np.uint8)


def _log_superpixels(v: FrameLogger, topic: str, msg: Any) -> None:
    mask = superpixel_boundaries(unpack_image(msg))
    v.rec.log(VIEWS["superpixels"].entity_of(topic), rr.SegmentationImage(mask))


def heat_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB inferno colour map of (H, W) values over [0, vmax]."""
    scaled = np.clip(np.nan_to_num(values / vmax, nan=0.0), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.rint(scaled * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    return bgr[..., ::-1].copy()


def _log_heatmap(v: FrameLogger, topic: str, msg: Any) -> None:
    image = unpack_image(msg).astype(np.float32)
    v.rec.log(VIEWS["heatmap"].entity_of(topic), rr.Image(heat_colors(image, ENTROPY_MAX)))


def _log_camera_pose(v: FrameLogger, topic: str, msg: Any) -> None:
    pose = pose_matrix(msg)
    v.rec.log(bp.CAMERA, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
    v.trajectory.append(pose[:3, 3])
    v.log_trajectory(bp.TRAJECTORY, v.trajectory, (255, 160, 0))


def _log_gt_pose(v: FrameLogger, topic: str, msg: Any) -> None:
    pose = pose_matrix(msg)
    if SLAM_POSE not in v.available:  # no estimate: the camera follows the ground truth
        v.rec.log(bp.CAMERA, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
    v.gt_trajectory.append(pose[:3, 3])
    v.log_trajectory(bp.GT_TRAJECTORY, v.gt_trajectory, (80, 200, 80))


def _log_slam_status(v: FrameLogger, topic: str, msg: Any) -> None:
    v.scalar(f"{bp.SLAM}/fitness", msg.fitness)
    v.scalar(f"{bp.SLAM}/inlier_rmse_mm", 1e3 * msg.inlier_rmse)
    v.scalar(f"{bp.COUNTS}/slam_map_size", float(msg.map_size))
    if not msg.tracking_ok:
        v.note(f"frame {v.frame}: tracking failed: {msg.failure_reason}", level="WARN")


def _log_timing(v: FrameLogger, topic: str, msg: Any) -> None:
    stage = topic.removeprefix("/timing/")
    v.scalar(f"{bp.TIMING}/{stage}", msg.wall_ms)
    v.frame_ms += msg.wall_ms


def _log_feature_memory(v: FrameLogger, topic: str, msg: Any) -> None:
    v.scalar(f"{bp.MEMORY}/segment_table_kib", msg.table_bytes / 1024.0)
    v.scalar(f"{bp.MEMORY}/per_element_baseline_kib", msg.baseline_bytes / 1024.0)


def _log_clusters(v: FrameLogger, topic: str, msg: Any) -> None:
    v.scalar(f"{bp.COUNTS}/clusters", float(msg.n_clusters))


def _log_segment_labels(v: FrameLogger, topic: str, msg: Any) -> None:
    v.scalar(f"{bp.COUNTS}/segments_N_l", float(unpack_array(msg.labels).shape[0]))
    v.scalar(f"{bp.COUNTS}/map_elements_N_s", float(msg.n_elements))


#: View kind (``Channel.view``) -> how it is logged. Add a row to show a new kind.
VIEWS: dict[str, ViewKind] = {
    "color": ViewKind(_log_color, bp.RGB),
    "depth": ViewKind(_log_depth, bp.DEPTH),
    "class_image": ViewKind(_log_class_image, bp.CLASSES + "/"),
    "segment_image": ViewKind(_id_image_logger("segment_image"), bp.IDS + "/"),
    "segments": ViewKind(_id_image_logger("segments"), bp.IDS + "/"),
    "rendered_labels": ViewKind(_id_image_logger("rendered_labels"), bp.IDS + "/"),
    "cluster_image": ViewKind(_id_image_logger("cluster_image"), bp.IDS + "/"),
    "superpixels": ViewKind(_log_superpixels, bp.OVERLAY + "/"),
    "heatmap": ViewKind(_log_heatmap, bp.HEAT + "/"),
    "camera_pose": ViewKind(_log_camera_pose),
    "gt_pose": ViewKind(_log_gt_pose),
    "slam_status": ViewKind(_log_slam_status),
    "timing": ViewKind(_log_timing),
    "feature_memory": ViewKind(_log_feature_memory),
    "clusters": ViewKind(_log_clusters),
    "segment_labels": ViewKind(_log_segment_labels),
}

#: View kinds of the pipeline's topics, used when no loaded stage declares a known kind for them.
TOPIC_VIEWS: dict[str, str] = {
    COLOR: "color",
    DEPTH: "depth",
    GT_POSE: "gt_pose",
    GT_CLASS: "class_image",
    "/gt/instance": "segment_image",
    SLAM_POSE: "camera_pose",
    "/slam/status": "slam_status",
    "/slic/labels": "superpixels",
    "/merge/segments": "segments",
    RENDERED: "rendered_labels",
    SEGMENT_LABELS: "segment_labels",
    "/unet/prediction": "class_image",
    "/entropy/image": "heatmap",
    "/features/segments": "feature_memory",
    "/cluster/assignments": "clusters",
    CLUSTER_IMAGE: "cluster_image",
}

#: The 2D views in display order: (topic, title, stage that produces it, shown only if present).
PANELS: tuple[tuple[str, str, str, bool], ...] = (
    (COLOR, "Color", "source", False),
    (DEPTH, "Depth", "source", False),
    ("/slic/labels", "Superpixels", "slic", False),
    ("/merge/segments", "Segments (2D)", "merge", False),
    (RENDERED, "Rendered labels R", "segmap", False),
    ("/unet/prediction", "Prediction", "unet", False),
    ("/entropy/image", "Entropy", "entropy", False),
    (CLUSTER_IMAGE, "Clusters", "cluster", False),
    (GT_CLASS, "GT class", "source", True),
    ("/gt/instance", "GT instance", "source", True),
)

#: Channels of the time series; a note names those a recording lacks.
SERIES_TOPICS: tuple[tuple[str, str], ...] = (
    (SLAM_POSE, "camera trajectory and map"),
    (SEGMENT_LABELS, "segment and map-element counts"),
    ("/features/segments", "feature memory"),
    ("/cluster/assignments", "cluster count and cluster colouring of the map"),
)


def declared_views() -> dict[str, str]:
    """Topic -> view kind declared by the source channels and the loaded stage table."""
    declared = {c.topic: c.view for c in SOURCE_CHANNELS if c.view}
    try:
        from inseg_log.stages.table import STAGE_TABLE
    except ImportError:  # a stage module being written elsewhere may not import yet
        STAGE_TABLE = ()
    for stage in STAGE_TABLE:
        for channel in stage.outputs:
            if channel.view:
                declared[channel.topic] = channel.view
    return declared


def resolve_view(topic: str, declared: Mapping[str, str]) -> str | None:
    """The view kind of ``topic``: its declared kind if known here, else ``TOPIC_VIEWS``'s."""
    if topic.startswith("/timing/"):
        return "timing"
    kind = declared.get(topic)
    if kind in VIEWS:
        return kind
    return TOPIC_VIEWS.get(topic)


def image_panels(available: Iterable[str], declared: Mapping[str, str]) -> list[bp.ImagePanel]:
    """The 2D views for a recording holding ``available`` topics (expected ones always)."""
    available = set(available)
    rgb = (bp.RGB,)
    panels: list[bp.ImagePanel] = []
    listed = set()
    for topic, title, _, only_if_present in PANELS:
        listed.add(topic)
        if only_if_present and topic not in available:
            continue
        kind = resolve_view(topic, declared) or TOPIC_VIEWS[topic]
        entity = VIEWS[kind].entity_of(topic)
        overlay = rgb if kind == "superpixels" else ()
        panels.append(bp.ImagePanel(title, (*overlay, entity)))
    for topic in sorted(available - listed):  # image channels of stages added later
        kind = resolve_view(topic, declared)
        if kind is not None and VIEWS[kind].entity.endswith("/"):
            panels.append(bp.ImagePanel(topic, (VIEWS[kind].entity_of(topic),)))
    return panels


def map_colourings(available: Iterable[str]) -> list[str]:
    """The map colourings a recording can show, in order of preference."""
    available = set(available)
    names = []
    if RENDERED in available:
        names.append("segment")
    if CLUSTER_IMAGE in available or "/cluster/assignments" in available:
        names.append("cluster")
    if GT_CLASS in available:
        names.append("class")
    return names


def blueprint_for(
    available: Iterable[str], declared: Mapping[str, str], timeline: str | None = None
) -> Any:
    """The default blueprint of a recording holding ``available`` topics."""
    colourings = map_colourings(available) or ["segment"]
    return bp.build_blueprint(
        image_panels(available, declared), map_colouring=colourings[0], timeline=timeline
    )


def initial_timeline(config: ViewerConfig, first_stamp_ns: int | None) -> str | None:
    """The timeline shown first: ``config.timeline``, or for "auto" the frame timeline when the
    source's stamps are relative (before 2000), else rerun's choice (None)."""
    if config.timeline != "auto":
        return config.timeline
    if first_stamp_ns is not None and first_stamp_ns < ABSOLUTE_TIME_NS:
        return "frame"
    return None


def missing_notes(available: Iterable[str]) -> list[str]:
    """One line per expected channel a recording lacks, naming the view left empty."""
    available = set(available)
    notes = [
        f"no {topic} (stage {stage}): view '{title}' is empty"
        for topic, title, stage, only_if_present in PANELS
        if topic not in available and not only_if_present
    ]
    notes += [
        f"no {topic}: {what} not shown" for topic, what in SERIES_TOPICS if topic not in available
    ]
    if not any(t.startswith("/timing/") for t in available):
        notes.append("no /timing/* channels: stage times not shown")
    return notes


# -- logging -------------------------------------------------------------------------------------


class IdPalette:
    """Logs the annotation context of segment and cluster ids, growing it as larger ids appear.

    Colours come from ``id_colors`` (a pure function of the id), so growing the table never
    changes a colour already shown.
    """

    def __init__(self, rec: rr.RecordingStream, entity: str, initial: int = 256) -> None:
        self.rec, self.entity, self.size = rec, entity, 0
        self._initial = initial

    def cover(self, max_id: int) -> None:
        if max_id < self.size:
            return
        size = max(self._initial, self.size)
        while size <= max_id:
            size *= 2
        size = min(size, 1 << 16) if max_id < (1 << 16) else max_id + 1
        colors = id_colors(np.arange(size))
        infos = [rr.AnnotationInfo(id=i, label=str(i), color=tuple(colors[i])) for i in range(size)]
        infos[0] = rr.AnnotationInfo(id=0, label="none", color=(0, 0, 0, 0))
        self.rec.log(self.entity, rr.AnnotationContext(infos), static=True)
        self.size = size


def log_static(rec: rr.RecordingStream) -> None:
    """The parts that never change: class colours, boundary colour, series styles."""
    table = class_color_table()
    rec.log(
        bp.CLASSES,
        rr.AnnotationContext(
            [
                rr.AnnotationInfo(id=i, label=name, color=tuple(int(c) for c in table[i]))
                for i, name in enumerate(CLASS_NAMES)
            ]
        ),
        static=True,
    )
    rec.log(
        bp.OVERLAY,
        rr.AnnotationContext(
            [
                rr.AnnotationInfo(id=0, label="inside", color=(0, 0, 0, 0)),
                rr.AnnotationInfo(id=1, label="boundary", color=(255, 230, 0, 255)),
            ]
        ),
        static=True,
    )
    rec.log(bp.TIMING + "/total", rr.SeriesLines(colors=(255, 255, 255), widths=2.0), static=True)
    rec.log(bp.RATE + "/hz", rr.SeriesLines(names="Hz (1000 / total stage ms)"), static=True)
    rec.log(
        bp.MEMORY + "/per_element_baseline_kib",
        rr.SeriesLines(names="per-element baseline O(N_s(S+G+1))", colors=(220, 80, 80)),
        static=True,
    )
    rec.log(
        bp.MEMORY + "/segment_table_kib",
        rr.SeriesLines(names="per-segment table O(N_l(S+G+1))", colors=(80, 160, 255)),
        static=True,
    )


@dataclass
class FrameLogger:
    """Logs frames of one recording (or a live run) to a rerun recording stream.

    Attributes:
        rec: the rerun stream.
        available: topics the recording holds (decides fallbacks, e.g. the camera's pose).
        config: what to log and how often.
    """

    rec: rr.RecordingStream
    available: set[str]
    config: ViewerConfig = field(default_factory=ViewerConfig)
    declared: dict[str, str] = field(default_factory=declared_views)

    def __post_init__(self) -> None:
        self.map = LabelledPointMap(self.config.map)
        self.palette = IdPalette(self.rec, bp.IDS)
        self.trajectory: list[np.ndarray] = []
        self.gt_trajectory: list[np.ndarray] = []
        self.frame = -1
        self.frame_ms = 0.0
        self.frames_logged = 0
        self._calibration: tuple[float, ...] | None = None
        self._views = {t: resolve_view(t, self.declared) for t in self.available}
        self.colourings = map_colourings(self.available)
        self.map_logger = MapLogger(
            self.rec,
            bp.MAP_COLOURINGS,
            self.config.map.voxel_size,
            self.config.map_points,
            self.config.map_block,
        )
        self.time_origin_ns: int | None = None
        self.seen = 0

    # -- helpers used by the view functions ----------------------------------------------------
    def scalar(self, entity: str, value: float) -> None:
        self.rec.log(entity, rr.Scalars(float(value)))

    def note(self, text: str, level: str = "INFO") -> None:
        self.rec.log(bp.NOTES, rr.TextLog(text, level=level))

    def log_trajectory(self, entity: str, points: list[np.ndarray], color: tuple) -> None:
        n = len(points)
        if n < 2:
            return
        limit = self.config.trajectory_points
        idx = np.arange(n) if n <= limit else np.linspace(0, n - 1, limit).astype(np.int64)
        strip = np.asarray(points, dtype=np.float32)[idx]
        self.rec.log(entity, rr.LineStrips3D([strip], colors=[color], radii=0.005))

    # -- frames --------------------------------------------------------------------------------
    def begin(self, notes: Iterable[str] = ()) -> None:
        """Log the static parts; ``notes`` go to ``notes`` at the first frame."""
        log_static(self.rec)
        self._pending_notes = list(notes)

    def topics(self) -> list[str]:
        """Topics to read from a recording: those with a view and those the map needs."""
        wanted = {t for t, kind in self._views.items() if kind is not None}
        wanted |= set(MAP_TOPICS) & self.available
        return sorted(wanted)

    def log_frame(
        self, frame: int, stamp_ns: int, messages: Mapping[str, Any], last: bool = False
    ) -> None:
        """Log one frame's messages (topic -> decoded message) on both timelines.

        With ``config.every`` > 1 only every n-th frame passed here is logged; the others only
        apply their segment merges and cluster assignment to the map (so it stays right).
        """
        self.seen += 1
        if not last and (self.seen - 1) % self.config.every:
            skip_frame(self.map, messages)
            return
        self.frame = frame
        self.rec.set_time("frame", sequence=frame)
        if self.time_origin_ns is None:
            self.time_origin_ns = 0 if stamp_ns >= ABSOLUTE_TIME_NS else int(stamp_ns)
        if self.time_origin_ns == 0:
            self.rec.set_time("source_time", timestamp=np.datetime64(int(stamp_ns), "ns"))
        else:  # relative stamps: seconds since the first frame, not 1970-01-01
            self.rec.set_time("source_time", duration=(stamp_ns - self.time_origin_ns) * 1e-9)
        for text in getattr(self, "_pending_notes", ()):
            self.note(text, level="WARN")
        self._pending_notes = []
        if CALIBRATION in messages:
            self._log_calibration(messages[CALIBRATION])
        self.frame_ms = 0.0
        for topic in sorted(messages):
            kind = self._views.get(topic)
            if kind is None and topic not in self._views:
                kind = self._views[topic] = resolve_view(topic, self.declared)
            if kind is not None:
                VIEWS[kind].log(self, topic, messages[topic])
        if self.frame_ms > 0:
            self.scalar(f"{bp.TIMING}/total", self.frame_ms)
            self.scalar(f"{bp.RATE}/hz", 1000.0 / self.frame_ms)
        update_from_messages(self.map, frame, messages)
        self.frames_logged += 1
        if last or self.frames_logged % self.config.map_every == 0:
            self.log_map()

    def _log_calibration(self, msg: Any) -> None:
        k = intrinsics_of(msg)
        key = (k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        if key == self._calibration:
            return
        self._calibration = key
        self.rec.log(
            bp.IMAGE,
            rr.Pinhole(
                image_from_camera=k.matrix(),
                resolution=[k.width, k.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.3,
            ),
        )

    def log_map(self) -> None:
        """Log the map's changed blocks (each colouring) and the labels at the current time."""
        if not len(self.map):
            return
        full = self.map.snapshot()
        colors = {
            "segment": lambda snap: id_colors(snap.segment),
            "cluster": lambda snap: id_colors(snap.cluster),
            "class": lambda snap: class_colors(snap.gt_class),
        }
        names = self.colourings or ["segment"]  # uncoloured (black) points when none
        self.map_logger.log(full, {name: colors[name] for name in names})
        if "segment" not in self.colourings or "cluster" not in self.colourings:
            return
        pick = segment_labels if self.config.segment_labels else cluster_labels
        labels = pick(full, self.config.label_budget, self.config.centroid_min_points)
        if labels.texts:
            self.rec.log(
                bp.CENTROIDS,
                rr.Points3D(
                    labels.positions,
                    colors=id_colors(labels.ids),
                    radii=rr.components.Radius.ui_points(5.0),  # screen size: no blobs up close
                    labels=labels.texts,
                    show_labels=True,
                ),
            )
        else:
            self.rec.log(bp.CENTROIDS, rr.Clear(recursive=False))


def skip_frame(point_map: LabelledPointMap, messages: Mapping[str, Any]) -> None:
    """A frame not logged: apply its segment merges and cluster assignment to the map only."""
    update_from_messages(
        point_map,
        -1,
        {t: messages[t] for t in (SEGMENT_LABELS, CLUSTER_ASSIGNMENTS) if t in messages},
    )


# -- sinks and drivers ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Sink:
    """Where the rerun data goes: an .rrd file, a spawned viewer, and/or a gRPC server.

    Attributes:
        save: the .rrd file to write.
        spawn: start a native viewer and stream to it.
        serve: host a gRPC server (``viewer_serve.ServeOptions``: 127.0.0.1 by default).
    """

    save: Path | None = None
    spawn: bool = False
    serve: ServeOptions | None = None


def open_stream(
    sink: Sink, blueprint: Any, recording_id: str, live: bool
) -> tuple[rr.RecordingStream, StartedServer | None]:
    """A rerun recording stream connected to ``sink`` with ``blueprint`` as its default.

    With ``sink.serve`` the gRPC server is listening when this returns (its startup line printed
    to stderr); it stops when the stream is disconnected or garbage-collected, so keep the stream.

    Raises:
        ServeError: the server cannot listen on the asked address and port.
    """
    server = make_server_sink(sink.serve) if sink.serve is not None else None
    rec = rr.RecordingStream("inseg-log", recording_id=recording_id, send_properties=False)
    rec.set_log_tick_enabled(False)
    if not live:  # replays are deterministic: only the recording's own timelines
        rec.set_log_time_enabled(False)
    sinks: list[Any] = []
    if sink.save is not None:
        sinks.append(rr.FileSink(str(sink.save)))
    if sink.spawn:
        rr.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if server is not None:
        sinks.append(server.sink)
    if not sinks:
        raise InputError("nothing to do: pass --save OUT.rrd, --spawn or --serve")
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    if server is not None:
        try:
            confirm_listening(server)
        except BaseException:
            rec.disconnect()
            raise
    return rec, server


@dataclass
class ViewSummary:
    """What ``view_recording`` did; ``stream`` is the still-open stream when serving."""

    frames: int
    seconds: float
    notes: list[str]
    stream: rr.RecordingStream | None = None
    logged: int | None = None  # frames logged (fewer than ``frames`` with ``every`` > 1)
    server: StartedServer | None = None

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


def parse_frame_range(text: str | None) -> slice:
    """``A:B`` (B exclusive, either side optional) or ``N`` -> slice over frame indices."""
    if text is None:
        return slice(None)
    try:
        if ":" not in text:
            n = int(text)
            return slice(n, n + 1)
        a, b = text.split(":", 1)
        return slice(int(a) if a else None, int(b) if b else None)
    except ValueError:
        raise InputError(f"--frames {text!r}: expected A:B, A:, :B or N") from None


def select_frames(frames: list[int], selection: slice) -> list[int]:
    lo = selection.start if selection.start is not None else -(1 << 62)
    hi = selection.stop if selection.stop is not None else 1 << 62
    return [f for f in frames if lo <= f < hi]


def view_recording(
    path: str | Path,
    sink: Sink,
    frames: slice = slice(None),
    config: ViewerConfig | None = None,
) -> ViewSummary:
    """Stream a recording into rerun, frame by frame.

    Args:
        path: the MCAP recording.
        sink: where the rerun data goes.
        frames: frame indices to show (slice over indices, stop exclusive).
        config: what to log.

    Raises:
        RecordingError: the file is missing, not an MCAP or corrupt.
    """
    t0 = time.perf_counter()
    with Recording.open(path) as recording:
        available = set(recording.channels)
        declared = declared_views()
        selected = select_frames(recording.frames, frames)
        config = config or ViewerConfig()
        first_stamp = recording.stamp_of(selected[0]) if selected else None
        blueprint = blueprint_for(available, declared, initial_timeline(config, first_stamp))
        rec, server = open_stream(sink, blueprint, f"inseg-log:{Path(path).name}", live=False)
        logger = FrameLogger(rec, available, config, declared)
        notes = missing_notes(available)
        if not selected:
            notes.append(f"no frames in the selected range of {Path(path).name}")
        logger.begin(notes)
        last = selected[-1] if selected else None
        for frame, stamp, group in recording.iter_frames(logger.topics(), frames=selected):
            logger.log_frame(
                frame, stamp, {t: m.message for t, m in group.items()}, last=frame == last
            )
        if not selected:
            rec.log(bp.NOTES, rr.TextLog(notes[-1], level="WARN"), static=True)
        rec.flush()
        if server is None:
            rec.disconnect()
    return ViewSummary(
        frames=len(selected),
        logged=logger.frames_logged,
        seconds=time.perf_counter() - t0,
        notes=notes,
        stream=rec if server is not None else None,
        server=server,
    )


class LiveViewer:
    """The recorder's ``on_frame`` callback that shows each processed frame in rerun.

    The blueprint and the notes on missing channels follow from the first frame's topics.
    """

    def __init__(self, sink: Sink, config: ViewerConfig | None = None) -> None:
        self.sink = sink
        self.config = config or ViewerConfig()
        self.logger: FrameLogger | None = None
        self.server: StartedServer | None = None
        if sink.serve is not None:  # a taken port fails now, before the recording starts
            resolve_port(sink.serve)

    def __call__(self, frame: Any, inputs: Mapping[str, Any], result: Any) -> None:
        messages: dict[str, Any] = dict(inputs)
        if result is not None:
            messages.update(result.outputs())
            messages.update(result.timing_messages())
        if self.logger is None:
            available = set(messages)
            declared = declared_views()
            timeline = initial_timeline(self.config, frame.stamp_ns)
            blueprint = blueprint_for(available, declared, timeline)
            rec, self.server = open_stream(
                self.sink, blueprint, f"inseg-log-live:{time.time_ns()}", True
            )
            self.logger = FrameLogger(rec, available, self.config, declared)
            self.logger.begin(missing_notes(available))
        self.logger.log_frame(frame.index, frame.stamp_ns, messages)

    def finish(self) -> None:
        """Log the final map and flush everything to the sink (a server keeps serving)."""
        if self.logger is not None:
            self.logger.log_map()
            self.logger.rec.flush()

    def close(self, keep_serving: bool = False) -> None:
        """``finish``, then disconnect the stream.

        With ``keep_serving`` a gRPC server first serves on until Ctrl-C or SIGTERM. rerun 0.41
        stops the server at the disconnect only once no viewer is connected; the CLI exits right
        after, which closes it (and releases the port) in every case.
        """
        if self.logger is not None:
            self.finish()
            if keep_serving and self.server is not None:
                wait_for_stop(
                    f"recording finished; still serving {self.server.url} until Ctrl-C (or SIGTERM)"
                )
            self.logger.rec.disconnect()
            self.logger = None


def make_live_viewer(
    target: str | Path, config: ViewerConfig | None = None, serve: ServeOptions | None = None
) -> LiveViewer:
    """A ``Recorder(on_frame=...)`` callback: ``target`` is ``spawn``, ``serve`` or an .rrd path.

    ``serve`` says where a ``serve`` target listens (default: 127.0.0.1, port 9876 when free).
    Call ``close()`` after the recording to flush the final map.
    """
    text = str(target)
    if text == "spawn":
        return LiveViewer(Sink(spawn=True), config)
    if text == "serve":
        return LiveViewer(Sink(serve=serve or ServeOptions()), config)
    return LiveViewer(Sink(save=Path(text)), config)
