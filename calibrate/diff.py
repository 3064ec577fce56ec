"""How far two calibrations' projections differ over each image, as mrcal-show-projection-diff does (mrcal
doc/differencing.org): a grid of pixels of camera A is unprojected to rays, the rays are carried to camera B and
projected, and the distance to the pixel they started from is the difference there.

Two ways to carry the rays (`mode`):
- "rotation" (default, mrcal's way for intrinsics): the rays, in A's camera frame, go into B's camera frame through
  the rotation that best aligns them (fitted per camera: orthogonal Procrustes on the rays, then least squares on the
  pixel differences), i.e. points at infinity, with the small turn of the camera frame that the intrinsics imply
  fitted away (a principal point shift is mostly such a turn). This compares the lenses (focal length, principal
  point, distortion); the camera poses do not enter. The fitted rotation's angle is reported.
- "rig": points at `distance_m` along A's rays go through A's pose to the common rig frame and through B's pose into
  B (no fit). This compares intrinsics and extrinsics together at that range, and needs both calibrations in the same
  rig frame (two solves of one rig share their reference camera's frame; a calibration from another tool may not).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from rig.errors import ConfigError
from rig.geometry.calibration import load_calibration, validate_calibration
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import rotation_from_rvec, rvec_from_rotation
from rig.types import CameraId

MODES = ("rotation", "rig")
DEFAULT_GRID = (60, 40)  # pixel columns x rows of the comparison grid, as mrcal's default gridn
DEFAULT_DISTANCE_M = 1.0  # rig mode without a turntable in A: the range the rays are compared at


@dataclass
class CameraDiff:
    """One camera's projection difference. xs: (nx,) and ys: (ny,) pixel coordinates of the grid (pixel centres at
    integers); difference_px: (ny, nx) float64 pixel distance (NaN where B cannot project the ray); rotation_deg:
    the fitted rotation's angle ("rotation" mode; 0 in "rig" mode); distance_m: the range in "rig" mode."""

    view: str
    image_size: tuple[int, int]
    xs: np.ndarray
    ys: np.ndarray
    difference_px: np.ndarray
    rotation_deg: float = 0.0
    distance_m: float | None = None

    @property
    def median_px(self) -> float:
        return float(np.nanmedian(self.difference_px))

    @property
    def max_px(self) -> float:
        return float(np.nanmax(self.difference_px))

    def to_json(self) -> dict[str, Any]:
        out = {"median_px": round(self.median_px, 6), "max_px": round(self.max_px, 6)}
        out["rotation_deg" if self.distance_m is None else "distance_m"] = round(
            self.rotation_deg if self.distance_m is None else self.distance_m, 6
        )
        return out


