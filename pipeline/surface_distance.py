"""Exact distances between points and triangle meshes, and a Chamfer distance built on them, for comparing
reconstructed stages with true meshes. `pipeline.mesh_metrics.chamfer` measures to the nearest *sample* of the other
surface, which adds about half the sample spacing (0.6 mm for 50k samples over the sim sphere); these measure to the
surface itself."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.mesh_metrics import sample_surface
from rig.geometry.mesh import TriangleMesh


def point_mesh_distance(points: np.ndarray, mesh: TriangleMesh, candidates: int = 16) -> np.ndarray:
    """(N,) float64 exact distance from each point (N, 3) to the mesh's surface.

    Candidate triangles come from a KD-tree of the centroids: the `candidates` nearest first, then more (doubling)
    for the points where a triangle not yet tried could still be nearer (its centroid within the best distance plus
    the largest centroid-to-corner radius); each candidate's distance is exact (Ericson's region tests)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    triangles = _split_large(mesh.triangles)
    centroids = triangles.mean(axis=1)
    radius = float(np.linalg.norm(triangles - centroids[:, None], axis=2).max())
    tree = cKDTree(centroids)
    best = np.full(len(points), np.inf)
    pending = np.arange(len(points))
    k, tried = min(candidates, len(triangles)), 0
    while len(pending):
        centroid_distance, nearest = tree.query(points[pending], k)
        centroid_distance = centroid_distance.reshape(len(pending), k)
        nearest = nearest.reshape(len(pending), k)
        rows_per_chunk = max(1, 400_000 // (k - tried))
        for start in range(0, len(pending), rows_per_chunk):
            chunk = slice(start, start + rows_per_chunk)
            query = np.repeat(points[pending[chunk]], k - tried, axis=0)
            closest = _closest_on_triangles(query, triangles[nearest[chunk, tried:].ravel()])
            distance = np.linalg.norm(query - closest, axis=1).reshape(-1, k - tried).min(axis=1)
            best[pending[chunk]] = np.minimum(best[pending[chunk]], distance)
        if k == len(triangles):
            break
        pending = pending[centroid_distance[:, -1] < best[pending] + radius]
        tried, k = k, min(2 * k, len(triangles))
    return best


def _split_large(triangles: np.ndarray, factor: float = 4.0, rounds: int = 10) -> np.ndarray:
    """The same surface with every triangle larger than `factor` times the median (centroid-to-corner radius) split
    into four at its edge midpoints, repeatedly: keeps the candidate search radius of `point_mesh_distance` small
    on meshes with a few long slivers."""
    for _ in range(rounds):
        centroids = triangles.mean(axis=1)
        radius = np.linalg.norm(triangles - centroids[:, None], axis=2).max(axis=1)
        large = radius > factor * np.median(radius)
        if not large.any():
            break
        a, b, c = (triangles[large, i] for i in range(3))
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        pieces = np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
        triangles = np.concatenate([triangles[~large], pieces])
    return triangles


def _closest_on_triangles(p: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N, 3) closest point to p[i] on triangles[i] (N, 3, 3) (Ericson, Real-Time Collision Detection 5.1.5)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    ab, ac, ap = b - a, c - a, p - a

    def dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", x, y)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = va + vb + vc
        v = np.where(denominator != 0, vb / denominator, 0.0)
        w = np.where(denominator != 0, vc / denominator, 0.0)
        result = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    regions = [
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), lambda: a + ab * t_ab[:, None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), lambda: a + ac * t_ac[:, None]),
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), lambda: b + (c - b) * t_bc[:, None]),
        ((d6 >= 0) & (d5 <= d6), lambda: c),
        ((d3 >= 0) & (d4 <= d3), lambda: b),
        ((d1 <= 0) & (d2 <= 0), lambda: a),
    ]
    for condition, value in regions:  # later (vertex) regions take precedence, as in Ericson's early returns
        result = np.where(condition[:, None], value(), result)
    return result


def chamfer_distance(a: TriangleMesh, b: TriangleMesh, samples: int = 20_000, seed: int = 0) -> dict:
    """Symmetric Chamfer distance between two surfaces: `samples` area-uniform points on each, their exact distance
    to the other mesh (`point_mesh_distance`). Returns a_to_b and b_to_a (means), a_to_b_p95, b_to_a_p95, chamfer
    (the mean of the two means) and diagonal (of b's bounding box: the reference of the issue's 1 % figure)."""
    a_to_b = point_mesh_distance(sample_surface(a, samples, seed), b)
    b_to_a = point_mesh_distance(sample_surface(b, samples, seed + 1), a)
    return {
        "a_to_b": float(a_to_b.mean()),
        "b_to_a": float(b_to_a.mean()),
        "a_to_b_p95": float(np.percentile(a_to_b, 95)),
        "b_to_a_p95": float(np.percentile(b_to_a, 95)),
        "chamfer": float(a_to_b.mean() + b_to_a.mean()) / 2,
        "diagonal": float(np.linalg.norm(np.ptp(b.vertices, axis=0))),
    }
