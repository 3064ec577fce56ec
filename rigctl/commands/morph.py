"""`rig morph` and `rig lumigraph build|import|crop|render`: 3D morphs of lumigraphs (seed 001) and the lumigraphs
themselves (built from captures, imported from COLMAP, rendered by unstructured lumigraph rendering)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import JsonOption, SchedulerOption, WorkersOption, check_video, command_group, emit, run

# The options of everything that opens captures as lumigraphs (rig morph, rig lumigraph build), declared once.
CalibrationOption = Annotated[
    Path | None,
    typer.Option(
        "--calibration",
        metavar="FILE",
        help="calibration.json of captures (default: sim ground truth).",
        show_default=False,
    ),
]
ProxyOption = Annotated[
    str,
    typer.Option(
        "--proxy",
        metavar="auto|ground-truth|hull|colmap|FILE",
        help="Proxy of captures: auto, ground-truth (sim), hull (visual hull), colmap, or a mesh file.",
    ),
]
ScaleOption = Annotated[
    float, typer.Option("--scale", metavar="FACTOR", help="Resample every view by this factor (0, 1].")
]


def morph(
    source: Annotated[
        Path, typer.Argument(metavar="PATH", help="Source: a capture (turntable sweep), a lumigraph or a COLMAP model.")
    ],
    target: Annotated[Path, typer.Argument(metavar="PATH", help="Target, the same kinds as the source.")],
    correspondences: Annotated[
        str,
        typer.Option(
            "--correspondences",
            metavar="FILE|auto",
            help="A correspondence file (docs/morph.md), or auto: pairs proposed from image features.",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", metavar="DIR", help="Morph directory (new): stages/<kk>/ and morph.json.")
    ],
    stages: Annotated[int, typer.Option("--stages", metavar="M", help="Stages M, alpha = k/(M-1).")] = 15,
    calibration: CalibrationOption = None,
    proxy: ProxyOption = "auto",
    scale: ScaleOption = 1.0,
    poisson_depth: Annotated[
        int,
        typer.Option(
            "--poisson-depth", metavar="N", help="--geometry views: the screened Poisson octree depth of each stage."
        ),
    ] = 8,
    max_pairs: Annotated[
        int, typer.Option("--max-pairs", metavar="N", help="At most this many automatic pairs.")
    ] = 400,
    geometry: Annotated[
        str,
        typer.Option(
            "--geometry",
            metavar="volume|views",
            help=(
                "Each stage's mesh: the zero set of the two proxies' blended signed distances, one 3D object for "
                "every view (volume; an open proxy, such as one built from photos, is made solid by what the views "
                "see as free), or screened Poisson of the stage's 2D-morphed depth images (views, the paper's "
                "path; its independently morphed views can disagree into spurious handles; docs/morph.md)."
            ),
        ),
    ] = "volume",
    volume_cells: Annotated[
        int,
        typer.Option("--volume-cells", metavar="N", help="--geometry volume: grid cells along the longest side."),
    ] = 256,
    register: Annotated[
        str,
        typer.Option(
            "--register",
            metavar="auto|always|none",
            help=(
                "Carry the target into the source's frame first (a similarity from the proxies' centres, sizes and "
                "the cameras' up, or from the given pairs, refined by ICP): auto when their proxies are not in one "
                "frame (lumigraphs reconstructed independently), always, or none."
            ),
        ),
    ] = "auto",
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
    resume: Annotated[
        bool,
        typer.Option("--resume", help="Continue the morph interrupted in --out: finished views and stages are kept."),
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Morph one lumigraph into another (3D shape and texture, seed 001): per view 2D morphs of colour and depth,
    then each stage's mesh (the blend of the two proxies' signed distances, or with --geometry views screened Poisson
    of its views); every stage is a complete lumigraph."""

    def body() -> None:
        from pipeline.lumigraph_jobs import LumigraphSource, morph_paths
        from pipeline.morph import MorphSettings
        from rigctl.display import phase_progress

        settings = MorphSettings(
            stages=stages,
            poisson_depth=poisson_depth,
            max_pairs=max_pairs,
            scheduler=scheduler,
            workers=workers,
            register=register,
            geometry=geometry,
            volume_cells=volume_cells,
        )
        opening = LumigraphSource(calibration, proxy, scale)
        result = morph_paths(source, target, correspondences, out, settings, opening, phase_progress(), resume)
        emit(result, as_json, f"morph: {out} ({result['stages']} stages, {result['views']} views)")

    run(as_json, body)


