"""Pipeline configuration: one pydantic model per stage, the paper's constants as defaults.

A config is built from defaults, optionally a TOML or YAML file, then ``--set stage.param=value``
overrides, and is validated once. Errors name the field and the reason in one line.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, Field, ValidationError

from inseg_log.config_model import StrictModel
from inseg_log.errors import ConfigError

__all__ = ["PipelineConfig", "StrictModel", "build_config", "pipeline_config_model"]


#: Processing resolutions the kernels support (the SLIC grid, U-Net strides and the label map's
#: ray casting are sized for camera images; 100000 px wide exhausts memory inside numba).
MIN_SIDE, MAX_SIDE = 16, 2048


class CameraConfig(StrictModel):
    """How source frames are brought to the processing resolution and encoded."""

    width: int = Field(
        320,
        ge=MIN_SIDE,
        le=MAX_SIDE,
        description=f"processing width in pixels (the paper: 320; {MIN_SIDE}..{MAX_SIDE})",
    )
    height: int = Field(
        240,
        ge=MIN_SIDE,
        le=MAX_SIDE,
        description=f"processing height in pixels (the paper: 240; {MIN_SIDE}..{MAX_SIDE})",
    )
    depth_encoding: Literal["16UC1", "32FC1"] = Field(
        "16UC1",
        description="depth on the wire: 16UC1 millimetres (Kinect, RealSense) or 32FC1 metres",
    )


class RecorderConfig(StrictModel):
    """How recordings are written."""

    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_size: int = Field(
        4 * 1024 * 1024, ge=1024, le=1 << 30, description="MCAP chunk size in bytes"
    )
    snapshot_interval: int = Field(
        25,
        ge=0,
        le=1 << 20,
        description="write stateful stages' snapshots every N frames (0 = never)",
    )
    concurrent: bool = Field(
        True, description="run independent stages of a frame in parallel threads"
    )
    workers: int = Field(
        2,
        ge=1,
        le=64,
        description="threads for concurrent stages (2 on 2 cores: with a third, the OS shares "
        "the cores between the frames in flight and their ends bunch up; 2 with the critical "
        "path first gave a lower median and p90 on the 7-Scenes sample and a training room, "
        "docs/results.md)",
    )
    threads: int = Field(
        1,
        ge=1,
        le=256,
        description="OpenCV / BLAS / torch thread pools (fixed for repeatable runs; 1: the "
        "stages already run in parallel, and pools on 320x240 images cost more CPU than they "
        "save)",
    )
    schedule: Literal["table", "critical_path"] = Field(
        "critical_path",
        description="which ready stage of a frame a free worker runs first: 'table' = table "
        "order; 'critical_path' = the stage with the longest path of thread CPU still ahead "
        "of it (costs measured as the run goes). Only the timing changes, never an output",
    )
    frames_in_flight: int = Field(
        2,
        ge=1,
        le=8,
        description="frames processed at once: a stage starts the next frame once it has "
        "finished this one and its inputs are ready (1 = one frame at a time; outputs are "
        "the same)",
    )


class _PipelineConfigBase(StrictModel):
    seed: int = Field(
        0, ge=0, le=2**32 - 1, description="seed for every random choice the pipeline makes"
    )
    camera: CameraConfig = Field(default_factory=CameraConfig)
    recorder: RecorderConfig = Field(default_factory=RecorderConfig)


def pipeline_config_model(stage_classes: Iterable[Any]) -> type[_PipelineConfigBase]:
    """The config model of a stage table: the common sections plus one field per stage."""
    from pydantic import create_model

    fields = {
        cls.config_key: (cls.config_model, Field(default_factory=cls.config_model))
        for cls in stage_classes
    }
    return create_model(  # type: ignore[call-overload]
        "PipelineConfig",
        __base__=_PipelineConfigBase,
        __doc__="The whole pipeline's configuration; one sub-model per stage.",
        **fields,
    )


def _default_model() -> type[_PipelineConfigBase]:
    from inseg_log.stages.table import STAGE_TABLE

    return pipeline_config_model(STAGE_TABLE)


PipelineConfig = _default_model()


def format_validation_error(error: ValidationError, prefix: str = "", section: str = "") -> str:
    """One line naming the first invalid field and the reason (and the value, kept short: a
    whole section is never printed); ``section`` names the config section a model validated
    alone stands for (e.g. "cluster": the field reads cluster.eta)."""
    first = error.errors()[0]
    parts = ([section] if section else []) + [str(part) for part in first["loc"]]
    location = ".".join(parts) or "config"
    reason = first["msg"].removeprefix("Value error, ")
    value = first.get("input")
    if "input" in first and first["type"] not in ("missing",) and not isinstance(value, dict):
        text = repr(value)  # a whole section (a dict) is never printed
        reason += f" (got {text[:77] + '...' if len(text) > 80 else text})"
    more = f" (+{error.error_count() - 1} more)" if error.error_count() > 1 else ""
    return f"{prefix}invalid config: {location}: {reason}{more}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``stage.param=value`` into the key path and a YAML-typed value."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"invalid override {text!r}: expected stage.param=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.strip().split("."), value


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``stage.param=value`` set (unknown keys fail later)."""
    data = json.loads(json.dumps(data))
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for part in path[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                if part not in node:
                    raise ConfigError(f"invalid override {text!r}: unknown section {part!r}")
                raise ConfigError(f"invalid override {text!r}: {part!r} is not a section")
            node = child
        node[path[-1]] = value
    return data


def load_config_file(path: Path) -> dict[str, Any]:
    """Read a TOML (.toml) or YAML (.yaml/.yml) config file into a dict."""
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() == ".toml":
            return tomllib.loads(text)
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"cannot read config file {path}: {_yaml_reason(exc)}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as exc:
        if isinstance(exc, OSError):
            reason = exc.strerror or type(exc).__name__
        else:  # tomllib's message ends with "(at line L, column C)"
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"cannot read config file {path}: {reason}") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    return loaded


