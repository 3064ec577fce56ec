"""Board detection: saddle corners by id, in this project's pixel convention (pixel centres at integers): ChArUco
boards here, Kalibr's AprilGrid through `calibrate.aprilgrid` (`detect_board` takes either spec).

OpenCV's ChArUco corners already use integer pixel centres; the sim's ground truth confirms it (tests measure the
residual against the exact projection and find no 0.5 px offset), so no shift is applied here.

Refinement. OpenCV's ChArUco corners (its cornerSubPix on the interpolated saddle corners) are refined again by a
quadric saddle fit (`calibrate.saddle`), each with a window of SADDLE_HALF_OF_CLEARANCE of its distance to the nearest
decoded marker corner, so that the markers' edges stay out of it. Measured on sim renders of the default board (8
poses tilted up to 55 deg x 4 cameras, the renderer's adaptive anti-aliasing, sensor read noise 3 grey levels; corner
RMS against the exact projection): OpenCV's corners 0.289 / 0.089 / 0.100 px at 320x240 / 640x480 / 1280x960, the
saddle fit 0.053 / 0.029 / 0.017 px, with no mean offset (< 0.003 px). The default 48-camera 640x480 sim calibration
capture solves to 0.0308 px RMS (OpenCV's corners: 0.077-0.082 px). On the real caliscope recording
(bench/calibration_real.py --quick) each camera alone fits 0.092-0.160 px instead of 0.194-0.277, and the
moving-board joint solve 0.256 px instead of 0.323. Tried before the fit, each a gain of 10 % at most: a second
cv2.cornerSubPix pass (window 2 -> 0.119, 3 -> 0.109, 4 -> 0.105, 6 -> 0.152 px at 640x480 with 3x3 supersampling,
where OpenCV's corners gave 0.117), `CharucoParameters.tryRefineMarkers` (identical corners) and
`DetectorParameters.cornerRefinementMethod = CORNER_REFINE_SUBPIX` (0.108 px).

Corners near the image's edge. OpenCV returns a ChArUco corner only when `CharucoParameters.minMarkers` of its two
adjacent markers were decoded (default 2), and a marker only when it lies wholly in the image, 3 px from the border
(`DetectorParameters.minDistanceToBorder`). With the default, no corner within about a square of the edge is found: on
the 48-camera sim's calibration capture planned before the saddle fit (19 of its 228 poses, 1,824 images; corners the
exact projection puts in the image) 0 % of the corners within 10 px of the edge were found, 0.4 % at 10-20 px, 21 % at
20-40 px, 85 % at 40-80 px, 99.6 % beyond. Those are the corners that separate a camera's principal point from its
rotation and tangential distortion. So one marker is enough (`CHARUCO_MIN_MARKERS = 1`), and `_edge_corners_kept`
decides: a corner with both markers is kept `EDGE_MARGIN_PX` inside; a corner with one only where the other marker is
cut by the image's edge and the corner lies `SINGLE_MARKER_EDGE_PX` inside. Measured on those images (RMS against the
exact projection): one-marker corners whose other marker was cut off 0.26 px within 10 px of the border, 0.20 px at
10-15, 0.17 px at 15-20, 0.15 px at 20-30, 0.078 px at 30-40 (two-marker corners 0.086 px overall); one-marker corners
whose other marker was in the image but not read (too small or steep) 0.23 px at 640x480 and 0.94 px at 320x240,
anywhere. With the rule: 26,194 corners instead of 24,058 on those images, RMS 0.085 px (the same as OpenCV's default
gives), 1,724 of them within 40 px of the edge. Solved end to end on the whole capture (235 framesets, 11,280 images),
the worst camera's principal point error fell from 0.54 px to 0.41 px with the rule (295,541 corners instead of 272,811,
RMS 0.081 px). Those figures are OpenCV's corners, when the lone corners had to lie 30 px inside. With the saddle fit
they are as good as any: on 744 images of a 48-camera sim calibration capture (93 framesets, every 6th image) the lone
corners 10-15 / 15-20 / 20-30 px inside have RMS 0.036 / 0.034 / 0.036 px (all corners 0.033), so SINGLE_MARKER_EDGE_PX
is 10 px, as for any corner: 25,188 corners instead of 23,438, all the 1,750 more within 30 px of the edge.
`calibrate.planning.detector_visibility` gives the planner the same rule."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from calibrate.saddle import refine_saddles
from rig.boards import AnyBoard, AprilGridSpec, BoardSpec
from rig.errors import ConfigError

MIN_CORNERS_FOR_A_BOARD = 4  # below this a detection counts as "almost nothing" (too few for a homography)
CHARUCO_MIN_MARKERS = 1  # adjacent markers a ChArUco corner needs (OpenCV's default is 2; see the module docstring)
EDGE_MARGIN_PX = 10.0  # ChArUco corners nearer the image's border than this are dropped (see the module docstring)
MARKER_BORDER_PX = 3.0  # OpenCV's DetectorParameters.minDistanceToBorder: a marker must lie this far inside
SINGLE_MARKER_EDGE_PX = 10.0  # a corner with one marker decoded is kept this far inside (see the module docstring)
# The shortest image side an AprilTag 36h11 marker needs to be decoded (what the planner assumes; not a detector
# setting). Measured on sim renders at 320x240 (16 poses, 432 markers wholly in the image, by the marker's shortest
# projected side): decoded 0 % under 6 px, 11 % at 6-8, 23 % at 8-10, 40 % at 10-12, 83 % at 12-14, 92 % at
# 14-16, 100 % from 16 px.
MIN_MARKER_SIDE_PX = 13.0
# The saddle fit's window half-size as a share of a corner's distance to its nearest decoded marker corner (the clear
# area around the junction; see calibrate.saddle): 0.35 gives h 1 at 320x240, 2-3 at 640x480 and 5 at 1280x960 for
# the default board, the sizes measured best there.
SADDLE_HALF_OF_CLEARANCE = 0.35


@dataclass(frozen=True)
class BoardDetection:
    """The board corners found in one image.

    ids: (N,) int32 corner ids (OpenCV's ChArUco ids, or Kalibr's AprilGrid point indices: see the spec's
    `chessboard_corners`), sorted ascending.
    corners: (N, 2) float64 pixel positions (x, y), integer pixel centres.
    marker_count: how many markers (AprilGrid: tags of the grid) were decoded.
    inverted: whether the image was inverted (255 - gray) to find the board (never, for an AprilGrid).
    image_size: (width, height) of the image, pixels.
    """

    ids: np.ndarray
    corners: np.ndarray
    marker_count: int
    inverted: bool
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.ids)


def _gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 from (H, W) gray, (H, W, 3) BGR or (H, W, 4) BGRA uint8."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"detect_board needs a uint8 image, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"detect_board needs a (H, W) or (H, W, 3) image, got shape {image.shape}")


_DETECTORS: dict[BoardSpec, cv2.aruco.CharucoDetector] = {}


def _detector(spec: BoardSpec) -> cv2.aruco.CharucoDetector:
    detector = _DETECTORS.get(spec)
    if detector is None:
        parameters = cv2.aruco.CharucoParameters()
        parameters.minMarkers = CHARUCO_MIN_MARKERS
        detector = cv2.aruco.CharucoDetector(spec.opencv_board(), parameters)
        _DETECTORS[spec] = detector
    return detector


def _detect_gray(gray: np.ndarray, spec: BoardSpec) -> tuple[np.ndarray, np.ndarray, int]:
    corners, ids, marker_corners, marker_ids = _detector(spec).detectBoard(gray)
    marker_count = 0 if marker_ids is None else len(marker_ids)
    if ids is None or len(ids) == 0:
        return np.zeros(0, np.int32), np.zeros((0, 2), np.float64), marker_count
    ids = np.asarray(ids, dtype=np.int32).ravel()
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    keep = _edge_corners_kept(spec, ids, corners, marker_corners, marker_ids, gray.shape)
    ids, corners = ids[keep], corners[keep]
    corners, refined = _refined(gray, corners, marker_corners)
    ids, corners = ids[refined], corners[refined]
    order = np.argsort(ids, kind="stable")
    return ids[order], corners[order], marker_count


_LAYOUTS: dict[BoardSpec, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _marker_layout(spec: BoardSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(markers (Q, 4, 3), adjacent (N, 2): the spec's `corner_markers`; the dictionary id of each marker (Q,))."""
    layout = _LAYOUTS.get(spec)
    if layout is None:
        markers, adjacent = spec.corner_markers()
        layout = (markers, adjacent, np.asarray(spec.opencv_board().getIds(), dtype=np.int64).ravel())
        _LAYOUTS[spec] = layout
    return layout


