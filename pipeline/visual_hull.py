"""Visual hulls: the volume whose projection lies inside every calibrated silhouette (voxel carving), meshed with
marching cubes (`skimage.measure.marching_cubes`).

Rather than a binary occupancy, every voxel centre gets an approximate signed distance to the hull: per camera the
signed distance of its projection to the mask's boundary (pixels, from `cv2.distanceTransform`, positive inside),
scaled to metres by the pixel footprint at its depth (z / f), and the minimum over the cameras (the hull is the
intersection of the silhouette cones). Marching cubes at level 0 then places the surface to a fraction of a voxel
instead of on voxel faces. A voxel that projects outside a camera's image, or behind it, is not constrained by that
camera; the volume is padded with one outside layer so the mesh is always closed.

Frames: `cameras[i].T_cam_rig` maps points of the hull's frame (for a turntable sweep the table frame) into camera i;
`bounds` and the mesh are in that frame, in its units (metres for captures).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.warp import sample_points
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh

_COARSE_RESOLUTION = 32  # voxels along the longest side of the first, whole-box carving


def visual_hull(
    masks: Sequence[np.ndarray | None],
    cameras: Sequence[CameraModel],
    bounds: np.ndarray,
    resolution: int = 128,
) -> TriangleMesh:
    """The visual hull of `masks` seen by `cameras`, inside the box `bounds`, as a closed triangle mesh (CCW outward).

    masks: (H, W) bool per camera, its image size (None: that camera does not constrain the hull).
    bounds: (2, 3) the box's minimum and maximum corner. resolution: voxels along the box's longest side (the
    others in proportion, same cubic voxel). ConfigError when the lists disagree, a mask has the wrong size, no mask
    is given, or nothing is left inside every silhouette (the masks or cameras do not agree: check the calibration).
    """
    occupancy, origin, voxel = carve(masks, cameras, bounds, resolution)
    return hull_mesh(occupancy, origin, voxel)


def carve(
    masks: Sequence[np.ndarray | None],
    cameras: Sequence[CameraModel],
    bounds: np.ndarray,
    resolution: int = 128,
) -> tuple[np.ndarray, np.ndarray, float]:
    """The signed-distance volume (nx, ny, nz) float32 (metres, positive inside the hull), the centre of voxel
    (0, 0, 0) (3,) and the voxel size: what `visual_hull` meshes."""
    if len(masks) != len(cameras):
        raise ConfigError(f"visual hull: {len(masks)} masks for {len(cameras)} cameras; give one mask per camera")
    bounds = np.asarray(bounds, np.float64).reshape(2, 3)
    extent = bounds[1] - bounds[0]
    if np.any(extent <= 0) or resolution < 4:
        raise ConfigError(f"visual hull: bounds {bounds.tolist()} must span a box and resolution ({resolution}) >= 4")
    voxel = float(extent.max()) / (resolution - 1)
    shape = np.maximum(np.ceil(extent / voxel).astype(int) + 1, 2)
    views = _checked_views(masks, cameras)
    centres = _grid(bounds[0], voxel, shape).reshape(-1, 3)
    if resolution <= 2 * _COARSE_RESOLUTION:
        distance = _signed_distance(centres, views, prune=2 * voxel)
    else:
        # Narrow band: carve a coarse grid, then evaluate exactly only the fine voxels the coarse field puts within
        # two coarse voxels of the surface; elsewhere the interpolated coarse value has the right sign.
        coarse_voxel = float(extent.max()) / (_COARSE_RESOLUTION - 1)
        coarse_shape = np.maximum(np.ceil(extent / coarse_voxel).astype(int) + 2, 2)
        coarse = _signed_distance(_grid(bounds[0], coarse_voxel, coarse_shape).reshape(-1, 3), views, np.inf)
        coarse = np.maximum(coarse, -4 * coarse_voxel).reshape(tuple(coarse_shape))
        from scipy.ndimage import map_coordinates

        distance = map_coordinates(coarse, ((centres - bounds[0]) / coarse_voxel).T, order=1, mode="nearest")
        band = np.abs(distance) < 2 * coarse_voxel
        distance = distance.astype(np.float32)
        distance[band] = _signed_distance(centres[band], views, prune=2 * voxel)
    if not np.any(distance > 0):
        raise ConfigError(
            f"visual hull: no voxel of {bounds.tolist()} lies inside every silhouette of the {len(views)} masks; "
            "the masks and cameras disagree (check the calibration, the turntable angles and the segmentation)"
        )
    return distance.reshape(tuple(shape)), bounds[0].copy(), voxel


def _checked_views(
    masks: Sequence[np.ndarray | None], cameras: Sequence[CameraModel]
) -> list[tuple[CameraModel, np.ndarray]]:
    """(camera, signed distance image in pixels) of every camera with a mask; ConfigError for a wrong size or none."""
    views = []
    for index, (mask, camera) in enumerate(zip(masks, cameras, strict=True)):
        if mask is None:
            continue
        mask = np.asarray(mask, bool)
        if mask.shape != (camera.height, camera.width):
            raise ConfigError(
                f"visual hull: mask {index} is {mask.shape}, its camera's image is {(camera.height, camera.width)}"
            )
        views.append((camera, _signed_distance_px(mask)))
    if not views:
        raise ConfigError("visual hull: no masks given; the hull needs the silhouette of at least one view")
    return views


def _grid(origin: np.ndarray, voxel: float, shape: np.ndarray) -> np.ndarray:
    """(nx, ny, nz, 3) voxel centres starting at `origin`."""
    axes = [origin[a] + voxel * np.arange(shape[a]) for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def _signed_distance(points: np.ndarray, views: list[tuple[CameraModel, np.ndarray]], prune: float) -> np.ndarray:
    """(N,) float32 approximate signed distance (metres, positive inside) of points to the hull of `views`.

    Outside a camera's image counts as outside its silhouette (the distance to the image rectangle), behind it as far
    outside: the textbook hull, which a turntable rig, framing the object in every view, satisfies. Points already
    more than `prune` outside are not projected again (the minimum can only fall)."""
    distance = np.full(len(points), np.inf, np.float32)
    active = np.arange(len(points))
    for camera, signed_px in views:
        pixels, z = _project(camera, points[active])
        front = np.isfinite(pixels).all(axis=1) & (z > 0)
        width, height = camera.width - 1, camera.height - 1
        clipped = np.stack([np.clip(pixels[:, 0], 0, width), np.clip(pixels[:, 1], 0, height)], axis=1)
        clipped[~front] = 0
        outside_px = np.linalg.norm(np.nan_to_num(pixels - clipped), axis=1)
        value = sample_points(signed_px, clipped) - outside_px
        metres = np.where(front, value * (np.abs(z) / camera.K[0, 0]), -np.inf).astype(np.float32)
        distance[active] = np.minimum(distance[active], metres)
        active = active[distance[active] > -prune]
    return distance


def hull_mesh(volume: np.ndarray, origin: np.ndarray, voxel: float) -> TriangleMesh:
    """Marching cubes of a signed-distance volume (positive inside) at 0, padded with an outside layer so the mesh
    is closed; vertices in the volume's frame, faces CCW seen from outside."""
    from skimage.measure import marching_cubes

    padded = np.pad(volume, 1, constant_values=-voxel)
    vertices, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(voxel, voxel, voxel))
    vertices = vertices + (np.asarray(origin, np.float64) - voxel)
    mesh = TriangleMesh(vertices, faces)
    # skimage orients faces by the gradient (descent: from the positive inside outwards); make sure of CCW outward
    # with the signed volume, which is positive for outward-facing closed meshes.
    if _signed_volume(mesh) < 0:
        mesh = TriangleMesh(mesh.vertices, mesh.faces[:, ::-1])
    return mesh


