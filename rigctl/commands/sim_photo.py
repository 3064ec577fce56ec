"""`rig sim photo`: a photo of a sim subject from a camera that is not a rig camera (between or beyond the grid
positions, nearer or farther, another focal length, roll, backdrop or exposure), with its ground truth; for trying
`rig match` on photos that do not come from the rig."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from rigctl.options import JsonOption, RigOption, SeedOption, command_group, emit, parse_subject, run

app = command_group("The simulated rig's extras: photos from cameras that are not rig cameras.")


@app.command("photo")
def photo_command(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            metavar="PATH",
            help="Output image (.png); .mask.png, .depth.png and .json (the truth) are written beside it.",
        ),
    ],
    subject: Annotated[
        str | None, typer.Option("--subject", "-s", metavar="N", help="Subject number N >= 1.", show_default=False)
    ] = None,
    sim_scene: Annotated[
        str, typer.Option("--sim-scene", metavar="NAME|PATH", help="person, person-b, or another sim scene.")
    ] = "person",
    view: Annotated[
        str | None,
        typer.Option(
            "--view", metavar="ID", help="A rig camera exactly (r<row>c<col>); else --row/--col.", show_default=False
        ),
    ] = None,
    row: Annotated[
        float | None,
        typer.Option("--row", metavar="ROW", help="Grid row (fractions between views).", show_default=False),
    ] = None,
    col: Annotated[
        float | None,
        typer.Option("--col", metavar="COL", help="Grid column (fractions between views).", show_default=False),
    ] = None,
    distance_scale: Annotated[
        float, typer.Option("--distance-scale", metavar="X", help="Distance to the table axis, x the rig's.")
    ] = 1.0,
    focal_scale: Annotated[float, typer.Option("--focal-scale", metavar="X", help="Focal length, x the rig's.")] = 1.0,
    roll: Annotated[float, typer.Option("--roll", metavar="DEG", help="Roll about the optical axis, degrees.")] = 0.0,
    backdrop: Annotated[
        str,
        typer.Option(
            "--backdrop",
            metavar="rig|B,G,R|pattern:SEED",
            help="The rig's backdrop, another plain colour (BGR fractions), or a textured wall.",
        ),
    ] = "rig",
    exposure: Annotated[float, typer.Option("--exposure", metavar="X", help="Exposure, x the rig's.")] = 1.0,
    table: Annotated[float, typer.Option("--table", metavar="DEG", help="Turntable angle, degrees.")] = 0.0,
    seed: SeedOption = None,
    rig_file: RigOption = None,
    as_json: JsonOption = False,
) -> None:
    """Render one photo of a sim subject by a camera anywhere, and write it with its mask, depth and truth."""

    def body() -> None:
        from rig.config import resolve_config
        from rig.errors import ConfigError
        from sim.offrig import GridPose, pattern_backdrop, render_photo, write_photo
        from sim.scenes import make_scene

        config = resolve_config(rig_file)
        if config.rig.backend != "sim":
            raise ConfigError(f"rig sim photo renders the simulated rig; {config.source} selects {config.rig.backend}")
        camera: Any
        if view is not None:
            if row is not None or col is not None or (distance_scale, focal_scale, roll) != (1.0, 1.0, 0.0):
                raise ConfigError("--view is a rig camera exactly; leave out --row/--col and the scales, or drop it")
            camera = view
        elif row is None or col is None:
            raise ConfigError("give --view ID, or both --row and --col (fractional grid position)")
        else:
            camera = GridPose(row, col, distance_scale, focal_scale, roll)
        chosen: Any = None
        if backdrop.startswith("pattern"):
            _, _, number = backdrop.partition(":")
            if not number.isdigit():
                raise ConfigError(f"--backdrop {backdrop!r}: a textured wall is pattern:SEED (e.g. pattern:1)")
            chosen = pattern_backdrop(int(number))
        elif backdrop != "rig":
            try:
                chosen = tuple(float(v) for v in backdrop.split(","))
            except ValueError:
                raise ConfigError(f"--backdrop {backdrop!r}: rig, B,G,R (fractions 0..1) or pattern:SEED") from None
        scene = make_scene(sim_scene, parse_subject(subject))
        photo = render_photo(
            config, scene, camera, backdrop=chosen, exposure=exposure, table_deg=table, seed=0 if seed is None else seed
        )
        paths = write_photo(photo, out)
        emit({"ok": True, **paths, "truth": photo.truth}, as_json, f"photo written: {out}")

    run(as_json, body)


def register(parent: typer.Typer) -> None:
    parent.add_typer(app, name="sim")
