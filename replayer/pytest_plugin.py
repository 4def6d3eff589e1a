"""pytest plugin: golden-recording regression tests for stages.

Installed as the ``pytest11`` entry point ``inseg_log_goldens``, so any project that installs
inseg-log gets the fixture::

    @pytest.mark.parametrize("stage", [cls.name for cls in STAGE_TABLE])
    def test_stage_matches_golden(golden_replay, stage):
        golden_replay("pipeline", stage)

``golden_replay(name, stage)`` replays ``<golden dir>/<name>.mcap`` from ``stage`` into a
temporary file and fails with the diff report when any message diverges (bit-exact by default;
``rtol``/``atol`` loosen float comparisons, ``tol`` takes ``diff --tol`` specs such as
``"/merge/segments=partition"``, so a refactor that renumbers segments but keeps the partition
passes). ``pytest --update-goldens`` first rewrites each golden
once per session by re-running its full pipeline from its camera channels with the current code
(``replay --from`` the table's first stage), keeping the golden's config.

Options: ``--update-goldens``; ini ``inseg_golden_dir`` (default ``tests/goldens``, relative to
the rootdir).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from inseg_log.replayer.diff import DiffOptions, DiffReport, diff_recordings, parse_tolerance
from inseg_log.replayer.replay import FrameRange, replay
from inseg_log.stage import Stage

_UPDATED = pytest.StashKey[set[Path]]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("inseg-log", "inseg-log golden recordings")
    group.addoption(
        "--update-goldens",
        action="store_true",
        default=False,
        help="re-run the golden recordings' pipelines with the current code and rewrite them",
    )
    parser.addini(
        "inseg_golden_dir",
        "folder of golden recordings, relative to the rootdir",
        default="tests/goldens",
    )


def golden_dir(config: pytest.Config) -> Path:
    """The configured golden folder (absolute)."""
    folder = Path(str(config.getini("inseg_golden_dir")) or "tests/goldens")
    return folder if folder.is_absolute() else Path(config.rootpath) / folder


def _table(stage_classes: Sequence[type[Stage]] | None) -> tuple[type[Stage], ...]:
    if stage_classes is None:
        from inseg_log.stages.table import STAGE_TABLE

        stage_classes = STAGE_TABLE
    return tuple(stage_classes)


def update_golden(
    path: Path,
    stage_classes: Sequence[type[Stage]] | None = None,
    overrides: Sequence[str] = (),
) -> Path:
    """Rewrite the golden ``path`` by re-running its whole pipeline from its camera channels.

    The new file is written next to it and moved over it only when complete.
    """
    table = _table(stage_classes)
    if not table:
        raise ValueError("the stage table is empty: nothing to re-run")
    fresh = path.with_name(path.stem + ".updating.mcap")
    fresh.unlink(missing_ok=True)
    replay(
        path,
        fresh,
        table[0].name,
        overrides=overrides,
        stage_classes=table,
        command=f"pytest --update-goldens ({path.name})",
    )
    os.replace(fresh, path)
    return path


class GoldenReplay:
    """The ``golden_replay`` fixture's callable."""

    def __init__(self, config: pytest.Config, tmp_path: Path) -> None:
        self._config = config
        self._tmp = tmp_path
        self.folder = golden_dir(config)
        self.updating = bool(config.getoption("--update-goldens"))

    def path(self, name: str) -> Path:
        return self.folder / (name if name.endswith(".mcap") else f"{name}.mcap")

    def __call__(
        self,
        name: str,
        stage: str,
        *,
        frames: FrameRange | str | None = None,
        overrides: Sequence[str] = (),
        rtol: float = 0.0,
        atol: float = 0.0,
        ignore: Sequence[str] = (),
        tol: Sequence[str] = (),
        stage_classes: Sequence[type[Stage]] | None = None,
    ) -> DiffReport:
        """Replay golden ``name`` from ``stage``; fail the test when anything diverges.

        Args:
            name: file name under the golden folder (``.mcap`` optional).
            stage: the stage to replay from.
            frames: replay only these frames (restoring state from snapshots).
            overrides: config changes for the replay (also used when updating), e.g. paths.
            rtol, atol: float tolerance of the comparison (default bit-exact).
            ignore: extra ``TOPIC[.FIELD]`` patterns to leave out.
            tol: per-channel tolerances in ``inseg-log diff --tol`` form, e.g.
                ``["/cluster/image=partition:0.99", "/slam/pose=pose:0.001,0.1deg"]``
                (label images as partitions whatever their numbering, poses by their error).
            stage_classes: the stage table (default: the package's STAGE_TABLE).

        Returns the (equal) diff report.
        """
        golden = self.path(name)
        if not golden.is_file():
            pytest.fail(
                f"golden recording {golden} is missing (record it with `inseg-log record`; "
                "see docs/replay.md)",
                pytrace=False,
            )
        table = _table(stage_classes)
        if self.updating:
            done = self._config.stash.setdefault(_UPDATED, set())
            if golden not in done:
                update_golden(golden, table, overrides)
                done.add(golden)
        out = self._tmp / f"{golden.stem}-from-{stage}.mcap"
        replay(
            golden,
            out,
            stage,
            frames=frames,
            overrides=overrides,
            stage_classes=table,
            force=True,
            command=f"golden_replay({name!r}, {stage!r})",
        )
        range_ = FrameRange.parse(frames) if isinstance(frames, str) else frames
        options = DiffOptions(
            rtol=rtol,
            atol=atol,
            tolerances=dict(parse_tolerance(t) for t in tol),
            ignore=tuple(ignore),
            frames=range_,
        )
        report = diff_recordings(out, golden, options, stage_classes=table)
        if not report.equal:
            pytest.fail(
                f"replay of golden {golden.name} from stage {stage} diverges "
                "(if the change is intended: pytest --update-goldens)\n" + report.format_text(),
                pytrace=False,
            )
        return report


@pytest.fixture
def golden_replay(request: pytest.FixtureRequest, tmp_path: Path) -> Any:
    """Callable ``golden_replay(name, stage, ...)``: see ``GoldenReplay.__call__``."""
    return GoldenReplay(request.config, tmp_path)
