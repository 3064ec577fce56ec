"""The `rig` command. Heavy modules load inside the commands, so `rig --help` stays fast.

Every command takes `--json` and then prints one JSON object as its last line of standard output; progress and
messages go to standard error. Errors print without a traceback and exit non-zero (1; 130 when interrupted).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(
    name="rig",
    help="Light-field capture rig: capture subjects on the 6x8 camera array (or the built-in simulated rig), "
    "browse the capture store, probe devices, calibrate, export captures to COLMAP and nerfstudio, build light field "
    "morphable models, match an image to one and render virtual views.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
captures_app = typer.Typer(help="Browse the captures in the data root.", no_args_is_help=True)
app.add_typer(captures_app, name="captures")
calibrate_app = typer.Typer(help="Calibrate the camera array from board captures.", no_args_is_help=True)
app.add_typer(calibrate_app, name="calibrate")

DataOption = Annotated[
    Path | None, typer.Option("--data", help="Data root (default: $RIG_DATA, else ./rig-data).", show_default=False)
]
RigOption = Annotated[
    Path | None,
    typer.Option(
        "--rig",
        help="Rig config (default: $RIG_CONFIG, else ./rig.toml, else the built-in simulated 6x8 rig).",
        show_default=False,
    ),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object as the last line of output.")]


def _emit(payload: dict[str, Any], as_json: bool, text: str | None = None) -> None:
    if as_json:
        typer.echo(json.dumps(payload, default=str))
    elif text is not None:
        typer.echo(text)


def _run(as_json: bool, body: Callable[[], None]) -> None:
    """Run a command body, turning the project's errors into a one-line message and an exit code."""
    from rig.errors import CaptureAborted, RigError

    try:
        body()
    except CaptureAborted as exc:
        _fail(as_json, exc, 130)
    except KeyboardInterrupt:
        _fail(as_json, CaptureAborted("interrupted"), 130)
    except RigError as exc:
        _fail(as_json, exc, 1)


def _fail(as_json: bool, exc: BaseException, code: int) -> None:
    typer.echo(f"error: {exc}", err=True)
    if as_json:
        payload: dict[str, Any] = {"ok": False, "error": str(exc), "error_type": type(exc).__name__}
        if getattr(exc, "capture_dir", None) is not None:
            payload["capture_dir"] = str(exc.capture_dir)
        if getattr(exc, "failures", None):
            payload["failed_views"] = sorted(exc.failures)
        typer.echo(json.dumps(payload))
    raise typer.Exit(code)


def parse_subject(text: str | None) -> int | None:
    """A subject id: a positive integer. ConfigError naming the value otherwise."""
    from rig.errors import ConfigError

    if text is None:
        return None
    value = text.strip()
    if not (value.isascii() and value.isdigit()) or int(value) < 1:
        raise ConfigError(f"--subject {text!r}: a subject id is a positive integer (1, 2, 3, ...)")
    return int(value)


