"""A morph's stage geometry as one 3D object: the blend of the two proxies' signed distances
(`rig morph --geometry volume`, the default; docs/morph.md).

The paper's path (`--geometry views`) reconstructs each stage from its views' independently
2D-morphed depth images (`pipeline.reconstruct`): every view pairs and masks its pixels on its own, so the views
disagree about the surface by pixels, and the cross-view vote and Poisson turn that disagreement into handles
(the sphere -> chair's last intermediates, genus 7 and 10 against 8 at its end). Here every stage's surface is
the zero set of one field,

    D_α(p) = (1 − α) D_s(p) + α D_t(p),

D_s, D_t the signed distances to the source's and target's proxies (negative inside), in the source's frame after
registration. At α = 0 and 1 the zero set is the proxy itself, re-meshed on the grid; between them the topology
changes only where the blended field changes sign (a torus's hole opens once the torus's field outweighs the
sphere's there), and every stage is one closed surface by construction (marching cubes on a grid whose border is
outside). Carrying the fields along the pairs' displacement first (D_s(p − α d(p)), d a Gaussian blend of the pairs'
moves) was measured and not kept: on the sim's sphere -> chair it gave genus up to 33 in the middle stages (σ 15,
30 and 60 mm), against 0 without. The views' colour and depth images stay the 2D morphs' (the appearance is the
paper's per-view morph); the mesh's vertex colours come from them.

How the distances are computed: inside/outside from signed ray crossings along the grid's z columns (Embree; +1
entering a face from its outside, −1 leaving, so a union of overlapping closed parts counts inside once), the
distance by scipy's exact Euclidean distance transform of that occupancy (to the nearest voxel centre of the other
side, less half a cell), corrected near the surface to the crossings' exact z where a column crosses within a cell.
A mesh whose columns do not close up is open (the sim's chair: boxes open underneath; a proxy built from photos):
its solid is what the morph's cameras do not see as free (`_carved_solid`), or without cameras its walls and the
cavities a ball cannot enter (`_open_solid`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh

NEAR_CELLS = 2.0  # the crossings along the grid lines give the distance within this many cells of the surface
MAX_CROSSINGS = 256  # per grid column: more is a mesh no column of a real proxy crosses that often
GRID_MARGIN_CELLS = 3  # empty cells around both proxies' boxes, so the grid's border is outside


@dataclass(frozen=True)
class Grid:
    """A regular grid: origin (3,) metres (the centre of voxel 0, 0, 0), cell (metres), shape (nx, ny, nz)."""

    origin: np.ndarray
    cell: float
    shape: tuple[int, int, int]

    def axes(self) -> list[np.ndarray]:
        return [self.origin[k] + self.cell * np.arange(self.shape[k]) for k in range(3)]


def grid_around(meshes: list[TriangleMesh], resolution: int) -> Grid:
    """The grid over all `meshes`' bounding box with `resolution` cells along its longest side, plus
    GRID_MARGIN_CELLS on every side."""
    if resolution < 8:
        raise ConfigError(f"a volume grid needs at least 8 cells along its longest side, got {resolution}")
    points = np.concatenate([np.asarray(m.vertices) for m in meshes if len(m.vertices)])
    low, high = points.min(axis=0), points.max(axis=0)
    cell = float((high - low).max()) / resolution
    if not cell > 0:
        raise ConfigError("the proxies have no extent (all vertices at one point)")
    low = low - GRID_MARGIN_CELLS * cell
    shape = tuple(int(np.ceil((high[k] - low[k]) / cell)) + GRID_MARGIN_CELLS + 1 for k in range(3))
    return Grid(low, cell, shape)


def _column_crossings(mesh: TriangleMesh, grid: Grid, axis: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Every crossing of the grid lines along `axis` (through the voxel centres of the other two axes, in index
    order) with the mesh: (positions along the axis (lines, K) float64 sorted, inf where none; signs (lines, K)
    int8: +1 where the ray (towards +axis) enters a face from its outside, −1 leaving, 0 where none)."""
    from rig.geometry.raycast import RayCaster

    others = [k for k in range(3) if k != axis]
    axes = grid.axes()
    # the lines a thousandth of a cell off the centres: sim meshes put vertices on exact lattice positions, where a
    # ray meets an edge or a vertex
    u, v = np.meshgrid(axes[others[0]] + 3.7e-4 * grid.cell, axes[others[1]] + 6.1e-4 * grid.cell, indexing="ij")
    origins = np.zeros((u.size, 3))
    origins[:, others[0]], origins[:, others[1]] = u.ravel(), v.ravel()
    origins[:, axis] = grid.origin[axis] - grid.cell
    direction = np.zeros(3)
    direction[axis] = 1.0
    caster = RayCaster(mesh)
    normals = np.asarray(mesh.face_normals)[:, axis]
    found, signs = [], []
    active = np.arange(len(origins))
    position = origins[:, axis].copy()
    nudge = 1e-6 * grid.cell * max(grid.shape)
    for _ in range(MAX_CROSSINGS):
        if not len(active):
            break
        start = origins[active].copy()
        start[:, axis] = position[active]
        hits = caster.cast(start.astype(np.float32), np.broadcast_to(direction, start.shape), unit=True)
        hit = hits.hit
        crossing = np.full(len(origins), np.inf)
        sign = np.zeros(len(origins), np.int8)
        where = active[hit]
        crossing[where] = position[where] + hits.distance[hit]
        sign[where] = np.where(normals[hits.triangle[hit]] < 0, 1, -1)
        found.append(crossing)
        signs.append(sign)
        position[where] = crossing[where] + nudge
        active = where
    if not found:
        return np.full((len(origins), 1), np.inf), np.zeros((len(origins), 1), np.int8)
    return np.stack(found, axis=1), np.stack(signs, axis=1)


