"""Registering two lumigraphs into one frame before a morph (seed 001 morphs lumigraphs of one capture setup; two
lumigraphs reconstructed independently, e.g. from two photo sets by SfM, live in unrelated frames and scales).

`in_one_frame(source, target)` says whether the two are already in one frame: their cameras stand where each
other's do (two captures of one rig), or their proxies overlap as two objects of one setup do (centres within half
the larger radius, sizes within a factor of 2).
`register(source, target)` finds the similarity X_source = s R X_target + t that carries the target into the
source's frame:

1. the start: given correspondence pairs, their least-squares similarity; else the proxies' area-weighted centres
   and RMS radii give t and s, each lumigraph's up is the direction perpendicular to its cameras' image-right axes
   (`camera_up`; a photo set and a turntable sweep are both taken upright), R turns the target's up onto the
   source's, and as the turn about the up is unknown, `TURNS` starts are tried;
2. each start is refined by symmetric scaled point-to-plane ICP: points sampled uniformly over the target proxy
   and their nearest samples of the source proxy, and points over the source proxy and their nearest samples of
   the moved target; the small turn, scale and shift that best moves the target's points onto the source's tangent
   planes and the target's tangent planes onto the source's points (in each direction the pairs within the trimmed
   share of distances), until it settles. One direction alone has a trivial optimum: shrunk towards a point, the
   whole target lies on one tangent plane of the source (a lumigraph of a bunny registered onto a real cube's
   came out at scale -9e-17 with an RMS of 8e-17, and the morph then saw no target at all). ICP turns the target
   about the up only from every start; the start with the least RMS plane distance (both directions) is then
   refined with every turn free, which is kept only where it makes the two proxies one shape (RMS within
   `SAME_SHAPE_RMS`), since two different objects fit a little better tipped over (the bunny lay on its side on
   the cube) and an upright morph is what registering them means; from the user's pairs, one free refinement;
3. that RMS (a share of the source's radius) is reported.

`transform_lumigraph(lumigraph, similarity)` moves a lumigraph: the proxy's vertices, the cameras (a camera sees
the same image of the moved scene: R' = R_c R^T, t' = s t_c - R' t) and its depths (times s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.lumigraph import Lumigraph
from pipeline.scene_geometry import level_up
from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform, rotation_about_axis

TURNS = 8  # starts about the up direction (45 degrees apart)
SAMPLES = 3000  # points over the target proxy for ICP
SOURCE_SAMPLES = 40_000  # points (with normals) over the source proxy that ICP's nearest points are taken from
ITERATIONS = 60
TRIM = 0.9  # the share of nearest pairs each ICP step fits
CENTRE_SHARE = 0.5  # in one frame: centres within this share of the larger radius ...
SIZE_RATIO = 2.0  # ... and radii within this factor


@dataclass(frozen=True)
class Similarity:
    """X' = scale R X + t."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def to_json(self) -> dict[str, Any]:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}


def proxy_frame(mesh: TriangleMesh) -> tuple[np.ndarray, float]:
    """(centre (3,), RMS radius): the area-weighted centre of the surface and the RMS distance of the surface from
    it (by the triangles' centroids, weighted by area)."""
    triangles = mesh.triangles
    area = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    if area.sum() <= 0:
        raise ValueError("the proxy has no surface area")
    centroids = triangles.mean(axis=1)
    centre = (centroids * area[:, None]).sum(axis=0) / area.sum()
    radius = float(np.sqrt((np.sum((centroids - centre) ** 2, axis=1) * area).sum() / area.sum()))
    return centre, radius


def camera_up(lumigraph: Lumigraph) -> np.ndarray:
    """The unit up direction of upright photos in the lumigraph's frame (`scene_geometry.level_up` of its
    cameras)."""
    return level_up(lumigraph.cameras)


def camera_spread(lumigraph: Lumigraph) -> tuple[np.ndarray, float]:
    """(mean camera centre, RMS distance of the centres from it)."""
    centres = np.array([camera.center_rig for camera in lumigraph.cameras])
    mean = centres.mean(axis=0)
    return mean, float(np.sqrt(np.mean(np.sum((centres - mean) ** 2, axis=1))))


