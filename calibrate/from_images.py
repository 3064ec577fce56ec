"""Board observations from a plain image folder: `DIR/<camera-name>/<frame>.png|jpg`, from any rig.

Each sub-directory is a camera (its name is the view name, as is); each image file in it (png, jpg, jpeg, any case)
is a frame named by its stem, and frames are matched across cameras by that stem. Other files are ignored.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from calibrate.detect import require_detections
from calibrate.from_captures import detect_jobs
from calibrate.observations import BoardObservations
from rig.boards import BoardSpec
from rig.errors import ConfigError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def natural_key(name: str) -> tuple:
    """Sort key that orders the digit runs of `name` by value: cam_2 < cam_10, "9" < "10"."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(part) if i % 2 else part.casefold() for i, part in enumerate(parts)), name


def camera_images(folder: Path) -> dict[str, dict[str, Path]]:
    """Per camera (sub-directory name, naturally sorted), its images by frame name (file stem, naturally sorted).
    Raises ConfigError for a missing folder, a folder without camera sub-directories, a camera without images or a
    frame name used twice within one camera."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"image folder {folder} does not exist or is not a directory")
    cameras: dict[str, dict[str, Path]] = {}
    camera_dirs = sorted(
        (p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")), key=lambda p: natural_key(p.name)
    )
    if not camera_dirs:
        raise ConfigError(f"image folder {folder} has no camera sub-directories (expected DIR/<camera>/<frame>.png)")
    for camera_dir in camera_dirs:
        images: dict[str, Path] = {}
        for path in sorted(camera_dir.iterdir(), key=lambda p: natural_key(p.name)):
            if not path.is_file() or path.name.startswith(".") or path.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            if path.stem in images:
                raise ConfigError(
                    f"camera {camera_dir.name}: frame {path.stem!r} appears twice ({images[path.stem].name} and "
                    f"{path.name}); one image a frame"
                )
            images[path.stem] = path
        if not images:
            raise ConfigError(f"camera {camera_dir.name}: no images ({', '.join(IMAGE_SUFFIXES)}) in {camera_dir}")
        cameras[camera_dir.name] = dict(sorted(images.items(), key=lambda item: natural_key(item[0])))
    return cameras


def observations_from_image_folder(
    folder: Path, spec: BoardSpec, on_image: Callable[[int, int], None] | None = None
) -> tuple[BoardObservations, dict]:
    """Detect the board in every image of `folder` (`<camera>/<frame>.png|jpg`). Views are the camera names,
    naturally sorted; frames the union of the file stems, naturally sorted. Images without the board are skipped.
    Returns the observations and counts: images, images_with_board, and per camera
    (`cameras[name] = {"images": n, "images_with_board": m}`)."""
    cameras = camera_images(folder)
    views = list(cameras)
    jobs = [(frame_name, view, path) for view, images in cameras.items() for frame_name, path in images.items()]
    frames = sorted({name for name, _, _ in jobs}, key=natural_key)
    results = detect_jobs(jobs, spec, on_image)
    sizes: dict[str, tuple[int, int]] = {}
    first_of_size: dict[str, Path] = {}
    for _, view, path, size, _ in results:
        if sizes.setdefault(view, size) != size:
            raise ConfigError(
                f"camera {view}: images of different sizes ({sizes[view][0]}x{sizes[view][1]} in "
                f"{first_of_size[view].name} and {size[0]}x{size[1]} in {path.name}); one size a camera"
            )
        first_of_size.setdefault(view, path)
    require_detections({f"{view}/{name}": d for name, view, _, _, d in results}, spec)
    per_camera = {view: {"images": len(images), "images_with_board": 0} for view, images in cameras.items()}
    for _, view, _, _, detection in results:
        if len(detection.ids):
            per_camera[view]["images_with_board"] += 1
    blind = [view for view, counts in per_camera.items() if counts["images_with_board"] == 0]
    if blind:
        raise ConfigError(
            f"camera{'s' if len(blind) > 1 else ''} {', '.join(blind)}: the calibration board was found in none of "
            f"{'their' if len(blind) > 1 else 'its'} images; check that camera's images (or leave its folder out)"
        )
    observations = BoardObservations.from_detections(
        tuple(views), tuple(frames), sizes, spec.chessboard_corners(), ((v, n, d) for n, v, _, _, d in results)
    )
    with_board = sum(counts["images_with_board"] for counts in per_camera.values())
    return observations, {"images": len(jobs), "images_with_board": with_board, "cameras": per_camera}