def _nearest_crossing(crossings: np.ndarray, grid: Grid, axis: int, reach: float) -> np.ndarray:
    """(nx, ny, nz) float32: the distance from every voxel centre along `axis` to the nearest of its line's
    `crossings` (`_column_crossings(..., axis)`), inf beyond `reach` metres."""
    others = [k for k in range(3) if k != axis]
    lines = crossings.reshape(grid.shape[others[0]], grid.shape[others[1]], -1)
    centres = grid.axes()[axis]
    nearest = np.full((*lines.shape[:2], len(centres)), np.inf, np.float32)
    for k in range(lines.shape[2]):
        position = lines[:, :, k]
        if not np.isfinite(position).any():
            break
        np.minimum(nearest, np.abs(centres[None, None, :] - position[:, :, None]).astype(np.float32), out=nearest)
    nearest[nearest > reach] = np.inf
    # back to (x, y, z) order: the line axes first, then `axis`
    order = [*others, axis]
    return np.transpose(nearest, np.argsort(order))


# an open surface's walls: the points within this many cells of it. Measured (sphere -> chair, 29 stages): walls of
# 1 cell left pinholes that the blend opened into handles (genus up to 24 at 256 cells, 10 at 128); 2 cells gave
# genus 0 at every stage at 128, 192 and 256 cells
SHELL_CELLS = 2.0
BAND_CELLS = 3.0  # near the surface the distance is the exact one to dense samples of it, beyond that the EDT's
# an open surface's solid: its walls and every cavity that a ball of this share of the surface's bounding-box
# diagonal cannot enter from outside (the sim chair, diagonal 0.41 m, ball radius 12 mm: its legs, 2 cm tubes, and
# its back rest are filled; the wide space under its seat and the 13 cm between its legs stay open)
FILL_SHARE = 0.03

MAX_BAD_COLUMNS = 0.05  # of the columns that cross the mesh: more that do not close up means an open mesh


