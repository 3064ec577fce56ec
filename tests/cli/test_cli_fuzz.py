"""A table-driven fuzz of every `rig` command's arguments (issue 15, section 4): the typer app in rigctl.main is walked,
every command's every option and argument gets values of the right and the wrong kinds (huge and negative numbers,
NaN, inf, empty strings, unicode, paths that do not exist, a file where a directory is expected and the reverse),
one parameter at a time on top of a baseline that would run, in this process through typer's CliRunner.

A run fails on any exception other than a clean exit (what a user would see as a traceback), "Traceback" in the
output, an exit code other than 0/1/2/130, more than PER_CALL_S seconds, or (memory capped) a MemoryError. Nothing
real is touched: RIG_DAEMON=off, a temporary data root and a 2x2 sim rig at 96x72. `rig daemon` is run with its
server replaced by one that returns at once, so only its argument checks and start-up run.
"""

from __future__ import annotations

import json
import resource
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import typer.main
import typer.testing
from typer._click.core import Context
from typer.testing import CliRunner

from rigctl.main import app

RIG = """
[rig]
name = "fuzz"
rows = 2
cols = 2
[cameras]
width = 96
height = 72
[sim]
column_spacing_m = 0.12
row_spacing_m = 0.12
"""
PER_CALL_S = 30
MEMORY_CAP = 6 * 1024**3  # bytes of address space while fuzzing: a memory bomb is a MemoryError, not a dead machine
ALLOWED_EXIT = {0, 1, 2, 130}

INTS = ["0", "-1", "2", "99999999999999999999", "-99999999999999999999", "nan", "inf", "", "1.5", "٣", "0x10"]
FLOATS = ["0", "-1", "0.5", "nan", "inf", "-inf", "1e308", "-1e308", "5e-324", "", "x", "1e309"]
STRINGS = [
    "",
    " ",
    "💥",
    "-1",
    "0",
    "99999999999999999999",
    "nan",
    "inf",
    "x" * 4096,
    "auto",
    "r9c9",
    "r0c0",
    "0:360:0",
    "-1e308:1e308:1e305",
    "nan:1:1",
    "1-3000000",
    "3-1",
    "0x0",
    "1e308x1e308",
    "0,0;nan,inf",
    "../../../../etc/passwd",
    "tcp://",
    "grbl-emu://",
]
#: values tried for every Path parameter (placeholders filled per run): what does not exist, a file, an empty and a
#: non-empty directory, the empty string, unicode
PATHS = [
    "{missing}",
    "{file}",
    "{binary}",
    "{empty_dir}",
    "{full_dir}",
    "",
    "💥/nowhere",
    "{capture}",
    "{model}",
    "{lumigraph}",
]

#: per command: the baseline (positional arguments, options), placeholders filled per run; each would work or fail
#: cleanly, and quickly (a morph into a non-empty directory is refused after its values are checked)
BASELINES: dict[str, tuple[list[str], list[str]]] = {
    "capture": ([], ["--subject", "5"]),
    "probe": ([], []),
    "export": (["colmap", "{capture}"], ["--out", "{new}"]),
    "match": (["{image}"], ["--model", "{model}", "--out", "{new}"]),
    "morph": (
        ["{lumigraph}", "{lumigraph}"],
        ["--correspondences", "auto", "--out", "{full_dir}", "--stages", "2", "--poisson-depth", "5"],
    ),
    "daemon": ([], ["--port", "0"]),
    "captures list": ([], []),
    "captures show": (["{capture}"], []),
    "captures recover": (["{capture}"], []),
    "catalog rebuild": ([], []),
    "calibrate capture": ([], ["--poses", "3"]),
    "calibrate solve": (["{capture}"], []),
    "model build": ([], ["--subjects", "1,2,4", "--size", "32x24", "--out", "{new}", "--workers", "0"]),
    "render view": ([], ["--model", "{model}", "--out", "{new}.png", "--row", "0.5", "--col", "0.5"]),
    "render traversal": ([], ["--model", "{model}", "--out", "{new}", "--frames", "2"]),
    "lumigraph build": (["{sweep}"], ["--out", "{full_dir}"]),
    "lumigraph import": (["{missing}"], ["--out", "{new}"]),
    "lumigraph crop": (["{lumigraph}"], ["--out", "{full_dir}"]),
    "lumigraph render": (["{lumigraph}"], ["--out", "{new}.png", "--view", "{view}"]),
    "turntable home": ([], []),
    "turntable move": (["10"], []),
    "turntable status": ([], []),
    "turntable stop": ([], []),
    "turntable setup": ([], ["--port", "grbl-emu://"]),
    "doctor": ([], ["--udev-dir", "{empty_dir}"]),
}
#: Known failures still open (none: each one the fuzz found is fixed): commands whose --json result lacks "ok" ...
KNOWN_NO_OK: set[str] = set()
#: ... and (command, parameter) pairs ("*": any command) whose bad values still raise: the exception the run shows
KNOWN_RAISES: dict[tuple[str, str], str] = {}


