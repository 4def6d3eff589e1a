"""Data folders inside inseg_log (no __init__.py) are listed as packages with package data, so
setuptools ships them without its "importable package absent from packages" warnings."""

from __future__ import annotations

import fnmatch
import tomllib

from conftest import ROOT


def test_data_folders_are_listed_with_their_files() -> None:
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed, data = set(setuptools["packages"]), setuptools["package-data"]
    folders = [
        d
        for d in (ROOT / "inseg_log").rglob("*")
        if d.is_dir()
        and d.name != "__pycache__"
        and not (d / "__init__.py").exists()
        and any(f.is_file() for f in d.iterdir())
    ]
    assert folders, "expected inseg_log/assets and inseg_log/presets"
    for folder in folders:
        name = ".".join(["inseg_log", *folder.relative_to(ROOT / "inseg_log").parts])
        assert name in listed, f"{name} missing from [tool.setuptools] packages"
        patterns = data.get(name, [])
        for f in folder.iterdir():
            if f.is_file():
                assert any(fnmatch.fnmatch(f.name, p) for p in patterns), f"{f} not shipped"
