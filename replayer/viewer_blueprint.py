"""The default rerun layout of a recording: 3D map and camera, the 2D images, the time series.

Entity paths live here so the viewer and its blueprint agree on them:

    world/camera                       Transform3D, current camera-to-world pose
    world/camera/image                 Pinhole (calibration)
    world/camera/image/rgb             Image, color
    world/camera/image/depth           DepthImage
    world/camera/image/classes/<topic> SegmentationImage, class ids (paper colours)
    world/camera/image/ids/<topic>     SegmentationImage, segment / cluster ids (stable palette)
    world/camera/image/overlay/<topic> SegmentationImage, superpixel boundaries over color
    world/camera/image/heat/<topic>    Image, colour-mapped heat map (entropy)
    world/trajectory/estimated         LineStrips3D of the estimated poses
    world/trajectory/ground_truth      LineStrips3D of the ground-truth poses
    world/map/segment|cluster|class/b<i>_<j>_<k>
                                       Points3D, the labelled map in three colourings, 1 m blocks
    world/map/centroids                Points3D, one text label per cluster (or per segment)
    plots/timing/<stage>, plots/timing/total, plots/rate/hz, plots/counts/*, plots/memory/*,
    plots/slam/*                       Scalars
    notes                              TextLog (missing channels, tracking failures)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import rerun.blueprint as rrb

WORLD = "world"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
RGB = "world/camera/image/rgb"
DEPTH = "world/camera/image/depth"
CLASSES = "world/camera/image/classes"
IDS = "world/camera/image/ids"
OVERLAY = "world/camera/image/overlay"
HEAT = "world/camera/image/heat"
TRAJECTORY = "world/trajectory/estimated"
GT_TRAJECTORY = "world/trajectory/ground_truth"
MAP_SEGMENT = "world/map/segment"
MAP_CLUSTER = "world/map/cluster"
MAP_CLASS = "world/map/class"
CENTROIDS = "world/map/centroids"
TIMING = "plots/timing"
RATE = "plots/rate"
COUNTS = "plots/counts"
MEMORY = "plots/memory"
SLAM = "plots/slam"
NOTES = "notes"


@dataclass(frozen=True)
class ImagePanel:
    """One 2D view: a title and the entities it overlays (drawn in this order)."""

    title: str
    entities: tuple[str, ...]


MAP_COLOURINGS = {"segment": MAP_SEGMENT, "cluster": MAP_CLUSTER, "class": MAP_CLASS}


def spatial_3d_view(map_colouring: str = "segment") -> rrb.Spatial3DView:
    """The map, trajectories and current camera; the map shows one colouring, the other two are
    hidden (toggle them in the viewer's blueprint panel)."""
    if map_colouring not in MAP_COLOURINGS:
        raise ValueError(f"map colouring {map_colouring!r} is not one of {list(MAP_COLOURINGS)}")
    return rrb.Spatial3DView(
        origin=WORLD,
        name="Map and camera",
        contents=["+ $origin/**", f"- /{IMAGE}/**", f"+ /{IMAGE}", f"+ /{RGB}"],
        overrides={
            f"/{entity}": rrb.EntityBehavior(visible=False)
            for name, entity in MAP_COLOURINGS.items()
            if name != map_colouring
        },
    )


def image_view(panel: ImagePanel) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(
        origin=IMAGE, name=panel.title, contents=[f"+ /{e}" for e in panel.entities]
    )


def build_blueprint(
    panels: Sequence[ImagePanel],
    map_colouring: str = "segment",
    grid_columns: int = 3,
    timeline: str | None = None,
) -> rrb.Blueprint:
    """The default layout: 3D view and time series on the left, the image grid on the right.

    Args:
        panels: the 2D views in display order (a view whose entities never get data stays
            empty; the viewer logs a note saying why).
        map_colouring: the map colouring visible at first: "segment", "cluster" or "class".
        grid_columns: columns of the image grid.
        timeline: the timeline the time panel shows first ("frame", "source_time"; None: rerun's
            choice).
    """
    series = rrb.Horizontal(
        rrb.TimeSeriesView(origin=TIMING, name="Stage time (ms)"),
        rrb.TimeSeriesView(origin=RATE, name="Rate (Hz)"),
        rrb.TimeSeriesView(origin=COUNTS, name="Counts"),
        rrb.TimeSeriesView(origin=MEMORY, name="Feature memory (KiB)"),
    )
    side = rrb.Tabs(
        rrb.TextLogView(origin=NOTES, name="Notes"),
        rrb.TimeSeriesView(origin=SLAM, name="SLAM tracking"),
    )
    layout = rrb.Horizontal(
        rrb.Vertical(spatial_3d_view(map_colouring), series, row_shares=[3, 2]),
        rrb.Vertical(
            rrb.Grid(*(image_view(p) for p in panels), grid_columns=grid_columns),
            side,
            row_shares=[4, 1],
        ),
        column_shares=[1, 1],
    )
    if timeline is None:
        return rrb.Blueprint(layout, collapse_panels=False)
    return rrb.Blueprint(layout, rrb.TimePanel(timeline=timeline), collapse_panels=False)
