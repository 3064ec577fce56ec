"""A moving virtual camera through a lumigraph's cameras, and the morph video: every frame an unstructured lumigraph
rendering (`pipeline.ulr`) of the stage of its α, from a camera that moves along the path (seed 001's videos)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.lumigraph import Lumigraph
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform


def orbit_keys(cameras: Sequence[CameraModel], centre: np.ndarray, count: int = 12) -> list[int]:
    """Indices of up to `count` cameras spread evenly in azimuth about `centre` (3,), ordered by azimuth. The
    azimuth is measured in the plane of the camera centres' two main directions (the turntable plane for a sweep,
    whatever an SfM model's frame)."""
    if not cameras:
        raise ConfigError("a camera path needs at least one camera")
    centres = np.array([camera.center_rig for camera in cameras]) - np.asarray(centre, dtype=np.float64)
    if len(cameras) < 3:
        return list(range(len(cameras)))
    _, _, axes = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=False)
    azimuth = np.arctan2(centres @ axes[1], centres @ axes[0])
    order = np.argsort(azimuth)
    if len(order) <= count:
        return [int(i) for i in order]
    picks = np.linspace(0, len(order), count, endpoint=False).astype(int)
    return [int(order[i]) for i in picks]


def camera_path(keys: Sequence[CameraModel], frames: int, closed: bool = True) -> list[CameraModel]:
    """`frames` cameras moving through the key cameras: centres interpolated linearly, orientations by slerp, the
    intrinsics of the first key. `closed` returns to the first key at the end."""
    if frames < 1:
        raise ConfigError(f"a camera path needs at least one frame, got {frames}")
    keys = list(keys)
    if len(keys) == 1:
        return [keys[0]] * frames
    stops = [*keys, keys[0]] if closed else keys
    centres = np.array([camera.center_rig for camera in stops])
    rotations = Rotation.from_matrix(np.array([camera.T_cam_rig.R.T for camera in stops]))  # R_rig_cam
    times = np.arange(len(stops), dtype=np.float64)
    slerp = Slerp(times, rotations)
    at = np.linspace(0.0, times[-1], frames, endpoint=not closed) if frames > 1 else np.zeros(1)
    R_rig_cam = slerp(at).as_matrix()
    path = []
    first = keys[0]
    for t, R in zip(at, R_rig_cam, strict=True):
        i = min(int(np.floor(t)), len(stops) - 2)
        w = t - i
        c = (1 - w) * centres[i] + w * centres[i + 1]
        T_rig_cam = Transform(R, c)
        path.append(CameraModel(first.image_size, first.K, first.dist, T_rig_cam.inverse()))
    return path


def morph_frames(
    load_stage: Callable[[int], Lumigraph], stages: int, cameras: Sequence[CameraModel], k: int = 4
) -> Iterator[np.ndarray]:
    """Frame f: stage round(f (M − 1) / (F − 1)) rendered by ULR from cameras[f]; (H, W, 3) uint8 BGR, black where
    the proxy is not seen. `load_stage(kk)` opens a stage; the current one is kept, so each is read once."""
    from pipeline.ulr import render

    current: tuple[int, Lumigraph] | None = None
    total = len(cameras)
    for frame, camera in enumerate(cameras):
        stage = round(frame * (stages - 1) / max(total - 1, 1))
        if current is None or current[0] != stage:
            current = (stage, load_stage(stage))
        image, mask = render(current[1], camera, k=k)
        yield np.where(mask[..., None], image, 0).astype(np.uint8)


def morph_video(
    stage_dirs: Sequence[Path], out: str | Path, frames: int = 120, fps: float = 24, k: int = 4
) -> dict[str, Any]:
    """The morph video of a finished morph: the camera circles the first stage's cameras once while α goes 0 → 1."""
    from pipeline.lumigraph import load
    from pipeline.video import write_video

    if len(stage_dirs) < 2:
        raise ConfigError(f"a morph video needs at least 2 stages, got {len(stage_dirs)}")
    first = load(stage_dirs[0])
    keys = [first.cameras[i] for i in orbit_keys(first.cameras, first.proxy.vertices.mean(axis=0))]
    path = camera_path(keys, frames)
    return write_video(
        morph_frames(lambda kk: first if kk == 0 else load(stage_dirs[kk]), len(stage_dirs), path, k), out, fps
    )
