"""Read a caliscope project (https://github.com/mprib/caliscope): its board, its calibrated cameras, its recorded
extrinsic videos with their frame times, and its own corner detections — to calibrate such a recording here and
compare with caliscope's result.

Layout read (as in ../shared/data/caliscope-4cam-charuco): `charuco.toml` (columns, rows, square_size_override_cm,
aruco_scale, dictionary, inverted), `camera_array.toml` (`[cameras.N]` with size, matrix, distortions, rotation and
translation: x_cam = R x_world + t), and `calibration/extrinsic/cam_N.mp4` with `timestamps.csv` (sync_index,
cam_id, frame_time): the k-th frame of cam_N.mp4 is the k-th row of cam_id N. `CHARUCO/xy_CHARUCO.csv` holds
caliscope's detections (sync_index, cam_id, keypoint_id, img_loc_x, img_loc_y).
"""

from __future__ import annotations

import csv
import tomllib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibrate.detect import detect_board
from calibrate.observations import BoardObservations
from rig.boards import BoardSpec
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform

_DICTIONARIES = {"DICT_4X4_1000": "4x4_1000", "DICT_5X5_1000": "5x5_1000", "DICT_APRILTAG_36h11": "apriltag_36h11"}


def _toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}; is this a caliscope project folder?") from None


def caliscope_board(project: Path) -> BoardSpec:
    """The project's ChArUco board. caliscope's `columns` count squares along the board's x (OpenCV's squares_x)."""
    config = _toml(Path(project) / "charuco.toml")
    if config["dictionary"] not in _DICTIONARIES:
        raise ConfigError(f"{project}/charuco.toml: dictionary {config['dictionary']} is not supported here")
    square_m = config["square_size_override_cm"] / 100
    return BoardSpec(
        squares_x=config["columns"],
        squares_y=config["rows"],
        square_m=square_m,
        marker_m=square_m * config["aruco_scale"],
        dictionary=_DICTIONARIES[config["dictionary"]],
        inverted=bool(config.get("inverted", False)),
    )


def caliscope_cameras(project: Path) -> dict[str, CameraModel]:
    """caliscope's calibrated cameras by view name `cam_N`, T_cam_rig = their world-to-camera transform."""
    cameras = {}
    for key, entry in sorted(_toml(Path(project) / "camera_array.toml")["cameras"].items(), key=lambda kv: int(kv[0])):
        T = Transform(np.array(entry["rotation"]), np.array(entry["translation"]))
        cameras[f"cam_{key}"] = CameraModel(tuple(entry["size"]), np.array(entry["matrix"]), entry["distortions"], T)
    return cameras


@dataclass
class CaliscopeRecording:
    """Our detections in the extrinsic videos. observations: frames named by sync index; frame_times_s: per frame
    name the mean of its cameras' frame times (s); view_times_s[(view, frame)]: each camera's own recorded time."""

    observations: BoardObservations
    frame_times_s: dict[str, float]
    view_times_s: dict[tuple[str, str], float]
    images: int
    images_with_board: int


def _timestamps(extrinsic: Path) -> list[dict[str, str]]:
    path = extrinsic / "timestamps.csv"
    if not path.is_file():
        raise ConfigError(f"{path} is missing; the caliscope extrinsic recording needs its timestamps.csv")
    with path.open() as f:
        return list(csv.DictReader(f))


def caliscope_recording(project: Path, spec: BoardSpec | None = None) -> CaliscopeRecording:
    """Detect `spec` (default: the project's board) in every frame of the extrinsic videos."""
    extrinsic = Path(project) / "calibration" / "extrinsic"
    spec = spec or caliscope_board(project)
    rows = _timestamps(extrinsic)
    camera_ids = sorted({int(row["cam_id"]) for row in rows})
    views = tuple(f"cam_{n}" for n in camera_ids)
    syncs = sorted({int(row["sync_index"]) for row in rows})
    view_times: dict[tuple[str, str], float] = {}
    detections, sizes = [], {}
    images = with_board = 0
    for c, n in enumerate(camera_ids):
        mine = [row for row in rows if int(row["cam_id"]) == n]
        video = cv2.VideoCapture(str(extrinsic / f"cam_{n}.mp4"))
        try:
            for row in mine:
                ok, image = video.read()
                if not ok:
                    break
                images += 1
                sizes[views[c]] = (image.shape[1], image.shape[0])
                view_times[(views[c], row["sync_index"])] = float(row["frame_time"])
                detection = detect_board(image, spec)
                if len(detection):
                    with_board += 1
                    detections.append((views[c], str(int(row["sync_index"])), detection))
        finally:
            video.release()
    if not detections:
        raise ConfigError(f"no board found in the videos of {extrinsic} (or OpenCV cannot decode them)")
    per_frame = defaultdict(list)
    for (_, name), t in view_times.items():
        per_frame[name].append(t)
    observations = BoardObservations.from_detections(
        views, tuple(str(s) for s in syncs), sizes, spec.chessboard_corners(), detections
    )
    times = {name: float(np.mean(values)) for name, values in per_frame.items()}
    return CaliscopeRecording(observations, times, view_times, images, with_board)


def caliscope_corners(project: Path, like: BoardObservations) -> BoardObservations:
    """caliscope's own detections (xy_CHARUCO.csv) as observations with the views and frames of `like`."""
    path = Path(project) / "calibration" / "extrinsic" / "CHARUCO" / "xy_CHARUCO.csv"
    if not path.is_file():
        raise ConfigError(f"{path} is missing (caliscope's detections)")
    view_index = {view: c for c, view in enumerate(like.views)}
    frame_index = {name: f for f, name in enumerate(like.frames)}
    camera, frame, corner, pixel = [], [], [], []
    with path.open() as f:
        for row in csv.DictReader(f):
            view, name = f"cam_{row['cam_id']}", row["sync_index"]
            if view in view_index and name in frame_index:
                camera.append(view_index[view])
                frame.append(frame_index[name])
                corner.append(int(row["keypoint_id"]))
                pixel.append((float(row["img_loc_x"]), float(row["img_loc_y"])))
    order = np.lexsort((corner, frame, camera))
    return BoardObservations(
        like.views,
        like.frames,
        like.image_sizes,
        like.board_points,
        np.array(camera, dtype=np.int64)[order],
        np.array(frame, dtype=np.int64)[order],
        np.array(corner, dtype=np.int64)[order],
        np.array(pixel, dtype=np.float64).reshape(-1, 2)[order],
    )
