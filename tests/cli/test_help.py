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


def test_log_file_and_verbosity(tmp_path, monkeypatch) -> None:
    from tests.rig_command import run_rig

    (tmp_path / "rig.toml").write_text("[rig]\nrows = 2\ncols = 2\n[cameras]\nwidth = 96\nheight = 72\n")
    env = {**__import__("os").environ, "RIG_DAEMON": "off"}
    run_rig("-v", "--log-file", "rig.log", "capture", "-s", "2", "--rig", "rig.toml", cwd=tmp_path, env=env)
    logged = (tmp_path / "rig.log").read_text()
    assert "INFO capture.runner: start: capturing one light field" in logged and "frameset 0 exposed" in logged
    bad = run_rig("--log-file", str(tmp_path / "missing" / "x.log"), "probe", cwd=tmp_path, env=env, check=False)
    assert bad.returncode == 1 and "--log-file" in bad.stderr and "Traceback" not in bad.stderr