def _winding(mesh: TriangleMesh, grid: Grid) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(inside (nx, ny, nz) bool, or None when the mesh is not closed; the crossings and signs of
    `_column_crossings`). A column that leaves more often than it enters, or ends inside, is one a ray met at an
    edge or vertex (counted twice or not at all: 2 of 12,851 crossing columns of the sim's sphere, 73 of 4,320 of
    its torus at 128 cells) or the sign that the mesh is open (most of the sim chair's columns): up to
    MAX_BAD_COLUMNS of them are taken from their neighbours' verdicts, more mean an open mesh (None)."""
    nx, ny, nz = grid.shape
    crossings, signs = _column_crossings(mesh, grid)
    running = np.cumsum(signs.astype(np.int32), axis=1)
    bad = np.any(running < 0, axis=1) | (running[:, -1] != 0)
    crossing = np.isfinite(crossings[:, 0])
    if bad.sum() > MAX_BAD_COLUMNS * max(int(crossing.sum()), 1):
        return None, crossings, signs
    zc = grid.axes()[2]
    below = crossings[:, None, :] < zc[None, :, None]  # (columns, nz, K): the signed crossings below each centre
    winding = np.einsum("cnk,ck->cn", below, signs.astype(np.int32), optimize=True)
    inside = (winding > 0).reshape(nx, ny, nz).astype(np.float32)
    bad = bad.reshape(nx, ny)
    for _ in range(8):
        if not bad.any():
            break
        good = (~bad).astype(np.float32)
        kernel = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float32)
        votes = ndimage.convolve(inside * good[..., None], kernel[..., None], mode="constant")
        weight = ndimage.convolve(good, kernel, mode="constant")
        fill = bad & (weight > 0)
        inside[fill] = (votes[fill] > 0.5 * weight[fill][:, None]).astype(np.float32)
        bad = bad & ~fill
    return inside > 0.5, crossings, signs


def _from_inside(inside: np.ndarray, cell: float) -> np.ndarray:
    """Signed distance (metres, negative inside) of a voxel set from scipy's exact Euclidean distance transforms: to
    the nearest voxel centre of the other side, less half a cell."""
    return (
        np.where(
            inside,
            -(ndimage.distance_transform_edt(inside) - 0.5),
            ndimage.distance_transform_edt(~inside) - 0.5,
        )
        * cell
    )


def signed_distance(mesh: TriangleMesh, grid: Grid, cameras: list[CameraModel] | None = None) -> tuple[np.ndarray, str]:
    """((nx, ny, nz) float32 signed distance at the grid's voxel centres, metres, negative inside; "closed",
    "carved" or "open"). A closed mesh's inside is what its signed crossings say (module docstring). An open one
    (the sim's chair: boxes open underneath; a proxy from photos, with holes where no photo saw it) has none, so its
    solid is made: with `cameras`, the space none of them sees as free (`_carved_solid`, "carved"); without, or
    where that leaves nothing, its walls and the cavities too narrow for a ball of FILL_SHARE of its diagonal
    (`_open_solid`, "open"). ConfigError for a mesh with no faces."""
    if not len(mesh.faces):
        raise ConfigError("a proxy with no faces has no inside: its signed distance is undefined")
    inside, crossings, _ = _winding(mesh, grid)
    if inside is None or not inside.any():
        carved = None if not cameras else _carved_solid(mesh, grid, cameras)
        if carved is not None and carved.sum() >= SPECK_VOXELS:
            # the occupancy's own distance is a staircase of +-0.5 cell whose diagonal contacts marching cubes
            # turns into one-voxel tunnels (measured: the photographed bunny's solid genus 13 at 128 cells);
            # smoothed by a Gaussian of one cell, 0
            distance = ndimage.gaussian_filter(_from_inside(carved, grid.cell), CARVE_SMOOTH_CELLS)
            return distance.astype(np.float32), "carved"
        return _from_inside(_open_solid(mesh, grid), grid.cell).astype(np.float32), "open"
    distance = _from_inside(inside, grid.cell)
    # Near the surface, the exact crossings: for a plane at distance r with unit normal n, the crossing along axis
    # k lies r / |n_k| away, so r = 1 / sqrt(sum_k 1 / d_k^2) from the three axes' nearest crossings d_k. The EDT
    # alone is off by up to half a cell (the sphere's surface a staircase of +-0.5 cell).
    reach = NEAR_CELLS * grid.cell
    inverse = np.zeros(grid.shape, np.float32)
    for axis in range(3):
        lines = crossings if axis == 2 else _column_crossings(mesh, grid, axis)[0]
        inverse += 1.0 / np.square(_nearest_crossing(lines, grid, axis, reach))
    # A line that grazes a curved surface crosses it near a point the plane's formula then puts too near, so the
    # result stays within half a cell of the EDT's (which is good to that), and keeps the occupancy's sign: a
    # surface exactly through a voxel centre would otherwise give it 0, which marching cubes puts outside.
    near = inverse > 0
    edt = np.abs(distance[near])
    exact = np.clip(
        1.0 / np.sqrt(inverse[near]), np.maximum(edt - 0.5 * grid.cell, 1e-4 * grid.cell), edt + 0.5 * grid.cell
    )
    distance[near] = np.where(distance[near] < 0, -exact, exact)
    return distance.astype(np.float32), "closed"


