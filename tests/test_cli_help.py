"""Every command's --help ends with one example that parses (the cheap ones also run, from a
folder holding runs/demo.mcap); ``inseg-log`` alone lists the commands a new user needs first."""

from __future__ import annotations

import shlex
import shutil
from pathlib import Path

import pytest

from inseg_log import cli

from conftest import ROOT

GOLDEN = ROOT / "tests" / "goldens" / "pipeline.mcap"
CHEAP = ("info", "check", "recover", "diff", "layout")


def _subcommands() -> dict[str, object]:
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    return dict(sub.choices)


def _example_lines(help_text: str, name: str) -> list[str]:
    """The ``inseg-log NAME ...`` lines after the help's "example" heading (comments cut;
    lines with a ``...`` placeholder are not runnable as written and are left out)."""
    _, heading, tail = help_text.partition("\nexample")
    assert heading, f"{name} --help has no example"
    lines = [ln.strip() for ln in tail.splitlines()]
    return [
        " ".join(shlex.split(ln, comments=True))
        for ln in lines
        if (ln + " ").startswith(f"inseg-log {name} ") and "..." not in ln
    ]


def test_every_command_help_ends_with_an_example_that_parses() -> None:
    commands = _subcommands()
    assert len(commands) >= 13
    for name, parser in commands.items():
        examples = _example_lines(parser.format_help(), name)
        assert examples, f"{name} --help has no runnable example line"
        for line in examples:
            args = cli.build_parser().parse_args(shlex.split(line)[1:])  # SystemExit on a typo
            assert args.command == name
    for name, line in cli.EXAMPLES.items():  # the table's own lines, shown or not
        assert cli.build_parser().parse_args(shlex.split(line)[1:]).command == name


def test_no_arguments_lists_the_first_commands(capsys) -> None:
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    firsts = [name for name, _ in cli.FIRST_COMMANDS]
    assert len(firsts) == 5 and set(firsts) <= set(_subcommands())
    for name in firsts:
        assert cli.EXAMPLES[name] in out
    assert "inseg-log --help" in out and "inseg-log COMMAND --help" in out


def test_cheap_examples_run_as_written(tmp_path: Path, monkeypatch, capsys) -> None:
    if not GOLDEN.is_file():
        pytest.skip("tests/goldens/pipeline.mcap is missing")
    (tmp_path / "runs").mkdir()
    shutil.copy(GOLDEN, tmp_path / "runs" / "demo.mcap")
    shutil.copy(GOLDEN, tmp_path / "runs" / "eta3.mcap")  # what the replay example writes
    monkeypatch.chdir(tmp_path)
    for name in CHEAP:
        code = cli.main(shlex.split(cli.EXAMPLES[name])[1:])
        err = capsys.readouterr().err
        assert code == 0, f"{cli.EXAMPLES[name]}: {err}"
    assert (tmp_path / "runs" / "demo-recovered.mcap").is_file()
    assert (tmp_path / "runs" / "layout.json").is_file()