def in_one_frame(source: Lumigraph, target: Lumigraph) -> tuple[bool, dict[str, float]]:
    """Whether the two lumigraphs are in one frame, and the figures that say so: their cameras stand where each
    other's do (two captures of one rig: the camera centres' means within 10 % of their spread, the spreads within
    10 %), or their proxies overlap as two objects of one setup do (centres within CENTRE_SHARE of the larger
    radius, radii within SIZE_RATIO). Independent reconstructions agree in neither."""
    centre_s, radius_s = proxy_frame(source.proxy)
    centre_t, radius_t = proxy_frame(target.proxy)
    offset = float(np.linalg.norm(centre_s - centre_t))
    cameras_s, spread_s = camera_spread(source)
    cameras_t, spread_t = camera_spread(target)
    spread = max(spread_s, spread_t, 1e-12)
    figures = {
        "centre_offset": offset,
        "centre_offset_share": offset / max(radius_s, radius_t),
        "size_ratio": max(radius_s, radius_t) / max(min(radius_s, radius_t), 1e-12),
        "source_radius": radius_s,
        "target_radius": radius_t,
        "camera_offset_share": float(np.linalg.norm(cameras_s - cameras_t)) / spread,
        "camera_spread_ratio": spread / max(min(spread_s, spread_t), 1e-12),
    }
    same_cameras = figures["camera_offset_share"] <= 0.1 and figures["camera_spread_ratio"] <= 1.1
    overlap = figures["centre_offset_share"] <= CENTRE_SHARE and figures["size_ratio"] <= SIZE_RATIO
    return bool(same_cameras or overlap), figures


def start_from_pairs(spec: Any) -> Similarity:
    """The similarity carrying a correspondence spec's target points onto its source points (least squares): the
    user's pairs say how the two frames relate. ConfigError when they cannot (fewer than 3, or all on a line)."""
    source, target = spec.source_points, spec.target_points
    spread = np.linalg.svd(target - target.mean(axis=0), compute_uv=False) if len(target) >= 3 else np.zeros(3)
    if len(target) < 3 or spread[1] <= 1e-6 * max(spread[0], 1e-300):
        raise ConfigError(
            f"{spec.where}: registering the lumigraphs from the given pairs needs at least 3 pairs not on one line "
            f"(got {len(target)}); add pairs, or morph with --register none if the lumigraphs share a frame"
        )
    from pipeline.photogrammetry import register as least_squares_similarity  # Umeyama's

    scale, moved, _ = least_squares_similarity(target, source)
    return Similarity(scale, moved.R, moved.t)


def move_spec_target(spec: Any, similarity: Similarity) -> Any:
    """The spec with its target points (and its curves' target control points) moved by `similarity`."""
    from dataclasses import replace

    from pipeline.morph_spec import MorphSpec

    curves = [replace(curve, target=similarity.apply(curve.target)) for curve in spec.curves]
    meta = {**spec.meta, "target_moved_by": similarity.to_json()}
    return MorphSpec(spec.source_points, similarity.apply(spec.target_points), spec.kinds, meta, curves, spec.items)


def _turn_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(np.dot(a, b))
    if sin < 1e-12:
        if cos > 0:
            return np.eye(3)
        other = np.eye(3)[int(np.argmin(np.abs(a)))]
        return rotation_about_axis(np.cross(a, other) / np.linalg.norm(np.cross(a, other)), np.pi)
    return rotation_about_axis(axis / sin, float(np.arctan2(sin, cos)))


@dataclass(frozen=True)
class Registration:
    similarity: Similarity
    rms: float  # RMS plane distance of the trimmed pairs of both directions, a share of the source proxy's radius
    start_deg: float  # the turn about the up the winning start had

    def to_json(self) -> dict[str, Any]:
        return {**self.similarity.to_json(), "rms_share_of_radius": self.rms, "start_deg": self.start_deg}


