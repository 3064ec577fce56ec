"""The cross-view vote on a morph stage's points (`consistent_points`): the 2D morphs of the views are made
independently, so a point one view's depth put in space can lie where other views saw free space or another surface
in front; such floaters are dropped before Poisson (`pipeline.reconstruct.reconstruct_views`)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from rig.geometry.camera import CameraModel


def consistent_points(
    points: np.ndarray,
    cameras: Sequence[CameraModel],
    depths: Sequence[np.ndarray],
    tolerance: float = 0.01,
    max_share: float = 0.1,
    silhouette: bool = True,
    margin_px: float = 0.0,
) -> np.ndarray:
    """(N,) bool: the points the views agree on. Each view that `points` (N, 3) project into votes against a point
    that it contradicts everywhere within `margin_px` of the point's projection: lying in front of the nearest
    surface the view saw there (D_j, (H, W) float32, 0 = no surface) by more than `tolerance` × depth, or (with
    `silhouette`) more than `margin_px` outside its surface (free space for that view). The 2D morphs of the views
    are made independently, so between the correspondence pairs their surfaces disagree by millimetres and their
    silhouettes by pixels (on steep and grazing surfaces a small offset along the normal is a large one along the
    ray); a point that more than `max_share` of its views (and at least 2) see through is a floater, and floaters
    are what give Poisson spurious handles. margin_px 0: the pixel and its 8 neighbours.

    Each view's verdict is one (H, W) float32 image, the depth a point must reach there not to be voted against
    (+inf where the view saw free space), and the points go through it in chunks of `_VOTE_CHUNK`, so that the
    temporaries stay small and are reused (see `_view_votes`)."""
    columns = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3).T)  # (3, N): see _view_votes
    votes = np.zeros(columns.shape[1], np.int32)
    seen = np.zeros(columns.shape[1], np.int32)
    kernel = np.ones((3, 3), np.uint8)
    if margin_px > 0:
        reach = int(np.ceil(margin_px))
        window = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
    else:  # the pixel and its 8 neighbours (a 3x3 ellipse would be a cross)
        window = kernel
    limits: dict[tuple[int, int], np.ndarray] = {}
    band = int(np.ceil(max(margin_px, 1.0))) + 1  # how far from the surface a pixel's verdict can depend on it
    for camera, depth in zip(cameras, depths, strict=True):
        depth = np.asarray(depth, np.float32)
        # the verdicts are worked out in the box around the view's surface: beyond it is free space
        x, y, w, h = cv2.boundingRect((depth > 0).astype(np.uint8))  # NaN is no surface
        x0, y0 = max(x - band, 0), max(y - band, 0)
        x1, y1 = min(x + w + band, camera.width), min(y + h + band, camera.height)
        crop = depth[y0:y1, x0:x1]
        surface = crop > 0
        # a view votes only against what it contradicts everywhere within margin_px of the point's projection: in
        # front of the nearest surface it saw there (on steep and grazing surfaces a small offset along the normal
        # is a large one along the ray, and the views' silhouettes differ by pixels), or no surface there at all
        nearest = cv2.erode(np.where(surface, crop, np.float32(np.inf)), window)
        if margin_px > 0:  # pixels within margin_px of the surface count as covered
            gap = cv2.distanceTransform((~surface).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            covered = gap <= margin_px
        else:
            covered = cv2.dilate(surface.astype(np.uint8), kernel).astype(bool)
        # a point at depth z is voted against where z < limit: in front of the surface by more than the tolerance,
        # or anywhere in the free space outside the covered pixels
        limit = limits.get((camera.height, camera.width))
        if limit is None:
            limit = limits[(camera.height, camera.width)] = np.empty((camera.height, camera.width), np.float32)
        limit.fill(np.inf)
        box = limit[y0:y1, x0:x1]
        np.multiply(nearest, np.float32(1.0 - tolerance), out=box)
        if silhouette:
            box[~covered] = np.inf
        _view_votes(columns, camera, limit.reshape(-1), votes, seen)
    return votes <= np.maximum(1, np.floor(max_share * seen))


_VOTE_CHUNK = 1 << 16


def _view_votes(
    columns: np.ndarray, camera: CameraModel, limit: np.ndarray, votes: np.ndarray, seen: np.ndarray
) -> None:
    """One view's votes on points given as (3, N) coordinate rows: `seen` += 1 where a point projects into the image
    in front of the camera, `votes` += 1 where its depth is also below `limit` ((H W,) float32) at its nearest
    pixel. In chunks of `_VOTE_CHUNK` points: with whole-cloud (N, 3) temporaries a gnome-sized stage (2.5 M points)
    took 1.8 s a view, most of it the page faults of fresh 60 MB arrays and (N, 3) @ (3, 3) products."""
    R, t = camera.T_cam_rig.R, camera.T_cam_rig.t[:, None]
    width, height = camera.width, camera.height
    for begin in range(0, columns.shape[1], _VOTE_CHUNK):
        points_cam = R @ columns[:, begin : begin + _VOTE_CHUNK]
        points_cam += t
        front = np.flatnonzero(points_cam[2] > 0)
        x, y, z = points_cam[:, front]
        u, v = camera.project_rows(x, y, z)
        u, v = np.rint(u, out=u), np.rint(v, out=v)
        inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
        index = front[inside]
        flat = v[inside].astype(np.intp) * width + u[inside].astype(np.intp)
        seen[begin + index] += 1
        votes[begin + index] += z[inside] < limit[flat]
