"""`rig model build` and `rig match`: the light field morphable model over the capture store (pipeline.model_store)
and one image matched to it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import DataOption, JsonOption, SchedulerOption, WorkersOption, command_group, emit, run

MAX_WORKING_SIDE = 4096  # px: the model's working resolution, never above the cameras'

app = command_group("Light field morphable models built from captured subjects.")


@app.command("build")
def model_build(
    subjects: Annotated[
        str, typer.Option("--subjects", metavar="SPEC", help="Subjects, e.g. 1-50 or 1,3,7-9.", show_default=False)
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", metavar="DIR", help="Model directory (default DATA/models/<model-id>).", show_default=False
        ),
    ] = None,
    calibration: Annotated[
        str | None,
        typer.Option(
            "--calibration",
            metavar="FILE|DIR|ID",
            help="calibration.json, its directory or its id (default: the newest in DATA/calibrations); its colour "
            "correction is applied.",
            show_default=False,
        ),
    ] = None,
    background: Annotated[
        Path | None,
        typer.Option(
            "--background",
            metavar="DIR",
            help="Background (empty rig) capture (default: the newest).",
            show_default=False,
        ),
    ] = None,
    size: Annotated[
        str, typer.Option("--size", metavar="WIDTHxHEIGHT", help="Working resolution WIDTHxHEIGHT.")
    ] = "320x240",
    flow: Annotated[
        str,
        typer.Option(
            "--flow", metavar="dis|deepflow|lk|farneback", help="Optical flow: dis, deepflow, lk or farneback."
        ),
    ] = "dis",
    masks: Annotated[
        str,
        typer.Option(
            "--masks",
            metavar="segment|truth",
            help="Subject masks: segment (against the background capture) or truth (sim).",
        ),
    ] = "segment",
    pca: Annotated[
        float, typer.Option("--pca", metavar="SHARE", help="Share of variance the principal components keep.")
    ] = 0.98,
    interview: Annotated[
        str,
        typer.Option(
            "--interview",
            metavar="average|prototypes",
            help="The correspondence between views: flows between the average's views (average), or the mean of the "
            "subjects' own flows between their views, carried by their shapes (prototypes; docs/pipeline.md).",
        ),
    ] = "prototypes",
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue an interrupted build of the same subjects and settings (DIR.partial, or the newest one in "
            "DATA/models without --out): finished views are kept.",
        ),
    ] = False,
    data: DataOption = None,
    as_json: JsonOption = False,
) -> None:
    """Build a light field morphable model from each subject's newest light-field capture: per view, the average
    light field by bootstrapping, then every subject's shape (flow from the average) and texture."""

    def body() -> None:
        from capture.store import CaptureStore
        from pipeline.model import BuildSettings
        from pipeline.model_store import StoreBuild, build_model_from_store, parse_size
        from rig.config import default_data_root
        from rig.errors import ConfigError
        from rig.values import parse_subjects
        from rigctl.display import phase_progress

        working = parse_size(size)
        if max(working) > MAX_WORKING_SIDE:
            raise ConfigError(f"--size {size}: at most {MAX_WORKING_SIDE} px a side (the model is kept in memory)")
        settings = BuildSettings(size=working, method=flow, mask_source=masks, pca_variance=pca, interview=interview)
        build = StoreBuild(
            tuple(parse_subjects(subjects)), settings, out, calibration, background, workers, scheduler, resume
        )
        store = CaptureStore(data or default_data_root())
        try:
            result = build_model_from_store(store, build, phase_progress())
        finally:
            store.close()
        emit(result, as_json, f"model: {result['model_dir']} ({len(result['subjects'])} subjects)")

    run(as_json, body)


def match(
    image: Annotated[
        Path, typer.Argument(metavar="FILE", help="An image of a person in front of the rig (PNG or JPEG).")
    ],
    model: Annotated[Path, typer.Option("--model", metavar="DIR", help="Model directory.", show_default=False)],
    out: Annotated[
        Path, typer.Option("--out", metavar="DIR", help="Output directory (new or empty).", show_default=False)
    ],
    view: Annotated[
        str, typer.Option("--view", metavar="ID", help="The input's view (r<row>c<col>) or auto.")
    ] = "auto",
    mask: Annotated[
        Path | None,
        typer.Option(
            "--mask", metavar="FILE", help="The person's mask (white on black); default: segmented.", show_default=False
        ),
    ] = None,
    solver: Annotated[
        str, typer.Option("--solver", metavar="linear|pca|lm", help="linear, pca or lm (texture refined by LM).")
    ] = "lm",
    synthesis: Annotated[
        str,
        typer.Option(
            "--synthesis",
            metavar="input|model",
            help="input: every view drawn from the image along the model's correspondences, in the view's colour "
            "response from the matched texture; model: the paper's (sum b_i T_i) o (sum c_i S_i).",
        ),
    ] = "input",
    as_json: JsonOption = False,
) -> None:
    """Match one image to the model and infer every view of the person: writes views/r<row>c<col>.png (and
    .mask.png) and match.json (pose, b, c, timings, confidence)."""

    def body() -> None:
        from pipeline.match_output import MatchSettings, write_match

        result = write_match(image, model, out, mask, MatchSettings(view, solver, synthesis))
        flag = " (LOW CONFIDENCE: " + "; ".join(result["reasons"]) + ")" if result["low_confidence"] else ""
        emit(result, as_json, f"matched at {result['pose']['view']}: {out}{flag}")

    run(as_json, body)


@app.command("list")
def model_list(data: DataOption = None, as_json: JsonOption = False) -> None:
    """The models in the data root's catalog, newest first."""

    def body() -> None:
        from capture.store import CaptureStore
        from rig.config import default_data_root

        store = CaptureStore(data or default_data_root())
        try:
            rows = store.catalog.models()
        finally:
            store.close()
        if as_json:
            emit({"ok": True, "models": rows}, True)
            return
        if not rows:
            typer.echo(f"no models in {store.root}")
        for row in rows:
            info = row.get("info") or {}
            subjects = info.get("subjects") or []
            typer.echo(f"{row['model_id']}  {row['created']}  {len(subjects)} subjects  {row['path']}")

    run(as_json, body)


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="model")
    models = command_group("The models in the data root.")
    models.command("list")(model_list)
    root.add_typer(models, name="models")
    root.command("match")(match)
