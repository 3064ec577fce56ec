"""The separate parts of a synthetic person (eyes, ears, glasses) and the mesh helpers they are built from.

Frame and units as in `sim.heads`: the table frame, metres, z up, the face looking towards -y. `p` is always the
subject's `sim.heads.HeadParameters`; it is typed `Any` because `sim.heads` imports this module, never the reverse.
Each part is given what it needs of the head (an eye's centre, the ear's attachment point on the skin, a `HeadShape`
to clear) rather than computing it, so that the skin's shape stays in `sim.heads`; `sphere_faces` also gives the
skin template its faces.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from rig.geometry.mesh import TriangleMesh
from sim import head_texture as texture
from sim.scene import Material, Surface

EYE_RADIUS = 0.012
_LENS_OUTLINE = np.arange(72) * 2 * np.pi / 72  # outline angles; index 3/33 outer and 5/31 inner upper corners
_LENS_RINGS = np.linspace(0, 1, 9)[1:]


class HeadShape(Protocol):
    """The skin and hair of one subject, in the table frame: what the glasses must keep clear of."""

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """(N,) metres: how far each of `points` (N, 3) lies radially outside the skin and hair (negative inside)."""
        ...

    def push_out(self, points: np.ndarray, clearance: float) -> np.ndarray:
        """(N, 3) `points` (N, 3), each moved radially to at least `clearance` metres off the skin and hair."""
        ...


# --- eyes and ears ----------------------------------------------------------------------------------------------------
def eye_surfaces(p: Any, rng: np.random.Generator, centres: np.ndarray) -> list[Surface]:
    """The surfaces "eye-right" and "eye-left": eyeballs of EYE_RADIUS about `centres` (2, 3), the right eye's first."""
    material = Material(color=(0.9, 0.9, 0.9), specular=0.5, shininess=90.0)
    meshes = [_eye_mesh(p, rng, centre) for centre in centres]
    return [Surface(f"eye-{side}", mesh, material) for side, mesh in zip(("right", "left"), meshes, strict=True)]


def ear_surfaces(p: Any, rng: np.random.Generator, attachment: np.ndarray) -> list[Surface]:
    """The surfaces "ear-right" and "ear-left", attached at the skin point `attachment` (3,) and its mirror in x."""
    meshes = [_ear_mesh(p, rng, attachment, sign) for sign in (-1.0, 1.0)]
    return [
        Surface(f"ear-{side}", mesh, Material(color=p.skin_bgr, specular=0.1, shininess=20.0))
        for side, mesh in zip(("right", "left"), meshes, strict=True)
    ]


def _eye_mesh(p: Any, rng: np.random.Generator, centre: np.ndarray) -> TriangleMesh:
    """An eyeball of EYE_RADIUS about `centre` (3,), looking along -y, rings crowded at the pupil and iris edges."""
    edges = np.array([np.arcsin(p.pupil_radius / EYE_RADIUS), np.arcsin(p.iris_radius / EYE_RADIUS)])
    polar = np.sort(np.concatenate([np.linspace(0.04, 2.9, 22), edges - 0.012, edges + 0.012, [edges[1] + 0.05]]))
    n_columns = 56
    around = np.arange(n_columns) * 2 * np.pi / n_columns
    t, a = np.meshgrid(polar, around, indexing="ij")
    local = np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], axis=-1).reshape(-1, 3)
    local = np.concatenate([[[0.0, 0.0, 1.0]], local, [[0.0, 0.0, -1.0]]])
    # Local (x, y, z) = table (x, z, -y): right-handed, so the sphere's faces stay outward.
    vertices = centre + EYE_RADIUS * np.stack([local[:, 0], -local[:, 2], local[:, 1]], axis=1)
    polar_all = np.arccos(np.clip(local[:, 2], -1, 1))
    around_all = np.arctan2(local[:, 1], local[:, 0])
    colors = texture.eye_colors(p, rng, EYE_RADIUS * np.sin(polar_all), around_all, polar_all)
    return TriangleMesh(vertices, sphere_faces(len(polar), n_columns), colors)


