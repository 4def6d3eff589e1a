"""A Foxglove layout (JSON) with the views of the rerun blueprint, generated from the stage table.

Every channel of the source and of the stage table that declares a ``view`` kind gets the Foxglove
panel of that kind (``FOXGLOVE_VIEWS``: one row per kind of ``viewer.VIEWS``, checked by a test so a
new kind cannot be forgotten); the stage times come from the stage names (``/timing/<stage>``).
Nothing is listed by hand, so the layout follows the pipeline as stages are added.

What Foxglove shows, from the MCAP as recorded: the 2D images (colour, depth, superpixels, 2D
segments, rendered labels R, U-Net prediction, entropy, clusters, ground truth), the camera poses
(``foxglove.FrameTransform``: estimated and ground-truth camera frames) and the image in a 3D panel,
and the time series (stage times, SLAM tracking, counts, feature memory). The labelled point map of
the rerun view is computed by the viewer, not recorded: ``inseg-log export --ply`` gives it.

    layout = foxglove_layout()            # dict, JSON-serialisable
    write_layout(layout, "inseg.json")    # Foxglove: Layouts -> Import from file
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from inseg_log.camera import CALIBRATION
from inseg_log.replayer.viewer import PANELS, declared_views

#: Foxglove's world and camera frame ids, as written by ``camera.pose_message``.
WORLD_FRAME_ID = "world"


@dataclass(frozen=True)
class FoxgloveView:
    """How a view kind appears in Foxglove.

    Attributes:
        panel: "image" (an Image panel of the topic), "pose" (a frame in the 3D panel),
            "plot" (message fields plotted in the plot group ``group``) or "" (not shown).
        fields: for plots, the message fields plotted (Foxglove message-path syntax).
        group: for plots, the plot panel's title.
        color_map: for single-channel images, Foxglove's colour map ("turbo", "rainbow").
    """

    panel: str
    fields: tuple[str, ...] = ()
    group: str = ""
    color_map: str = ""


#: View kind (``Channel.view``, the keys of ``viewer.VIEWS``) -> its Foxglove panel.
FOXGLOVE_VIEWS: dict[str, FoxgloveView] = {
    "color": FoxgloveView("image"),
    "depth": FoxgloveView("image", color_map="turbo"),
    "class_image": FoxgloveView("image", color_map="rainbow"),
    "segment_image": FoxgloveView("image", color_map="rainbow"),
    "segments": FoxgloveView("image", color_map="rainbow"),
    "rendered_labels": FoxgloveView("image", color_map="rainbow"),
    "cluster_image": FoxgloveView("image", color_map="rainbow"),
    "superpixels": FoxgloveView("image", color_map="rainbow"),
    "heatmap": FoxgloveView("image", color_map="turbo"),
    "camera_pose": FoxgloveView("pose"),
    "gt_pose": FoxgloveView("pose"),
    "slam_status": FoxgloveView("plot", ("fitness", "inlier_rmse"), "SLAM tracking"),
    "timing": FoxgloveView("plot", ("wall_ms",), "Stage time (ms)"),
    "feature_memory": FoxgloveView(
        "plot", ("table_bytes", "baseline_bytes"), "Feature memory (bytes)"
    ),
    "clusters": FoxgloveView("plot", ("n_clusters",), "Counts"),
    "segment_labels": FoxgloveView("plot", ("n_elements",), "Counts"),
}


def stage_names() -> list[str]:
    """Names of the stages of the loaded stage table, in its order."""
    try:
        from inseg_log.stages.table import STAGE_TABLE
    except ImportError:  # a stage module being written elsewhere may not import yet
        return []
    return [stage.name for stage in STAGE_TABLE]


def viewed_topics(
    declared: Mapping[str, str] | None = None, stages: Iterable[str] | None = None
) -> dict[str, str]:
    """Topic -> view kind: the declared channels' and ``/timing/<stage>`` for every stage."""
    topics = dict(declared_views() if declared is None else declared)
    for name in stage_names() if stages is None else stages:
        topics[f"/timing/{name}"] = "timing"
    return topics


def _image_order(topic: str) -> tuple[int, str]:
    order = [p[0] for p in PANELS]
    return (order.index(topic), topic) if topic in order else (len(order), topic)


