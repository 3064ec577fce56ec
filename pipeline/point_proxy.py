"""A proxy mesh from the sparse points of a reconstruction: the shared step of lumigraphs built from photos
(`pipeline.photo_lumigraph`) and of COLMAP models imported without a proxy (`pipeline.lumigraph.import_colmap`).

- `triangulate_tracks`: 3D points from 2D observations grouped into tracks (a COLMAP model's POINTS2D with their
  POINT3D_ID when points3D.txt is absent), with known cameras: the point nearest to every observing ray (least
  squares), kept when it lies in front of every observing camera, its rays meet at 2 degrees or more, and it
  reprojects within `max_error_px` into every observing view.
- `proxy_from_points`: screened Poisson (`pipeline.reconstruct`) through the points, normals oriented towards the
  cameras that observed each point, with the settings `POINT_PROXY_SETTINGS`: no merging (the points are sparse),
  depth 7, low-density faces trimmed, since a photographed scene is open (a table top around the object) and Poisson
  would otherwise close it into a blob.

This module imports neither `pipeline.lumigraph` nor `pipeline.photogrammetry`, so both can use it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.reconstruct import reconstruct
from pipeline.reconstruct_settings import ReconstructSettings
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh

# On the real cube this took the Chamfer distance to the shipped proxy from 7.6 % (closed) to 2.8 % of its diagonal.
POINT_PROXY_SETTINGS = ReconstructSettings(
    poisson_depth=7,
    voxel_size=0.0,
    outlier_neighbours=8,
    smooth_iterations=0,
    normal_neighbours=10,
    trim="faces",
    trim_density_drop=1.0,
)
MIN_PROXY_POINTS = 16


def proxy_from_points(
    points: np.ndarray,
    colours: np.ndarray,
    viewpoints: np.ndarray | None,
    settings: ReconstructSettings | None = None,
    where: str = "",
) -> tuple[TriangleMesh, dict]:
    """A proxy mesh (vertex colours BGR in [0, 1]) through sparse points (P, 3) float64 with colours (P, 3) uint8
    BGR, normals oriented towards viewpoints (P, 3) (the mean centre of the cameras observing each point; None:
    MeshLab's orientation). Returns the mesh and `reconstruct`'s stats. ConfigError (prefixed by `where`) when there
    are fewer than 16 points."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    prefix = f"{where}: " if where else ""
    if len(points) < MIN_PROXY_POINTS:
        raise ConfigError(
            f"{prefix}only {len(points)} 3D points to build a proxy mesh from (at least {MIN_PROXY_POINTS}); "
            "the photos overlap too little or have too little texture"
        )
    try:
        return reconstruct(points, colours, settings or POINT_PROXY_SETTINGS, viewpoints=viewpoints)
    except ConfigError as exc:
        raise ConfigError(f"{prefix}building the proxy mesh from {len(points)} points: {exc}") from None


def triangulate_tracks(
    cameras: Sequence[CameraModel],
    track_ids: np.ndarray,
    views: np.ndarray,
    pixels: np.ndarray,
    *,
    max_error_px: float = 2.0,
    min_angle_deg: float = 2.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Points from observations with known cameras.

    cameras: the views' CameraModel (T_cam_rig into each camera); observations as three aligned arrays: track_ids
    (M,) int (one id per 3D point), views (M,) int indices into `cameras`, pixels (M, 2) float64 in the camera's
    pixels (centres at integers). Returns the kept track ids (P,), points (P, 3) float64 in the cameras' frame,
    viewpoints (P, 3) (the mean centre of each point's cameras) and stats (tracks, kept, and the counts rejected
    as too short, behind a camera, too narrow, or off by more than max_error_px).
    """
    track_ids = np.asarray(track_ids, np.int64).ravel()
    views = np.asarray(views, np.int64).ravel()
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    centres = np.array([camera.center_rig for camera in cameras]).reshape(-1, 3)
    directions = np.zeros((len(pixels), 3))
    for index, camera in enumerate(cameras):
        chosen = views == index
        if chosen.any():
            normalized = camera.undistort_points(pixels[chosen])
            rays = np.concatenate([normalized, np.ones((len(normalized), 1))], axis=1)
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            directions[chosen] = rays @ camera.T_cam_rig.R  # camera frame -> rig frame: R^T d
    unique, track = np.unique(track_ids, return_inverse=True)
    counts = np.bincount(track, minlength=len(unique))
    # least squares: sum over rays of (I - d d^T) x = sum of (I - d d^T) c
    projector = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    normal = np.zeros((len(unique), 3, 3))
    right = np.zeros((len(unique), 3))
    np.add.at(normal, track, projector)
    np.add.at(right, track, np.einsum("mij,mj->mi", projector, centres[views]))
    long_enough = counts >= 2
    solvable = long_enough & (np.linalg.cond(normal) < 1e8)
    points = np.full((len(unique), 3), np.nan)
    points[solvable] = np.linalg.solve(normal[solvable], right[solvable][:, :, None])[:, :, 0]
    good = solvable.copy()
    # in front of every camera and within max_error_px of every observation
    error = np.zeros(len(pixels))
    depth = np.zeros(len(pixels))
    for index, camera in enumerate(cameras):
        chosen = np.flatnonzero((views == index) & solvable[track])
        if len(chosen):
            projected, z = camera.project(points[track[chosen]])
            error[chosen] = np.linalg.norm(projected - pixels[chosen], axis=1)
            depth[chosen] = z
    behind = np.zeros(len(unique), bool)
    np.logical_or.at(behind, track, depth <= 0)
    off = np.zeros(len(unique), bool)
    np.logical_or.at(off, track, ~(error <= max_error_px))
    # the widest angle between the point's rays: against the mean ray, twice the largest deviation bounds it
    to_point = points[track] - centres[views]
    to_point /= np.maximum(np.linalg.norm(to_point, axis=1, keepdims=True), 1e-300)
    mean_ray = np.zeros((len(unique), 3))
    np.add.at(mean_ray, track, to_point)
    mean_ray /= np.maximum(np.linalg.norm(mean_ray, axis=1, keepdims=True), 1e-300)
    deviation = np.zeros(len(unique))
    np.maximum.at(deviation, track, np.arccos(np.clip(np.einsum("ij,ij->i", to_point, mean_ray[track]), -1, 1)))
    narrow = 2 * deviation < np.radians(min_angle_deg)
    good &= ~behind & ~off & ~narrow
    viewpoint_sum = np.zeros((len(unique), 3))
    np.add.at(viewpoint_sum, track, centres[views])
    viewpoints = viewpoint_sum / np.maximum(counts, 1)[:, None]
    stats = {
        "tracks": len(unique),
        "kept": int(good.sum()),
        "too_short": int((~long_enough).sum()),
        "behind": int((solvable & behind).sum()),
        "narrow": int((solvable & ~behind & narrow).sum()),
        "off": int((solvable & ~behind & ~narrow & off).sum()),
    }
    return unique[good], points[good], viewpoints[good], stats