def _ear_mesh(p: Any, rng: np.random.Generator, attachment: np.ndarray, sign: float) -> TriangleMesh:
    """One ear (sign +1: the left ear at +x): a thickened curved disc attached at its front edge, its back turned out
    by the protrusion angle. `attachment` (3,) is the skin point the right ear's front edge meets (the left ear is its
    mirror image in x)."""
    n_rings, n_columns = 26, 56
    polar = np.linspace(0, np.pi, n_rings + 2)[1:-1]
    around = np.arange(n_columns) * 2 * np.pi / n_columns
    t, a = np.meshgrid(polar, around, indexing="ij")
    t = np.concatenate([[0.0], t.ravel(), [np.pi]])
    a = np.concatenate([[0.0], a.ravel(), [0.0]])
    xi, eta, zeta = np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)  # back, up, out
    rho = np.sin(t)
    width = 0.5 * p.ear_width * (1 + xi * (1 - 0.32 * np.clip(-eta, 0, 1) ** 2))
    height = 0.5 * p.ear_height * eta
    rim = 0.0042 * np.exp(-(((rho - 0.86) / 0.1) ** 2)) * np.clip((xi + 0.6) / 0.5, 0, 1) * np.clip(eta + 1.1, 0, 1)
    bowl = -0.0055 * np.exp(-(((xi + 0.12) / 0.42) ** 2) - ((eta + 0.08) / 0.34) ** 2)
    antihelix = 0.0022 * np.exp(-(((rho - 0.58) / 0.1) ** 2)) * np.clip(eta + 0.2, 0, 1)
    middle = rim + bowl + antihelix
    out = middle + (0.0008 + 0.0022 * np.sqrt(np.clip(1 - rho**2, 0, 1))) * zeta
    tilt = p.ear_tilt
    turn = (p.ear_protrusion * (0.6 + 0.4 * eta))[:, None]  # the lobe lies closer to the head than the helix
    back0, up0, side0 = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    up = np.cos(tilt) * up0 + np.sin(tilt) * back0
    back_flat = np.cos(tilt) * back0 - np.sin(tilt) * up0
    back = np.cos(turn) * back_flat + np.sin(turn) * side0
    side = np.cos(turn) * side0 - np.sin(turn) * back_flat
    anchor = attachment - 0.004 * side0 - 0.002 * back0
    vertices = anchor + width[:, None] * back + height[:, None] * up + out[:, None] * side
    faces = sphere_faces(n_rings, n_columns)
    if sign < 0:
        vertices, faces = vertices * [-1.0, 1.0, 1.0], faces[:, ::-1]
    return TriangleMesh(vertices, np.ascontiguousarray(faces), texture.ear_colors(p, rng, vertices, bowl))