def _refined(gray: np.ndarray, corners: np.ndarray, marker_corners: Any) -> tuple[np.ndarray, np.ndarray]:
    """(corners, kept (N,) bool): OpenCV's ChArUco corners refined by the saddle fit (`calibrate.saddle`), each with
    a window from its distance to the nearest decoded marker corner. A corner the fit cannot refine (no saddle there,
    or one more than 1.5 px away) is dropped: on 744 images of a 48-camera sim calibration capture the fit failed
    for 7 of 25,188 corners, and those 7 were exactly the corners more than 1 px from the truth (1.6-2.7 px)."""
    if len(corners) == 0 or marker_corners is None or len(marker_corners) == 0:
        return corners, np.zeros(len(corners), dtype=bool)
    marker_points = np.concatenate([np.asarray(c, np.float64).reshape(-1, 2) for c in marker_corners])
    clearance = np.linalg.norm(corners[:, None, :] - marker_points[None, :, :], axis=2).min(axis=1)
    halves = np.rint(SADDLE_HALF_OF_CLEARANCE * clearance).astype(int)
    return refine_saddles(gray, corners, halves)


def _edge_corners_kept(
    spec: BoardSpec,
    ids: np.ndarray,
    corners: np.ndarray,
    marker_corners: Any,
    marker_ids: Any,
    shape: tuple[int, int],
) -> np.ndarray:
    """(N,) bool: the corners kept (see the module docstring). A corner both of whose markers were decoded is kept
    EDGE_MARGIN_PX from the border. A corner with one is kept only where the other marker is cut by the image's edge
    (its corners, carried through the decoded marker's homography, fall within MARKER_BORDER_PX of the border or
    outside) and the corner lies SINGLE_MARKER_EDGE_PX inside: a lone marker elsewhere means the other was not read
    (too small or too steep), and such corners were off by 0.23 px RMS at 640x480 and 0.94 px at 320x240."""
    height, width = shape
    x, y = corners[:, 0], corners[:, 1]
    border = np.minimum.reduce([x, y, width - 1 - x, height - 1 - y])
    keep = border >= EDGE_MARGIN_PX
    markers, adjacent, board_ids = _marker_layout(spec)
    decoded = {}
    if marker_ids is not None:
        decoded = {
            int(m): np.asarray(c, np.float64).reshape(4, 2)
            for m, c in zip(np.ravel(marker_ids), marker_corners, strict=True)
        }
    homographies: dict[int, Any] = {}
    for k, corner_id in enumerate(ids):
        pair = [int(board_ids[m]) for m in adjacent[corner_id]]
        present = [m for m in pair if m in decoded]
        if len(present) == 2 or not keep[k]:
            continue
        if len(present) == 0 or border[k] < SINGLE_MARKER_EDGE_PX:
            keep[k] = False
            continue
        lone, other = (adjacent[corner_id][0], adjacent[corner_id][1])
        if pair[0] != present[0]:
            lone, other = other, lone
        if present[0] not in homographies:  # one per decoded marker, shared by its lone corners
            homographies[present[0]] = cv2.findHomography(markers[lone][:, :2], decoded[present[0]])[0]
        H = homographies[present[0]]
        if H is None:
            keep[k] = False
            continue
        carried = cv2.perspectiveTransform(np.ascontiguousarray(markers[other][None, :, :2]), H)[0]
        inside = (carried >= MARKER_BORDER_PX) & (carried <= np.array([width, height]) - 1 - MARKER_BORDER_PX)
        keep[k] = not inside.all()
    return keep


