"""Cutting an object out of its scene in a lumigraph (`rig lumigraph crop`).

A lumigraph built from hand-held photos holds the whole scene the photos show: the real cube's 13 photos give a
proxy of the desk, the laptop and the screen around the cube (11,315 faces). A morph needs the object alone, so
`crop_faces` keeps the part of the proxy that is the object:

1. **the floor**: the dominant plane of the proxy's vertices (`scene_geometry.dominant_plane`: RANSAC within
   `plane_tolerance` x their median distance from their median), taken as the floor or table top when it holds at
   least `plane_min_share` of the vertices and at least 90 % of the cameras stand on one side of it (the side that is
   "up"); every face with a vertex less than `height` above it is cut (default: twice the plane's inlier band, so
   the band's noise and the surface bending into the plane go too). No such plane (a turntable capture, whose
   proxy is the object alone): nothing is cut here, and the JSON says why;
2. **near what the photos look at**: with `radius`, only faces within it of the look-at point (the point nearest
   every camera's optical axis, `scene_geometry.look_at_point`);
3. **one object**: of the connected pieces left, `keep="nearest"` keeps the one nearest the look-at point (the
   object the photos are aimed at), `largest` the one with the most area, `all` every piece.

`crop_lumigraph` returns the lumigraph with that proxy and its depth rendered again; the views, cameras and frame
are unchanged. On the real cube (`--height` and `--radius` left out) the floor is the desk (53 % of the vertices),
and the piece nearest the look-at point is the cube; the laptop and the screen are the two largest pieces.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from pipeline.lumigraph import Lumigraph
from pipeline.mesh_metrics import face_components
from pipeline.scene_geometry import dominant_plane, look_at_point
from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh

KEEP = ("nearest", "largest", "all")
PLANE = ("auto", "none")
# Share of the cameras that must stand on one side of the dominant plane for it to be the floor.
CAMERAS_ABOVE = 0.9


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
    proxy: TriangleMesh, centres: np.ndarray, look_at: np.ndarray, settings: CropSettings
) -> tuple[np.ndarray, dict[str, Any]]:
    """The (F,) bool mask of the proxy faces to keep, given the cameras' centres (N, 3) and the look-at point (3,)
    in the proxy's frame, and a JSON description of what was found and kept. ConfigError when nothing is left,
    saying which step removed the last faces and what to change."""
    settings.check()
    vertices = np.asarray(proxy.vertices, np.float64)
    faces = np.asarray(proxy.faces, np.int64)
    keep = np.ones(len(faces), bool)
    info: dict[str, Any] = {"settings": asdict(settings), "faces_in": len(faces), "look_at": look_at.tolist()}
    plane = _floor(vertices, centres, settings) if settings.plane == "auto" else {"found": False, "why": "--plane none"}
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
    labels[keep] = face_components(faces[keep], len(vertices))
    pieces = []
    area = _face_areas(vertices, faces)
    for label in np.unique(labels[keep]):
        members = labels == label
        used = np.unique(faces[members])
        pieces.append(
            {
                "label": int(label),
                "faces": int(np.count_nonzero(members)),
                "area": float(area[members].sum()),
                "distance": float(np.min(np.linalg.norm(vertices[used] - look_at, axis=1))),
                "extent": np.ptp(vertices[used], axis=0).tolist(),
            }
        )
    if settings.keep == "nearest":
        chosen = [min(pieces, key=lambda piece: piece["distance"])]
    elif settings.keep == "largest":
        chosen = [max(pieces, key=lambda piece: piece["area"])]
    else:
        chosen = pieces
    keep &= np.isin(labels, [piece["label"] for piece in chosen])
    info["pieces"] = sorted(
        [{k: v for k, v in piece.items() if k != "label"} | {"kept": piece in chosen} for piece in pieces],
        key=lambda piece: -piece["area"],
    )
    info["faces_out"] = int(np.count_nonzero(keep))
    return keep, info


def crop_lumigraph(
    lumigraph: Lumigraph, settings: CropSettings, progress: Callable[[str, int, int], None] | None = None
) -> tuple[Lumigraph, dict[str, Any]]:
    """The lumigraph with its proxy cut to the object (`crop_faces`) and every view's depth rendered again from it;
    `progress(phase, done, total)` hears each view's depth. Returns it and the JSON description."""
    report = progress or (lambda phase, done, total: None)
    centres = np.array([camera.center_rig for camera in lumigraph.cameras])
    look_at = look_at_point(lumigraph.cameras, lumigraph.proxy.vertices)
    keep, info = crop_faces(lumigraph.proxy, centres, look_at, settings)
    faces = np.asarray(lumigraph.proxy.faces)[keep]
    used = np.unique(faces)
    remap = np.full(len(lumigraph.proxy.vertices), -1)
    remap[used] = np.arange(len(used))
    proxy = TriangleMesh(np.asarray(lumigraph.proxy.vertices)[used], remap[faces])
    cropped = Lumigraph(proxy, lumigraph.names, lumigraph.cameras, lumigraph.images, None)
    depths = []
    for done, camera in enumerate(cropped.cameras):
        report("rendering depth from the cut proxy", done, len(cropped))
        depths.append(cropped.caster.render(camera, camera.T_cam_rig).depth)
    report("rendering depth from the cut proxy", len(cropped), len(cropped))
    seen = [float(np.count_nonzero(depth > 0)) / depth.size for depth in depths]
    info["views_seeing_the_object"] = int(np.count_nonzero(np.array(seen) > 0))
    info["depth_pixel_share"] = float(np.mean(seen))
    return cropped.with_depths(depths), info


def _floor(vertices: np.ndarray, centres: np.ndarray, settings: CropSettings) -> dict[str, Any]:
    """The dominant plane as the floor (step 1 of the module docstring): found, normal (towards the cameras),
    offset (normal . x on the plane), share, band (the inlier threshold); or found False and why."""
    normal, point, share, band = dominant_plane(vertices, settings.plane_tolerance)
    if normal is None or share < settings.plane_min_share:
        return {"found": False, "why": f"no plane holds {settings.plane_min_share:.0%} of the vertices", "share": share}
    offset = float(normal @ point)
    sides = centres @ normal - offset
    above = float(np.mean(sides > 0))
    if max(above, 1 - above) < CAMERAS_ABOVE:
        return {
            "found": False,
            "why": f"the cameras stand on both sides of the dominant plane ({above:.0%} on one side)",
            "share": share,
        }
    if above < 0.5:
        normal, offset = -normal, -offset
    return {"found": True, "normal": normal.tolist(), "offset": offset, "share": share, "band": band}


def _face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