# --- glasses ----------------------------------------------------------------------------------------------------------
def glasses_surfaces(p: Any, eyes: np.ndarray, ears: list[TriangleMesh], head: HeadShape) -> list[Surface]:
    """The surfaces "glasses-frame" (a glossy frame: two rims, a bridge, two temples over the ears), "lens-right" and
    "lens-left" (see-through, single sheets facing -y), about 15 mm in front of the corneas and at least 2 mm off the
    skin and hair. `eyes` (2, 3): the right and left eyeballs' centres; `ears`: the right and left ears' meshes."""
    centres = eyes + np.array([0.0, 0.0, 0.003])
    centres[:, 0] += np.sign(eyes[:, 0]) * 0.001
    centres[:, 1] = eyes[:, 1].min() - EYE_RADIUS - 0.015
    for _ in range(3):  # move the glasses forward until nothing touches the face
        lenses = [_lens_points(p, centre) for centre in centres]
        rims = [lens[1 - len(_LENS_OUTLINE) :] for lens in lenses]
        bridge = _bridge_path(rims)
        margin = head.clearance(np.concatenate([*lenses, bridge]))
        need = 0.002 + p.frame_radius - margin.min()
        if need <= 0:
            break
        centres[:, 1] -= need
    facing = np.array([0.0, -1.0, 0.0])
    parts = [_tube(rim, p.frame_radius, facing, True) for rim in rims]
    parts.append(_tube(bridge, 0.8 * p.frame_radius, facing, False))
    for rim, ear in zip(rims, ears, strict=True):
        parts.append(_tube(_temple_path(p, head, rim, ear), 0.8 * p.frame_radius, np.array([0.0, 0.0, 1.0]), False))
    frame = TriangleMesh.concatenate(parts)
    colors = np.tile(np.float32(p.frame_bgr), (len(frame.vertices), 1))
    frame_material = Material(color=p.frame_bgr, specular=0.6, shininess=60.0)
    surfaces = [Surface("glasses-frame", TriangleMesh(frame.vertices, frame.faces, colors), frame_material)]
    lens_faces = _disc_faces(len(_LENS_RINGS), len(_LENS_OUTLINE))
    lens_material = Material(color=(0.9, 0.9, 0.88), specular=1.0, shininess=200.0, opacity=0.15)
    for side, lens in zip(("right", "left"), lenses, strict=True):
        colors = np.tile(np.float32(lens_material.color), (len(lens), 1))
        surfaces.append(Surface(f"lens-{side}", TriangleMesh(lens, lens_faces, colors), lens_material))
    return surfaces


def _lens_points(p: Any, centre: np.ndarray) -> np.ndarray:
    """(1 + 8 * 72, 3) a lens about `centre` (3,): its centre, then rings out to the rim (a rounded rectangle, tilted
    with its lower edge nearer the face, a little wrapped)."""
    c, s = np.cos(_LENS_OUTLINE), np.sin(_LENS_OUTLINE)
    x = _LENS_RINGS[:, None] * (np.sign(c) * np.abs(c) ** 0.625 * p.lens_half_width)[None, :]
    z = _LENS_RINGS[:, None] * (np.sign(s) * np.abs(s) ** 0.625 * p.lens_half_height)[None, :]
    y = -np.tan(0.14) * z + 2.0 * (x**2 + z**2)
    return np.concatenate([[centre], centre + np.stack([x, y, z], axis=-1).reshape(-1, 3)])


def _bridge_path(rims: list[np.ndarray]) -> np.ndarray:
    """(11, 3) an arch from the right rim's upper inner corner to the left rim's, over the nose."""
    start, stop = rims[0][5], rims[1][31]
    control = 0.5 * (start + stop) + [0.0, -0.002, 0.004]
    s = np.linspace(0, 1, 11)[:, None]
    return (1 - s) ** 2 * start + 2 * s * (1 - s) * control + s**2 * stop


def _temple_path(p: Any, head: HeadShape, rim: np.ndarray, ear: TriangleMesh) -> np.ndarray:
    """(24, 3) a temple from the rim's outer upper corner straight back over the ear, hugging the head."""
    hinge = rim[33] if rim[:, 0].mean() < 0 else rim[3]
    y_end = ear.vertices[:, 1].max() - 0.006
    s = np.linspace(0, 1, 24)
    y = hinge[1] + (y_end - hinge[1]) * s
    over_ear = ear.vertices[ear.vertices[:, 1] > hinge[1] + 0.3 * (y_end - hinge[1]), 2].max()
    z_arm = max(hinge[2], over_ear + p.frame_radius + 0.0015)
    z = hinge[2] + (z_arm - hinge[2]) * np.clip(s / 0.5, 0, 1) ** 1.5
    path = np.stack([np.full_like(s, hinge[0]), y, z], axis=1)
    for _ in range(3):
        path = head.push_out(path, 0.0015 + p.frame_radius)
        path[1:-1] = (path[:-2] + path[1:-1] + path[2:]) / 3
    path[0] = hinge
    return head.push_out(path, 0.0015 + p.frame_radius)


