"""Kalibr AprilGrid detection: AprilTag 36h11 tags (2-bit border) found by OpenCV's aruco, their corners refined as
saddles, returned by Kalibr's corner ids in our pixel convention (pixel centres at integers).

Every tag corner of an AprilGrid meets a black corner square diagonally, so it is a checkerboard-like saddle; the
tag's outline alone (what a marker detector fits) is a poor estimate of it. Measured on sim renders
(`AprilGridSpec()`, 4 board poses x 2 cameras, 3x3 supersampled, read noise 3 grey levels; offset against the sim's
exact projection, mean (x, y) and RMS, at 320x240 / 640x480 / 1280x960):

- OpenCV's marker corners, no refinement: (-0.03, -0.02) 2.07 / (0.03, 0.00) 2.16 / (0.00, 0.00) 2.19 px;
- OpenCV's CORNER_REFINE_CONTOUR: (-0.02, -0.01) 1.32 / (0.02, 0.01) 1.33 / (0.01, 0.00) 1.35 px;
- OpenCV's CORNER_REFINE_APRILTAG (apriltag's quad fit): (0.44, 0.44) 0.73 / (0.48, 0.46) 0.75 / (0.45, 0.46) 0.72 px;
- contour then cv2.cornerSubPix as a saddle: (0.00, 0.00) 0.13 / (0.00, 0.00) 0.09 / (0.00, 0.00) 0.07 px
  (max 0.28 / 0.19 / 0.14 px); 4 / 5 / 14 ms an image;
- ours, that and then the quadric saddle fit (`calibrate.saddle`, window half-size SADDLE_FIT_OF_SIDE of the tag's
  side), on other renders (6 poses x 3 cameras, the renderer's adaptive anti-aliasing, read noise 3):
  0.044 / 0.022 / 0.016 px (max 0.11 / 0.07 / 0.05 px) against 0.103 / 0.072 / 0.061 px for cornerSubPix alone on
  the same images; 5 / 14 / 41 ms an image.

The marker corners are cut ~2 px inwards where the tag's border touches the corner squares (the thresholded outline
rounds there), at every scale. apriltag's quad fit carries the known +0.5 px offset in x and y (as if its pixel centres
were at 0.5), loses a third of the tags here (520 of 768 corners at 640x480) and is 15-30x slower. At 320x240 the tags
are ~17 px wide and 110 of the 192 tags in view are decoded (440 of 768 corners). The saddle refinement starts from the
contour-refined corners (which have no offset and are within ~2 px) with a window of 0.15 of the tag's shortest side in
pixels (at least 2 px, half-width): the nearest other edge, the inner edge of the 2-bit border, is 0.2 of a side away.
Windows of 0.1 / 0.2 of a side gave 0.093 / 0.094 px at 640x480; starting from the unrefined corners needs the larger
window and misses some corners at 320x240 (max error 3.2 px). A refined corner that moved more than 0.2 of a side, or
whose window leaves the image, is dropped (it may have found another edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibrate.saddle import refine_saddles
from rig.boards import DICTIONARIES, AprilGridSpec

REFINEMENTS = ("saddle", "contour", "apriltag", "none")
SADDLE_WINDOW_OF_SIDE = 0.15  # cornerSubPix half-window, as a fraction of the tag's shortest side in the image
MIN_SADDLE_WINDOW_PX = 2
# the quadric saddle fit's window half-size, as a fraction of the tag's shortest side: half the distance to the
# 2-bit border's inner edge (0.2 of a side), as the ChArUco corners' window is half their clear area
SADDLE_FIT_OF_SIDE = 0.1
MAX_SHIFT_OF_SIDE = 0.2  # a refined corner further than this from its start is dropped (the border's inner edge)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.001)
_OPENCV_REFINEMENT = {
    "saddle": cv2.aruco.CORNER_REFINE_CONTOUR,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "none": cv2.aruco.CORNER_REFINE_NONE,
}
_DETECTORS: dict[tuple[str, str], cv2.aruco.ArucoDetector] = {}


@dataclass(frozen=True)
class TagCorners:
    """The tags found in one image: ids (T,) int, corners (T, 4, 2) float64 px in OpenCV's corner order (see
    `AprilGridSpec.tag_corner_ids`), after the given refinement; `wild` counts decoded tags that are not the grid's
    (ids beyond it, or an id seen twice: a stray tag in view)."""

    ids: np.ndarray
    corners: np.ndarray
    wild: int


def _detector(spec: AprilGridSpec, refinement: str) -> cv2.aruco.ArucoDetector:
    key = (spec.dictionary, refinement)
    detector = _DETECTORS.get(key)
    if detector is None:
        parameters = cv2.aruco.DetectorParameters()
        parameters.markerBorderBits = spec.border_bits
        parameters.cornerRefinementMethod = _OPENCV_REFINEMENT[refinement]
        dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[spec.dictionary])
        detector = cv2.aruco.ArucoDetector(dictionary, parameters)
        _DETECTORS[key] = detector
    return detector


def find_tags(gray: np.ndarray, spec: AprilGridSpec, refinement: str = "saddle") -> TagCorners:
    """The grid's tags in `gray` ((H, W) uint8), their corners refined by `refinement`: "saddle" (ours: OpenCV's
    contour refinement, then each corner as a saddle with cv2.cornerSubPix and the quadric fit of calibrate.saddle;
    corners cornerSubPix fails are NaN), or OpenCV's
    own "contour", "apriltag" or "none" (for comparison)."""
    if refinement not in REFINEMENTS:
        raise ValueError(f"refinement {refinement!r}: choose one of {', '.join(REFINEMENTS)}")
    corners, ids, _ = _detector(spec, refinement).detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return TagCorners(np.zeros(0, np.int64), np.zeros((0, 4, 2)), 0)
    ids = np.asarray(ids, dtype=np.int64).ravel()
    quads = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    unique, counts = np.unique(ids, return_counts=True)
    repeated = unique[counts > 1]
    keep = (ids < spec.tag_count) & ~np.isin(ids, repeated)
    wild = int((~keep).sum())
    ids, quads = ids[keep], quads[keep]
    order = np.argsort(ids, kind="stable")
    ids, quads = ids[order], quads[order]
    if refinement == "saddle":
        quads = _refine_saddles(gray, quads)
    return TagCorners(ids, quads, wild)


def _refine_saddles(gray: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(T, 4, 2) corners refined with cv2.cornerSubPix, a window per tag from its size (NaN where that failed), then
    by the quadric saddle fit (`calibrate.saddle`)."""
    height, width = gray.shape
    refined = np.full_like(quads, np.nan)
    sides = np.linalg.norm(np.roll(quads, -1, axis=1) - quads, axis=2).min(axis=1)
    windows = np.maximum(MIN_SADDLE_WINDOW_PX, np.rint(SADDLE_WINDOW_OF_SIDE * sides)).astype(int)
    for window in np.unique(windows):
        tags = np.flatnonzero(windows == window)
        start = quads[tags].reshape(-1, 1, 2).astype(np.float32)
        inside = (
            (start[:, 0, 0] >= window + 1)
            & (start[:, 0, 0] <= width - window - 2)
            & (start[:, 0, 1] >= window + 1)
            & (start[:, 0, 1] <= height - window - 2)
        )
        if not inside.any():
            continue
        moved = start.copy()
        moved[inside] = cv2.cornerSubPix(gray, start[inside].copy(), (window, window), (-1, -1), _SUBPIX_CRITERIA)
        moved = moved.reshape(-1, 4, 2).astype(np.float64)
        shift = np.linalg.norm(moved - quads[tags], axis=2)
        good = inside.reshape(-1, 4) & (shift <= MAX_SHIFT_OF_SIDE * sides[tags, None])
        refined[tags] = np.where(good[..., None], moved, np.nan)
    # then the quadric saddle fit (calibrate.saddle) from cornerSubPix's corners, a window of SADDLE_FIT_OF_SIDE of
    # the tag's side; a corner it cannot refine keeps cornerSubPix's position
    flat = refined.reshape(-1, 2)
    found = ~np.isnan(flat[:, 0])
    halves = np.repeat(np.rint(SADDLE_FIT_OF_SIDE * sides), 4)[found]
    flat[found] = refine_saddles(gray, flat[found], halves)[0]
    return flat.reshape(refined.shape)


def aprilgrid_corners(tags: TagCorners, spec: AprilGridSpec) -> tuple[np.ndarray, np.ndarray]:
    """(ids (N,) int32 sorted ascending, corners (N, 2) float64 px): the tags' corners by Kalibr's corner id, without
    the ones whose refinement failed."""
    corner_ids = spec.tag_corner_ids()[tags.ids].ravel()
    pixels = tags.corners.reshape(-1, 2)
    good = np.isfinite(pixels).all(axis=1)
    corner_ids, pixels = corner_ids[good], pixels[good]
    order = np.argsort(corner_ids, kind="stable")
    return corner_ids[order].astype(np.int32), pixels[order]
