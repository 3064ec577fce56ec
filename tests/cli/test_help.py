"""Every command's --help: the value each option takes is named (N, PATH, DIR, ...), never a bare type such as
<int> or <str>; `rig --version` prints the installed version."""

from __future__ import annotations

import re

import typer
from typer.testing import CliRunner

from rigctl.main import app

BARE_TYPES = re.compile(r"<(int|float|str|bool|path|text|integer)>", re.IGNORECASE)


def every_command(command: object, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    found = [path]
    if hasattr(command, "commands"):  # a group (typer's own click)
        for name, child in command.commands.items():
            found += every_command(child, (*path, name))
    return found


def test_every_help_names_the_values_it_takes() -> None:
    runner = CliRunner()
    commands = every_command(typer.main.get_command(app))
    assert len(commands) > 30
    bare = {}
    for path in commands:
        result = runner.invoke(app, [*path, "--help"], terminal_width=120)
        assert result.exit_code == 0, (path, result.output)
        found = sorted(set(BARE_TYPES.findall(result.output)))
        if found:
            bare[" ".join(path) or "rig"] = found
    assert bare == {}


def test_version() -> None:
    from importlib.metadata import version

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"rig (lightfield-rig) {version('lightfield-rig')}"
