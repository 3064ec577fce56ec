"""Starting values for the bundle adjustment: per-camera calibration, then a camera graph over shared board frames.

Each camera is calibrated alone from its own views of the board (OpenCV's `calibrateCamera`, which also gives the
board's pose in that camera per frame). Cameras that saw the board in the same frames are linked; the relative pose
of two linked cameras is averaged over their shared frames; every camera is then chained to the reference camera
along the path that maximises shared frames (Dijkstra with cost 1 / shared frames per edge).
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from calibrate.observations import BoardObservations
from rig.errors import ConfigError
from rig.geometry.transforms import Transform

log = logging.getLogger(__name__)
MIN_CORNERS_PER_VIEW = 6
MIN_FRAMES_PER_CAMERA = 3


@dataclass
class InitialGuess:
    """K (3, 3) and dist (5,) per camera index; T_cam_ref per camera index; T_ref_board per frame index."""

    K: dict[int, np.ndarray]
    dist: dict[int, np.ndarray]
    T_cam_ref: dict[int, Transform]
    T_ref_board: dict[int, Transform]
    reference: int
    per_camera_rms_px: dict[int, float]


START_VIEWS = 40  # the most views a camera's own OpenCV calibration (the joint solve's start) takes


def calibrate_each_camera(
    observations: BoardObservations,
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[tuple[int, int], Transform], dict[int, float]]:
    """Per camera: K, dist (5) and T_cam_board per frame it saw, from OpenCV's single-camera calibration."""
    K, dist, poses, rms = {}, {}, {}, {}
    planar = _flattened(observations.board_points)
    views = _view_rows(observations)
    for c, view in enumerate(observations.views):
        mine = observations.camera == c
        frames = []
        for (camera, f), rows in views.items():
            if camera != c:
                continue
            if len(rows) >= MIN_CORNERS_PER_VIEW and _spread(observations.board_points[observations.corner[rows]]):
                frames.append((int(f), rows))
        if not mine.any():
            raise ConfigError(f"camera {view} never sees the board; check its view, focus and exposure")
        if len(frames) < MIN_FRAMES_PER_CAMERA:
            raise ConfigError(
                f"camera {view} sees the board ({MIN_CORNERS_PER_VIEW}+ corners) in only {len(frames)} frame(s); "
                f"it needs at least {MIN_FRAMES_PER_CAMERA} — capture more board poses in its view"
            )
        object_points = [planar[observations.corner[rows]].astype(np.float32) for _, rows in frames]
        image_points = [observations.pixel[rows].astype(np.float32) for _, rows in frames]
        size = tuple(observations.image_sizes[view])
        # The start needs a good K, not every view in it: past START_VIEWS views (evenly chosen) the rest get their
        # poses by PnP with that K. calibrateCamera's time grows with the views (5.5 of the 21.7 s of a 48-camera,
        # 40-pose solve here; a 228-pose capture, as the plan took before the saddle fit, has ~235 views a camera).
        chosen = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), START_VIEWS)).round().astype(int))
        error, K_c, dist_c, rvecs, tvecs = cv2.calibrateCamera(
            [object_points[i] for i in chosen],
            [image_points[i] for i in chosen],
            size,
            None,
            None,
            flags=cv2.CALIB_FIX_K3,
        )
        K[c], dist[c], rms[c] = K_c, dist_c.ravel()[:5], float(error)
        found = dict(zip(chosen.tolist(), zip(rvecs, tvecs, strict=True), strict=True))
        for i, (f, _) in enumerate(frames):
            if i in found:
                rvec, tvec = found[i]
            else:
                _, rvec, tvec = cv2.solvePnP(object_points[i], image_points[i], K_c, dist_c)
            poses[(c, f)] = Transform.from_rvec(np.asarray(rvec).ravel(), np.asarray(tvec).ravel())
    return K, dist, poses, rms


def _view_rows(observations: BoardObservations) -> dict[tuple[int, int], np.ndarray]:
    """(camera, frame) -> the indices of its observations, ascending, in (camera, frame) order: one sort instead of a
    scan of every observation per view (which took 11 of 25 s of a 228-pose, 48-camera start)."""
    if observations.count == 0:
        return {}
    key = observations.camera.astype(np.int64) * (len(observations.frames) + 1) + observations.frame
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(key[order]) != 0])
    ends = np.r_[starts[1:], len(order)]
    return {
        (int(observations.camera[order[a]]), int(observations.frame[order[a]])): order[a:b]
        for a, b in zip(starts, ends, strict=True)
    }