def _grid(image_size: tuple[int, int], grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    columns, rows = grid
    if columns < 2 or rows < 2:
        raise ConfigError(f"the comparison grid must be at least 2x2 pixels, got {columns}x{rows}")
    width, height = image_size
    xs, ys = np.linspace(0, width - 1, columns), np.linspace(0, height - 1, rows)
    pixels = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return xs, ys, pixels


def _best_rotation(rays_a: np.ndarray, rays_b: np.ndarray) -> np.ndarray:
    """(3, 3) R minimising sum |R a - b|^2 over unit rays (N, 3) (Kabsch / orthogonal Procrustes)."""
    u, _, vt = np.linalg.svd(rays_b.T @ rays_a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def camera_projection_diff(
    a: CameraModel,
    b: CameraModel,
    view: str = "",
    mode: str = "rotation",
    grid: tuple[int, int] = DEFAULT_GRID,
    distance_m: float = DEFAULT_DISTANCE_M,
) -> CameraDiff:
    """The projection difference of one camera from calibration A to calibration B (see the module doc)."""
    if mode not in MODES:
        raise ConfigError(f"unknown diff mode {mode!r}; choose one of {', '.join(MODES)}")
    if a.image_size != b.image_size:
        raise ConfigError(
            f"{view}: the calibrations are for different image sizes ({a.image_size} and {b.image_size}); "
            "compare calibrations of the same camera setting"
        )
    xs, ys, pixels = _grid(a.image_size, grid)
    rays_a = a.unproject(pixels)
    if mode == "rig":
        if not distance_m > 0:
            raise ConfigError(f"the comparison distance must be positive metres, got {distance_m}")
        points_rig = a.T_cam_rig.inverse().apply(rays_a * distance_m)
        projected, _ = b.project(points_rig)
        difference = np.linalg.norm(projected - pixels, axis=1)
        return CameraDiff(view, a.image_size, xs, ys, difference.reshape(len(ys), len(xs)), 0.0, float(distance_m))

    def residuals(rvec: np.ndarray) -> np.ndarray:
        projected = b.project_cam(rays_a @ rotation_from_rvec(rvec).T)
        return np.nan_to_num(projected - pixels, nan=1e6).ravel()

    start = rvec_from_rotation(_best_rotation(rays_a, b.unproject(pixels)))
    fit = least_squares(residuals, start, x_scale=1e-3, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    projected = b.project_cam(rays_a @ rotation_from_rvec(fit.x).T)
    difference = np.linalg.norm(projected - pixels, axis=1).reshape(len(ys), len(xs))
    return CameraDiff(view, a.image_size, xs, ys, difference, math.degrees(float(np.linalg.norm(fit.x))))


def _view_order(view: str) -> tuple:
    try:
        camera = CameraId.parse(view)
        return (0, camera.row, camera.col, view)
    except ConfigError:
        return (1, 0, 0, view)


def projection_diff(
    calibration_a: Mapping[str, Any],
    calibration_b: Mapping[str, Any],
    mode: str = "rotation",
    grid: tuple[int, int] = DEFAULT_GRID,
    distance_m: float | None = None,
) -> dict[str, CameraDiff]:
    """Per camera both calibrations have (row-major order), the projection difference from A to B. In "rig" mode
    `distance_m` defaults to each camera's distance to A's turntable axis point, else 1 m."""
    validate_calibration(calibration_a, "calibration A")
    validate_calibration(calibration_b, "calibration B")
    views = sorted(set(calibration_a["cameras"]) & set(calibration_b["cameras"]), key=_view_order)
    if not views:
        raise ConfigError(
            "the two calibrations have no camera in common "
            f"(A: {', '.join(sorted(calibration_a['cameras']))}; B: {', '.join(sorted(calibration_b['cameras']))})"
        )
    diffs = {}
    for view in views:
        a = CameraModel.from_json(calibration_a["cameras"][view])
        b = CameraModel.from_json(calibration_b["cameras"][view])
        distance = distance_m
        if distance is None:
            turntable = calibration_a.get("turntable")
            point = np.asarray(turntable["point_rig"], dtype=np.float64) if turntable else None
            distance = float(np.linalg.norm(point - a.center_rig)) if point is not None else DEFAULT_DISTANCE_M
        diffs[view] = camera_projection_diff(a, b, view, mode, grid, distance)
    return diffs


def write_heatmap(diffs: Mapping[str, CameraDiff], path: str | Path, title: str = "") -> float:
    """A PNG of every camera's difference on one shared colour scale (0 to the largest difference of all
    cameras), panels at the image's aspect, laid out by grid position (r<row>c<col>); returns the scale's top, px."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    positions = {}
    for index, view in enumerate(diffs):
        order = _view_order(view)
        positions[view] = (order[1], order[2]) if order[0] == 0 else (0, index)
    rows = max(r for r, _ in positions.values()) + 1
    columns = max(c for _, c in positions.values()) + 1
    top = max((d.max_px for d in diffs.values() if np.isfinite(d.max_px)), default=1.0) or 1.0
    fig, axes = plt.subplots(rows, columns, figsize=(2.4 * columns + 1.0, 2.0 * rows + 0.6), dpi=100, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    image = None
    for view, d in diffs.items():
        ax = axes[positions[view]]
        ax.set_axis_on()
        dx, dy = d.xs[1] - d.xs[0], d.ys[1] - d.ys[0]
        extent = (d.xs[0] - dx / 2, d.xs[-1] + dx / 2, d.ys[-1] + dy / 2, d.ys[0] - dy / 2)
        image = ax.imshow(d.difference_px, cmap="viridis", vmin=0.0, vmax=top, extent=extent, interpolation="nearest")
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{view}  med {d.median_px:.3g}  max {d.max_px:.3g} px", fontsize=7)
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), fraction=0.03, pad=0.02, label="projection difference (px)")
    fig.suptitle(title or "projection difference, one colour scale for every camera", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return float(top)


def _load(path: str | Path) -> tuple[str, dict[str, Any]]:
    path = Path(path)
    path = path / "calibration.json" if path.is_dir() else path
    return str(path), load_calibration(path)


def diff_calibrations(
    path_a: str | Path,
    path_b: str | Path,
    out: str | Path | None = None,
    mode: str = "rotation",
    grid: tuple[int, int] = DEFAULT_GRID,
    distance_m: float | None = None,
) -> dict[str, Any]:
    """`rig calibrate diff A B [--out heatmap.png] [--mode rotation|rig] [--distance M] [--grid NXxNY]`: A and B are
    calibration.json files (or their directories). The summary: a, b, mode, grid, cameras {view: median_px, max_px,
    rotation_deg | distance_m}, worst {view, max_px}, median_px (the median of the cameras' medians), only_in_a,
    only_in_b, and with `out` the heatmap's path and colour scale."""
    source_a, calibration_a = _load(path_a)
    source_b, calibration_b = _load(path_b)
    diffs = projection_diff(calibration_a, calibration_b, mode, grid, distance_m)
    worst = max(diffs.values(), key=lambda d: d.max_px)
    summary: dict[str, Any] = {
        "a": source_a,
        "b": source_b,
        "mode": mode,
        "grid": list(grid),
        "cameras": {view: d.to_json() for view, d in diffs.items()},
        "worst": {"view": worst.view, "max_px": round(worst.max_px, 6)},
        "median_px": round(float(np.median([d.median_px for d in diffs.values()])), 6),
        "only_in_a": sorted(set(calibration_a["cameras"]) - set(calibration_b["cameras"]), key=_view_order),
        "only_in_b": sorted(set(calibration_b["cameras"]) - set(calibration_a["cameras"]), key=_view_order),
    }
    if out is not None:
        title = f"{Path(source_a).parent.name} vs {Path(source_b).parent.name} ({mode})"
        summary["color_scale_px"] = round(write_heatmap(diffs, out, title), 6)
        summary["heatmap"] = str(out)
    return summary
