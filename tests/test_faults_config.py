"""Bad configuration is refused before anything runs, naming the field (and the value)."""

from __future__ import annotations

from pathlib import Path

import pytest

from inseg_log.config import build_config
from inseg_log.errors import ConfigError
from inseg_log.recorder.record import Recorder

from stages_for_tests import REPLAY_TABLE, TinySource, make_replay_config


@pytest.mark.parametrize(
    ("override", "field", "why"),
    [
        ("slic.geometry.normal_window=4", "slic.geometry.normal_window", "odd"),
        ("slic.geometry.bilateral_diameter=6", "slic.geometry.bilateral_diameter", "odd"),
        ("segmap.normal_window=4", "segmap.normal_window", "odd"),
        ("surface.depth_min=10", "surface.depth_min", "below surface.depth_max"),
        ("slic.geometry.min_depth=20", "slic.geometry.min_depth", "below"),
        ("camera.width=100000", "camera.width", "2048"),
        ("camera.height=0", "camera.height", "16"),
        ("cluster.eta=inf", "cluster.eta", "finite"),
        ("merge.sigma_lambda=.inf", "merge.sigma_lambda", "finite"),
        ("slam.icp_max_dist=[0.1, .nan, 0.04]", "slam.icp_max_dist", "finite"),
        ("surface.max_rel_jump=.nan", "surface.max_rel_jump", "finite"),
        ("seed=-1", "seed", "greater than or equal to 0"),
        ("recorder.chunk_size=10", "recorder.chunk_size", "1024"),
        ("recorder.workers=100000", "recorder.workers", "64"),
    ],
)
def test_out_of_bounds_values_name_the_field(override: str, field: str, why: str) -> None:
    with pytest.raises(ConfigError) as info:
        build_config(overrides=[override])
    message = str(info.value)
    assert "\n" not in message and f"{field}:" in message and why in message


def test_defaults_and_the_presets_pass_the_bounds() -> None:
    from inseg_log.commands.common import PRESETS

    build_config()
    for preset in PRESETS.glob("*.toml"):
        build_config(path=preset)


def test_parse_errors_name_line_and_column(tmp_path: Path) -> None:
    yaml_file = tmp_path / "bad.yaml"
    yaml_file.write_text("slic:\n  alpha: 1\n   beta: 2\n")
    with pytest.raises(ConfigError, match=r"line 3, column \d+"):
        build_config(path=yaml_file)
    toml_file = tmp_path / "bad.toml"
    toml_file.write_text("[slic]\nalpha = \n")
    with pytest.raises(ConfigError, match=r"line 2, column \d+"):
        build_config(path=toml_file)


def test_wrong_type_names_the_field_and_value_not_the_section(tmp_path: Path) -> None:
    config = tmp_path / "type.yaml"
    config.write_text('slic:\n  alpha: "abc"\n')
    with pytest.raises(ConfigError) as info:
        build_config(path=config)
    assert "slic.alpha" in str(info.value) and "'abc'" in str(info.value)
    with pytest.raises(ConfigError) as info:
        build_config(overrides=["slam.depth_min=5"])  # a whole-model check of the slam section
    assert "depth" in str(info.value) and "{" not in str(info.value)


def test_replay_refuses_settings_of_stages_it_does_not_run(tmp_path: Path) -> None:
    from inseg_log.replayer.replay import Replayer

    rec = tmp_path / "run.mcap"
    config = make_replay_config()
    Recorder(TinySource(3), config, rec, stage_classes=REPLAY_TABLE).run_all()
    with pytest.raises(ConfigError) as info:
        Replayer(
            rec, tmp_path / "out.mcap", "accum", stage_classes=REPLAY_TABLE,
            overrides=["colormean.delay_s=0.5"],
        )
    message = str(info.value)
    assert "colormean.delay_s" in message and "colormean" in message and "--from" in message
    assert not (tmp_path / "out.mcap").exists()
    # a setting of a replayed stage is fine
    Replayer(
        rec, tmp_path / "ok.mcap", "accum", stage_classes=REPLAY_TABLE,
        overrides=["accum.gain=2.0"],
    ).rec.close()