def bounds_from_cameras(cameras: Sequence[CameraModel]) -> np.ndarray:
    """(2, 3) a cube around the point nearest to every camera's optical axis (least squares), half as wide as that
    point's distance to the nearest camera: a first box to carve when the object's extent is unknown."""
    if not cameras:
        raise ConfigError("visual hull: no cameras to place the carving volume")
    normal_matrix, right = np.zeros((3, 3)), np.zeros(3)
    centres = []
    for camera in cameras:
        T_rig_cam = camera.T_cam_rig.inverse()
        centre, axis = T_rig_cam.t, T_rig_cam.R[:, 2]
        projector = np.eye(3) - np.outer(axis, axis)
        normal_matrix += projector
        right += projector @ centre
        centres.append(centre)
    target = np.linalg.lstsq(normal_matrix, right, rcond=None)[0]
    half = 0.5 * float(np.min(np.linalg.norm(np.asarray(centres) - target, axis=1)))
    return np.stack([target - half, target + half])


def fit_bounds(volume: np.ndarray, origin: np.ndarray, voxel: float, margin_voxels: int = 2) -> np.ndarray:
    """(2, 3) the box around a carved volume's inside voxels, `margin_voxels` wider on every side."""
    inside = np.argwhere(volume > 0)
    low = origin + voxel * (inside.min(axis=0) - margin_voxels)
    high = origin + voxel * (inside.max(axis=0) + margin_voxels)
    return np.stack([low, high])


def _signed_distance_px(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32: distance to the mask's boundary, positive inside, negative outside (boundary at +-0.5)."""
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(mask, inside - 0.5, 0.5 - outside).astype(np.float32)


def _project(camera: CameraModel, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) float32 (NaN behind the camera) and z (N,) of points (N, 3): OpenCV's model with up to eight
    distortion terms in NumPy (float32: voxel centres need no more), others through `camera.project`."""
    if camera.dist.size > 8:
        pixels, z = camera.project(points)
        return pixels.astype(np.float32), z.astype(np.float32)
    R, t = camera.T_cam_rig.R.astype(np.float32), camera.T_cam_rig.t.astype(np.float32)
    points_cam = points.astype(np.float32) @ R.T + t
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = points_cam[:, 0] / z, points_cam[:, 1] / z
    k1, k2, p1, p2, k3, k4, k5, k6 = (np.float32(v) for v in np.pad(camera.dist, (0, 8 - camera.dist.size)))
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = camera.K.astype(np.float32)
    pixels = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)
    pixels[z <= 0] = np.nan
    return pixels, z


def _signed_volume(mesh: TriangleMesh) -> float:
    triangles = mesh.triangles
    return float(np.einsum("ij,ij->i", triangles[:, 0], np.cross(triangles[:, 1], triangles[:, 2])).sum() / 6.0)