def _open_solid(mesh: TriangleMesh, grid: Grid) -> np.ndarray:
    """(nx, ny, nz) bool: the solid of an open surface: the voxels within SHELL_CELLS of it (the unsigned distance,
    exact to samples of the surface a third of a cell apart within BAND_CELLS, the EDT's beyond) and every voxel a
    ball of radius FILL_SHARE x the surface's diagonal cannot reach from the grid's border without touching them
    (the morphological opening of the free space).

    Why: a blend of a solid's distance with the distance to a surface that has hollows (the chair's legs and seat,
    open underneath) opens those hollows late and all at once, in the blend's noise. Measured on the sphere -> chair
    at 128 cells, genus per stage: the walls alone (a two-sided shell of 1.5 cells) 0 to stage 9, then 1, 6, 25,
    65, 0; the solid 0 at every stage. With a ball of 0.02 of the diagonal (7.6 mm) some cavities stay open: genus
    up to 26 (256 cells, 29 stages)."""
    from scipy.spatial import cKDTree

    from pipeline.mesh_metrics import face_areas, sample_surface

    vertices = np.asarray(mesh.vertices)
    area = float(np.sum(face_areas(vertices, mesh.faces)))
    count = int(min(max(area / (grid.cell / 3) ** 2, 10_000), 20_000_000))
    samples = sample_surface(mesh, count, 0)
    index = np.clip(np.floor((samples - grid.origin) / grid.cell + 0.5).astype(np.int64), 0, np.array(grid.shape) - 1)
    occupied = np.zeros(grid.shape, bool)
    occupied[index[:, 0], index[:, 1], index[:, 2]] = True
    distance = ndimage.distance_transform_edt(~occupied) * grid.cell
    band = distance <= BAND_CELLS * grid.cell
    centres = np.stack(np.nonzero(band), axis=1) * grid.cell + grid.origin
    distance[band] = cKDTree(samples).query(centres)[0]
    free = distance >= SHELL_CELLS * grid.cell
    radius = FILL_SHARE * float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    # the opening of the free space by a ball: the centres a ball fits at, grown by the ball again
    centres_fit = ndimage.distance_transform_edt(free) * grid.cell > radius
    reachable = ndimage.distance_transform_edt(~centres_fit) * grid.cell <= radius
    return ~reachable


HOLE_SHARE = 0.02  # a hole in a view's silhouette smaller than this share of it is a hole in the proxy, not a gap
CARVE_SMOOTH_CELLS = 1.0
# A voxel is free for a camera only when its pixel lies more than CARVE_DILATE_PX outside the silhouette, or the
# surface there lies more than CARVE_MARGIN_CELLS beyond it: the pixel's depth is that of its centre's ray, and
# near a view's rim it changes fast across the pixel. Measured on a sphere carved by 12 cameras (64 cells,
# tests/pipeline/test_morph_volume.py): the carved surface 0.29 cells inside the sphere (median) with neither
# margin, 0.05 with both.
CARVE_MARGIN_CELLS = 0.5
CARVE_DILATE_PX = 1
CARVE_SLAB = 8  # grid layers (along x) projected at a time: bounds the memory of the carving


