"""Simple textured objects for the morph work (sphere, torus, a chair with an open bottom) and meshes from files.

All in the table frame: metres, z up, resting around the origin (the point the array looks at).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh
from sim.scene import Material, Scene, Surface


def _pattern_colors(points: np.ndarray, base_bgr: tuple[float, float, float], frequency: float) -> np.ndarray:
    """(N, 3) float32 BGR: a smooth, non-repeating colour pattern over the surface (texture for optical flow)."""
    base = np.asarray(base_bgr, dtype=np.float64)
    x, y, z = (points[:, i] * frequency for i in range(3))
    wave = (
        0.5 * np.sin(x * 1.0 + 2.0 * np.sin(z * 0.7))
        + 0.3 * np.sin(y * 1.7 - z * 1.3 + 1.0)
        + 0.2 * np.sin((x + y + z) * 2.9)
    )
    tint = np.stack([np.sin(z * 0.9 + 0.5), np.sin(x * 1.1 + 2.0), np.sin(y * 1.3 + 4.0)], axis=1)
    colors = base[None, :] * (0.75 + 0.25 * wave[:, None]) + 0.12 * tint
    return np.clip(colors, 0.02, 0.98).astype(np.float32)


def _uv_sphere(radius: float, n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    phi = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    vertices = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]]) * radius
    faces = []
    index = np.arange(len(ring)).reshape(n_lat - 1, n_lon) + 1
    nxt = np.roll(index, -1, axis=1)
    faces.append(np.stack([np.zeros(n_lon, int), index[0], nxt[0]], axis=1))
    a, b, c, d = index[:-1], nxt[:-1], index[1:], nxt[1:]
    faces.append(np.stack([a, c, b], axis=-1).reshape(-1, 3))
    faces.append(np.stack([b, c, d], axis=-1).reshape(-1, 3))
    bottom = len(vertices) - 1
    faces.append(np.stack([np.full(n_lon, bottom), nxt[-1], index[-1]], axis=1))
    return vertices, np.concatenate(faces)


def make_sphere(radius: float = 0.1) -> Scene:
    """A textured sphere of `radius` metres centred on the origin."""
    vertices, faces = _uv_sphere(radius, 96, 192)
    mesh = TriangleMesh(vertices, faces, _pattern_colors(vertices, (0.35, 0.55, 0.85), 40.0))
    return Scene("sphere", (Surface("sphere", mesh, Material(specular=0.25, shininess=40.0)),), "textured sphere")


def make_torus(major_radius: float = 0.09, minor_radius: float = 0.035) -> Scene:
    """A textured torus around the vertical axis, standing on its side facing the array (hole visible)."""
    n_major, n_minor = 192, 64
    u = np.linspace(0.0, 2 * np.pi, n_major, endpoint=False)
    v = np.linspace(0.0, 2 * np.pi, n_minor, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    # Ring in the x-z plane so the hole looks towards the array (-y).
    x = (major_radius + minor_radius * np.cos(vv)) * np.cos(uu)
    z = (major_radius + minor_radius * np.cos(vv)) * np.sin(uu)
    y = minor_radius * np.sin(vv)
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    index = np.arange(n_major * n_minor).reshape(n_major, n_minor)
    a, b = index, np.roll(index, -1, axis=0)
    c, d = np.roll(index, -1, axis=1), np.roll(np.roll(index, -1, axis=0), -1, axis=1)
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    mesh = TriangleMesh(vertices, faces, _pattern_colors(vertices, (0.3, 0.75, 0.6), 45.0))
    mesh = _outward(mesh)
    return Scene("torus", (Surface("torus", mesh, Material(specular=0.2, shininess=30.0)),), "textured torus")


def _box(lo: np.ndarray, hi: np.ndarray, open_bottom: bool) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box (8 corners, 10 or 12 triangles, CCW outward); without its bottom face when asked."""
    corners = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    quads = [(4, 5, 7, 6), (0, 1, 5, 4), (1, 3, 7, 5), (3, 2, 6, 7), (2, 0, 4, 6)]  # top, -y, +x, +y, -x
    if not open_bottom:
        quads.append((0, 2, 3, 1))
    faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
    return corners, np.array(faces)