def known(command: str, parameter: str | None, problem: str) -> bool:
    """Is `problem` one of KNOWN_RAISES?"""
    expected = KNOWN_RAISES.get((command, parameter)) or KNOWN_RAISES.get(("*", parameter))
    return expected is not None and problem.startswith(f"{expected}:")


#: parameters never fuzzed, and why
NOT_FUZZED = {
    ("calibrate capture", "guided"): "waits for the operator's keys",
    ("calibrate capture", "interval"): "guided only: takes framesets until the operator stops",
    ("doctor", "install_udev"): "installs udev rules into this machine's /etc and runs udevadm",
}


def walk_commands() -> Iterator[tuple[str, Any]]:
    """(command path, click command) of every leaf command of the rig app."""
    root = typer.main.get_command(app)

    def walk(command: Any, path: list[str], context: Context) -> Iterator[tuple[str, Any]]:
        if hasattr(command, "list_commands"):
            for name in command.list_commands(context):
                sub = command.get_command(context, name)
                yield from walk(sub, [*path, name], Context(sub, parent=context))
        else:
            yield " ".join(path), command

    yield from walk(root, [], Context(root))


def kind_of(parameter: Any) -> str:
    if getattr(parameter, "is_flag", False):
        return "flag"
    annotation = parameter.type_descriptor.annotation
    return {int: "int", float: "float", Path: "path", bool: "flag"}.get(annotation, "str")


def values_for(kind: str) -> list[str]:
    return {"int": INTS, "float": FLOATS, "path": PATHS + STRINGS[:3], "str": STRINGS, "flag": [""]}[kind]


def mutate(command: Any, baseline: tuple[list[str], list[str]], parameter: Any, value: str) -> list[str]:
    """The baseline's arguments with `parameter` set to `value`: a flag added, an option replaced or added, an
    argument put in its place."""
    positional, options = list(baseline[0]), list(baseline[1])
    if getattr(parameter, "is_flag", False):
        return [*positional, *options, parameter.opts[0]]
    if parameter.param_type_name == "option":
        for index, arg in enumerate(options):
            if arg in parameter.opts:
                options[index + 1] = value
                return [*positional, *options]
        return [*positional, *options, parameter.opts[0], value]
    index = [p.name for p in command.params if p.param_type_name == "argument"].index(parameter.name)
    if index < len(positional):
        positional[index] = value
    else:
        positional.append(value)
    return [*positional, *options]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """A temporary rig world: the tiny rig, a data root with two subjects' light fields, a background, an object
    sweep, a model and a lumigraph; the environment pointing at them."""
    root = tmp_path_factory.mktemp("fuzz")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        for key in ("RIG_DATA", "RIG_CONFIG", "RIG_DAEMON", "RIG_DAEMON_TOKEN", "RIG_HARDWARE"):
            patch.delenv(key, raising=False)
        (root / "rig.toml").write_text(RIG)
        patch.setenv("RIG_CONFIG", str(root / "rig.toml"))
        patch.setenv("RIG_DATA", str(root / "data"))
        patch.setenv("RIG_DAEMON", "off")
        runner = CliRunner()

        def rig(*args: str) -> dict:
            result = runner.invoke(app, [*args, "--json"], catch_exceptions=False)
            assert result.exit_code == 0, f"rig {' '.join(args)}: {result.output}"
            return json.loads(result.stdout.strip().splitlines()[-1])

        captures = [rig("capture", "--subject", str(s))["capture_dir"] for s in (1, 2, 4)]
        rig("capture", "--background")
        sweep = rig("capture", "--subject", "3", "--sim-scene", "sphere", "--sweep", "0:360:120")["capture_dir"]
        rig("model", "build", "--subjects", "1,2,4", "--size", "32x24", "--out", str(root / "model"), "--workers", "0")
        lumigraph = rig("lumigraph", "build", sweep, "--out", str(root / "lumigraph"))["lumigraph_dir"]
        (root / "full").mkdir()
        (root / "full" / "something").write_text("x")
        view = json.loads((Path(lumigraph) / "cameras.json").read_text())["views"][0]
        places = {
            "capture": captures[0],
            "sweep": sweep,
            "model": str(root / "model"),
            "lumigraph": lumigraph,
            "image": str(next((Path(captures[0]) / "frames" / "000").glob("*.png"))),
            "full_dir": str(root / "full"),
            "view": view,
            "root": str(root),
        }
        yield places