def _carved_solid(mesh: TriangleMesh, grid: Grid, cameras: list[CameraModel]) -> np.ndarray:
    """(nx, ny, nz) bool: the solid of an open surface as the views see it: the voxels, within the surface's
    bounding box (grown by a cell), that some camera sees and none sees as free. A voxel is free for a camera when
    its pixel's ray misses the surface and the pixel lies outside the silhouette (holes in the silhouette smaller
    than HOLE_SHARE of it are the proxy's holes, and tell nothing), or when the ray meets the surface's outside
    beyond the voxel. A ray that first meets a face from behind went through a hole into the inside: it tells
    nothing either. What no camera sees (the underside of an object photographed from above) stays solid within the
    box; it is never rendered.

    Why: a proxy built from photos is a shell with holes (the real cube's crop: 64 boundary edges, the
    photographed bunny's 160) and a wide inside the ball of `_open_solid` reaches through them; its solid was 10 %
    and 8 % of the box, and the real pair's stages had genus 2, 61, 15, 33, 12. Carved (the cube's 13 views), both
    are genus 0, and so are the blends between them but for a passing handle (21 stages: genus 1 at α = 0.9 at 256
    cells, at 0.8 and 0.9 at 128; not examined further). Without the back-face rule the rays
    through the holes hollowed the bunny out (genus 26)."""
    from skimage.morphology import remove_small_holes

    from rig.geometry.raycast import RayCaster

    vertices = np.asarray(mesh.vertices)
    low, high = vertices.min(axis=0) - grid.cell, vertices.max(axis=0) + grid.cell
    axes = grid.axes()
    chosen = [np.nonzero((axes[k] >= low[k]) & (axes[k] <= high[k]))[0] for k in range(3)]
    caster = RayCaster(mesh)
    views = []
    for camera in cameras:
        seen = caster.render(camera, camera.T_cam_rig)
        on = seen.depth > 0
        silhouette = remove_small_holes(on, max_size=max(int(HOLE_SHARE * on.sum()), 1))
        silhouette = ndimage.binary_dilation(silhouette, iterations=CARVE_DILATE_PX)
        rays = camera.pixel_rays().reshape(*on.shape, 3)
        outside = on & (np.sum(rays * seen.normal, axis=2) < 0)  # the face's outside faces the camera
        views.append((camera, seen.depth, silhouette, outside))
    solid = np.zeros(grid.shape, bool)
    if not all(len(c) for c in chosen):
        return solid
    jj, kk = np.meshgrid(chosen[1], chosen[2], indexing="ij")
    for start in range(0, len(chosen[0]), CARVE_SLAB):
        layers = chosen[0][start : start + CARVE_SLAB]
        index = np.stack(
            [np.repeat(layers, jj.size), np.tile(jj.ravel(), len(layers)), np.tile(kk.ravel(), len(layers))], axis=1
        )
        points = index * grid.cell + grid.origin
        alive = np.ones(len(points), bool)  # no camera has seen it as free yet
        seen_by = np.zeros(len(points), bool)
        for camera, depth, silhouette, outside in views:
            candidates = np.nonzero(alive)[0]
            if not len(candidates):
                break
            pixels, z = camera.project(points[candidates])
            height, width = depth.shape
            with np.errstate(invalid="ignore"):
                u, v = np.floor(pixels[:, 0] + 0.5), np.floor(pixels[:, 1] + 0.5)  # pixel centres at integers
                inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
            u, v, hit = u[inside].astype(np.int64), v[inside].astype(np.int64), candidates[inside]
            free = ~silhouette[v, u] | (outside[v, u] & (z[inside] < depth[v, u] - CARVE_MARGIN_CELLS * grid.cell))
            seen_by[hit] = True
            alive[hit[free]] = False
        keep = alive & seen_by
        solid[index[keep, 0], index[keep, 1], index[keep, 2]] = True
    return solid


def blended_field(source_distance: np.ndarray, target_distance: np.ndarray, alpha: float) -> np.ndarray:
    """D_α = (1 − α) D_s + α D_t at the grid's voxel centres, (nx, ny, nz) float32."""
    if not 0.0 <= alpha <= 1.0:
        raise ConfigError(f"α must lie in [0, 1], got {alpha}")
    return ((1 - alpha) * source_distance + alpha * target_distance).astype(np.float32)


SPECK_VOXELS = 27  # a part of the blend, solid or hollow, smaller than this is a speck and goes