def _subdivide(vertices: np.ndarray, faces: np.ndarray, times: int) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint subdivision (flat): more vertices so vertex colours can carry a pattern."""
    for _ in range(times):
        tri = vertices[faces]
        mids = (tri + np.roll(tri, -1, axis=1)) / 2  # (F, 3, 3): midpoints of edges 01, 12, 20
        n = len(faces)
        new_vertices = np.concatenate([tri.reshape(-1, 3), mids.reshape(-1, 3)])
        c = np.arange(3 * n).reshape(n, 3)
        m = 3 * n + np.arange(3 * n).reshape(n, 3)
        faces = np.concatenate(
            [
                np.stack([c[:, 0], m[:, 0], m[:, 2]], 1),
                np.stack([m[:, 0], c[:, 1], m[:, 1]], 1),
                np.stack([m[:, 2], m[:, 1], c[:, 2]], 1),
                np.stack([m[:, 0], m[:, 1], m[:, 2]], 1),
            ]
        )
        vertices = new_vertices
    return vertices, faces


def make_chair() -> Scene:
    """A small chair-like open shape: seat, back rest and four legs, the legs and seat open underneath."""
    parts = [
        ((-0.09, -0.09, -0.02), (0.09, 0.09, 0.0)),  # seat
        ((-0.09, 0.07, 0.0), (0.09, 0.09, 0.16)),  # back rest
    ]
    for x in (-0.085, 0.065):
        for y in (-0.085, 0.065):
            parts.append(((x, y, -0.16), (x + 0.02, y + 0.02, -0.02)))  # legs
    meshes = []
    for lo, hi in parts:
        v, f = _box(np.array(lo), np.array(hi), open_bottom=True)
        v, f = _subdivide(v, f, 4)
        meshes.append(TriangleMesh(v, f))
    shape = TriangleMesh.concatenate(meshes)
    colors = _pattern_colors(shape.vertices, (0.25, 0.45, 0.7), 35.0)
    mesh = TriangleMesh(shape.vertices, shape.faces, colors)
    return Scene("chair", (Surface("chair", mesh, Material(specular=0.1, shininess=20.0)),), "chair, open bottom")


def _outward(mesh: TriangleMesh) -> TriangleMesh:
    """Flip the winding if the normals point inwards on average (for closed, roughly star-shaped meshes)."""
    centroid = mesh.vertices.mean(axis=0)
    centres = mesh.triangles.mean(axis=1)
    if np.mean(np.sum(mesh.face_normals * (centres - centroid), axis=1)) < 0:
        return TriangleMesh(mesh.vertices, mesh.faces[:, ::-1], mesh.vertex_colors, mesh.uv)
    return mesh


def load_mesh_scene(path: str | Path) -> Scene:
    """A mesh file (PLY, OBJ, STL, GLB, ... via trimesh) as a scene, in its own coordinates taken as the table frame
    in metres; vertex colours are kept when the file has them, and so is a texture image with its uv coordinates
    (an OBJ's `map_Kd`), else a smooth colour pattern is painted on."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--sim-scene {path}: no such mesh file (scenes: person, sphere, torus, chair, board)")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise ConfigError(f"--sim-scene {path}: cannot read the mesh ({exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ConfigError(f"--sim-scene {path}: the file holds no triangles")
    colors = None
    visual = loaded.visual
    if getattr(visual, "kind", None) == "vertex" and visual.vertex_colors is not None:
        colors = np.asarray(visual.vertex_colors[:, [2, 1, 0]], dtype=np.float32) / 255.0  # RGBA to BGR
    extent = float(np.ptp(loaded.vertices, axis=0).max())
    if not 1e-3 < extent < 10:
        raise ConfigError(f"--sim-scene {path}: the mesh spans {extent:g} units; it must be in metres (1 mm to 10 m)")
    texture, uv = _texture(visual, path) if colors is None else (None, None)
    if texture is not None:
        mesh = TriangleMesh(loaded.vertices, loaded.faces, uv=uv)
        return Scene(
            path.stem, (Surface(path.stem, mesh, Material(texture=texture, specular=0.1)),), f"mesh file {path}"
        )
    mesh = TriangleMesh(loaded.vertices, loaded.faces, colors)
    if colors is None:
        mesh = TriangleMesh(mesh.vertices, mesh.faces, _pattern_colors(mesh.vertices, (0.6, 0.6, 0.6), 40.0))
    return Scene(path.stem, (Surface(path.stem, mesh, Material(specular=0.1)),), f"mesh file {path}")


def _texture(visual, path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(texture (H, W, 3) float32 BGR in [0, 1], uv (V, 2) float32 with v down the image as the renderer samples
    it) of a trimesh TextureVisuals with an image, else (None, None). ConfigError for uv outside [0, 1] (tiled
    textures are not rendered)."""
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return None, None
    image = getattr(getattr(visual, "material", None), "image", None)
    if image is None:
        return None, None
    rgb = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    uv = np.asarray(visual.uv, dtype=np.float64)
    if not np.isfinite(uv).all() or uv.min() < -1e-6 or uv.max() > 1 + 1e-6:
        raise ConfigError(f"--sim-scene {path}: texture coordinates outside [0, 1] (a tiled texture) are not supported")
    uv = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]).astype(np.float32)  # OBJ's v runs up the image
    return np.ascontiguousarray(rgb[:, :, ::-1]), uv
