"""Board observations from stored calibration captures: detect the board in every frame of every capture."""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2

from calibrate.detect import BoardDetection, detect_board, require_detections
from calibrate.observations import BoardObservations
from capture.store import read_manifest
from rig.boards import BoardSpec
from rig.errors import ConfigError


def board_spec_of(capture_dir: Path) -> BoardSpec | None:
    """The board a sim capture shows (from its ground truth), or None."""
    import json

    scene = Path(capture_dir) / "ground_truth" / "scene.json"
    if not scene.is_file():
        return None
    info = json.loads(scene.read_text())
    return BoardSpec.from_json(info["board"], str(scene)) if "board" in info else None


def detect_jobs(
    jobs: list[tuple[str, str, Path]], spec: BoardSpec, on_image: Callable[[int, int], None] | None = None
) -> list[tuple[str, str, Path, tuple[int, int], BoardDetection]]:
    """Detect the board in each (frame name, view, image path) on two threads (OpenCV releases the GIL); returns
    (frame name, view, path, (width, height), detection) in the same order. ConfigError for an unreadable image."""
    done = [0]
    lock = threading.Lock()

    def detect(job: tuple[str, str, Path]) -> tuple[str, str, Path, tuple[int, int], BoardDetection]:
        name, view, path = job
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ConfigError(f"cannot read image {path}")
        detection = detect_board(image, spec)
        with lock:
            done[0] += 1
            if on_image is not None:
                on_image(done[0], len(jobs))
        return name, view, path, (image.shape[1], image.shape[0]), detection

    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(detect, jobs))


def observations_from_captures(
    capture_dirs: list[Path],
    spec: BoardSpec,
    on_image: Callable[[int, int], None] | None = None,
    first_frameset: dict[str, BoardDetection] | None = None,
) -> tuple[BoardObservations, dict[str, int]]:
    """Detect the board in every frame. Frames are named `<capture-id>/<kkk>`; views are the cameras of the first
    capture (every capture must have the same cameras and image sizes). Returns the observations and a summary:
    images, images_with_board, and turntable_deg (frames taken on the turntable at a commanded angle, by name).
    `first_frameset`, when given, is filled with the detections of the first capture's first frameset by view (for
    the colour correction, which samples that frameset's squares)."""
    jobs = []
    turntable: dict[str, float] = {}
    views: list[str] | None = None
    for directory in capture_dirs:
        manifest = read_manifest(directory)
        if not manifest.get("complete"):
            raise ConfigError(f"{directory} is not a complete capture (status {manifest.get('status')!r})")
        capture_views = sorted(manifest["camera_settings"])
        if views is None:
            views = capture_views
        elif capture_views != views:
            raise ConfigError(f"{directory} has other cameras than {capture_dirs[0]}; calibrate one rig at a time")
        for frameset in manifest["framesets"]:
            frame_name = f"{manifest['capture_id']}/{frameset['index']:03d}"
            if frameset.get("turntable_deg") is not None:
                turntable[frame_name] = float(frameset["turntable_deg"])
            for view, entry in frameset["views"].items():
                jobs.append((frame_name, view, Path(directory) / entry["path"]))
    assert views is not None
    frames = sorted({name for name, _, _ in jobs})
    results = detect_jobs(jobs, spec, on_image)
    require_detections({f"{name}/{view}": d for name, view, _, _, d in results}, spec)
    if first_frameset is not None and results:
        first_name = results[0][0]
        first_frameset.update({view: d for name, view, _, _, d in results if name == first_name})
    sizes: dict[str, tuple[int, int]] = {}
    for _, view, _, size, _ in results:
        if sizes.setdefault(view, size) != size:
            raise ConfigError(f"camera {view}: images of different sizes ({sizes[view]} and {size}); one size a camera")
    observations = BoardObservations.from_detections(
        tuple(views), tuple(frames), sizes, spec.chessboard_corners(), ((v, n, d) for n, v, _, _, d in results)
    )
    with_board = sum(1 for *_, detection in results if len(detection.ids))
    return observations, {"images": len(jobs), "images_with_board": with_board, "turntable_deg": turntable}