# --- mesh helpers -----------------------------------------------------------------------------------------------------
def sphere_faces(n_rings: int, n_columns: int) -> np.ndarray:
    """(F, 3) int32 faces of a latitude-longitude sphere: vertex 0 the north pole, then `n_rings` rings of `n_columns`
    (north to south, each in the positive sense about the pole axis), then the south pole; outward, CCW."""
    index = np.arange(n_rings * n_columns).reshape(n_rings, n_columns) + 1
    following = np.roll(index, -1, axis=1)
    south = n_rings * n_columns + 1
    a, b, c, d = index[:-1], following[:-1], index[1:], following[1:]
    return np.concatenate(
        [
            np.stack([np.zeros(n_columns, int), index[0], following[0]], axis=1),
            np.stack([a, c, b], axis=-1).reshape(-1, 3),
            np.stack([b, c, d], axis=-1).reshape(-1, 3),
            np.stack([np.full(n_columns, south), following[-1], index[-1]], axis=1),
        ]
    ).astype(np.int32)


def _disc_faces(n_rings: int, n_columns: int) -> np.ndarray:
    """(F, 3) faces of a disc: vertex 0 the centre, then `n_rings` rings of `n_columns` counter-clockwise seen from
    the side the normals face."""
    index = np.arange(n_rings * n_columns).reshape(n_rings, n_columns) + 1
    nxt = np.roll(index, -1, axis=1)
    a, b, c, d = index[:-1], nxt[:-1], index[1:], nxt[1:]
    return np.concatenate(
        [
            np.stack([np.zeros(n_columns, int), index[0], nxt[0]], axis=1),
            np.stack([a, c, d], axis=-1).reshape(-1, 3),
            np.stack([a, d, b], axis=-1).reshape(-1, 3),
        ]
    ).astype(np.int32)


def _tube(path: np.ndarray, radius: float, up: np.ndarray, closed: bool, sides: int = 12) -> TriangleMesh:
    """A closed tube of `radius` metres along `path` (K, 3) (a loop if `closed`, else capped at both ends); `up` (3,)
    orients the rings (it must not be along the path)."""
    step = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0) if closed else np.gradient(path, axis=0)
    tangent = step / np.linalg.norm(step, axis=1, keepdims=True)
    normal = up - (tangent @ up)[:, None] * tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangent, normal)
    angle = np.arange(sides) * 2 * np.pi / sides
    rings = path[:, None, :] + radius * (
        np.cos(angle)[None, :, None] * normal[:, None, :] + np.sin(angle)[None, :, None] * binormal[:, None, :]
    )
    k = len(path)
    index = np.arange(k * sides).reshape(k, sides)
    nxt = np.roll(index, -1, axis=1)
    following = np.roll(index, -1, axis=0) if closed else index[1:]
    following_nxt = np.roll(nxt, -1, axis=0) if closed else nxt[1:]
    rows = slice(None) if closed else slice(0, k - 1)
    a, b, c, d = index[rows], nxt[rows], following, following_nxt
    faces = [np.stack([a, b, d], axis=-1).reshape(-1, 3), np.stack([a, d, c], axis=-1).reshape(-1, 3)]
    vertices = rings.reshape(-1, 3)
    if not closed:
        ends = np.array([path[0], path[-1]])
        start, stop = len(vertices), len(vertices) + 1
        vertices = np.concatenate([vertices, ends])
        faces += [np.stack([np.full(sides, start), nxt[0], index[0]], axis=1)]
        faces += [np.stack([np.full(sides, stop), index[-1], nxt[-1]], axis=1)]
    faces = np.concatenate(faces)
    return _outward(TriangleMesh(vertices, faces))


def _outward(mesh: TriangleMesh) -> TriangleMesh:
    """`mesh` (closed) with its faces flipped if they wind inwards (negative signed volume)."""
    tri = mesh.triangles
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    return mesh if volume > 0 else TriangleMesh(mesh.vertices, mesh.faces[:, ::-1])
