"""The calibration report: one HTML page and a few PNGs that show at a glance which camera is bad and why.

`write_report(result, out_dir, document)` writes `report.html` with, in order: a Problems section (cameras whose
inlier RMS is above twice the median, cameras whose corners cover under half of the image, cameras without inliers,
cameras far above the others in projection uncertainty, the solver's warnings, how many cameras the plan advice
names);
from the calibration document (calibration.json's content, when given): the plan's advice for cameras short of the
accuracy targets, the comparison with a sim capture's ground truth against the targets (per camera where the
comparison has it), the rig in 3D (`scene.png`: camera frustums, board poses, turntable axis and table), the
turntable axis (direction, tilt from the vertical, a point on it, its error against the truth) and the colour
correction (`colour.png` and a table; uncorrected cameras and why); then the per-camera RMS bar chart (`rms.png`), a
table of every camera, and three grids with one panel per camera at its place in the array, each panel at its
image's aspect: inlier residual vectors with outliers as red crosses (`residuals.png`), the corner positions over an
8 x 6 grid of image cells (`coverage.png`), and the projection uncertainty map on one colour scale for all cameras
(`uncertainty.png`); last the warnings.

The projection uncertainty at a pixel is the standard deviation (px, per image axis) of where the ray through that
pixel projects when the intrinsics vary by their solved covariance: sigma = sqrt(trace(J C J^T) / 2), J the (2, 4 + d)
derivative of the projection of the fixed ray with respect to fx, fy, cx, cy, dist.
"""

from __future__ import annotations

import html
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibrate.projection import project
from calibrate.solver import CalibrationResult
from rig.geometry.camera import CameraModel

COVERAGE_CELLS = (8, 6)  # (columns, rows) of image cells
LOW_COVERAGE = 0.5  # covered fraction below which a camera is named in Problems
HIGH_RMS_FACTOR = 2.0  # inlier RMS above this times the median RMS is named in Problems
_DPI = 80
_PANEL_IN = (2.4, 2.0)  # inches per camera panel
_MAX_ARROWS = 600  # per camera panel, for speed
_VIEW_NAME = re.compile(r"^r(\d+)c(\d+)$")


@dataclass
class CameraSummary:
    """One camera's row of the report. std: (4 + d,) std of fx, fy, cx, cy, dist (NaN where unknown)."""

    view: str
    row: int
    col: int
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    std: np.ndarray
    rms_before_px: float
    rms_after_px: float
    observations: int
    outliers: int
    coverage: float
    max_uncertainty_px: float
    high_rms: bool = False
    low_coverage: bool = False
    high_uncertainty: bool = False

    @property
    def bad(self) -> bool:
        return self.high_rms or self.low_coverage or self.high_uncertainty or not math.isfinite(self.rms_after_px)


