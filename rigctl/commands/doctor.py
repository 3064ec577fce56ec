"""`rig doctor`: is this machine ready to run the rig? Groups, udev rules, camera identities, USB topology and
bandwidth, the turntable's GRBL settings and the trigger link, each with its fix (the checks: rig.drivers.doctor).
`rig doctor --install-udev` installs the rig's udev rules."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from rigctl.options import JsonOption, RigOption, emit, run

InstallOption = Annotated[
    bool,
    typer.Option(
        "--install-udev",
        help="Install the rig's udev rules (70-rig.rules) into /etc/udev/rules.d (or --udev-dir), then run "
        "`udevadm control --reload` and `udevadm trigger`. Needs root.",
    ),
]
UdevDirOption = Annotated[
    Path | None,
    typer.Option(
        "--udev-dir",
        help="The udev rules folder to install into and check (default: /etc/udev/rules.d to install; the system's "
        "rules folders to check).",
        show_default=False,
        metavar="DIR",
    ),
]
UserOption = Annotated[
    str | None,
    typer.Option(
        "--user",
        help="Check this account's groups (default: you; under sudo, the one who ran sudo).",
        show_default=False,
        metavar="NAME",
    ),
]
StepsOption = Annotated[
    float | None,
    typer.Option(
        "--steps-per-degree",
        help="The table's motor steps x microsteps x gear ratio / 360, when you know it (checked against GRBL's $10x).",
        show_default=False,
        metavar="N",
    ),
]
TriggerPortOption = Annotated[
    str | None,
    typer.Option(
        "--trigger-port",
        help="Ping the trigger board on this serial device or URL (default: the rig config's trigger port, if any).",
        show_default=False,
        metavar="URL",
    ),
]


def _open_trigger(port: str) -> Any:
    from rig.drivers.trigger import TriggerBoard
    from rigctl.backends import register_emulators_if_needed

    register_emulators_if_needed(port)
    return TriggerBoard(port)


def _lines(title: str, checks: list[Any]) -> list[str]:
    lines = [title]
    for check in checks:
        lines.append(f"  {'ok  ' if check.ok else 'FAIL'}  {check.name}: {check.detail}")
        if not check.ok and check.fix:
            lines.append(f"        fix: {check.fix}")
    return lines


def _verdict(payload: dict[str, Any], as_json: bool, text: str, what: str) -> None:
    """Print the result; exit 1 naming the failed checks when some failed."""
    emit(payload, as_json, text)
    failed = [c["name"] for c in payload["checks"] if not c["ok"]]
    if failed:
        typer.echo(f"error: {what}: {len(failed)} check(s) failed: {', '.join(failed)}", err=True)
        raise typer.Exit(1)


def doctor(
    rig_file: RigOption = None,
    install_udev: InstallOption = False,
    udev_dir: UdevDirOption = None,
    user: UserOption = None,
    steps_per_degree: StepsOption = None,
    trigger_port: TriggerPortOption = None,
    as_json: JsonOption = False,
) -> None:
    """Check that this machine can run the rig (groups, udev rules, cameras, USB, turntable, trigger), each failed
    check with its fix; exit 1 when one fails. See docs/bring-up.md."""

    def body() -> None:
        from rig.drivers import doctor as checks_module

        if install_udev:
            steps = checks_module.install_udev_rules(udev_dir or checks_module.INSTALL_DIR)
            target = Path(udev_dir or checks_module.INSTALL_DIR) / checks_module.RULES_NAME
            payload = {
                "ok": all(s.ok for s in steps),
                "command": "install-udev",
                "rules": str(target),
                "checks": [s.to_json() for s in steps],
            }
            text = "\n".join(_lines(f"udev rules installed as {target}:", steps))
            _verdict(payload, as_json, text, "rig doctor --install-udev")
            return
        from rig.config import resolve_config
        from rigctl.backends import open_turntable

        config = resolve_config(rig_file)
        checks = checks_module.run_checks(
            config,
            open_turntable=open_turntable,
            open_trigger=_open_trigger,
            udev_dirs=[udev_dir] if udev_dir is not None else checks_module.RULES_DIRS,
            user=user,
            steps_per_degree=steps_per_degree,
            trigger_port=trigger_port,
        )
        passed = sum(c.ok for c in checks)
        payload = {
            "ok": passed == len(checks),
            "config": config.source,
            "backend": config.rig.backend,
            "checks": [c.to_json() for c in checks],
        }
        title = f"rig doctor: {config.rig.backend} rig {config.rig.name!r} ({config.source}): {passed} of "
        text = "\n".join(_lines(f"{title}{len(checks)} checks passed", checks))
        _verdict(payload, as_json, text, "rig doctor")

    run(as_json, body)


def register(app: typer.Typer) -> None:
    app.command("doctor")(doctor)