def _yaml_reason(exc: yaml.YAMLError) -> str:
    """A YAML error as "problem at line L, column C" (1-based, as editors count)."""
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    if mark is None:
        return problem
    return f"{problem} (at line {mark.line + 1}, column {mark.column + 1})"


#: Fields whose value is a window side in pixels centred on a pixel: odd (or 1 = off).
_ODD_SUFFIXES = ("_window", "_diameter")


def check_bounds(config: BaseModel) -> None:
    """Rules every stage's config obeys beyond its field types (ConfigError naming the field):
    every number finite, window sides odd, and each ``min_X``/``max_X`` (``X_min``/``X_max``)
    pair ordered."""
    problem = _first_problem(config, "")
    if problem:
        raise ConfigError(f"invalid config: {problem}")


def _first_problem(model: BaseModel, prefix: str) -> str | None:
    values = {name: getattr(model, name) for name in type(model).model_fields}
    for name, value in values.items():
        path = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            found = _first_problem(value, path + ".")
            if found:
                return found
            continue
        items = value if isinstance(value, list | tuple) else [value]
        for item in items:
            if isinstance(item, float) and not math.isfinite(item):
                return f"{path}: must be a finite number (got {item!r})"
        if (
            name.endswith(_ODD_SUFFIXES)
            and isinstance(value, int)
            and not isinstance(value, bool)
            and value > 1
            and value % 2 == 0
        ):
            return f"{path}: a window side must be odd (got {value})"
    for name, low in values.items():
        for high_name in _partner(name):
            high = values.get(high_name)
            if (
                isinstance(low, int | float)
                and isinstance(high, int | float)
                and not isinstance(low, bool)
                and low >= high
            ):
                return (
                    f"{prefix}{name}: must be below {prefix}{high_name} ({high}) (got {low})"
                )
    return None


def _partner(name: str) -> list[str]:
    if name.startswith("min_"):
        return ["max_" + name[4:]]
    if name.endswith("_min"):
        return [name[:-4] + "_max"]
    return []


def build_config(
    base: Mapping[str, Any] | None = None,
    path: Path | None = None,
    overrides: Iterable[str] = (),
    model: type[BaseModel] | None = None,
) -> Any:
    """Defaults, then ``base``, then the file at ``path``, then ``overrides``; validated.

    Returns a ``PipelineConfig``. Raises ConfigError with a one-line message.
    """
    model = model or PipelineConfig
    data: dict[str, Any] = model().model_dump(mode="json")
    for layer in (base or {}), (load_config_file(path) if path else {}):
        data = _deep_merge(data, layer)
    data = apply_overrides(data, overrides)
    try:
        config = model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc)) from None
    check_bounds(config)
    return config


def _deep_merge(base: dict[str, Any], layer: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in layer.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _changed_keys(a: Any, b: Any, prefix: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b)):
            out += _changed_keys(a.get(key), b.get(key), f"{prefix}.{key}")
        return out
    return [] if a == b or _same_file(a, b) else [prefix]


def keep_recorded_paths(recorded: Mapping[str, Any], config: BaseModel) -> BaseModel:
    """``config`` with every setting that names the same existing file as the ``recorded``
    config's setting spelled as recorded (e.g. a relative checkpoint path kept when an override
    gives it absolutely), so a replay's manifest does not pin this checkout's absolute paths."""
    new = config.model_dump(mode="json")
    changed = False

    def walk(old: Mapping[str, Any], cur: dict[str, Any]) -> None:
        nonlocal changed
        for key, value in cur.items():
            before = old.get(key)
            if isinstance(value, dict) and isinstance(before, Mapping):
                walk(before, value)
            elif before is not None and before != value and _same_file(before, value):
                cur[key] = before
                changed = True

    walk(recorded, new)
    return type(config).model_validate(new) if changed else config


def _same_file(a: Any, b: Any) -> bool:
    """Two path strings naming one existing file (e.g. a relative and an absolute checkpoint)."""
    if not (isinstance(a, str) and isinstance(b, str)):
        return False
    try:
        return Path(a).is_file() and Path(b).is_file() and Path(a).samefile(b)
    except OSError:
        return False


def refuse_unreplayed_changes(
    recorded: BaseModel, config: BaseModel, stage_classes: Iterable[Any], run: Iterable[str]
) -> None:
    """ConfigError when ``config`` changes a setting of a stage that a replay does not run
    (``run``: the stages it runs): the change would do nothing yet be written to the manifest.

    ``recorded``: the recording's own config (validated the same way, without overrides).
    """
    running = set(run)
    old, new = recorded.model_dump(mode="json"), config.model_dump(mode="json")
    changed: dict[str, list[str]] = {}
    for cls in stage_classes:
        if cls.name in running:
            continue
        keys = _changed_keys(old.get(cls.config_key), new.get(cls.config_key), cls.config_key)
        if keys:
            changed[cls.name] = keys
    if changed:
        names = list(changed)
        keys = [k for v in changed.values() for k in v]
        raise ConfigError(
            f"{', '.join(keys)} would change stage{'s' if len(names) > 1 else ''} "
            f"{', '.join(names)}, which this replay does not run: replay --from "
            f"{names[0]} (or earlier) to change {'them' if len(names) > 1 else 'it'}"
        )
