"""Mesh accuracy and topology: Chamfer distance between surfaces, Euler characteristic, genus, watertightness, and the
edge and connectivity helpers they are made of (shared with the reconstruction's Poisson retry and mesh repair). Used
by the morph's benchmark and tests to compare reconstructed stages with the sim's true meshes."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from rig.geometry.mesh import TriangleMesh


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64 area of each face of `faces` (F, 3) over `vertices` (V, 3)."""
    return _areas(np.asarray(vertices, dtype=np.float64)[np.asarray(faces)])


def _areas(triangles: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)


def sample_surface(mesh: TriangleMesh, count: int, seed: int | np.random.Generator = 0) -> np.ndarray:
    """`count` points (count, 3) float64 uniformly distributed over the mesh's area (`seed`: a seed or a Generator,
    which is advanced)."""
    return sample_surface_faces(mesh.vertices, mesh.faces, count, seed)[0]


def sample_surface_faces(
    vertices: np.ndarray, faces: np.ndarray, count: int, seed: int | np.random.Generator = 0
) -> tuple[np.ndarray, np.ndarray]:
    """`sample_surface` over `faces` (F, 3) of `vertices`, with the (count,) index of the face each point lies on.
    ValueError when the faces have no area."""
    triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    areas = _areas(triangles)
    if len(areas) == 0 or areas.sum() <= 0:
        raise ValueError("the mesh has no area to sample")
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(areas), size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = triangles[chosen]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0]), chosen


def chamfer(a: TriangleMesh, b: TriangleMesh, count: int = 50_000, seed: int = 0) -> dict[str, float]:
    """Symmetric Chamfer distance between two surfaces from `count` area-uniform samples of each: `mean` is the
    average of the two directed mean nearest-neighbour distances (units of the meshes), `a_to_b`/`b_to_a` the directed
    means, `hausdorff_95` the larger directed 95th percentile, `diagonal` b's bounding-box diagonal and `relative`
    mean / diagonal."""
    points_a = sample_surface(a, count, seed)
    points_b = sample_surface(b, count, seed + 1)
    d_ab, _ = cKDTree(points_b).query(points_a)
    d_ba, _ = cKDTree(points_a).query(points_b)
    vertices = np.asarray(b.vertices, dtype=np.float64)
    diagonal = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    mean = 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))
    return {
        "mean": mean,
        "a_to_b": float(d_ab.mean()),
        "b_to_a": float(d_ba.mean()),
        "hausdorff_95": float(max(np.percentile(d_ab, 95), np.percentile(d_ba, 95))),
        "diagonal": diagonal,
        "relative": mean / diagonal if diagonal > 0 else float("nan"),
    }


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The undirected edges of triangles `faces` (F, 3) int, each once as (E, 2) int64 (lower vertex first, sorted
    lexicographically), and how many faces share each (E,) int64."""
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    stride = int(faces.max()) + 1
    keys, counts = np.unique(edges[:, 0] * stride + edges[:, 1], return_counts=True)
    return np.stack([keys // stride, keys % stride], axis=1), counts


def is_closed(faces: np.ndarray) -> bool:
    """Every edge of triangles `faces` (F, 3) int shared by exactly two faces (watertight); False without faces."""
    _, counts = unique_edges(faces)
    return bool(len(counts) > 0 and np.all(counts == 2))


def vertex_components(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """(vertex_count,) connected-component label of each vertex, vertices connected through the edges of `faces`
    (F, 3) int (an unused vertex is a component of its own)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges, _ = unique_edges(faces)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(vertex_count, vertex_count))
    _, labels = connected_components(graph, directed=False)
    return labels


def face_components(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """(F,) connected-component label of each face of `faces` (F, 3) int (faces connected through shared
    vertices)."""
    return vertex_components(faces, vertex_count)[np.asarray(faces)[:, 0]]


def topology(mesh: TriangleMesh) -> dict[str, Any]:
    """Vertices V, edges E, faces F of the used part of the mesh, the Euler characteristic V − E + F, the number of
    connected components, whether every edge has exactly two faces (watertight), and the genus of a watertight
    orientable mesh: components − χ/2 summed over components (a sphere 0, a torus 1); None when not watertight."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    used = np.unique(faces)
    unique, counts = unique_edges(faces)
    euler = len(used) - len(unique) + len(faces)
    components = len(np.unique(vertex_components(faces, len(mesh.vertices))[used])) if len(used) else 0
    watertight = bool(len(faces) > 0 and np.all(counts == 2))
    return {
        "vertices": len(used),
        "edges": len(unique),
        "faces": len(faces),
        "euler": int(euler),
        "components": components,
        "watertight": watertight,
        "genus": int(components - euler // 2) if watertight and euler % 2 == 0 else None,
    }