@contextmanager
def limits(seconds: int) -> Iterator[None]:
    """A call cut off after `seconds` (TimeoutError) with the address space capped at MEMORY_CAP."""

    def expire(signum: int, frame: Any) -> None:
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, hard))
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def fill(args: list[str], places: dict[str, str], counter: list[int]) -> list[str]:
    counter[0] += 1
    root = Path(places["root"])
    (root / "empty" / str(counter[0])).mkdir(parents=True)
    (root / "files").mkdir(exist_ok=True)
    (root / "files" / f"{counter[0]}.txt").write_text("not what any command wants\n")
    (root / "files" / f"{counter[0]}.bin").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    values = {
        **places,
        "file": str(root / "files" / f"{counter[0]}.txt"),
        "binary": str(root / "files" / f"{counter[0]}.bin"),
        "missing": str(root / "missing" / str(counter[0])),
        "new": str(root / "new" / str(counter[0])),
        "empty_dir": str(root / "empty" / str(counter[0])),
    }
    return [arg.format(**values) if "{" in arg and "}" in arg and len(arg) < 100 else arg for arg in args]


def test_every_command_and_option_fails_cleanly(world: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    import uvicorn

    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets=None: None)
    # typer's CliRunner builds the click command tree from the app on every invoke: 62 of the 73 ms a call took
    # (cProfile, typer.main.get_command). Built once here; each call still parses and runs as `rig` does.
    command_tree = typer.main.get_command(app)
    monkeypatch.setattr(typer.testing, "_get_command", lambda _app: command_tree)
    runner = CliRunner()
    commands = dict(walk_commands())
    assert not set(BASELINES) - set(commands), "a baseline of a command that is gone"
    tried, failures, known_failures, counter = 0, [], [], [0]
    seconds: dict[str, float] = {}
    started = time.perf_counter()
    for name, command in commands.items():
        baseline = BASELINES.get(name, ([], []))  # a new command: fuzzed from no arguments (give it a baseline)
        cases, names = [[*baseline[0], *baseline[1]]], [None]
        for parameter in command.params:
            if parameter.name == "as_json" or (name, parameter.name) in NOT_FUZZED:
                continue
            for value in values_for(kind_of(parameter)):
                cases.append(mutate(command, baseline, parameter, value))
                names.append(parameter.name)
        for case, parameter_name in zip(cases, names, strict=True):
            for as_json in (False, True) if case is cases[0] else (True,):
                args = [*name.split(), *fill(case, world, counter), *(["--json"] if as_json else [])]
                tried += 1
                tick = time.perf_counter()
                try:
                    with limits(PER_CALL_S):
                        result = runner.invoke(app, args, input="q\n")
                except BaseException as exc:  # the time limit, when it fires outside typer's catch
                    failures.append((args, f"{type(exc).__name__}: {exc}"))
                    continue
                seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - tick
                problem = problem_of(result, as_json and name not in KNOWN_NO_OK)
                if problem and known(name, parameter_name, problem):
                    known_failures.append((args, problem))
                elif problem:
                    failures.append((args, f"{problem} ({time.perf_counter() - tick:.1f} s)"))
    shown = "\n".join(f"rig {' '.join(a)[:300]}\n    {p[:300]}" for a, p in failures[:60])
    Path(world["root"], "failures.txt").write_text(shown)
    print(
        f"fuzz: {tried} inputs tried, {len(failures)} failures, {len(known_failures)} known failures of other "
        f"modules ({', '.join(sorted({' '.join(k) for k in KNOWN_RAISES}))}), {time.perf_counter() - started:.0f} s"
    )
    slowest = sorted(seconds.items(), key=lambda item: -item[1])[:5]
    print("fuzz: slowest commands " + ", ".join(f"{name} {total:.0f} s" for name, total in slowest))
    assert not failures, f"{len(failures)} of {tried} inputs failed:\n{shown}"


def problem_of(result: Any, as_json: bool) -> str | None:
    """What is wrong with one run, or None."""
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        import traceback

        where = traceback.extract_tb(result.exception.__traceback__)[-1]
        return f"{type(result.exception).__name__}: {str(result.exception)[:200]} at {where.filename}:{where.lineno}"
    output = result.stdout + (result.stderr or "")
    if "Traceback" in output:
        return "a traceback in the output"
    if result.exit_code not in ALLOWED_EXIT:
        return f"exit code {result.exit_code}"
    if as_json and result.exit_code in (0, 1, 130):
        lines = result.stdout.strip().splitlines()
        try:
            payload = json.loads(lines[-1]) if lines else None
        except ValueError:
            payload = None
        if not isinstance(payload, dict) or "ok" not in payload:
            return f"--json: the last line of stdout is not a JSON object with ok: {lines[-1:]!r}"
    return None
