"""The calibration report: one HTML page and a few PNGs that show at a glance which camera is bad and why.

`write_report(result, out_dir)` writes `report.html` with, in order: a Problems section (cameras whose inlier RMS is
above twice the median, cameras whose corners cover under half of the image, cameras without inliers, the solver's
warnings), the per-camera RMS bar chart (`rms.png`), a table of every camera, and three grids with one panel per
camera at its place in the array: inlier residual vectors with outliers as red crosses (`residuals.png`), the corner
positions over an 8 x 6 grid of image cells (`coverage.png`), and the projection uncertainty map (`uncertainty.png`).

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


def _plot_uncertainty(summaries: list[CameraSummary], maps: dict[str, tuple], path: Path) -> float:
    """Writes the uncertainty grid, each panel on its own colour scale (so its shape shows) with its colour bar;
    returns the level (twice the median camera's maximum) above which a camera's title is red."""
    maxima = [s.max_uncertainty_px for s in summaries if math.isfinite(s.max_uncertainty_px)]
    limit = HIGH_RMS_FACTOR * float(np.median(maxima)) if maxima else float("inf")
    plt, fig, panels = _figure_grid(summaries)
    for s in summaries:
        ax = panels[s.view]
        width, height = s.image_size
        if s.view in maps:
            xs, ys, sigma = maps[s.view]
            dx, dy = xs[1] - xs[0], ys[1] - ys[0]
            image = ax.imshow(
                sigma,
                cmap="magma",
                interpolation="bilinear",
                aspect="auto",
                extent=(xs[0] - dx / 2, xs[-1] + dx / 2, ys[-1] + dy / 2, ys[0] - dy / 2),
            )
            ax.set_xlim(-0.5, width - 0.5)
            ax.set_ylim(height - 0.5, -0.5)
            bar = fig.colorbar(image, ax=ax, fraction=0.05, pad=0.02)
            bar.ax.tick_params(labelsize=6)
        _title(ax, s, f"max {_fmt(s.max_uncertainty_px)} px", s.high_uncertainty)
    fig.suptitle("Projection uncertainty from the intrinsic covariance (px; each panel its own scale)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return limit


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
table { border-collapse: collapse; font-size: 12px; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eee; }
tr.bad-camera { background: #fde0e0; }
.bad { color: #c00; font-weight: bold; }
#problems { border: 2px solid #c00; padding: 0.3em 1em; background: #fff4f4; }
#problems.none { border-color: #3a3; background: #f4fff4; }
img { max-width: 100%; }
"""


def write_report(result: CalibrationResult, out_dir: str | Path, document: dict | None = None) -> Path:
    """Write report.html and its PNGs (rms.png, residuals.png, coverage.png, uncertainty.png) into out_dir (created
    if needed); returns the path of report.html. `document` is the calibration document (calibration.json's
    content: colour, vs_ground_truth, turntable, plan_advice) when the caller has it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries, maps = summarize(result)
    found = problems(result, summaries)
    _plot_rms(summaries, result.rms_px, out_dir / "rms.png")
    arrow_scale = _plot_residuals(result, summaries, out_dir / "residuals.png")
    _plot_coverage(result, summaries, out_dir / "coverage.png")
    sigma_limit = _plot_uncertainty(summaries, maps, out_dir / "uncertainty.png")
    obs = result.observations
    if found:
        problem_html = (
            '<section id="problems"><h2>Problems</h2><ul>\n'
            + "\n".join(f'<li class="problem">{html.escape(p)}</li>' for p in found)
            + "\n</ul></section>"
        )
    else:
        problem_html = '<section id="problems" class="none"><h2>Problems</h2><p>None found.</p></section>'
    warnings_html = (
        "<ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in result.warnings) + "</ul>"
        if result.warnings
        else "<p>None.</p>"
    )
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Calibration report</title><style>{_STYLE}</style></head>
<body>
<h1>Calibration report</h1>
<p>{len(obs.views)} cameras, {len(obs.frames)} board frames, {obs.count} corner observations,
{int((~result.inlier).sum())} rejected as outliers; overall inlier RMS <b>{result.rms_px:.3f} px</b>;
reference camera {html.escape(result.reference)}; {result.iterations} iterations.</p>
{problem_html}
<h2>Reprojection RMS</h2>
<p>Inlier RMS per camera in array order; red bars are above {HIGH_RMS_FACTOR:g}x the median (dashed line).</p>
<img src="rms.png" alt="per-camera RMS">
<h2>Cameras</h2>
<p>Intrinsics ± one standard deviation from the solver's covariance; RMS before is each camera calibrated alone;
coverage is the fraction of {COVERAGE_CELLS[0]}x{COVERAGE_CELLS[1]} image cells with a detected corner.</p>
{_table(summaries)}
<h2>Residuals</h2>
<p>Inlier residual (reprojected minus detected) at each detected corner, arrows drawn {arrow_scale:g}x their
length; rejected corners are red crosses. A camera with long or systematically aligned arrows is badly modelled.</p>
<img src="residuals.png" alt="residual vectors per camera">
<h2>Coverage</h2>
<p>Detected corners over each image; cells without any are white. Below {100 * LOW_COVERAGE:.0f} % the distortion
is extrapolated over most of the image.</p>
<img src="coverage.png" alt="corner coverage per camera">
<h2>Projection uncertainty</h2>
<p>Standard deviation (px, per axis) of the projection of the ray through each pixel given the intrinsic
covariance: sqrt(trace(J C J<sup>T</sup>)/2); each panel has its own colour bar, titles in red above
{_fmt(sigma_limit)} px ({HIGH_RMS_FACTOR:g}x the median camera's maximum). Its floor is mostly the principal point's
uncertainty, which a joint rig solve partly trades against the camera's rotation; what matters is a camera far above
the others, or steep growth towards uncovered parts of its image.</p>
<img src="uncertainty.png" alt="projection uncertainty per camera">
<h2>Solver warnings</h2>
{warnings_html}
</body></html>
"""
    path = out_dir / "report.html"
    path.write_text(page, encoding="utf-8")
    return path