def _without_specks(field: np.ndarray) -> np.ndarray:
    """`field` with its specks taken out: solid parts of fewer than SPECK_VOXELS voxels turned outside, and hollows
    as small (not connected to the grid's border) turned inside. Where two fields blend, single voxels change sign
    on their own (measured: four one-voxel bubbles inside the sim's sphere -> chair at α = 0.35, 96 cells), each a
    separate component."""
    result = field
    for solid in (True, False):
        part = field < 0 if solid else field >= 0
        labels, count = ndimage.label(part)
        if count < 2:
            continue
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        small = sizes < SPECK_VOXELS
        small[0] = False
        if not solid:  # the outside, which touches the border, is never a speck
            border = np.unique(
                np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[..., [0, -1]].ravel()])
            )
            small[border] = False
        specks = small[labels]
        if specks.any():
            result = result.copy() if result is field else result
            result[specks] = (
                np.abs(result[specks]) + np.float32(1e-6) if solid else -np.abs(result[specks]) - np.float32(1e-6)
            )
    return result


def surface(field: np.ndarray, grid: Grid) -> TriangleMesh:
    """The zero set of `field` as a closed mesh (marching cubes, scikit-image's Lewiner variant), outward normals.
    ConfigError when the field has no zero crossing."""
    from skimage import measure

    field = _without_specks(np.asarray(field, np.float32))
    if not (field.min() < 0 < field.max()):
        raise ConfigError("the blended distance field has no surface (no sign change on the grid)")
    # a value exactly at the level puts a vertex on a grid point, where marching cubes can leave an edge with one
    # face (measured: 4-32 such edges on two of the sphere -> chair stages): move it off
    field = np.where(field == 0, np.float32(1e-6 * grid.cell), field)
    padded = np.pad(field, 1, mode="constant", constant_values=max(float(field.max()), grid.cell))
    vertices, faces, _, _ = measure.marching_cubes(padded, level=0.0, spacing=(grid.cell,) * 3)
    vertices = vertices + grid.origin - grid.cell
    # scikit-image's faces wind counter-clockwise seen from the side of higher values, outside here, as TriangleMesh
    # wants (tests/pipeline/test_morph_volume.py checks the normals point out)
    return TriangleMesh(vertices.astype(np.float64), faces.astype(np.int32))


def save_fields(
    source: TriangleMesh,
    target: TriangleMesh,
    cells: int,
    directory: str | Path,
    cameras: list[CameraModel] | None = None,
) -> dict[str, Any]:
    """The two proxies' signed distances on one grid around both (`cells` along its longest side), written to
    `directory` (grid.json, source.npy, target.npy) for the stages to blend; returns what morph.json records: the
    grid's shape and cell, and how each proxy was taken (closed; open and carved by the `cameras`, the morph's
    views; or open and made solid without them). `cameras`: in the proxies' frame."""
    if source is None or target is None:
        raise ConfigError("a volume morph needs both lumigraphs' proxies (give --proxy, or --geometry views)")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    grid = grid_around([source, target], cells)
    kinds = {}
    for name, mesh in (("source", source), ("target", target)):
        try:
            distance, kinds[name] = signed_distance(mesh, grid, cameras)
        except ConfigError as exc:
            raise ConfigError(f"the {name} proxy: {exc}") from None
        np.save(directory / f"{name}.npy", distance)
    content = {"origin": [float(v) for v in grid.origin], "cell": grid.cell, "shape": list(grid.shape)}
    (directory / "grid.json").write_text(json.dumps(content))
    return {"grid_shape": list(grid.shape), "cell_m": grid.cell, "source": kinds["source"], "target": kinds["target"]}


def load_fields(directory: str | Path) -> tuple[Grid, np.ndarray, np.ndarray]:
    """What `save_fields` wrote: the grid and the source's and target's signed distances (memory-mapped)."""
    directory = Path(directory)
    content = json.loads((directory / "grid.json").read_text())
    grid = Grid(np.asarray(content["origin"], np.float64), float(content["cell"]), tuple(content["shape"]))
    return grid, np.load(directory / "source.npy", mmap_mode="r"), np.load(directory / "target.npy", mmap_mode="r")
