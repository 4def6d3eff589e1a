"""inseg-log layout --foxglove: every topic and field it names exists in a fresh recording of the
whole pipeline; every view kind has a Foxglove panel; the CLI writes valid JSON once."""

from __future__ import annotations

import json
from pathlib import Path

from inseg_log.camera import SOURCE_CHANNELS
from inseg_log.replayer.reader import Recording
from inseg_log.replayer.viewer import VIEWS
from inseg_log.replayer.viewer_foxglove import FOXGLOVE_VIEWS, foxglove_layout, layout_topics
from inseg_log.stages.table import STAGE_TABLE

from conftest import run_cli


def test_every_view_kind_has_a_foxglove_panel() -> None:
    assert set(FOXGLOVE_VIEWS) == set(VIEWS)


def test_layout_names_only_topics_and_fields_of_a_fresh_recording(demo_recording: Path) -> None:
    layout = foxglove_layout()
    named = layout_topics(layout)
    with Recording.open(demo_recording) as rec:
        available = set(rec.channels)
        assert named <= available, sorted(named - available)
        # Plotted fields exist in the recorded messages.
        for panel in layout["configById"].values():
            for path in panel.get("paths", ()):
                topic, field = path["value"].split(".", 1)
                msg = next(rec.messages([topic])).message
                assert field in msg.DESCRIPTOR.fields_by_name, path["value"]
    # The views of the blueprint: every declared image channel and pose, every stage's time.
    images = {
        p["imageMode"]["imageTopic"]
        for p in layout["configById"].values()
        if "imageTopic" in (p.get("imageMode") or {})
    }
    declared = {c.topic: c.view for c in SOURCE_CHANNELS if c.view}
    for stage in STAGE_TABLE:
        declared |= {c.topic: c.view for c in stage.outputs if c.view}
    expected_images = {t for t, v in declared.items() if FOXGLOVE_VIEWS[v].panel == "image"}
    assert images == expected_images
    for must in (
        "/camera/color",
        "/camera/depth",
        "/merge/segments",
        "/cluster/image",
        "/unet/prediction",
        "/entropy/image",
    ):
        assert must in images
    assert {f"/timing/{s.name}" for s in STAGE_TABLE} <= named
    assert "/slam/pose" in layout["configById"]["3D!map_and_camera"]["topics"]


def test_cli_writes_once(tmp_path: Path) -> None:
    out = tmp_path / "inseg.json"
    result = run_cli("layout", "--foxglove", str(out))
    assert result.returncode == 0, result.stderr
    data = json.loads(out.read_text())
    assert set(data) >= {"configById", "layout"}
    again = run_cli("layout", "--foxglove", str(out))
    assert again.returncode == 2 and "--force" in again.stderr
