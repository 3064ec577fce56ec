"""Cutting an object out of its scene in a lumigraph (`rig lumigraph crop`).

A lumigraph built from hand-held photos holds the whole scene the photos show: the real cube's 13 photos give a
proxy of the desk, the laptop and the screen around the cube (11,315 faces). A morph needs the object alone, so
`crop_faces` keeps the part of the proxy that is the object:

1. **the floor**: the dominant plane of the proxy's vertices (`scene_geometry.dominant_plane`: RANSAC within
   `plane_tolerance` x their median distance from their median), taken as the floor or table top when it holds at
   least `plane_min_share` of the vertices, at least 90 % of the cameras stand on one side of it (the side that is
   "up") and it lies within 45 degrees of level (its normal against the cameras' level up,
   `scene_geometry.level_up`: a wall or a screen behind the object is not the floor; where the dominant plane is
   such a wall, the dominant plane of the vertices off it is tried, up to 3 planes); every face with a vertex
   less than `height` above it is cut (default: twice the plane's inlier band, so the band's noise and the surface
   bending into the plane go too). No such plane (a turntable capture, whose proxy is the object alone): nothing
   is cut here, and the JSON says why;
2. **near what the photos look at**: with `radius`, only faces within it of the look-at point (the point nearest
   every camera's optical axis, `scene_geometry.look_at_point`);
3. **one object**: of the pieces left (faces connected through their vertices, merged where they coincide, and
   pieces joined where their surfaces touch or pass into each other: a proxy made of parts, as the sim's chair's
   seat and legs are, is one object), `keep="nearest"` keeps the one nearest the look-at point (the
   object the photos are aimed at) among those of at least 1 % of all the pieces' area (specks left just above the
   height are not objects), `largest` the one with the most area, `all` every piece.

`crop_lumigraph` returns the lumigraph with that proxy and its depth rendered again; the views, cameras and frame
are unchanged. On the real cube (`--height` and `--radius` left out) the floor is the desk (53 % of the vertices),
and the piece nearest the look-at point is the cube; the laptop with its keyboard and the screen's stand are the
two larger pieces left.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from pipeline.lumigraph import Lumigraph, render_depth
from pipeline.mesh_metrics import face_areas, face_components, sample_surface_faces
from pipeline.scene_geometry import dominant_plane, level_up, look_at_point
from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh

KEEP = ("nearest", "largest", "all")
PLANE = ("auto", "none")
# Share of the cameras that must stand on one side of the dominant plane for it to be the floor, and the most it may
# lean from the cameras' level up (as the upright frame of photo lumigraphs allows).
CAMERAS_ABOVE = 0.9
MAX_FLOOR_TILT_DEG = 45.0
FLOOR_TRIES = 3  # planes looked at for the floor (a wall or a screen can hold more of the scene than the floor)
# keep="nearest" chooses among pieces of at least this share of all the pieces' area (specks of floor or noise left
# just above the height are not objects).
SPECK_SHARE = 0.01


@dataclass(frozen=True)
class CropSettings:
    """What `crop_faces` keeps (module docstring). height / radius: in the lumigraph's units (None: the default
    height, no radius). plane: auto (cut at the floor when there is one) or none."""

    plane: str = "auto"
    height: float | None = None
    radius: float | None = None
    keep: str = "nearest"
    plane_tolerance: float = 0.02
    plane_min_share: float = 0.2

    def check(self) -> None:
        if self.plane not in PLANE:
            raise ConfigError(f"--plane {self.plane!r}: give auto (cut at the floor when there is one) or none")
        if self.keep not in KEEP:
            raise ConfigError(f"--keep {self.keep!r}: give nearest, largest or all (the pieces left to keep)")
        if self.height is not None and not (np.isfinite(self.height) and self.height >= 0):
            raise ConfigError(f"--height {self.height}: give a distance above the floor, 0 or more")
        if self.radius is not None and not (np.isfinite(self.radius) and self.radius > 0):
            raise ConfigError(f"--radius {self.radius}: give a distance from the look-at point, above 0")


def crop_faces(
    proxy: TriangleMesh, centres: np.ndarray, up: np.ndarray, look_at: np.ndarray, settings: CropSettings
) -> tuple[np.ndarray, dict[str, Any]]:
    """The (F,) bool mask of the proxy faces to keep, given the cameras' centres (N, 3), their level up (3,) and
    the look-at point (3,) in the proxy's frame, and a JSON description of what was found and kept. ConfigError
    when the proxy has no faces or nothing is left, saying which step removed the last faces and what to change."""
    settings.check()
    vertices = np.asarray(proxy.vertices, np.float64)
    faces = np.asarray(proxy.faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise ConfigError("the lumigraph's proxy has no faces: there is nothing to cut")
    keep = np.ones(len(faces), bool)
    info: dict[str, Any] = {"settings": asdict(settings), "faces_in": len(faces), "look_at": look_at.tolist()}
    if settings.plane == "auto":
        plane = _floor(vertices, centres, up, settings)
    else:
        plane = {"found": False, "why": "--plane none"}
    info["plane"] = plane
    if plane["found"]:
        height = settings.height if settings.height is not None else 2.0 * plane["band"]
        plane["height"] = height
        above = vertices @ np.array(plane["normal"]) - plane["offset"] > height
        keep &= above[faces].all(axis=1)
        plane["faces_cut"] = int(np.count_nonzero(~keep))
        if not keep.any():
            raise ConfigError(
                f"no face of the proxy lies more than {height:.4g} above its floor plane (normal "
                f"{np.round(plane['normal'], 3).tolist()}, {plane['share']:.0%} of its vertices); give a smaller "
                "--height, or --plane none if that plane is the object"
            )
    if settings.radius is not None:
        near = np.linalg.norm(vertices - look_at, axis=1) <= settings.radius
        keep &= near[faces].all(axis=1)
        if not keep.any():
            raise ConfigError(
                f"no face of the proxy{' above the floor' if plane['found'] else ''} lies within --radius "
                f"{settings.radius:.4g} of the look-at point {np.round(look_at, 3).tolist()}; give a larger radius"
            )
    labels = np.full(len(faces), -1)
    welded, count = _welded(vertices, faces)  # faces that meet at a point are one piece, shared vertex or not
    labels[keep] = _touching(vertices, faces[keep], face_components(welded[keep], count))
    names, labels[keep] = np.unique(labels[keep], return_inverse=True)  # pieces 0..P-1
    count = len(names)
    areas = np.bincount(labels[keep], weights=face_areas(vertices, faces)[keep], minlength=count)
    faces_of = np.bincount(labels[keep], minlength=count)
    # each piece's nearest vertex to the look-at point and its extent, over the corners of its faces
    corner_piece = np.repeat(labels[keep], 3)
    corners = vertices[faces[keep].ravel()]
    distance = np.full(count, np.inf)
    np.minimum.at(distance, corner_piece, np.linalg.norm(corners - look_at, axis=1))
    low, high = np.full((count, 3), np.inf), np.full((count, 3), -np.inf)
    np.minimum.at(low, corner_piece, corners)
    np.maximum.at(high, corner_piece, corners)
    if settings.keep == "nearest":
        candidates = np.flatnonzero(areas >= SPECK_SHARE * areas.sum())  # specks left above the height: not objects
        if not len(candidates):  # every piece is that small: none is a speck more than another
            candidates = np.arange(count)
        chosen = {int(candidates[np.argmin(distance[candidates])])}
    elif settings.keep == "largest":
        chosen = {int(np.argmax(areas))}
    else:
        chosen = set(range(count))
    keep &= np.isin(labels, sorted(chosen))
    info["pieces"] = [
        {
            "faces": int(faces_of[k]),
            "area": float(areas[k]),
            "distance": float(distance[k]),
            "extent": (high[k] - low[k]).tolist(),
            "kept": k in chosen,
        }
        for k in np.argsort(-areas)
    ]
    info["faces_out"] = int(np.count_nonzero(keep))
    return keep, info


def crop_lumigraph(
    lumigraph: Lumigraph, settings: CropSettings, progress: Callable[[str, int, int], None] | None = None
) -> tuple[Lumigraph, dict[str, Any]]:
    """The lumigraph with its proxy cut to the object (`crop_faces`; the proxy's vertex colours and uv kept) and
    every view's depth rendered again from it; `progress(phase, done, total)` hears the cut and each view's depth.
    Returns it and the JSON description."""
    report = progress or (lambda phase, done, total: None)
    report("cutting the proxy", 0, 1)
    centres = np.array([camera.center_rig for camera in lumigraph.cameras])
    up = np.zeros(3)  # only the floor needs it
    if settings.plane == "auto":
        try:
            up = level_up(lumigraph.cameras)
        except ValueError:
            raise ConfigError(
                "the lumigraph's cameras' up directions cancel out, so no floor can be told from a wall: give "
                "--plane none"
            ) from None
    look_at = look_at_point(lumigraph.cameras, lumigraph.proxy.vertices)
    source = lumigraph.proxy
    keep, info = crop_faces(source, centres, up, look_at, settings)
    faces = np.asarray(source.faces)[keep]
    used = np.unique(faces)
    remap = np.full(len(source.vertices), -1)
    remap[used] = np.arange(len(used))
    proxy = TriangleMesh(
        np.asarray(source.vertices)[used],
        remap[faces],
        None if source.vertex_colors is None else source.vertex_colors[used],
        None if source.uv is None else source.uv[used],
    )
    report("cutting the proxy", 1, 1)
    cropped = Lumigraph(proxy, lumigraph.names, lumigraph.cameras, lumigraph.images, None)
    cropped = render_depth(cropped, report, "rendering depth from the cut proxy")
    seen = [float(np.count_nonzero(depth > 0)) / depth.size for depth in cropped.depths]
    info["views_seeing_the_object"] = int(np.count_nonzero(np.array(seen) > 0))
    info["depth_pixel_share"] = float(np.mean(seen))
    return cropped, info


def _welded(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """The faces over vertices merged where they coincide (to 1e-9 of the proxy's size), and how many merged
    vertices there are. A mesh written with its vertices repeated per part or per face (the sim's chair: 15,360
    faces in 3,840 pieces of 4 before this) is then one piece where its parts touch."""
    size = max(float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0, 1e-300)
    keys = np.round((vertices - vertices.min(axis=0)) / (size * 1e-9)).astype(np.int64)
    _, ids = np.unique(keys, axis=0, return_inverse=True)
    ids = np.asarray(ids).reshape(-1)
    return ids[faces], int(ids.max()) + 1 if len(ids) else 0


def _touching(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, samples: int = 20_000) -> np.ndarray:
    """Labels (F,) of connected pieces joined where their surfaces touch or cross without sharing a vertex (the
    sim's chair: a seat and four legs, boxes that pass into each other): `samples` points spread over the faces by
    area, and two pieces are one where points of each lie within twice the samples' mean spacing."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(np.unique(labels)) < 2:
        return labels
    areas = face_areas(vertices, faces)
    if not areas.sum() > 0:
        return labels
    points, chosen = sample_surface_faces(vertices, faces, samples, seed=0)
    reach = 2.0 * np.sqrt(areas.sum() / samples)
    names, piece = np.unique(labels, return_inverse=True)
    pairs = cKDTree(points).query_pairs(reach, output_type="ndarray")
    first, second = piece[chosen[pairs[:, 0]]], piece[chosen[pairs[:, 1]]]
    touching = coo_matrix((np.ones(len(first)), (first, second)), shape=(len(names), len(names)))
    return connected_components(touching, directed=False)[1][piece]


def _floor(vertices: np.ndarray, centres: np.ndarray, up: np.ndarray, settings: CropSettings) -> dict[str, Any]:
    """The floor (step 1 of the module docstring): the dominant plane, or where that is a wall (not level, or seen
    from both sides) the dominant plane of the vertices off it, up to FLOOR_TRIES planes. Returns found, normal
    (towards the cameras), offset (normal . x on the plane), share (of all the vertices), band (the inlier
    threshold), tilt_deg (from the cameras' level up) and passed_over (the planes that were not the floor, and
    why); or found False and why."""
    rest, passed_over = vertices, []
    for _ in range(FLOOR_TRIES):
        normal, point, share, band = dominant_plane(rest, settings.plane_tolerance)
        if normal is None:
            break
        inliers = np.abs((rest - point) @ normal) < band
        share = float(np.count_nonzero(inliers)) / len(vertices)
        if share < settings.plane_min_share:
            break
        offset = float(normal @ point)
        above = float(np.mean(centres @ normal - offset > 0))
        if above < 0.5:
            normal, offset, above = -normal, -offset, 1.0 - above
        tilt = float(np.degrees(np.arccos(np.clip(normal @ up, -1.0, 1.0))))
        if above >= CAMERAS_ABOVE and tilt <= MAX_FLOOR_TILT_DEG:
            return {
                "found": True,
                "normal": normal.tolist(),
                "offset": offset,
                "share": share,
                "band": band,
                "tilt_deg": tilt,
                "passed_over": passed_over,
            }
        why = (
            f"the cameras stand on both sides of it ({above:.0%} on one side)"
            if above < CAMERAS_ABOVE
            else f"{tilt:.0f} degrees from level (a wall or a screen)"
        )
        passed_over.append({"normal": normal.tolist(), "share": share, "why": why})
        rest = rest[~inliers]
        if len(rest) < 3:
            break
    why = f"no plane holds {settings.plane_min_share:.0%} of the vertices"
    if passed_over:
        reasons = "; ".join(f"one of {p['share']:.0%}: {p['why']}" for p in passed_over)
        why = f"no plane that holds {settings.plane_min_share:.0%} of the vertices is a floor ({reasons})"
    return {"found": False, "why": why, "passed_over": passed_over}