def detect_board(image: np.ndarray, spec: AnyBoard) -> BoardDetection:
    """Find `spec`'s corners in `image` ((H, W) gray or (H, W, 3) BGR uint8).

    ChArUco: an inverted spec (white-on-black print) is detected on the inverted image. If a plain spec finds fewer
    than MIN_CORNERS_FOR_A_BOARD corners, the inverted image is tried too and the better result kept (`inverted` says
    which). AprilGrid: `calibrate.aprilgrid` (tag corners refined as saddles). Finding nothing is not an error: the
    detection then has N = 0.
    """
    gray = _gray(image)
    height, width = gray.shape
    if isinstance(spec, AprilGridSpec):
        from calibrate.aprilgrid import aprilgrid_corners, find_tags

        tags = find_tags(gray, spec)
        ids, corners = aprilgrid_corners(tags, spec)
        return BoardDetection(ids, corners, len(tags.ids), False, (width, height))
    first_inverted = bool(spec.inverted)
    ids, corners, markers = _detect_gray(255 - gray if first_inverted else gray, spec)
    inverted = first_inverted
    if len(ids) < MIN_CORNERS_FOR_A_BOARD:
        other_ids, other_corners, other_markers = _detect_gray(gray if first_inverted else 255 - gray, spec)
        if (len(other_ids), other_markers) > (len(ids), markers):
            ids, corners, markers, inverted = other_ids, other_corners, other_markers, not first_inverted
    return BoardDetection(ids, corners, markers, inverted, (width, height))


def detect_images(images: Mapping[str, np.ndarray], spec: AnyBoard) -> dict[str, BoardDetection]:
    """`detect_board` on each image, keyed as given (e.g. by view name or file name)."""
    return {name: detect_board(image, spec) for name, image in images.items()}


def require_detections(detections: Mapping[str, BoardDetection], spec: AnyBoard, min_fraction: float = 0.05) -> None:
    """Raise ConfigError when the whole set found (almost) no board: fewer than MIN_CORNERS_FOR_A_BOARD corners in all
    but a `min_fraction` of the images. That is nearly always the wrong board spec (dictionary, size, inversion)."""
    if not detections:
        raise ConfigError("no images to detect the calibration board in")
    found = sum(len(d) >= MIN_CORNERS_FOR_A_BOARD for d in detections.values())
    if found <= min_fraction * len(detections):
        total_markers = sum(d.marker_count for d in detections.values())
        raise ConfigError(
            f"the calibration board was found in {found} of {len(detections)} images tried "
            f"({total_markers} markers decoded in all); check the board spec: {spec.describe()}; pass the spec of the "
            "board that was actually filmed (--board FILE)"
        )