def _split(items: list[Any], direction: str) -> Any:
    """A balanced Foxglove mosaic tree of panel ids (``first``/``second`` splits)."""
    if len(items) == 1:
        return items[0]
    half = len(items) // 2
    return {
        "first": _split(items[:half], direction),
        "second": _split(items[half:], direction),
        "direction": direction,
        "splitPercentage": 100.0 * half / len(items),
    }


def _grid(ids: list[str], columns: int) -> Any:
    rows = [_split(ids[i : i + columns], "row") for i in range(0, len(ids), columns)]
    return _split(rows, "column")


def _panel_id(kind: str, name: str) -> str:
    slug = "".join(c if c.isalnum() else "_" for c in name.strip("/"))
    return f"{kind}!{slug}"


def foxglove_layout(topics: Mapping[str, str] | None = None, grid_columns: int = 3) -> dict:
    """The layout: 3D panel and plots on the left, the image grid on the right.

    Args:
        topics: topic -> view kind (default: ``viewed_topics()``, from the stage table).
        grid_columns: columns of the image grid.

    Raises:
        KeyError: a view kind without a ``FOXGLOVE_VIEWS`` row.
    """
    topics = viewed_topics() if topics is None else dict(topics)
    config: dict[str, Any] = {}
    images, poses = [], []
    plots: dict[str, list[dict[str, Any]]] = {}
    titles = {p[0]: p[1] for p in PANELS}
    for topic in sorted(topics):
        view = FOXGLOVE_VIEWS[topics[topic]]
        if view.panel == "image":
            images.append(topic)
        elif view.panel == "pose":
            poses.append(topic)
        elif view.panel == "plot":
            for field in view.fields:
                plots.setdefault(view.group, []).append(
                    {
                        "value": f"{topic}.{field}",
                        "enabled": True,
                        "timestampMethod": "receiveTime",
                        "label": f"{topic.removeprefix('/timing/')} {field}"
                        if view.group.startswith("Stage")
                        else f"{topic} {field}",
                    }
                )
    image_ids = []
    for topic in sorted(images, key=_image_order):
        pid = _panel_id("Image", topic)
        image_ids.append(pid)
        mode: dict[str, Any] = {"imageTopic": topic, "calibrationTopic": CALIBRATION}
        color_map = FOXGLOVE_VIEWS[topics[topic]].color_map
        if color_map:
            mode |= {"colorMode": "colormap", "colorMap": color_map}
        config[pid] = {
            "title": titles.get(topic, topic),
            "imageMode": mode,
            "topics": {},
            "layers": {},
            "scene": {},
            "transforms": {},
        }
    three_d = "3D!map_and_camera"
    config[three_d] = {
        "title": "Camera poses and image",
        "followTf": WORLD_FRAME_ID,
        "followMode": "follow-none",
        "scene": {},
        "transforms": {},
        "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "position": [0, 0, 0]}},
        "topics": {t: {"visible": True} for t in poses}
        | {"/camera/color": {"visible": True, "cameraInfoTopic": CALIBRATION}},
        "imageMode": {},
    }
    plot_ids = []
    for group, paths in plots.items():
        pid = _panel_id("Plot", group)
        plot_ids.append(pid)
        config[pid] = {
            "title": group,
            "paths": paths,
            "showLegend": True,
            "legendDisplay": "floating",
            "isSynced": True,
            "xAxisVal": "timestamp",
        }
    left = (
        three_d
        if not plot_ids
        else {
            "first": three_d,
            "second": _split(plot_ids, "row"),
            "direction": "column",
            "splitPercentage": 60,
        }
    )
    layout: Any = left
    if image_ids:
        layout = {
            "first": left,
            "second": _grid(image_ids, grid_columns),
            "direction": "row",
            "splitPercentage": 50,
        }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": layout,
    }


def layout_topics(layout: Mapping[str, Any]) -> set[str]:
    """Every topic a layout names (image, calibration, 3D and plot topics)."""
    names: set[str] = set()
    for panel in layout["configById"].values():
        mode = panel.get("imageMode") or {}
        names |= {mode[k] for k in ("imageTopic", "calibrationTopic") if k in mode}
        names |= set(panel.get("topics") or {})
        names |= {t.get("cameraInfoTopic") for t in (panel.get("topics") or {}).values()} - {None}
        names |= {path["value"].split(".", 1)[0] for path in panel.get("paths", ())}
    return names


def write_layout(layout: Mapping[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(layout, indent=2, sort_keys=True) + "\n")
