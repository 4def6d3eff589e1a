"""Configuration: the paper's constants as defaults, files, overrides, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from inseg_log.config import PipelineConfig, build_config
from inseg_log.errors import ConfigError


def test_defaults_are_the_papers_constants() -> None:
    c = PipelineConfig()
    assert (c.merge.sigma_lambda, c.merge.sigma_phi) == (7.0, 0.8)
    # Clustering constants are calibrated on training rooms instead (docs/results.md; the
    # paper's eq. 11 is tested in tests/test_mcl.py).
    assert (c.slic.alpha, c.slic.beta, c.slic.n_superpixels) == (110.0, 0.5, 250)
    assert (c.camera.width, c.camera.height) == (320, 240)
    assert c.cluster.n_trained_classes == 9 and c.features.cnn_dim == 64
    assert c.features.geo_dim == 75 and c.good.bins == 5


def test_files_then_overrides(tmp_path: Path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text("seed = 4\n[cluster]\neta = 3.5\n[slic]\nuse_color = false\n")
    c = build_config(path=toml, overrides=["cluster.eta=2", "slam.icp_iterations=[3, 2, 1]"])
    assert c.seed == 4 and c.cluster.eta == 2.0 and c.slic.use_color is False
    assert c.slam.icp_iterations == (3, 2, 1)
    yml = tmp_path / "c.yaml"
    yml.write_text("cluster:\n  mode: geo_only\n")
    assert build_config(path=yml).cluster.mode == "geo_only"


@pytest.mark.parametrize("overrides, match", [
    (["cluster.eta=abc"], "cluster.eta: Input should be a valid number"),
    (["cluster.eta=-1"], "cluster.eta"),
    (["cluster.mode=best"], "cluster.mode"),
    (["slic.nope=1"], "slic.nope: Extra inputs are not permitted"),
    (["nope.x=1"], "unknown section 'nope'"),
    (["cluster.eta"], "expected stage.param=value"),
    (["seed.x=1"], "'seed' is not a section"),
])
def test_bad_overrides_name_the_field(overrides: list[str], match: str) -> None:
    with pytest.raises(ConfigError) as info:
        build_config(overrides=overrides)
    message = str(info.value)
    assert match in message and "\n" not in message


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        build_config(path=tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[cluster\n")
    with pytest.raises(ConfigError, match="cannot read"):
        build_config(path=bad)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="cannot read"):
        build_config(path=binary)
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        build_config(path=listy)


def test_depth_only_preset_through_the_cli_options() -> None:
    import argparse

    from inseg_log.commands.common import add_config_options, config_from_args, preset_names

    assert "depth-only" in preset_names()
    parser = argparse.ArgumentParser()
    add_config_options(parser)
    args = parser.parse_args(["--preset", "depth-only", "--set", "slic.beta=3.0"])
    c = config_from_args(args)
    assert c.slic.use_color is False and c.merge.use_color is False
    assert c.slic.beta == 3.0  # --set wins over the preset