def surface_samples(mesh: TriangleMesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(points (count, 3), unit normals (count, 3)): uniform over the surface area, each with its face's normal."""
    triangles = mesh.triangles
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    area = np.linalg.norm(cross, axis=1)
    faces = rng.choice(len(triangles), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = triangles[faces]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return points, cross[faces] / np.maximum(area[faces], 1e-300)[:, None]


def _plane_step(
    moved: np.ndarray, nearest: np.ndarray, normals: np.ndarray, centre: np.ndarray, axis: np.ndarray | None = None
) -> Similarity:
    """The small similarity (turn w, scale 1 + d about `centre`, shift u) that best moves `moved` onto the planes
    through `nearest` with `normals`, linearised (point-to-plane ICP with a scale); with `axis` the turn is about
    that axis only."""
    arm = moved - centre
    turn = np.cross(arm, normals)
    if axis is not None:
        turn = (turn @ axis)[:, None]
    A = np.concatenate([turn, np.sum(arm * normals, axis=1)[:, None], normals], axis=1)
    b = np.sum((nearest - moved) * normals, axis=1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    if axis is not None:
        x = np.concatenate([x[0] * axis, x[1:]])
    w, d, u = x[:3], float(x[3]), x[4:]
    angle = float(np.linalg.norm(w))
    R = rotation_about_axis(w / angle, angle) if angle > 1e-15 else np.eye(3)
    scale = 1.0 + d
    return Similarity(scale, R, centre + u - scale * R @ centre)


def register(source: Lumigraph, target: Lumigraph, seed: int = 0, start: Similarity | None = None) -> Registration:
    """The similarity carrying `target` into `source`'s frame (see the module docstring); `start`: one start to
    refine instead of the TURNS starts (from the user's pairs, `start_from_pairs`). Nearest points are looked
    up among SOURCE_SAMPLES samples of the source's surface (a k-d tree: exact closest points on the mesh took
    minutes for the 320 lookups), and each step fits points to those samples' tangent planes, so the sampling's
    spacing does not limit the result."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    centre_s, radius_s = proxy_frame(source.proxy)
    centre_t, radius_t = proxy_frame(target.proxy)
    up_s, up_t = camera_up(source), camera_up(target)
    samples, sample_normals = surface_samples(target.proxy, SOURCE_SAMPLES, rng)
    reference, normals = surface_samples(source.proxy, SOURCE_SAMPLES, rng)
    tree = cKDTree(reference)
    # the points each direction moves: SAMPLES of each side's; the other side's nearest among its SOURCE_SAMPLES
    probes_t, probes_s = samples[:SAMPLES], reference[:SAMPLES]
    tree_t = cKDTree(samples)  # a similarity keeps which point is nearest: the moved target's nearest are found
    # by carrying the source's points back into the target's frame
    level = _turn_onto(up_t, up_s)

    def refine(current: Similarity, axis: np.ndarray | None) -> tuple[Similarity, float]:
        rms = np.inf
        for _ in range(ITERATIONS):
            # target -> source: the target's points onto the source's tangent planes
            moved = current.apply(probes_t)
            distance, index = tree.query(moved)
            keep = distance <= np.quantile(distance, TRIM)
            forward = (moved[keep], reference[index[keep]], normals[index[keep]])
            # source -> target: the moved target's tangent planes onto the source's points (moving the target's
            # point p by the same small similarity moves its plane; the rows have the same form)
            back = (probes_s - current.t) @ current.R / current.scale
            distance_back, index_back = tree_t.query(back)
            keep_back = distance_back <= np.quantile(distance_back, TRIM)
            nearest_t = index_back[keep_back]
            turned = (np.sign(current.scale) * sample_normals[nearest_t]) @ current.R.T
            backward = (current.apply(samples[nearest_t]), probes_s[keep_back], turned)
            plane = np.concatenate([np.sum((near - at) * n, axis=1) for at, near, n in (forward, backward)])
            previous, rms = rms, float(np.sqrt(np.mean(plane**2))) / radius_s
            parts = (np.concatenate(pair) for pair in zip(forward, backward, strict=True))
            step = _plane_step(*parts, centre_s, axis)
            current = Similarity(step.scale * current.scale, step.R @ current.R, step.apply(current.t[None])[0])
            if previous - rms < 1e-6:
                break
        return current, rms

    if start is not None:  # the user's pairs give the start: every turn free
        found, rms = refine(start, None)
        return Registration(found, rms, 0.0)
    # upright first (both lumigraphs' ups kept together, the turn about the up free) from every start; then the
    # best of them with every turn free, which is kept only where it makes the proxies one shape: two different
    # objects (a bunny onto a cube) fit a little better tipped over, and an upright morph is what a user means
    best: Registration | None = None
    for k in range(TURNS):
        angle = 2 * np.pi * k / TURNS
        R = rotation_about_axis(up_s, angle) @ level
        scale = radius_s / radius_t
        found, rms = refine(Similarity(scale, R, centre_s - scale * R @ centre_t), up_s)
        if best is None or rms < best.rms:
            best = Registration(found, rms, float(np.degrees(angle)))
    assert best is not None
    free, rms_free = refine(best.similarity, None)
    if rms_free <= SAME_SHAPE_RMS:
        best = Registration(free, rms_free, best.start_deg)
    return best


SAME_SHAPE_RMS = 0.02  # of the source's radius: proxies this close are one shape (the moved sim chair: 0.0008)


def transform_lumigraph(lumigraph: Lumigraph, similarity: Similarity) -> Lumigraph:
    """The lumigraph moved by `similarity`: the same images, seen by the moved cameras of the moved proxy."""
    s, R, t = similarity.scale, similarity.R, similarity.t
    proxy = TriangleMesh(similarity.apply(lumigraph.proxy.vertices), np.asarray(lumigraph.proxy.faces))
    cameras = []
    for camera in lumigraph.cameras:
        R_c, t_c = camera.T_cam_rig.R, camera.T_cam_rig.t
        R_new = R_c @ R.T
        cameras.append(camera.with_pose(Transform(R_new, s * t_c - R_new @ t)))
    depths = None if lumigraph.depths is None else [d * np.float32(s) for d in lumigraph.depths]
    return Lumigraph(proxy, lumigraph.names, cameras, lumigraph.images, depths)