lumigraph_app = command_group("Lumigraphs (proxy mesh, cameras, colour and depth images): build, import, crop, render.")


@lumigraph_app.command("build")
def lumigraph_build(
    capture_dir: Annotated[
        Path | None,
        typer.Argument(metavar="[CAPTURE_DIR]", help="A capture directory (a turntable sweep); or give --photos."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", metavar="DIR", help="Lumigraph directory (new).")] = None,
    photos: Annotated[
        Path | None,
        typer.Option(
            "--photos",
            metavar="DIR",
            help="Instead of a capture: a folder of photos (hand-held or turntable, no calibration): structure from "
            "motion, a proxy from its points, an upright frame.",
            show_default=False,
        ),
    ] = None,
    cameras: Annotated[
        str,
        typer.Option("--cameras", metavar="photo|size", help="--photos: one camera per photo, or one per image size."),
    ] = "photo",
    max_image_size: Annotated[
        int,
        typer.Option(
            "--max-image-size", metavar="PX", help="--photos: features found at this size (longest side).", min=100
        ),
    ] = 1000,
    camera_spread: Annotated[
        float,
        typer.Option(
            "--camera-spread",
            metavar="LENGTH",
            help="--photos: the cameras' RMS distance from their mean in the output's units (metres if you know it).",
        ),
    ] = 1.0,
    require_all: Annotated[
        bool, typer.Option("--require-all", help="--photos: a photo that does not register is an error.")
    ] = False,
    calibration: CalibrationOption = None,
    proxy: ProxyOption = "auto",
    scale: ScaleOption = 1.0,
    resume: Annotated[
        bool,
        typer.Option("--resume", help="Continue the build interrupted in --out: its proxy and saved views are kept."),
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """A lumigraph from a capture (one view per camera and table angle, cameras in the table frame), or from a folder
    of photos with --photos (structure from motion: cameras with their distortion, a proxy from the reconstruction)."""

    def body() -> None:
        from rig.errors import ConfigError
        from rigctl.display import phase_progress

        if out is None:
            raise ConfigError("--out DIR is required: the new lumigraph's directory")
        if (capture_dir is None) == (photos is None):
            raise ConfigError("give a capture directory or --photos DIR (one of them)")
        if photos is not None:
            if resume:
                raise ConfigError("--resume continues a build from a capture; a --photos build starts over")
            from pipeline.photo_lumigraph import (
                PhotoLumigraphSettings,
                build_lumigraph_from_photos,
                photo_lumigraph_summary,
            )
            from pipeline.photogrammetry import SfMSettings

            if cameras not in ("photo", "size"):
                raise ConfigError(f"--cameras {cameras!r}: photo (one camera per photo) or size (one per image size)")
            settings = PhotoLumigraphSettings(
                sfm=SfMSettings(max_image_size=max_image_size, camera_model="SIMPLE_RADIAL"),
                require_all=require_all,
                camera_spread=camera_spread,
                cameras=cameras,
                scale=scale,
            )
            result = photo_lumigraph_summary(build_lumigraph_from_photos(photos, out, settings, phase_progress()))
            text = f"lumigraph: {out} ({result['registered']} of {result['photos']} photos registered)"
            emit(result, as_json, text)
            return
        from pipeline.lumigraph_jobs import build_lumigraph

        result = build_lumigraph(capture_dir, out, calibration, proxy, scale, phase_progress(), resume)
        emit(result, as_json, f"lumigraph: {out} ({result['views']} views)")

    run(as_json, body)


@lumigraph_app.command("import")
def lumigraph_import(
    directory: Annotated[
        Path,
        typer.Argument(
            metavar="DIR",
            help="A COLMAP text model: cameras.txt, images.txt, images/ and optionally a proxy mesh "
            "(else one is made from points3D.txt or the tracks).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="Lumigraph directory (new).")],
    images: Annotated[
        str, typer.Option("--images", metavar="NAME", help="The photos' folder inside the model.")
    ] = "images",
    scale: ScaleOption = 1.0,
    as_json: JsonOption = False,
) -> None:
    """Import a COLMAP text model with its photos (and its proxy mesh, or one built from its points); depth is rendered
    from the proxy."""

    def body() -> None:
        from pipeline.lumigraph_jobs import import_lumigraph
        from rigctl.display import phase_progress

        result = import_lumigraph(directory, out, images, scale, phase_progress())
        emit(result, as_json, f"lumigraph: {out} ({result['views']} views)")

    run(as_json, body)


@lumigraph_app.command("crop")
def lumigraph_crop(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="A lumigraph directory (e.g. built from photos).")],
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="Lumigraph directory (new).")],
    height: Annotated[
        float | None,
        typer.Option(
            "--height",
            metavar="LENGTH",
            help="Cut what lies less than this above the floor plane (default: twice the plane's noise band).",
            show_default=False,
        ),
    ] = None,
    radius: Annotated[
        float | None,
        typer.Option(
            "--radius",
            metavar="LENGTH",
            help="Keep only what lies within this of the point the cameras look at (default: no limit).",
            show_default=False,
        ),
    ] = None,
    plane: Annotated[
        str,
        typer.Option(
            "--plane", metavar="auto|none", help="auto: cut at the floor or table top when there is one; none."
        ),
    ] = "auto",
    keep: Annotated[
        str,
        typer.Option(
            "--keep",
            metavar="nearest|largest|all",
            help="Of the pieces left: the one nearest the look-at point, the largest, or all.",
        ),
    ] = "nearest",
    as_json: JsonOption = False,
) -> None:
    """Cut the object out of a lumigraph's scene (a photo set's proxy holds the table and what stands around): the
    floor plane and what is below it go, and the piece the cameras look at is kept; depth is rendered again. Units
    are the lumigraph's (a photo lumigraph's cameras spread 1 unit unless --camera-spread was given)."""

    def body() -> None:
        from pipeline.lumigraph_crop import CropSettings
        from pipeline.lumigraph_jobs import crop_lumigraph_dir
        from rigctl.display import phase_progress

        settings = CropSettings(plane=plane, height=height, radius=radius, keep=keep)
        result = crop_lumigraph_dir(directory, out, settings, phase_progress())
        crop = result["crop"]
        text = f"lumigraph: {out} ({crop['faces_out']} of {crop['faces_in']} proxy faces kept)"
        emit(result, as_json, text)

    run(as_json, body)


@lumigraph_app.command("render")
def lumigraph_render(
    directory: Annotated[
        Path, typer.Argument(metavar="DIR", help="A lumigraph directory, or a morph directory (a video).")
    ],
    out: Annotated[
        Path, typer.Option("--out", metavar="DIR", help="Output .png for one camera; .mp4 or a folder for a video.")
    ],
    view: Annotated[
        str | None, typer.Option("--view", metavar="NAME", help="Render from this view's camera.", show_default=False)
    ] = None,
    camera: Annotated[
        Path | None,
        typer.Option(
            "--camera", metavar="FILE", help="A camera JSON (one calibration.json camera entry).", show_default=False
        ),
    ] = None,
    hold_out: Annotated[
        bool, typer.Option("--hold-out", help="With --view: leave that view out and compare against it (PSNR).")
    ] = False,
    k: Annotated[int, typer.Option("--k", metavar="K", help="Blend the k best cameras per pixel.")] = 4,
    frames: Annotated[int, typer.Option("--frames", metavar="N", help="Video frames (no --view/--camera).")] = 120,
    fps: Annotated[int, typer.Option("--fps", metavar="N", help="Video frames per second.")] = 24,
    as_json: JsonOption = False,
) -> None:
    """Unstructured lumigraph rendering (Buehler et al. 2001) from a camera, or a video from a camera moving
    around the object (for a morph directory, alpha goes from 0 to 1 during the video)."""

    def body() -> None:
        from pipeline.lumigraph_render import LumigraphRenderSettings, render_lumigraph
        from rigctl.display import phase_progress

        check_video(frames, fps)
        settings = LumigraphRenderSettings(view, camera, hold_out, k, frames, fps)
        result = render_lumigraph(directory, out, settings, phase_progress())
        emit(result, as_json, f"rendered {out}")

    run(as_json, body)


def register(root: typer.Typer) -> None:
    root.command("morph")(morph)
    root.add_typer(lumigraph_app, name="lumigraph")