def projection_uncertainty_px(
    camera: CameraModel, covariance: np.ndarray, grid: tuple[int, int] = (32, 24)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projection uncertainty over the image of `camera`.

    covariance: (4 + d, 4 + d) of fx, fy, cx, cy, dist (d in 5, 8, 12). grid: (nx, ny) sample points spanning the
    image from pixel 0 to width - 1 / height - 1. Returns xs (nx,) px, ys (ny,) px and sigma (ny, nx) px: the per-axis
    standard deviation of the reprojection of the ray through each pixel.
    """
    covariance = np.asarray(covariance, dtype=np.float64)
    d = covariance.shape[0] - 4
    nx, ny = grid
    xs = np.linspace(0, camera.width - 1, nx)
    ys = np.linspace(0, camera.height - 1, ny)
    pixels = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    normalized = camera.undistort_points(pixels)
    rays = np.concatenate([normalized, np.ones((len(normalized), 1))], axis=1)
    dist = np.zeros(d)
    n = min(d, camera.dist.size)
    dist[:n] = camera.dist[:n]
    params = np.concatenate([[camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]], dist])
    J = np.empty((len(rays), 2, len(params)))
    for k in range(len(params)):
        step = 1e-6 * max(abs(params[k]), 1.0)
        plus, minus = params.copy(), params.copy()
        plus[k] += step
        minus[k] -= step
        J[:, :, k] = (project(rays, plus[:4], plus[4:]) - project(rays, minus[:4], minus[4:])) / (2 * step)
    variance = np.einsum("nip,pq,niq->n", J, covariance, J) / 2
    return xs, ys, np.sqrt(np.maximum(variance, 0)).reshape(ny, nx)


def coverage_fraction(
    pixels: np.ndarray, image_size: tuple[int, int], cells: tuple[int, int] = COVERAGE_CELLS
) -> tuple[float, np.ndarray]:
    """Fraction of image cells holding at least one observation. pixels: (N, 2) px; image_size: (width, height);
    cells: (columns, rows). Returns the fraction and the per-cell counts (rows, columns) int."""
    width, height = image_size
    columns, rows = cells
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    inside = (
        (pixels[:, 0] >= -0.5) & (pixels[:, 0] < width - 0.5) & (pixels[:, 1] >= -0.5) & (pixels[:, 1] < height - 0.5)
    )
    p = pixels[inside]
    col = np.clip(((p[:, 0] + 0.5) * columns / width).astype(int), 0, columns - 1)
    row = np.clip(((p[:, 1] + 0.5) * rows / height).astype(int), 0, rows - 1)
    counts = np.zeros((rows, columns), dtype=int)
    np.add.at(counts, (row, col), 1)
    return float((counts > 0).mean()), counts


def _grid_positions(views: list[str]) -> dict[str, tuple[int, int]]:
    """(row, col) of each view: from its `r<row>c<col>` name, else row-major in the given order."""
    parsed = {v: _VIEW_NAME.match(v) for v in views}
    if all(parsed.values()) and len({(int(m[1]), int(m[2])) for m in parsed.values()}) == len(views):
        return {v: (int(m[1]), int(m[2])) for v, m in parsed.items()}
    columns = max(1, math.ceil(math.sqrt(len(views))))
    return {v: divmod(i, columns) for i, v in enumerate(views)}


def summarize(result: CalibrationResult) -> tuple[list[CameraSummary], dict[str, tuple]]:
    """Per-camera summaries in camera grid order, and per view the uncertainty map (xs, ys, sigma) (absent where the
    solver gave no covariance)."""
    obs = result.observations
    positions = _grid_positions(list(obs.views))
    rms_values = [r for r in result.per_camera_rms_px.values() if math.isfinite(r)]
    median = float(np.median(rms_values)) if rms_values else float("nan")
    summaries, maps = [], {}
    for c, view in enumerate(obs.views):
        camera = result.cameras[view]
        mine = obs.camera == c
        coverage, _ = coverage_fraction(obs.pixel[mine], camera.image_size)
        covariance = result.intrinsic_covariance.get(view)
        max_sigma = float("nan")
        if covariance is not None:
            maps[view] = projection_uncertainty_px(camera, covariance)
            max_sigma = float(np.nanmax(maps[view][2]))
        std = result.intrinsic_std.get(view)
        rms = float(result.per_camera_rms_px.get(view, float("nan")))
        summaries.append(
            CameraSummary(
                view=view,
                row=positions[view][0],
                col=positions[view][1],
                image_size=tuple(camera.image_size),
                K=camera.K,
                dist=camera.dist,
                std=np.full(4 + camera.dist.size, np.nan) if std is None else np.asarray(std),
                rms_before_px=float(result.initial_per_camera_rms_px.get(view, float("nan"))),
                rms_after_px=rms,
                observations=int(mine.sum()),
                outliers=int((mine & ~result.inlier).sum()),
                coverage=coverage,
                max_uncertainty_px=max_sigma,
                high_rms=bool(math.isfinite(rms) and math.isfinite(median) and rms > HIGH_RMS_FACTOR * median),
                low_coverage=coverage < LOW_COVERAGE,
            )
        )
    maxima = [s.max_uncertainty_px for s in summaries if math.isfinite(s.max_uncertainty_px)]
    if maxima:
        limit = HIGH_RMS_FACTOR * float(np.median(maxima))
        for s in summaries:
            s.high_uncertainty = bool(s.max_uncertainty_px > limit)
    summaries.sort(key=lambda s: (s.row, s.col))
    return summaries, maps


def problems(result: CalibrationResult, summaries: list[CameraSummary]) -> list[str]:
    """One sentence per problem, each naming its camera and what to do."""
    rms_values = [s.rms_after_px for s in summaries if math.isfinite(s.rms_after_px)]
    median = float(np.median(rms_values)) if rms_values else float("nan")
    found = []
    for s in summaries:
        if not math.isfinite(s.rms_after_px):
            found.append(f"camera {s.view}: no inlier observations — check that it sees the board and is in focus")
        elif s.high_rms:
            found.append(
                f"camera {s.view}: inlier RMS {s.rms_after_px:.3f} px is {s.rms_after_px / median:.1f}x the median "
                f"{median:.3f} px ({s.outliers} of {s.observations} corners rejected) — check focus, motion blur, "
                "a loose lens or a wrong distortion model"
            )
    for s in summaries:
        if s.low_coverage:
            found.append(
                f"camera {s.view}: board corners cover {100 * s.coverage:.0f} % of its image "
                f"({COVERAGE_CELLS[0]}x{COVERAGE_CELLS[1]} cells) — capture board poses near its edges and corners; "
                "its distortion is extrapolated elsewhere"
            )
    maxima = [s.max_uncertainty_px for s in summaries if math.isfinite(s.max_uncertainty_px)]
    for s in summaries:
        if s.high_uncertainty:
            found.append(
                f"camera {s.view}: projection uncertainty up to {s.max_uncertainty_px:.2f} px, "
                f"{s.max_uncertainty_px / float(np.median(maxima)):.1f}x the median camera's — its intrinsics are "
                "poorly constrained by the board poses it saw"
            )
    found += [f"solver: {w}" for w in result.warnings]
    return found


# --- plots ----------------------------------------------------------------------------------------------------------
def _figure_grid(summaries: list[CameraSummary]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = max(s.row for s in summaries) + 1
    columns = max(s.col for s in summaries) + 1
    fig, axes = plt.subplots(
        rows, columns, figsize=(_PANEL_IN[0] * columns, _PANEL_IN[1] * rows + 0.5), dpi=_DPI, squeeze=False
    )
    used = set()
    panels = {}
    for s in summaries:
        ax = axes[s.row, s.col]
        used.add((s.row, s.col))
        width, height = s.image_size
        ax.set_xlim(-0.5, width - 0.5)
        ax.set_ylim(height - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.add_patch(plt.Rectangle((-0.5, -0.5), width, height, fill=False, edgecolor="0.3", linewidth=1))
        panels[s.view] = ax
    for r in range(rows):
        for c in range(columns):
            if (r, c) not in used:
                axes[r, c].set_axis_off()
    return plt, fig, panels


def _title(ax, s: CameraSummary, text: str, bad: bool) -> None:
    ax.set_title(f"{s.view}  {text}", fontsize=8, color="red" if bad else "black", fontweight="bold" if bad else None)
    if bad:
        for spine in ax.spines.values():
            spine.set_edgecolor("red")
            spine.set_linewidth(2)


def _nice(value: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above value."""
    if not math.isfinite(value) or value <= 0:
        return 1.0
    exponent = math.floor(math.log10(value))
    for m in (5, 2, 1):
        if m * 10**exponent <= value:
            return float(m * 10**exponent)
    return float(10**exponent)


def _plot_rms(summaries: list[CameraSummary], overall: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = np.array([s.rms_after_px for s in summaries])
    median = float(np.nanmedian(values)) if np.isfinite(values).any() else float("nan")
    fig, ax = plt.subplots(figsize=(max(5.5, 0.28 * len(summaries) + 1.5), 3.0), dpi=_DPI)
    colors = ["tab:red" if s.high_rms or not math.isfinite(s.rms_after_px) else "tab:blue" for s in summaries]
    ax.bar(range(len(summaries)), np.nan_to_num(values), color=colors)
    ax.axhline(overall, color="black", linewidth=1, label=f"overall {overall:.3f} px")
    if math.isfinite(median):
        ax.axhline(
            HIGH_RMS_FACTOR * median,
            color="tab:red",
            linestyle="--",
            linewidth=1,
            label=f"{HIGH_RMS_FACTOR:g}x median {HIGH_RMS_FACTOR * median:.3f} px",
        )
    ax.set_xticks(range(len(summaries)))
    ax.set_xticklabels([s.view for s in summaries], rotation=90, fontsize=7)
    for tick, color in zip(ax.get_xticklabels(), colors, strict=True):
        if color == "tab:red":
            tick.set_color("red")
            tick.set_fontweight("bold")
    ax.set_ylabel("inlier RMS (px)")
    ax.set_title("Reprojection RMS per camera (red: above the dashed line)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_residuals(result: CalibrationResult, summaries: list[CameraSummary], path: Path) -> float:
    """Writes the residual grid; returns the arrow scale (arrow length in image px per px of residual)."""
    obs = result.observations
    index = {v: c for c, v in enumerate(obs.views)}
    norms = np.linalg.norm(result.residuals_px, axis=1)
    p90 = [
        np.percentile(norms[(obs.camera == index[s.view]) & result.inlier], 90)
        for s in summaries
        if ((obs.camera == index[s.view]) & result.inlier).any()
    ]
    width = float(np.median([s.image_size[0] for s in summaries]))
    scale = _nice(0.06 * width / float(np.median(p90))) if p90 else 1.0
    plt, fig, panels = _figure_grid(summaries)
    rng = np.random.default_rng(0)
    for s in summaries:
        ax = panels[s.view]
        mine = obs.camera == index[s.view]
        good = np.nonzero(mine & result.inlier)[0]
        if len(good) > _MAX_ARROWS:
            good = np.sort(rng.choice(good, _MAX_ARROWS, replace=False))
        if len(good):
            ax.quiver(
                obs.pixel[good, 0],
                obs.pixel[good, 1],
                result.residuals_px[good, 0],
                result.residuals_px[good, 1],
                angles="xy",
                scale_units="xy",
                scale=1.0 / scale,
                width=0.006,
                color="tab:blue",
            )
        bad = np.nonzero(mine & ~result.inlier)[0]
        if len(bad):
            ax.scatter(obs.pixel[bad, 0], obs.pixel[bad, 1], marker="x", color="red", s=14, linewidths=1)
        _title(ax, s, f"{s.rms_after_px:.2f} px, {s.outliers} out", s.high_rms or not math.isfinite(s.rms_after_px))
    fig.suptitle(f"Inlier residuals (arrow = {scale:g}x residual), outliers as red crosses", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return scale


def _plot_coverage(result: CalibrationResult, summaries: list[CameraSummary], path: Path) -> None:
    obs = result.observations
    index = {v: c for c, v in enumerate(obs.views)}
    plt, fig, panels = _figure_grid(summaries)
    for s in summaries:
        ax = panels[s.view]
        mine = obs.camera == index[s.view]
        _, counts = coverage_fraction(obs.pixel[mine], s.image_size)
        width, height = s.image_size
        ax.imshow(
            counts > 0,
            cmap="Greens",
            vmin=0,
            vmax=2.5,
            extent=(-0.5, width - 0.5, height - 0.5, -0.5),
            interpolation="nearest",
            aspect="auto",
        )
        ax.scatter(obs.pixel[mine, 0], obs.pixel[mine, 1], s=0.5, color="0.15", linewidths=0, rasterized=True)
        ax.set_xlim(-0.5, width - 0.5)
        ax.set_ylim(height - 0.5, -0.5)
        _title(ax, s, f"covers {100 * s.coverage:.0f} %", s.low_coverage)
    fig.suptitle(
        f"Detected corners; green: covered cells of a {COVERAGE_CELLS[0]}x{COVERAGE_CELLS[1]} grid", fontsize=10
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@dataclass
class UncertaintyPlot:
    """What `plot_uncertainty` drew, read back from the figure: the one colour scale (vmin, vmax px) and the level above
    which a camera's title is red; per view the colour limits its image was drawn with and its panel's on-screen
    width / height; how many colour bars the figure has."""

    vmin: float
    vmax: float
    limit: float
    panel_clim: dict[str, tuple[float, float]]
    panel_aspect: dict[str, float]
    colorbars: int


def plot_uncertainty(summaries: list[CameraSummary], maps: dict[str, tuple], path: Path) -> UncertaintyPlot:
    """Writes the uncertainty grid: every panel at its image's aspect ratio and on ONE colour scale (the smallest to
    the largest sigma of all cameras), with one colour bar, so a camera far above the others stands out."""
    from matplotlib.colors import Normalize

    maxima = [s.max_uncertainty_px for s in summaries if math.isfinite(s.max_uncertainty_px)]
    limit = HIGH_RMS_FACTOR * float(np.median(maxima)) if maxima else float("inf")
    finite = [m[2][np.isfinite(m[2])] for m in maps.values()]
    values = np.concatenate(finite) if finite else np.zeros(0)
    vmin, vmax = (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)
    if vmax <= vmin:
        vmin, vmax = vmin - 0.5, vmax + 0.5
    norm = Normalize(vmin=vmin, vmax=vmax)
    plt, fig, panels = _figure_grid(summaries)
    images = {}
    for s in summaries:
        ax = panels[s.view]
        width, height = s.image_size
        if s.view in maps:
            xs, ys, sigma = maps[s.view]
            dx, dy = xs[1] - xs[0], ys[1] - ys[0]
            images[s.view] = ax.imshow(
                sigma,
                cmap="magma",
                norm=norm,
                interpolation="bilinear",
                aspect="equal",
                extent=(xs[0] - dx / 2, xs[-1] + dx / 2, ys[-1] + dy / 2, ys[0] - dy / 2),
            )
            ax.set_xlim(-0.5, width - 0.5)
            ax.set_ylim(height - 0.5, -0.5)
        else:
            ax.text(width / 2, height / 2, "no covariance", ha="center", va="center", fontsize=8, color="0.4")
        _title(ax, s, f"max {_fmt(s.max_uncertainty_px)} px", s.high_uncertainty)
    fig.suptitle(
        f"Projection uncertainty from the intrinsic covariance (px, one scale for all cameras: "
        f"{vmin:.2f} to {vmax:.2f})",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 0.92, 1))
    colorbars = 0
    if images:
        top = fig.subplotpars.top
        bar_axes = fig.add_axes((0.935, 0.08, 0.015, max(0.2, top - 0.08)))
        bar = fig.colorbar(next(iter(images.values())), cax=bar_axes)
        bar.set_label("σ (px)", fontsize=8)
        bar.ax.tick_params(labelsize=7)
        colorbars = 1
    fig.savefig(path)  # drawing places the equal-aspect panels: their boxes below are the saved ones
    aspect = {}
    for view, ax in panels.items():
        box = ax.get_window_extent()
        aspect[view] = float(box.width / box.height)
    clim = {view: tuple(float(v) for v in image.get_clim()) for view, image in images.items()}
    plt.close(fig)
    return UncertaintyPlot(vmin, vmax, limit, clim, aspect, colorbars)


# --- the rig in 3D ------------------------------------------------------------------------------------------------
# Plot axes: rig x (right), rig z (away from the array), -rig y (up): a proper rotation, so the plot is not mirrored.
_LABEL_BOX = {"facecolor": "white", "alpha": 0.75, "edgecolor": "none", "pad": 0.6}
_PLOT_FROM_RIG = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass
class ScenePlot:
    """What `plot_scene` drew, read back from the figure where it can be: the number of cameras and board outlines,
    the labelled views, whether the turntable axis and table disc were drawn, the frustum depth (m), the plotted
    extent (m) along plot x (rig x), y (rig z), z (rig -y), the 3D axes' box aspect (proportional to the extent
    for equal scale) and, for the front and top projections, screen px per metre across over px per metre up
    (1 for equal scale)."""

    cameras: int
    boards: int
    labelled: list[str]
    turntable: bool
    frustum_m: float
    extent_m: tuple[float, float, float]
    box_aspect: tuple[float, float, float]
    projection_scale_ratio: tuple[float, ...]


def board_outline(board_points: np.ndarray) -> np.ndarray:
    """(4, 3) corners in the board frame of the chessboard area around the inner corners `board_points` (M, 3): their
    bounding box grown by one square (the grid step), i.e. the printed squares' outer edge."""
    points = np.asarray(board_points, dtype=np.float64).reshape(-1, 3)
    lo, hi = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    steps = []
    for k in (0, 1):
        distinct = np.unique(np.round(points[:, k], 9))
        steps.append(float(np.diff(distinct).min()) if len(distinct) > 1 else 0.0)
    step = max(steps) if max(steps) > 0 else 0.0
    steps = [s if s > 0 else step for s in steps]
    lo, hi = lo - steps, hi + steps
    z = float(points[:, 2].mean())
    return np.array([[lo[0], lo[1], z], [hi[0], lo[1], z], [hi[0], hi[1], z], [lo[0], hi[1], z]])


def _frustum_rig(camera: CameraModel, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and the four image corners (4, 3) at z = depth in front of it, rig frame."""
    w, h = camera.image_size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    rays = np.linalg.solve(camera.K, np.concatenate([corners, np.ones((4, 1))], axis=1).T).T
    R, t = camera.T_cam_rig.R, camera.T_cam_rig.t
    centre = -R.T @ t
    return centre, (rays * depth / rays[:, 2:]) @ R + centre


def _frustum_segments(centre: np.ndarray, corners: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """The lines of a frustum (any dimension): the image rectangle, its top edge thick, and the four edges to the
    centre, as (points (2 or 5, D), line width)."""
    segments = [(np.vstack([corners, corners[:1]]), 0.8), (corners[:2], 2.0)]
    return segments + [(np.stack([centre, corner]), 0.5) for corner in corners]


def _label_sample(summaries: list[CameraSummary], reference: str) -> list[str]:
    """Every view for up to 12 cameras, else the array's four corner cameras and the reference."""
    if len(summaries) <= 12:
        return [s.view for s in summaries]
    rows = [s.row for s in summaries]
    cols = [s.col for s in summaries]
    corners = {(min(rows), min(cols)), (min(rows), max(cols)), (max(rows), min(cols)), (max(rows), max(cols))}
    return [s.view for s in summaries if (s.row, s.col) in corners or s.view == reference]


def plot_scene(
    result: CalibrationResult, summaries: list[CameraSummary], turntable: dict | None, path: Path
) -> ScenePlot:
    """Writes the rig in 3D (rig frame, equal scale on all axes) seen in perspective, from the front and from above:
    each camera's frustum (red: a camera of the Problems section, black: the reference), every board pose's outline
    (coloured by frame order) and, with a turntable, its axis and the table frame's xy plane (a disc around the
    axis at the table frame's origin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    bad = {s.view for s in summaries if s.bad}
    centres = np.array([-c.T_cam_rig.R.T @ c.T_cam_rig.t for c in result.cameras.values()])
    outline = board_outline(result.observations.board_points)
    boards = [T.apply(outline) for T in result.board_poses.values()]
    board_centres = np.array([b.mean(axis=0) for b in boards]) if boards else centres + np.array([0.0, 0.0, 1.0])
    reach = float(np.median(np.linalg.norm(board_centres - centres.mean(axis=0), axis=1)))
    spacing = float(np.ptp(centres, axis=0).max()) if len(centres) > 1 else reach
    depth = max(0.06 * reach, 0.15 * spacing / max(1.0, math.sqrt(len(centres)))) if reach > 0 else 0.05
    frustums = {view: _frustum_rig(camera, depth) for view, camera in result.cameras.items()}
    axis_line, disc = None, None
    if turntable:
        axis = np.asarray(turntable["axis_rig"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        point = np.asarray(turntable["point_rig"], dtype=np.float64)
        along = [(p - point) @ axis for b in boards for p in b] or [-0.2, 0.2]
        span = max(abs(min(along)), abs(max(along)), 0.1)
        axis_line = np.array([point - 1.2 * span * axis, point + 1.2 * span * axis])
        radius = 0.5 * float(np.linalg.norm(outline[2] - outline[0]))
        u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        angles = np.linspace(0, 2 * np.pi, 73)
        disc = point + radius * (np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v)
    everything = [centres, *[f[1] for f in frustums.values()], *boards]
    if axis_line is not None:
        everything += [axis_line, disc]
    plotted = np.concatenate(everything) @ _PLOT_FROM_RIG.T
    lo, hi = plotted.min(axis=0), plotted.max(axis=0)
    pad = 0.05 * float((hi - lo).max())
    lo, hi = lo - pad, hi + pad
    labelled = _label_sample(summaries, result.reference)
    positions = {s.view: s.row for s in summaries}
    top_row = min(positions.values(), default=0)
    colormap = plt.get_cmap("viridis")
    board_colors = [colormap(j / max(1, len(boards) - 1)) for j in range(len(boards))]
    camera_colors = {
        view: "tab:red" if view in bad else "black" if view == result.reference else "tab:blue" for view in frustums
    }
    fig = plt.figure(figsize=(15.0, 6.0), dpi=_DPI)
    grid = fig.add_gridspec(1, 3, width_ratios=(1.5, 1.0, 0.8), wspace=0.12)
    ax = fig.add_subplot(grid[0], projection="3d")
    for corners, color in zip(boards, board_colors, strict=True):
        polygon = Poly3DCollection([corners @ _PLOT_FROM_RIG.T], facecolor=(*color[:3], 0.12))
        polygon.set_edgecolor((*color[:3], 0.7))
        polygon.set_linewidth(0.7)
        ax.add_collection3d(polygon)
    for view, (centre, corners) in frustums.items():
        c, q = centre @ _PLOT_FROM_RIG.T, corners @ _PLOT_FROM_RIG.T
        for segment, width in _frustum_segments(c, q):
            ax.plot(*segment.T, color=camera_colors[view], linewidth=width)
        if view in labelled:
            ax.text(
                *(c + np.array([0.0, 0.0, 0.6 * depth])), view, fontsize=7, color=camera_colors[view], bbox=_LABEL_BOX
            )
    if axis_line is not None:
        line, ring = axis_line @ _PLOT_FROM_RIG.T, disc @ _PLOT_FROM_RIG.T
        ax.plot(*line.T, color="tab:green", linewidth=1.6, linestyle="--")
        ax.plot(*ring.T, color="tab:green", linewidth=1.2)
        ax.add_collection3d(Poly3DCollection([ring], facecolor=(0.17, 0.63, 0.17, 0.15), edgecolor="none"))
        ax.text(*line[1], "table axis", fontsize=7, color="tab:green")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo), zoom=1.1)  # equal scale on the three axes
    ax.view_init(elev=22.0, azim=-58.0)
    ax.set_xlabel("x (m)", fontsize=7, labelpad=-2)
    ax.set_ylabel("z (m)", fontsize=7, labelpad=-2)
    ax.set_zlabel("-y (m)", fontsize=7, labelpad=-2)
    ax.tick_params(labelsize=6, pad=0)
    ax.set_title("perspective", fontsize=9)
    # Front (seen from behind the array: plot x, up) and top (from above: plot x, away) as orthographic projections.
    projections = []
    for k, (name, keep, ylabel) in enumerate(
        (("front (from behind the array)", (0, 2), "-y (m)"), ("top (from above)", (0, 1), "z (m)"))
    ):
        ax2 = fig.add_subplot(grid[k + 1])
        projections.append(ax2)
        front = k == 0
        for corners, color in zip(boards, board_colors, strict=True):
            q = (corners @ _PLOT_FROM_RIG.T)[:, keep]
            ax2.add_patch(
                plt.Polygon(q, closed=True, facecolor=(*color[:3], 0.12), edgecolor=(*color[:3], 0.7), linewidth=0.7)
            )
        for view, (centre, corners) in frustums.items():
            c, q = (centre @ _PLOT_FROM_RIG.T)[list(keep)], (corners @ _PLOT_FROM_RIG.T)[:, keep]
            for segment, width in _frustum_segments(c, q):
                ax2.plot(*segment.T, color=camera_colors[view], linewidth=width, zorder=3)
            # seen from above, a column's cameras lie on each other: the top row's names only
            if view in labelled and (front or positions[view] == top_row):
                offset = np.array([0.0, 0.9 * depth]) if front else np.array([0.0, -0.5 * depth])
                ax2.text(
                    *(c + offset),
                    view,
                    fontsize=7,
                    color=camera_colors[view],
                    ha="center",
                    va="bottom" if front else "top",
                    zorder=4,
                    bbox=_LABEL_BOX,
                )
        if axis_line is not None:
            line, ring = (axis_line @ _PLOT_FROM_RIG.T)[:, keep], (disc @ _PLOT_FROM_RIG.T)[:, keep]
            ax2.plot(*line.T, color="tab:green", linewidth=1.6, linestyle="--", zorder=2)
            ax2.fill(*ring.T, facecolor=(0.17, 0.63, 0.17, 0.15), edgecolor="tab:green", linewidth=1.2, zorder=2)
        ax2.set_xlim(lo[keep[0]], hi[keep[0]])
        ax2.set_ylim(lo[keep[1]], hi[keep[1]])
        ax2.set_aspect("equal")
        ax2.grid(True, linewidth=0.4, color="0.85")
        ax2.set_xlabel("x (m)", fontsize=7)
        ax2.set_ylabel(ylabel, fontsize=7)
        ax2.tick_params(labelsize=6)
        ax2.set_title(name, fontsize=9)
    fig.suptitle(
        f"Cameras (frustums {1000 * depth:.0f} mm deep, thick edge = image top; black: reference "
        f"{result.reference}, red: named in Problems), {len(boards)} board poses (by frame order, viridis)"
        + (", turntable axis and table frame plane (green)" if axis_line is not None else "")
        + "; rig frame",
        fontsize=9,
    )
    fig.subplots_adjust(left=0.0, right=0.99, bottom=0.08, top=0.9)
    fig.savefig(path)
    ratios = []
    for projected in projections:
        box, (x0, x1), (y0, y1) = projected.get_window_extent(), projected.get_xlim(), projected.get_ylim()
        ratios.append(float((box.width / (x1 - x0)) / (box.height / (y1 - y0))))
    box_aspect = tuple(float(v) for v in ax.get_box_aspect())
    plt.close(fig)
    extent = tuple(float(v) for v in hi - lo)
    return ScenePlot(
        len(frustums), len(boards), labelled, axis_line is not None, depth, extent, box_aspect, tuple(ratios)
    )


# --- the calibration document's sections ----------------------------------------------------------------------------
RIG_UP = np.array([0.0, -1.0, 0.0])  # the rig's vertical: -y (y points down)
# The calibration issue's accuracy targets, as the sim's ground-truth comparison measures them.
TRUTH_TARGETS = {
    "focal_error_percent": 0.05,
    "principal_point_error_px": 0.3,
    "rotation_error_deg": 0.05,
    "translation_error_mm": 0.5,
    "turntable_axis_error_deg": 0.02,
}
# (label, vs_ground_truth's key for the worst camera, per-camera key, unit, target key)
_TRUTH_ROWS = (
    ("focal length", "max_focal_error_percent", "focal_error_percent", "%", "focal_error_percent"),
    ("principal point", "max_principal_point_error_px", "principal_point_error_px", "px", "principal_point_error_px"),
    ("rotation", "max_rotation_error_deg", "rotation_error_deg", "°", "rotation_error_deg"),
    ("position", "max_translation_error_mm", "translation_error_mm", "mm", "translation_error_mm"),
)
_TRUTH_EXTRA = (
    ("worst error in the solver's own σ", "worst_error_in_sigmas", "σ", None),
    ("turntable axis direction", "turntable_axis_error_deg", "°", "turntable_axis_error_deg"),
    ("turntable axis position", "turntable_axis_offset_mm", "mm", None),
    ("colour gain", "color_gain_error_percent", "%", None),
    ("colour offset", "color_offset_error_grey_levels", "grey levels", None),
)


def axis_tilt_deg(axis_rig, up=RIG_UP) -> tuple[float, bool]:
    """The turntable axis's tilt from the vertical `up` (default the rig's, -y), degrees (0 to 90, as a line), and
    whether the axis points up (its positive direction within 90 deg of `up`, as it does when positive angles turn
    counter-clockwise seen from above)."""
    axis = np.asarray(axis_rig, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    cosine = float(axis @ up / np.linalg.norm(axis) / np.linalg.norm(up))
    return float(np.degrees(np.arccos(min(1.0, abs(cosine))))), cosine > 0


def _cell(value: float, target: float | None = None, digits: int = 3, worst: bool = False) -> str:
    """A table cell's content: the value, red when above its target, bold when it is the column's worst."""
    classes = []
    if target is not None and math.isfinite(value) and value > target:
        classes.append("bad")
    if worst:
        classes.append("worst")
    text = _fmt(value, digits)
    return f'<span class="{" ".join(classes)}">{text}</span>' if classes else text


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def array_up(cameras: dict[str, CameraModel]) -> np.ndarray:
    """The array's vertical in the rig frame: the mean of the cameras' up directions (their -y axes), unit."""
    up = -np.mean([camera.T_cam_rig.R[1] for camera in cameras.values()], axis=0)
    return up / np.linalg.norm(up)


def _turntable_section(turntable: dict | None, truth: dict | None, vertical: np.ndarray) -> str:
    if not turntable:
        return ""
    axis = np.asarray(turntable["axis_rig"], dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    point = np.asarray(turntable["point_rig"], dtype=np.float64)
    tilt, up = axis_tilt_deg(axis)
    rows = [
        ("axis direction (rig frame)", "(" + ", ".join(f"{v:+.5f}" for v in axis) + ")"),
        (
            "tilt from the rig's vertical (-y)",
            f'<span id="turntable-tilt">{tilt:.3f}</span>°'
            + ("" if up else ' <span class="bad">(the axis points down: positive angles turn clockwise)</span>'),
        ),
        (
            "tilt from the array's vertical (the cameras' mean -y)",
            f'<span id="turntable-tilt-array">{axis_tilt_deg(axis, vertical)[0]:.3f}</span>°',
        ),
        ("point on the axis (rig frame, m)", "(" + ", ".join(f"{v:+.4f}" for v in point) + ")"),
        ("distance of the axis from the rig origin", f"{1000 * float(np.linalg.norm(point)):.1f} mm"),
    ]
    if truth:
        target = TRUTH_TARGETS["turntable_axis_error_deg"]
        if "turntable_axis_error_deg" in truth:
            error = _number(truth["turntable_axis_error_deg"])
            rows.append(("axis direction error vs truth", f"{_cell(error, target, 4)}° (target {target:g}°)"))
        if "turntable_axis_offset_mm" in truth:
            rows.append(("axis position error vs truth", f"{_fmt(_number(truth['turntable_axis_offset_mm']))} mm"))
    body = "".join(f"<tr><th>{name}</th><td>{value}</td></tr>" for name, value in rows)
    return f"""<section id="turntable"><h2>Turntable</h2>
<p>The table's rotation axis as solved from the frames taken on it, in the rig frame (the reference camera's: x
right, y down, z forward; its -y is the vertical as far as that camera is mounted level, so the tilt from the
array's vertical, the mean of every camera's, is given too). The point is the axis's closest to the rig origin, the
table frame's origin.</p>
<table class="keys">{body}</table></section>"""


def _truth_section(truth: dict | None, summaries: list[CameraSummary]) -> str:
    if not truth:
        return ""
    rows = []
    for label, key, _, unit, target_key in _TRUTH_ROWS:
        if key in truth:
            target = TRUTH_TARGETS[target_key]
            value = _number(truth[key])
            rows.append((label, value, unit, target))
    for label, key, unit, target_key in _TRUTH_EXTRA:
        if key in truth:
            rows.append((label, _number(truth[key]), unit, TRUTH_TARGETS.get(target_key) if target_key else None))
    summary = "".join(
        f"<tr><th>{html.escape(label)}</th><td>{_cell(value, target, 4)} {html.escape(unit)}</td>"
        f"<td>{'–' if target is None else f'{target:g} {html.escape(unit)}'}</td>"
        f"<td>{'' if target is None else ('<span class=bad>above</span>' if value > target else 'met')}</td></tr>"
        for label, value, unit, target in rows
    )
    page = f"""<section id="ground-truth"><h2>Against the sim's ground truth</h2>
<p>The solved cameras against the true ones the sim capture records, in the estimated rig frame (the reference
camera's); red: above the calibration targets.</p>
<table class="keys"><tr><th>error (worst camera)</th><th>value</th><th>target</th><th></th></tr>{summary}</table>
"""
    per_camera = truth.get("cameras")
    if isinstance(per_camera, dict) and per_camera:
        page += _truth_camera_table(per_camera, summaries)
    else:
        page += "<p>Per-camera errors: this calibration's comparison records only the worst camera's.</p>"
    return page + "</section>"


def _truth_camera_table(per_camera: dict, summaries: list[CameraSummary]) -> str:
    """One row per camera (array order) of its errors against the truth, with their size in the solver's σ where
    the comparison gives it (key + "_sigmas"); the median and worst rows; a camera above any target is highlighted,
    each column's worst value is bold."""
    order = [s.view for s in summaries if s.view in per_camera] + sorted(
        v for v in per_camera if v not in {s.view for s in summaries}
    )
    columns = [(label, key, unit, TRUTH_TARGETS[target]) for label, _, key, unit, target in _TRUTH_ROWS]
    values = {v: [_number(per_camera[v].get(key)) for _, key, _, _ in columns] for v in order}
    sigmas = {v: [_number(per_camera[v].get(f"{key}_sigmas")) for _, key, _, _ in columns] for v in order}
    table = np.array([values[v] for v in order], dtype=np.float64).reshape(len(order), len(columns))
    worst_index = [
        int(np.nanargmax(table[:, j])) if np.isfinite(table[:, j]).any() else -1 for j in range(len(columns))
    ]
    header = (
        "<tr><th>camera</th>"
        + "".join(
            f"<th>{html.escape(label)} ({html.escape(unit)})<br><small>target {target:g}</small></th>"
            for label, _, unit, target in columns
        )
        + "</tr>"
    )
    lines = []
    for i, view in enumerate(order):
        cells = []
        for j, (_, _, _, target) in enumerate(columns):
            text = _cell(values[view][j], target, 3, worst=worst_index[j] == i)
            if math.isfinite(sigmas[view][j]):
                text += f" <small>({sigmas[view][j]:.1f} σ)</small>"
            cells.append(text)
        above = any(math.isfinite(x) and x > t for x, (_, _, _, t) in zip(values[view], columns, strict=True))
        row_class = ' class="bad-camera"' if above else ""
        lines.append(
            f'<tr id="truth-{html.escape(view)}"{row_class}><td>{html.escape(view)}</td>'
            + "".join(f"<td>{c}</td>" for c in cells)
            + "</tr>"
        )
    for name, reduce in (("median", np.nanmedian), ("worst", np.nanmax)):
        cells = []
        for j, (_, _, _, target) in enumerate(columns):
            column = table[:, j]
            value = float(reduce(column)) if np.isfinite(column).any() else float("nan")
            cells.append(_cell(value, target, 3))
        lines.append(
            f'<tr class="summary" id="truth-{name}"><th>{name}</th>' + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"
        )
    return "<h3>Per camera</h3>\n<table>\n" + header + "\n" + "\n".join(lines) + "\n</table>"


def color_problems(document: dict) -> tuple[str | None, dict[str, str]]:
    """From the document's warnings: why there is no colour correction at all (None when there is one), and per
    uncorrected camera why it was left uncorrected (its own sentence where the warning has one)."""
    color = document.get("color")
    whole, per_view = None, {}
    for warning in document.get("warnings", []):
        if warning.startswith("no colour correction: "):
            whole = warning[len("no colour correction: ") :]
        elif warning.startswith("no colour correction for "):
            names, _, why = warning[len("no colour correction for ") :].partition(": ")
            pieces = re.split(r"; (?=[\w.-]+: )", why)  # one sentence per camera, each starting with its name
            for view in (n.strip() for n in names.split(",")):
                mine = [p for p in pieces if p.startswith(f"{view}:")]
                per_view[view] = "; ".join(mine) if mine else why
    if color is not None:
        for view in color.get("uncorrected", []):
            per_view.setdefault(view, "not given (see the warnings)")
    elif whole is None:
        whole = "the calibration has no colour correction"
    return (whole if color is None else None), per_view


def _color_cameras(summaries: list[CameraSummary], color: dict) -> tuple[list[str], dict, list[str]]:
    """The views in array order (then any others the correction names), the correction per view (the reference's
    is the identity, stored or not) and the uncorrected views."""
    cameras = dict(color.get("cameras", {}))
    reference = color.get("reference")
    if reference is not None:
        cameras.setdefault(reference, {"gain_bgr": [1.0, 1.0, 1.0], "offset_bgr": [0.0, 0.0, 0.0]})
    views = [s.view for s in summaries]
    views += sorted(set(cameras) - set(views)) + sorted(set(color.get("uncorrected", [])) - set(cameras) - set(views))
    return views, cameras, [v for v in views if v not in cameras]


def plot_color(summaries: list[CameraSummary], color: dict, path: Path) -> list[str]:
    """Writes the colour correction's gains and offsets (grey levels of 255) per BGR channel for every camera in
    array order, uncorrected cameras marked in red; returns the views plotted as uncorrected."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views, cameras, uncorrected = _color_cameras(summaries, color)
    gains = np.array([cameras[v]["gain_bgr"] if v in cameras else [np.nan] * 3 for v in views], dtype=np.float64)
    offsets = 255 * np.array(
        [cameras[v]["offset_bgr"] if v in cameras else [np.nan] * 3 for v in views], dtype=np.float64
    )
    fig, axes = plt.subplots(2, 1, figsize=(max(5.5, 0.3 * len(views) + 1.5), 4.6), dpi=_DPI, sharex=True)
    x = np.arange(len(views))
    channel_colors = ("tab:blue", "tab:green", "tab:red")
    for ax, data, baseline, label in ((axes[0], gains, 1.0, "gain"), (axes[1], offsets, 0.0, "offset (grey levels)")):
        for ch in range(3):
            ax.bar(
                x + (ch - 1) * 0.27,
                np.nan_to_num(data[:, ch] - baseline),
                0.27,
                bottom=baseline,
                color=channel_colors[ch],
                label="BGR"[ch],
            )
        ax.axhline(baseline, color="black", linewidth=0.8)
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
        for i in (i for i, v in enumerate(views) if v in uncorrected):
            ax.axvspan(i - 0.45, i + 0.45, color="red", alpha=0.12, linewidth=0)
    axes[0].legend(fontsize=7, ncol=3, loc="upper right")
    axes[1].set_xticks(x)
    labels = [f"{v} (ref)" if v == color.get("reference") else v for v in views]
    axes[1].set_xticklabels(labels, rotation=90, fontsize=7)
    for tick, view in zip(axes[1].get_xticklabels(), views, strict=True):
        if view in uncorrected:
            tick.set_color("red")
            tick.set_fontweight("bold")
    for i in (i for i, v in enumerate(views) if v in uncorrected):
        axes[1].text(
            i,
            0.5,
            "uncorrected",
            transform=axes[1].get_xaxis_transform(),
            rotation=90,
            ha="center",
            va="center",
            fontsize=7,
            color="red",
        )
    axes[0].set_title(
        f"Colour correction onto {color.get('reference')}: value_ref = gain x value + offset\n"
        "per BGR channel; red: uncorrected",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return uncorrected


def _color_section(document: dict, summaries: list[CameraSummary], out_dir: Path) -> str:
    if "color" not in document and not any(w.startswith("no colour correction") for w in document.get("warnings", [])):
        return ""
    whole, why = color_problems(document)
    color = document.get("color")
    truth = document.get("vs_ground_truth") or {}
    if color is None:
        return (
            '<section id="colour"><h2>Colour correction</h2>'
            f'<p class="bad">No colour correction: {html.escape(whole or "")}</p></section>'
        )
    plot_color(summaries, color, out_dir / "colour.png")
    views, cameras, uncorrected = _color_cameras(summaries, color)
    lines = []
    for view in views:
        if view in cameras:
            gain = " ".join(f"{g:.4f}" for g in cameras[view]["gain_bgr"])
            offset = " ".join(f"{255 * o:+.2f}" for o in cameras[view]["offset_bgr"])
            status = "reference" if view == color.get("reference") else "corrected"
            lines.append(
                f'<tr><td>{html.escape(view)}</td><td>{gain}</td><td>{offset}</td><td class="text">{status}</td></tr>'
            )
        else:
            reason = why.get(view, "no colour samples")
            lines.append(
                f'<tr id="colour-{html.escape(view)}" class="bad-camera"><td>{html.escape(view)}</td><td>–</td>'
                f'<td>–</td><td class="why">uncorrected: {html.escape(reason)}</td></tr>'
            )
    accuracy = ""
    if "color_gain_error_percent" in truth:
        accuracy = (
            f"<p>Against the sim's sensor truth: gains within {_fmt(_number(truth['color_gain_error_percent']))} %, "
            f"offsets within {_fmt(_number(truth.get('color_offset_error_grey_levels')))} grey levels.</p>"
        )
    summary = f"{len(cameras)} cameras mapped onto the reference {html.escape(str(color.get('reference')))}" + (
        f"; <span class=bad>{len(uncorrected)} uncorrected: {html.escape(', '.join(uncorrected))}</span>"
        if uncorrected
        else "; every camera corrected"
    )
    return f"""<section id="colour"><h2>Colour correction</h2>
<p>Per camera and BGR channel, the gain and offset that map its values onto the reference camera's (model
{html.escape(str(color.get("model")))}, fitted to the board's dark and light squares in the first frameset):
{summary}.</p>
{accuracy}<img src="colour.png" alt="colour gains and offsets per camera">
<table><tr><th>camera</th><th>gain B G R</th><th>offset B G R (grey levels)</th><th></th></tr>
{chr(10).join(lines)}
</table></section>"""


def _advice_section(document: dict) -> str:
    if "plan_advice" not in document:
        return ""
    advice = document["plan_advice"] or []
    if not advice:
        return '<section id="plan-advice"><h2>Plan advice</h2><p>Every camera meets the σ targets.</p></section>'
    lines = []
    for item in advice:
        sigma, targets = item.get("sigma") or {}, item.get("targets") or {}
        predicted = []
        for key, value in sigma.items():
            target = _number(targets.get(key)) if isinstance(targets, dict) else float("nan")
            text = f"{html.escape(str(key))} {_cell(_number(value), target if math.isfinite(target) else None, 3)}"
            if math.isfinite(target):
                text += f" / {target:g}"
            predicted.append(text)
        lines.append(
            f'<tr id="advice-{html.escape(str(item.get("view")))}"><td>{html.escape(str(item.get("view")))}</td>'
            f"<td>{html.escape(str(item.get('views_more', '–')))}</td>"
            f'<td class="text">{html.escape(str(item.get("needs", "")))}</td>'
            f"<td><small>{'<br>'.join(predicted) or '–'}</small></td></tr>"
        )
    return f"""<section id="plan-advice"><h2>Plan advice</h2>
<p>{len(advice)} camera{"s" if len(advice) != 1 else ""} short of the accuracy targets, and what each still needs
(predicted σ against its target, red where above).</p>
<table><tr><th>camera</th><th>views more</th><th>needs</th><th>predicted σ / target</th></tr>
{chr(10).join(lines)}
</table></section>"""


# --- HTML -----------------------------------------------------------------------------------------------------------
def _fmt(value: float, digits: int = 2) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "–"


def _with_std(value: float, std: float, digits: int = 2) -> str:
    return f"{_fmt(value, digits)} ± {_fmt(std, digits)}"


def _table(summaries: list[CameraSummary]) -> str:
    header = (
        "<tr><th>camera</th><th>image</th><th>fx</th><th>fy</th><th>cx</th><th>cy</th><th>distortion</th>"
        "<th>RMS before (px)</th><th>RMS after (px)</th><th>observations</th><th>outliers</th><th>coverage</th>"
        "<th>max projection σ (px)</th></tr>"
    )
    rows = []
    for s in summaries:
        std = s.std
        dist = ", ".join(f"{v:.4g}" for v in s.dist)
        cells = [
            html.escape(s.view),
            f"{s.image_size[0]}×{s.image_size[1]}",
            _with_std(s.K[0, 0], std[0]),
            _with_std(s.K[1, 1], std[1]),
            _with_std(s.K[0, 2], std[2]),
            _with_std(s.K[1, 2], std[3]),
            f"<small>{html.escape(dist)}</small>",
            _fmt(s.rms_before_px, 3),
            f'<span class="{"bad" if s.high_rms else ""}">{_fmt(s.rms_after_px, 3)}</span>',
            str(s.observations),
            str(s.outliers),
            f'<span class="{"bad" if s.low_coverage else ""}">{100 * s.coverage:.0f} %</span>',
            _fmt(s.max_uncertainty_px),
        ]
        row_class = ' class="bad-camera"' if s.bad else ""
        rows.append(f'<tr id="camera-{html.escape(s.view)}"{row_class}>' + "".join(f"<td>{c}</td>" for c in cells))
    return "<table>\n" + header + "\n" + "\n".join(r + "</tr>" for r in rows) + "\n</table>"


_STYLE = """
body { font-family: sans-serif; margin: 1.5em; }
table { border-collapse: collapse; font-size: 12px; margin-bottom: 0.8em; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eee; }
table.keys th { text-align: left; }
td.text, td.why { text-align: left; max-width: 48em; }
tr.bad-camera { background: #fde0e0; }
tr.summary th, tr.summary td { background: #f3f3f3; }
.bad { color: #c00; font-weight: bold; }
.worst { font-weight: bold; text-decoration: underline; }
#problems { border: 2px solid #c00; padding: 0.3em 1em; background: #fff4f4; }
#problems.none { border-color: #3a3; background: #f4fff4; }
nav a { margin-right: 1em; }
img { max-width: 100%; }
"""


def write_report(result: CalibrationResult, out_dir: str | Path, document: dict | None = None) -> Path:
    """Write report.html and its PNGs (rms.png, residuals.png, coverage.png, uncertainty.png, scene.png and, with a
    colour correction, colour.png) into out_dir (created if needed); returns the path of report.html. `document` is
    the calibration document (calibration.json's content: color, vs_ground_truth, turntable, warnings, plan_advice)
    when the caller has it; without it the turntable comes from `result`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    document = document or {}
    summaries, maps = summarize(result)
    found = problems(result, summaries)
    advice = document.get("plan_advice")
    if advice:
        # counted, not named: the cameras Problems names are the ones far off the others (a narrow lens leaves every
        # camera short of the principal point's target, and naming all would hide the one on a loose mount)
        found.append(
            f"plan: {len(advice)} of {len(result.cameras)} cameras short of the accuracy targets — see Plan advice "
            "for the views each still needs"
        )
    turntable = document.get("turntable", result.turntable)
    truth = document.get("vs_ground_truth")
    _plot_rms(summaries, result.rms_px, out_dir / "rms.png")
    arrow_scale = _plot_residuals(result, summaries, out_dir / "residuals.png")
    _plot_coverage(result, summaries, out_dir / "coverage.png")
    uncertainty = plot_uncertainty(summaries, maps, out_dir / "uncertainty.png")
    scene = plot_scene(result, summaries, turntable, out_dir / "scene.png")
    obs = result.observations
    if found:
        problem_html = (
            '<section id="problems"><h2>Problems</h2><ul>\n'
            + "\n".join(f'<li class="problem">{html.escape(p)}</li>' for p in found)
            + "\n</ul></section>"
        )
    else:
        problem_html = '<section id="problems" class="none"><h2>Problems</h2><p>None found.</p></section>'
    warnings = document.get("warnings", result.warnings)
    warnings_html = (
        "<ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in warnings) + "</ul>" if warnings else "<p>None.</p>"
    )
    scene_html = f"""<section id="scene"><h2>Rig in 3D</h2>
<p>The solved rig in its frame (the reference camera's), equal scale on every axis: {scene.cameras} camera frustums
(names on {"every camera" if len(scene.labelled) == scene.cameras else "the corner cameras and the reference"}),
{scene.boards} board poses{", the turntable axis and the table frame's plane" if scene.turntable else ""}; plotted
up is the rig's -y.</p>
<img src="scene.png" alt="cameras, board poses and turntable in 3D"></section>"""
    # (anchor, link text, the section's HTML: empty where the calibration has nothing for it), in page order
    sections = [
        ("plan-advice", "Plan advice", _advice_section(document)),
        ("ground-truth", "Ground truth", _truth_section(truth, summaries)),
        ("scene", "Rig in 3D", scene_html),
        ("turntable", "Turntable", _turntable_section(turntable, truth, array_up(result.cameras))),
        ("colour", "Colour", _color_section(document, summaries, out_dir)),
    ]
    nav = " ".join(f'<a href="#{key}">{name}</a>' for key, name, text in sections if text)
    nav += ' <a href="#rms">RMS</a> <a href="#cameras">Cameras</a> <a href="#residuals">Residuals</a>'
    nav += ' <a href="#coverage">Coverage</a> <a href="#uncertainty">Uncertainty</a> <a href="#warnings">Warnings</a>'
    document_html = "\n".join(text for _, _, text in sections if text)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Calibration report</title><style>{_STYLE}</style></head>
<body>
<h1>Calibration report</h1>
<p>{len(obs.views)} cameras, {len(obs.frames)} board frames, {obs.count} corner observations,
{int((~result.inlier).sum())} rejected as outliers; overall inlier RMS <b>{result.rms_px:.3f} px</b>;
reference camera {html.escape(result.reference)}; {result.iterations} iterations.</p>
<nav>{nav}</nav>
{problem_html}
{document_html}
<h2 id="rms">Reprojection RMS</h2>
<p>Inlier RMS per camera in array order; red bars are above {HIGH_RMS_FACTOR:g}x the median (dashed line).</p>
<img src="rms.png" alt="per-camera RMS">
<h2 id="cameras">Cameras</h2>
<p>Intrinsics ± one standard deviation from the solver's covariance; RMS before is each camera calibrated alone;
coverage is the fraction of {COVERAGE_CELLS[0]}x{COVERAGE_CELLS[1]} image cells with a detected corner.</p>
{_table(summaries)}
<h2 id="residuals">Residuals</h2>
<p>Inlier residual (reprojected minus detected) at each detected corner, arrows drawn {arrow_scale:g}x their
length; rejected corners are red crosses. A camera with long or systematically aligned arrows is badly modelled.</p>
<img src="residuals.png" alt="residual vectors per camera">
<h2 id="coverage">Coverage</h2>
<p>Detected corners over each image; cells without any are white. Below {100 * LOW_COVERAGE:.0f} % the distortion
is extrapolated over most of the image.</p>
<img src="coverage.png" alt="corner coverage per camera">
<h2 id="uncertainty">Projection uncertainty</h2>
<p>Standard deviation (px, per axis) of the projection of the ray through each pixel given the intrinsic
covariance: sqrt(trace(J C J<sup>T</sup>)/2), every camera on <span id="uncertainty-scale">one colour scale,
{uncertainty.vmin:.3f} to {uncertainty.vmax:.3f} px</span>, each panel at its image's aspect; titles in red above
{_fmt(uncertainty.limit)} px ({HIGH_RMS_FACTOR:g}x the median camera's maximum). Its floor is mostly the principal
point's uncertainty, which a joint rig solve partly trades against the camera's rotation; what matters is a camera
far above the others, or steep growth towards uncovered parts of its image.</p>
<img src="uncertainty.png" alt="projection uncertainty per camera">
<h2 id="warnings">Warnings</h2>
{warnings_html}
</body></html>
"""
    path = out_dir / "report.html"
    path.write_text(page, encoding="utf-8")
    return path