@app.command()
def capture(
    subject: Annotated[
        str | None,
        typer.Option("--subject", "-s", help="Subject number N >= 1 (sim: synthetic person N).", show_default=False),
    ] = None,
    data: DataOption = None,
    rig_file: RigOption = None,
    sweep: Annotated[
        str | None,
        typer.Option(
            "--sweep",
            help="Turntable sweep START:STOP:STEP in degrees, STOP excluded (0:360:10 = 36 framesets).",
            show_default=False,
        ),
    ] = None,
    sim_scene: Annotated[
        str,
        typer.Option(
            "--sim-scene",
            help="Sim backend only: person, sphere, torus, chair, board, empty, or a mesh file path.",
        ),
    ] = "person",
    seed: Annotated[int | None, typer.Option("--seed", help="Sim backend only: override sim.seed.")] = None,
    background: Annotated[
        bool,
        typer.Option(
            "--background",
            help="Capture the empty rig (background plates for segmentation; no --subject) into "
            "DATA/background-captures/. Sim: the empty scene.",
        ),
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Capture subject N's light field (one frameset of all views), or a turntable sweep.

    The capture lands in DATA/subjects/<NNNN>/captures/<capture-id>/ (a board without --subject goes to
    DATA/calibration-captures/, the empty rig with --background to DATA/background-captures/). Its manifest says
    complete: true only once every file is on disk.
    """

    def body() -> None:
        from rig.cli.capture_cmd import run_capture

        result = run_capture(parse_subject(subject), data, rig_file, sweep, sim_scene, seed, as_json, background)
        _emit(result, as_json, f"capture complete: {result['capture_dir']}")

    _run(as_json, body)


@app.command()
def probe(rig_file: RigOption = None, as_json: JsonOption = False) -> None:
    """List the configured devices and their state."""

    def body() -> None:
        from rig.cli.backends import open_devices
        from rig.config import resolve_config

        config = resolve_config(rig_file)
        if config.rig.backend != "sim":  # hardware: report every camera and problem without streaming
            from rig.cli.probe_cmd import probe_hardware, probe_lines

            report = probe_hardware(config)
            payload = {"config": config.source, "rig": config.rig.model_dump(), "ok": not report["problems"], **report}
            _emit(payload, as_json, "\n".join(probe_lines(config, report)))
            if report["problems"]:  # the report above is the JSON line; the exit code says it found problems
                problems = report["problems"]
                typer.echo(f"error: rig probe found {len(problems)} problem(s): {problems[0]}", err=True)
                raise typer.Exit(1)
            return
        with open_devices(config) as devices:
            description = devices.describe()
        payload = {"config": config.source, "rig": config.rig.model_dump(), **description}
        if as_json:
            _emit(payload, True)
            return
        typer.echo(
            f"rig {config.rig.name!r}: backend {config.rig.backend}, {config.rig.rows}x{config.rig.cols} "
            f"cameras, config {config.source}"
        )
        for view, settings in description["cameras"].items():
            typer.echo(
                f"  {view:6s} {settings.get('device', '?'):28s} {settings.get('width')}x{settings.get('height')}"
                f" @ {settings.get('fps')} fps  {settings.get('state', '')}"
            )
        table = description["turntable"]
        typer.echo(f"  turntable: {'none' if table is None else table}")

    _run(as_json, body)


@captures_app.command("list")
def captures_list(
    data: DataOption = None,
    subject: Annotated[str | None, typer.Option("--subject", "-s", help="Only this subject.")] = None,
    limit: Annotated[int, typer.Option("--limit", help="At most this many, newest first.")] = 50,
    as_json: JsonOption = False,
) -> None:
    """List captures in the data root, newest first."""

    def body() -> None:
        from capture.store import CaptureStore
        from rig.config import default_data_root

        store = CaptureStore(data or default_data_root())
        rows = store.catalog.captures(parse_subject(subject), limit)
        if as_json:
            _emit({"data_root": str(store.root), "captures": rows}, True)
            return
        if not rows:
            typer.echo(f"no captures in {store.root}")
        for row in rows:
            if row["subject"] is not None:
                who = f"{row['subject']:>5d}"
            else:  # no subject: a background plate of the empty rig, or a calibration board capture
                who = "   bg" if row["kind"] == "background" else "calib"
            typer.echo(
                f"{row['capture_id']}  {who}  {row['kind']:10s} {row['status']:11s} "
                f"{row['framesets']:>3d} x {row['views'] // max(row['framesets'], 1):>2d} views  {row['path']}"
            )

    _run(as_json, body)


@captures_app.command("show")
def captures_show(
    capture: Annotated[str, typer.Argument(help="A capture id or a capture directory.")],
    data: DataOption = None,
    verify: Annotated[bool, typer.Option("--verify", help="Re-hash every file against the manifest.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Show one capture's manifest summary (and check its files with --verify)."""

    def body() -> None:
        from capture.store import CaptureStore, read_manifest, verify_capture
        from rig.config import default_data_root
        from rig.errors import StorageError

        directory = Path(capture)
        if not (directory / "manifest.json").is_file():
            directory = CaptureStore(data or default_data_root()).find(capture)
        manifest = read_manifest(directory)
        summary = {
            "capture_dir": str(directory),
            **{
                k: manifest.get(k)
                for k in (
                    "capture_id",
                    "subject",
                    "kind",
                    "backend",
                    "status",
                    "complete",
                    "created",
                    "finished",
                    "error",
                )
            },
            "framesets": len(manifest.get("framesets", [])),
            "views": sorted({v for f in manifest.get("framesets", []) for v in f.get("views", {})}),
            "scene": (manifest.get("scene") or {}).get("name"),
        }
        if verify:
            summary["problems"] = verify_capture(directory)
        if as_json:
            _emit(summary, True)
        else:
            for key, value in summary.items():
                if key == "views":
                    value = f"{len(value)} ({', '.join(value[:4])}{', ...' if len(value) > 4 else ''})"
                typer.echo(f"{key:12s} {value}")
        if verify and summary["problems"]:
            raise StorageError(f"{directory}: {len(summary['problems'])} file(s) fail verification")

    _run(as_json, body)


@calibrate_app.command("capture")
def calibrate_capture(
    data: DataOption = None,
    rig_file: RigOption = None,
    poses: Annotated[int, typer.Option("--poses", help="Board poses (framesets).")] = 40,
    board: Annotated[
        Path | None, typer.Option("--board", help="Board spec file (JSON/TOML); default 9x6 ChArUco, 35 mm squares.")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Sim backend only: override sim.seed.")] = None,
    sweep: Annotated[
        str | None,
        typer.Option(
            "--sweep",
            help="Then turn the table START:STOP:STEP deg with the board on it, for the axis (e.g. -45:60:15).",
        ),
    ] = None,
    guided: Annotated[
        bool,
        typer.Option(
            "--guided",
            help="The operator guide with live coverage (always on hardware): Enter takes a frameset, q finishes.",
        ),
    ] = False,
    interval: Annotated[
        float | None, typer.Option("--interval", help="Guided: take a frameset every SECONDS instead of on Enter.")
    ] = None,
    fov: Annotated[
        float | None,
        typer.Option("--fov", help="Guided: nominal horizontal field of view (deg) for the live tilt; default 60."),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Capture a ChArUco board in many poses that every camera sees (sim: a board holder moves it; hardware, or
    --guided: the operator moves it, guided by live coverage), into DATA/calibration-captures/<capture-id>/."""

    def body() -> None:
        from rig.cli.calibrate_cmd import run_calibration_capture

        result = run_calibration_capture(data, rig_file, poses, board, seed, sweep, guided, interval, fov)
        _emit(result, as_json, f"calibration capture complete: {result['capture_dir']}")

    _run(as_json, body)


@calibrate_app.command("solve")
def calibrate_solve(
    captures: Annotated[list[Path] | None, typer.Argument(help="Calibration capture directories.")] = None,
    images: Annotated[
        Path | None,
        typer.Option("--images", help="Instead of captures: a folder DIR/<camera-name>/<frame>.png|jpg (any rig)."),
    ] = None,
    board: Annotated[
        Path | None, typer.Option("--board", help="Board spec file (default: the one a sim capture records).")
    ] = None,
    distortion: Annotated[int, typer.Option("--distortion", help="Distortion coefficients: 5, 8 or 12.")] = 5,
    out: Annotated[
        Path | None, typer.Option("--out", help="Output directory (default DATA/calibrations/<id>).")
    ] = None,
    caliscope: Annotated[
        Path | None,
        typer.Option(
            "--caliscope",
            help="Instead of captures: a caliscope project (free-running cameras; solved with the moving-board "
            "model from its frame times).",
            show_default=False,
        ),
    ] = None,
    data: DataOption = None,
    as_json: JsonOption = False,
) -> None:
    """Detect the board in every frame and solve all cameras jointly (and the turntable axis from frames taken on
    the turntable); writes calibration.json, a report and, from the board's squares, colour corrections."""

    def body() -> None:
        from rig.cli.calibrate_cmd import run_calibration_solve

        result = run_calibration_solve(captures or [], board, distortion, out, data, images, caliscope)
        _emit(result, as_json, f"calibration: {result['calibration_dir']} (RMS {result['rms_px']:.3f} px)")

    _run(as_json, body)


@app.command("export")
def export(
    format_name: Annotated[str, typer.Argument(metavar="FORMAT", help="colmap or nerfstudio.")],
    capture: Annotated[Path, typer.Argument(help="A capture directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory (new or empty).", show_default=False)],
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration",
            help="calibration.json (default: the capture's sim ground truth, if it has one).",
            show_default=False,
        ),
    ] = None,
    allow_incomplete: Annotated[
        bool, typer.Option("--allow-incomplete", help="Export a capture whose manifest says complete: false.")
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Export a calibrated capture as a COLMAP text model (cameras, images, rigs, frames) or a nerfstudio
    transforms.json, with the images copied beside it."""

    def body() -> None:
        from capture.export import export_capture

        summary = export_capture(format_name, capture, out, calibration, allow_incomplete)
        _emit({"ok": True, **summary}, as_json, f"exported {format_name} to {out}")

    _run(as_json, body)


model_app = typer.Typer(help="Light field morphable models built from captured subjects.", no_args_is_help=True)
app.add_typer(model_app, name="model")


@model_app.command("build")
def model_build(
    subjects: Annotated[str, typer.Option("--subjects", help="Subjects, e.g. 1-50 or 1,3,7-9.", show_default=False)],
    out: Annotated[
        Path | None, typer.Option("--out", help="Model directory (default DATA/models/<model-id>).", show_default=False)
    ] = None,
    calibration: Annotated[
        str | None,
        typer.Option(
            "--calibration",
            help="calibration.json, its directory or its id (default: the newest in DATA/calibrations); its colour "
            "correction is applied.",
            show_default=False,
        ),
    ] = None,
    background: Annotated[
        Path | None,
        typer.Option("--background", help="Background (empty rig) capture (default: the newest).", show_default=False),
    ] = None,
    size: Annotated[str, typer.Option("--size", help="Working resolution WIDTHxHEIGHT.")] = "320x240",
    flow: Annotated[str, typer.Option("--flow", help="Optical flow: dis, deepflow, lk or farneback.")] = "dis",
    masks: Annotated[
        str,
        typer.Option("--masks", help="Subject masks: segment (against the background capture) or truth (sim)."),
    ] = "segment",
    pca: Annotated[float, typer.Option("--pca", help="Share of variance the principal components keep.")] = 0.98,
    workers: Annotated[
        int | None, typer.Option("--workers", help="Local worker processes (default: one per core).")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="dask.distributed scheduler address, tcp://host:port.", show_default=False),
    ] = None,
    data: DataOption = None,
    as_json: JsonOption = False,
) -> None:
    """Build a light field morphable model from each subject's newest light-field capture: per view, the average
    light field by bootstrapping, then every subject's shape (flow from the average) and texture."""

    def body() -> None:
        from rig.cli.model_cmd import run_model_build

        result = run_model_build(
            subjects, out, data, calibration, background, size, flow, masks, pca, workers, scheduler, as_json
        )
        _emit(result, as_json, f"model: {result['model_dir']} ({len(result['subjects'])} subjects)")

    _run(as_json, body)


@app.command("match")
def match(
    image: Annotated[Path, typer.Argument(help="An image of a person in front of the rig (PNG or JPEG).")],
    model: Annotated[Path, typer.Option("--model", help="Model directory.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Output directory (new or empty).", show_default=False)],
    view: Annotated[str, typer.Option("--view", help="The input's view (r<row>c<col>) or auto.")] = "auto",
    mask: Annotated[
        Path | None,
        typer.Option("--mask", help="The person's mask (white on black); default: segmented.", show_default=False),
    ] = None,
    solver: Annotated[str, typer.Option("--solver", help="linear, pca or lm (texture refined by LM).")] = "lm",
    synthesis: Annotated[
        str,
        typer.Option(
            "--synthesis",
            help="input: every view drawn from the image along the model's correspondences, in the view's colour "
            "response from the matched texture; model: the paper's (sum b_i T_i) o (sum c_i S_i).",
        ),
    ] = "input",
    as_json: JsonOption = False,
) -> None:
    """Match one image to the model and infer every view of the person: writes views/r<row>c<col>.png (and
    .mask.png) and match.json (pose, b, c, timings, confidence)."""

    def body() -> None:
        from rig.cli.model_cmd import run_match

        result = run_match(image, model, view, out, mask, solver, synthesis)
        flag = " (LOW CONFIDENCE: " + "; ".join(result["reasons"]) + ")" if result["low_confidence"] else ""
        _emit(result, as_json, f"matched at {result['pose']['view']}: {out}{flag}")

    _run(as_json, body)


render_app = typer.Typer(
    help="Render a model's light field from a virtual camera anywhere inside the grid, or a traversal video.",
    no_args_is_help=True,
)
app.add_typer(render_app, name="render")


@render_app.command("view")
def render_view_command(
    model: Annotated[Path, typer.Option("--model", help="Model directory.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Output image (.png); a .mask.png is written beside it.")],
    row: Annotated[float, typer.Option("--row", help="Virtual camera row, 0..rows-1 (fractions between views).")],
    col: Annotated[float, typer.Option("--col", help="Virtual camera column, 0..cols-1.")],
    subject: Annotated[
        int | None, typer.Option("--subject", help="A subject of the model (default: the average).", show_default=False)
    ] = None,
    match_dir: Annotated[
        Path | None, typer.Option("--match", help="A `rig match` output directory to render.", show_default=False)
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """One virtual view, interpolated through the model's correspondences (not a blend of the nearest views)."""

    def body() -> None:
        from rig.cli.render_cmd import run_render

        result = run_render(model, out, row, col, subject, match_dir)
        _emit(result, as_json, f"rendered {out}")

    _run(as_json, body)


@render_app.command("traversal")
def render_traversal_command(
    model: Annotated[Path, typer.Option("--model", help="Model directory.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Output .mp4, or a directory for numbered PNGs.")],
    subjects: Annotated[
        str | None,
        typer.Option("--subjects", help="Subjects to travel through, in order (default: all).", show_default=False),
    ] = None,
    frames: Annotated[int, typer.Option("--frames", help="Frames in the video.")] = 120,
    fps: Annotated[int, typer.Option("--fps", help="Frames per second.")] = 24,
    path: Annotated[
        str | None,
        typer.Option(
            "--path", help="Camera path 'ROW,COL;ROW,COL;...' (default: once around the grid).", show_default=False
        ),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """A traversal along the manifold between subjects while the virtual camera moves (the paper's Figure 5)."""

    def body() -> None:
        from rig.cli.model_cmd import parse_subjects
        from rig.cli.render_cmd import run_traversal

        chosen = parse_subjects(subjects) if subjects else []
        result = run_traversal(model, out, chosen, frames, fps, path)
        _emit(result, as_json, f"traversal: {out}")

    _run(as_json, body)


@app.command("morph")
def morph(
    source: Annotated[Path, typer.Argument(help="Source: a capture (turntable sweep), a lumigraph or a COLMAP model.")],
    target: Annotated[Path, typer.Argument(help="Target, the same kinds as the source.")],
    correspondences: Annotated[
        str,
        typer.Option(
            "--correspondences",
            help="A correspondence file (docs/morph.md), or auto: pairs proposed from image features.",
            show_default=False,
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Morph directory (new): stages/<kk>/ and morph.json.")],
    stages: Annotated[int, typer.Option("--stages", help="Stages M, alpha = k/(M-1).")] = 15,
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration", help="calibration.json for captures (default: sim ground truth).", show_default=False
        ),
    ] = None,
    proxy: Annotated[
        str, typer.Option("--proxy", help="Proxy of captures: auto, ground-truth, hull, colmap or a mesh file.")
    ] = "auto",
    scale: Annotated[float, typer.Option("--scale", help="Resample every view by this factor (0, 1].")] = 1.0,
    poisson_depth: Annotated[int, typer.Option("--poisson-depth", help="Screened Poisson octree depth.")] = 8,
    max_pairs: Annotated[int, typer.Option("--max-pairs", help="At most this many automatic pairs.")] = 400,
    workers: Annotated[
        int | None, typer.Option("--workers", help="Local worker processes (default: one per core).")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="dask.distributed scheduler address, tcp://host:port.", show_default=False),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Morph one lumigraph into another (3D shape and texture, seed 001): per view 2D morphs of colour and depth,
    then a screened Poisson mesh per stage; every stage is a complete lumigraph."""

    def body() -> None:
        from rig.cli.morph_cmd import run_morph_command

        result = run_morph_command(
            source,
            target,
            correspondences,
            stages,
            out,
            calibration,
            proxy,
            scale,
            poisson_depth,
            max_pairs,
            workers,
            scheduler,
            as_json,
        )
        _emit(result, as_json, f"morph: {out} ({result['stages']} stages, {result['views']} views)")

    _run(as_json, body)


lumigraph_app = typer.Typer(
    help="Lumigraphs (proxy mesh, cameras, colour and depth images): build, import, render.", no_args_is_help=True
)
app.add_typer(lumigraph_app, name="lumigraph")


@lumigraph_app.command("build")
def lumigraph_build(
    capture_dir: Annotated[Path, typer.Argument(help="A capture directory (a turntable sweep).")],
    out: Annotated[Path, typer.Option("--out", help="Lumigraph directory (new).")],
    calibration: Annotated[
        Path | None,
        typer.Option("--calibration", help="calibration.json (default: sim ground truth).", show_default=False),
    ] = None,
    proxy: Annotated[
        str, typer.Option("--proxy", help="auto, ground-truth (sim), hull (visual hull), colmap, or a mesh file.")
    ] = "auto",
    scale: Annotated[float, typer.Option("--scale", help="Resample every view by this factor (0, 1].")] = 1.0,
    as_json: JsonOption = False,
) -> None:
    """A lumigraph from a capture: one view per camera and table angle, cameras in the table frame."""

    def body() -> None:
        from rig.cli.morph_cmd import run_lumigraph_build

        result = run_lumigraph_build(capture_dir, out, calibration, proxy, scale)
        _emit(result, as_json, f"lumigraph: {out} ({result['views']} views)")

    _run(as_json, body)


@lumigraph_app.command("import")
def lumigraph_import(
    directory: Annotated[Path, typer.Argument(help="A COLMAP text model: cameras.txt, images.txt, images/, proxy.")],
    out: Annotated[Path, typer.Option("--out", help="Lumigraph directory (new).")],
    images: Annotated[str, typer.Option("--images", help="The photos' folder inside the model.")] = "images",
    scale: Annotated[float, typer.Option("--scale", help="Resample every view by this factor.")] = 1.0,
    as_json: JsonOption = False,
) -> None:
    """Import a COLMAP text model with its photos and proxy mesh; depth is rendered from the proxy."""

    def body() -> None:
        from rig.cli.morph_cmd import run_lumigraph_import

        result = run_lumigraph_import(directory, out, images, scale)
        _emit(result, as_json, f"lumigraph: {out} ({result['views']} views)")

    _run(as_json, body)


@lumigraph_app.command("render")
def lumigraph_render(
    directory: Annotated[Path, typer.Argument(help="A lumigraph directory, or a morph directory (a video).")],
    out: Annotated[Path, typer.Option("--out", help="Output .png for one camera; .mp4 or a folder for a video.")],
    view: Annotated[
        str | None, typer.Option("--view", help="Render from this view's camera.", show_default=False)
    ] = None,
    camera: Annotated[
        Path | None,
        typer.Option("--camera", help="A camera JSON (one calibration.json camera entry).", show_default=False),
    ] = None,
    hold_out: Annotated[
        bool, typer.Option("--hold-out", help="With --view: leave that view out and compare against it (PSNR).")
    ] = False,
    k: Annotated[int, typer.Option("--k", help="Blend the k best cameras per pixel.")] = 4,
    frames: Annotated[int, typer.Option("--frames", help="Video frames (no --view/--camera).")] = 120,
    fps: Annotated[int, typer.Option("--fps", help="Video frames per second.")] = 24,
    as_json: JsonOption = False,
) -> None:
    """Unstructured lumigraph rendering (Buehler et al. 2001) from a camera, or a video from a camera moving
    around the object (for a morph directory, alpha goes from 0 to 1 during the video)."""

    def body() -> None:
        from rig.cli.morph_cmd import run_lumigraph_render

        result = run_lumigraph_render(directory, out, view, camera, hold_out, k, frames, fps)
        _emit(result, as_json, f"rendered {out}")

    _run(as_json, body)


@app.command("daemon")
def daemon(
    host: Annotated[str, typer.Option("--host", help="Address to listen on (loopback unless told otherwise).")] = (
        "127.0.0.1"
    ),
    port: Annotated[int, typer.Option("--port", help="Port (0: any free port, printed at start).")] = 8470,
    data: DataOption = None,
    rig_file: RigOption = None,
) -> None:
    """The lab capture daemon: owns the rig, runs queued jobs one at a time, serves the HTTP API and the status page
    at http://HOST:PORT/ (see docs/daemon.md). The token is created in DATA/daemon/token at the first start."""

    def body() -> None:
        from rig.cli.daemon_cmd import run_daemon

        raise typer.Exit(run_daemon(host, port, data, rig_file))

    _run(False, body)


from rig.cli.turntable_cmd import turntable_app  # noqa: E402  (it uses _run/_emit above; loads only typer)

app.add_typer(turntable_app, name="turntable")


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("error: interrupted", err=True)
        sys.exit(130)
