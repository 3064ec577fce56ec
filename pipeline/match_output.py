"""A match on disk: `write_match` matches an image file to a model directory and writes the inferred light field
(`views/r<row>c<col>.png` and `views/r<row>c<col>.mask.png`) and `match.json` (the input and
`MatchResult.to_json`) into a new folder, atomically (through `<out>.partial`); `read_match` reads a match folder back
for rendering (`pipeline.render_output`). The format's one owner."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.lightfield import read_image
from pipeline.match import DEFAULT_SOLVER, DEFAULT_SYNTHESIS, match_image
from pipeline.model import LightFieldModel
from pipeline.render import TextureAt, texture_from_views
from rig.errors import ConfigError, ModelError, StorageError


@dataclass(frozen=True)
class MatchSettings:
    """How to match (`pipeline.match.match_image`): view, the known pose as a view name or "auto" to estimate it;
    solver, one of `pipeline.match.SOLVERS`; synthesis, one of `pipeline.match.SYNTHESES`."""

    view: str = "auto"
    solver: str = DEFAULT_SOLVER
    synthesis: str = DEFAULT_SYNTHESIS


def write_match(
    image_path: Path,
    model_dir: Path,
    out: Path,
    mask_path: Path | None = None,
    settings: MatchSettings | None = None,
) -> dict[str, Any]:
    """Match the image file `image_path` (any size with the model's aspect ratio) to the model in `model_dir` and
    write every inferred view to the new folder `out`: views/<view>.png (uint8 BGR), views/<view>.mask.png (0/255)
    and match.json. mask_path: the subject's mask (an image of the input's size, > 127 = subject; default: segmented
    against the model's plates). Returns the summary: ok, out, pose, low_confidence, reasons, timings_s.
    StorageError when `out` exists and is not empty or an input cannot be read; ConfigError when the mask's size is
    not the image's; ModelError from the matcher (pipeline.match)."""
    settings = settings or MatchSettings()
    model_dir, out = (Path(p).resolve() if not Path(p).name else Path(p) for p in (model_dir, out))  # "" or "."
    if out.exists() and not out.is_dir():
        raise StorageError(f"--out {out} exists and is not a directory; give a new or empty directory for the match")
    if out.exists() and any(out.iterdir()):
        raise StorageError(f"--out {out} exists and is not empty; matches are never overwritten")
    model = LightFieldModel(model_dir)
    image = read_image(image_path)
    _check_resolution(image, model, image_path)
    mask = None
    if mask_path is not None:
        mask = read_image(mask_path)[..., 0] > 127
        if mask.shape != image.shape[:2]:
            raise ConfigError(f"--mask {mask_path}: {mask.shape[::-1]} but the image is {image.shape[1::-1]}")
    view = None if settings.view == "auto" else settings.view
    result = match_image(model, image, mask, view, settings.solver, synthesis=settings.synthesis)
    partial = out.with_name(out.name + ".partial")
    (partial / "views").mkdir(parents=True, exist_ok=True)
    for name, picture, picture_mask in zip(model.views, result.images, result.masks, strict=True):
        pixels = (np.clip(picture, 0, 1) * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(partial / "views" / f"{name}.png"), pixels)
        cv2.imwrite(str(partial / "views" / f"{name}.mask.png"), picture_mask.astype(np.uint8) * 255)
    document = {"input": str(image_path), **result.to_json(model)}
    (partial / "match.json").write_text(json.dumps(document, indent=2))
    if out.exists():
        out.rmdir()
    partial.rename(out)
    return {"ok": True, "out": str(out), **{k: document[k] for k in ("pose", "low_confidence", "reasons", "timings_s")}}


MIN_INPUT_SCALE = 0.25  # the input may be upsampled at most 4x to the model's views


def _check_resolution(image: np.ndarray, model: LightFieldModel, image_path: Path) -> None:
    """ModelError when `image` ((H, W, 3)) is too small to be matched: the matcher resizes it to the model's views,
    and upsampled more than 1 / MIN_INPUT_SCALE times it holds no detail for the pose search, the flow to the model
    or the texture (a 1x1 image would be "matched" to whatever the average looks like)."""
    width, height = model.size
    need = (max(1, round(width * MIN_INPUT_SCALE)), max(1, round(height * MIN_INPUT_SCALE)))
    if image.shape[1] < need[0] or image.shape[0] < need[1]:
        raise ModelError(
            f"{image_path} is {image.shape[1]}x{image.shape[0]} px, too small to match to the model's "
            f"{width}x{height} views; give an image of at least {need[0]}x{need[1]} px (ideally the model's size)"
        )


def read_match(model: LightFieldModel, match_dir: Path) -> tuple[list[float], list[float], TextureAt | None]:
    """(b, c, texture_at or None) of a match directory (match.json from `write_match`): when its inferred views are
    there at the model's size, their textures (details included) are used instead of sum b_i T_i. StorageError
    without a readable match.json with b and c lists; ConfigError when they do not fit the model's prototypes."""
    path = Path(match_dir) / "match.json"
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise StorageError(f"{match_dir} is not a match directory: no match.json (make one with rig match)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise StorageError(f"cannot read {path}: {exc}") from None
    b, c = document.get("b"), document.get("c")
    if not isinstance(b, list) or not isinstance(c, list):
        raise StorageError(f"{path} has no b and c weight lists")
    if len(b) != model.prototypes or len(c) != model.prototypes:
        raise ConfigError(
            f"{path} has {len(b)} weights, the model {model.directory} {model.prototypes} prototypes: the match was "
            "made against another model"
        )
    texture_at = texture_from_views(model, Path(match_dir) / "views", b, c)
    return [float(v) for v in b], [float(v) for v in c], texture_at