def _flattened(points: np.ndarray) -> np.ndarray:
    """The board points (M, 3) with z = 0 for OpenCV's planar start, when the board is nearly flat (a modelled bend
    of a few mm: OpenCV's calibrateCamera refuses non-planar points without a first K); the joint adjustment then
    uses the points as given."""
    extent = np.ptp(points[:, :2], axis=0).max()
    if np.abs(points[:, 2]).max() > 0.05 * extent:
        raise ConfigError(
            "the board's points are not planar (z beyond 5 % of its size); only flat boards are supported"
        )
    flat = points.copy()
    flat[:, 2] = 0.0
    return flat


def _spread(points: np.ndarray) -> bool:
    """True when board points (K, 3) span an area, not a line: a view of one row of corners has no homography, and
    OpenCV's calibrateCamera fails on it (such views still enter the joint adjustment)."""
    centred = points[:, :2] - points[:, :2].mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return len(singular) == 2 and singular[1] > 0.1 * singular[0]


def _average(transforms: list[Transform]) -> Transform:
    """A rotation average (sign-aligned quaternion mean) and the mean translation."""
    quaternions = np.array([_quaternion(T.R) for T in transforms])
    quaternions *= np.sign(quaternions @ quaternions[0])[:, None]
    mean = quaternions.mean(axis=0)
    return Transform(_rotation(mean / np.linalg.norm(mean)), np.mean([T.t for T in transforms], axis=0))


def _quaternion(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1 + np.trace(R))) / 2
    if w > 1e-6:
        return np.array(
            [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
        )
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = np.sqrt(max(0.0, 1 + R[i, i] - R[j, j] - R[k, k])) * 2
    q = np.zeros(4)
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def initial_guess(observations: BoardObservations, reference: int | None = None) -> InitialGuess:
    """Per-camera calibration, then the camera graph; ConfigError naming the groups if it is not connected."""
    K, dist, poses, rms = calibrate_each_camera(observations)
    cameras = range(len(observations.views))
    frames_of = {c: {f for (cc, f) in poses if cc == c} for c in cameras}
    shared = {
        (a, b): sorted(frames_of[a] & frames_of[b])
        for a in cameras
        for b in cameras
        if a < b and frames_of[a] & frames_of[b]
    }
    neighbours: dict[int, list[int]] = {c: [] for c in cameras}
    for a, b in shared:
        neighbours[a].append(b)
        neighbours[b].append(a)
    groups = _components(list(cameras), neighbours)
    if len(groups) > 1:
        names = ["{" + ", ".join(observations.views[c] for c in group) + "}" for group in groups]
        raise ConfigError(
            f"the cameras form {len(groups)} groups that never see the board at the same time: {'; '.join(names)}; "
            "capture board poses that two groups see together"
        )
    if reference is None:
        reference = max(cameras, key=lambda c: sum(len(shared.get((min(c, o), max(c, o)), [])) for o in neighbours[c]))

    def relative(a: int, b: int) -> Transform:  # T_b_a from their shared frames
        frames = shared[(min(a, b), max(a, b))]
        return _average([poses[(b, f)] @ poses[(a, f)].inverse() for f in frames])

    # Dijkstra from the reference with cost 1 / shared frames: chains prefer well-supported links.
    T_cam_ref = {reference: Transform.identity()}
    best = {reference: 0.0}
    queue = [(0.0, reference)]
    parent: dict[int, int] = {}
    while queue:
        cost, c = heapq.heappop(queue)
        if cost > best.get(c, np.inf):
            continue
        if c != reference:
            T_cam_ref[c] = relative(parent[c], c) @ T_cam_ref[parent[c]]
        for o in neighbours[c]:
            step = 1.0 / len(shared[(min(c, o), max(c, o))])
            if cost + step < best.get(o, np.inf):
                best[o] = cost + step
                parent[o] = c
                heapq.heappush(queue, (cost + step, o))

    T_ref_board = {}
    counts = {key: len(rows) for key, rows in _view_rows(observations).items()}
    for f in range(len(observations.frames)):
        seen = [(counts.get((c, f), 0), c) for c in cameras if (c, f) in poses]
        if seen:
            c = max(seen)[1]
            T_ref_board[f] = T_cam_ref[c].inverse() @ poses[(c, f)]
    return InitialGuess(K, dist, T_cam_ref, T_ref_board, reference, rms)


def _components(nodes: list[int], neighbours: dict[int, list[int]]) -> list[list[int]]:
    seen, groups = set(), []
    for start in nodes:
        if start in seen:
            continue
        group, stack = [], [start]
        seen.add(start)
        while stack:
            node = stack.pop()
            group.append(node)
            for other in neighbours[node]:
                if other not in seen:
                    seen.add(other)
                    stack.append(other)
        groups.append(sorted(group))
    return groups
