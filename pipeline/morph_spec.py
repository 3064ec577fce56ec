"""The morph specification (seed 001, section 4.1): sparse 3D correspondence pairs between the source and the target
lumigraph, and cubic curves through four points each, sampled into pairs. The file format is documented in
docs/morph.md ("Spec file format"); errors name the file and the item (`pairs[3]`, `curves[1]`).

Also the paper's partner proposal: a point on one proxy is projected from that proxy's centroid onto its bounding
sphere, the same spot of the other proxy's bounding sphere is projected back towards that proxy's centroid onto its
surface (`propose_partner`).
"""

from __future__ import annotations

import json
import math
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from rig.errors import ConfigError, StorageError
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import RayCaster

FORMAT_VERSION = 1
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "proxy": 1.0}  # file unit -> factor to the proxies' units
_TOP_KEYS = {"version", "units", "frames", "pairs", "curves", "meta"}
_MAX_SAMPLES = 10_000
DEFAULT_TOLERANCE = 0.02  # of the proxy's bounding-box diagonal: how far a point may lie off its surface


@dataclass(frozen=True, eq=False)
class Curve:
    """A cubic through four control points on each side. source, target: (4, 3) float64; samples: count >= 2."""

    name: str
    source: np.ndarray
    target: np.ndarray
    samples: int


@dataclass(eq=False)
class MorphSpec:
    """N correspondences. source_points: (N, 3) float64 in the SOURCE proxy frame; target_points: (N, 3) float64 in
    the TARGET proxy frame (metres, or the proxies' own units when meta["units"] == "proxy"); kinds: per pair
    "pair" or "curve:<name>"; meta: free JSON-ready facts (the file it came from under "path", "units", ...).
    curves: the curves the "curve:<name>" points were sampled from (kept so a saved spec stays editable);
    items: per pair where it came from ("pairs[3]", "curves[0] 'lip' sample 5"), for error messages."""

    source_points: np.ndarray
    target_points: np.ndarray
    kinds: list[str]
    meta: dict = field(default_factory=dict)
    curves: list[Curve] = field(default_factory=list)
    items: list[str] | None = None

    def __post_init__(self) -> None:
        self.source_points = np.asarray(self.source_points, dtype=np.float64).reshape(-1, 3)
        self.target_points = np.asarray(self.target_points, dtype=np.float64).reshape(-1, 3)
        self.kinds = list(self.kinds)
        if not len(self.source_points) == len(self.target_points) == len(self.kinds):
            raise ConfigError(
                f"morph spec: {len(self.source_points)} source points, {len(self.target_points)} target points and "
                f"{len(self.kinds)} kinds; give one of each per pair"
            )
        if self.items is None:
            self.items = [f"pairs[{i}]" for i in range(len(self.kinds))]

    def __len__(self) -> int:
        return len(self.kinds)

    @property
    def where(self) -> str:
        return str(self.meta.get("path", "morph spec"))


# --- curves ---------------------------------------------------------------------------------------------------------
def sample_curve(control_points: np.ndarray, count: int) -> np.ndarray:
    """(count, 3) float64 points of the cubic through the four control points (4, 3), which it passes at the
    parameters 0, 1/3, 2/3 and 1; samples at count equally spaced parameters from 0 to 1 (so count = 3k + 1 puts
    the control points at samples 0, k, 2k, 3k). count >= 2."""
    control_points = np.asarray(control_points, dtype=np.float64)
    if control_points.shape != (4, 3):
        raise ValueError(f"a curve needs (4, 3) control points, got {control_points.shape}")
    if count < 2:
        raise ValueError(f"a curve needs at least 2 samples, got {count}")
    t = np.linspace(0.0, 1.0, count)[:, None]
    knots = np.array([0.0, 1 / 3, 2 / 3, 1.0])
    basis = np.ones((count, 4))
    for k in range(4):  # Lagrange basis polynomials through the four knots
        for m in range(4):
            if m != k:
                basis[:, k : k + 1] *= (t - knots[m]) / (knots[k] - knots[m])
    return basis @ control_points


# --- file format ----------------------------------------------------------------------------------------------------
def load_spec(path: str | Path) -> MorphSpec:
    """Read a morph spec file (docs/morph.md). Curves are sampled into pairs after the plain pairs. Points are
    converted to metres (units m, cm, mm) or kept in the proxies' units ("proxy"). ConfigError naming the file and
    item for anything malformed; StorageError when the file cannot be read."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise StorageError(f"{path}: no such correspondence file (or pass `auto` for automatic ones)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StorageError(f"cannot read {path}: {exc}") from None
    try:
        content = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    return spec_from_json(content, str(path))


def spec_from_json(content: Any, where: str = "morph spec") -> MorphSpec:
    """The MorphSpec of an already parsed spec document (see `load_spec`); `where` names it in errors."""
    if not isinstance(content, dict):
        raise ConfigError(f"{where}: a morph spec is a JSON object with 'version', 'units' and 'pairs' / 'curves'")
    unknown = sorted(set(content) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; a morph spec has {sorted(_TOP_KEYS)}")
    if content.get("version") != FORMAT_VERSION:
        raise ConfigError(f"{where}: 'version' must be {FORMAT_VERSION}, got {content.get('version')!r}")
    units = content.get("units")
    if units not in UNITS:
        raise ConfigError(f"{where}: 'units' must be one of {list(UNITS)}, got {units!r}")
    scale = UNITS[units]
    frames = content.get("frames", {"source": "source proxy", "target": "target proxy"})
    if (
        not isinstance(frames, dict)
        or set(frames) - {"source", "target"}
        or not all(isinstance(v, str) for v in frames.values())
    ):
        raise ConfigError(f"{where}: 'frames' must be {{'source': name, 'target': name}} (strings)")
    meta = content.get("meta", {})
    if not isinstance(meta, dict):
        raise ConfigError(f"{where}: 'meta' must be an object")
    pairs = content.get("pairs", [])
    curves_json = content.get("curves", [])
    if not isinstance(pairs, list):
        raise ConfigError(f"{where}: 'pairs' must be a list of {{'source': [x, y, z], 'target': [x, y, z]}}")
    if not isinstance(curves_json, list):
        raise ConfigError(f"{where}: 'curves' must be a list of {{'name', 'source', 'target', 'samples'}}")

    source, target, kinds, items, origins = [], [], [], [], []
    for index, pair in enumerate(pairs):
        item = f"{where}: pairs[{index}]"
        if not isinstance(pair, dict) or not {"source", "target"} <= set(pair):
            raise ConfigError(f"{item}: a pair is {{'source': [x, y, z], 'target': [x, y, z]}}, got {pair!r}")
        extra = sorted(set(pair) - {"source", "target", "kind", "origin", "name"})
        if extra:
            raise ConfigError(f"{item}: unknown key(s) {extra}")
        source.append(_point(pair["source"], f"{item}.source") * scale)
        target.append(_point(pair["target"], f"{item}.target") * scale)
        kind = pair.get("kind", "pair")
        if not isinstance(kind, str) or not kind:
            raise ConfigError(f"{item}.kind must be a non-empty string")
        kinds.append(kind)
        items.append(f"pairs[{index}]")
        origins.append(str(pair.get("origin", "file")))

    curves: list[Curve] = []
    for index, entry in enumerate(curves_json):
        item = f"{where}: curves[{index}]"
        if not isinstance(entry, dict) or not {"name", "source", "target", "samples"} <= set(entry):
            raise ConfigError(f"{item}: a curve is {{'name', 'source': 4 points, 'target': 4 points, 'samples'}}")
        extra = sorted(set(entry) - {"name", "source", "target", "samples"})
        if extra:
            raise ConfigError(f"{item}: unknown key(s) {extra}")
        name = entry["name"]
        if not isinstance(name, str) or not name or any(c.name == name for c in curves):
            raise ConfigError(f"{item}.name must be a non-empty string, unique among the curves; got {name!r}")
        samples = entry["samples"]
        if not isinstance(samples, int) or isinstance(samples, bool) or not 2 <= samples <= _MAX_SAMPLES:
            raise ConfigError(f"{item}.samples must be an integer from 2 to {_MAX_SAMPLES}, got {samples!r}")
        sides = []
        for side in ("source", "target"):
            points = entry[side]
            if not isinstance(points, list) or len(points) != 4:
                raise ConfigError(f"{item}.{side} must be a list of 4 points [x, y, z], got {points!r}")
            sides.append(np.stack([_point(p, f"{item}.{side}[{k}]") for k, p in enumerate(points)]) * scale)
        curve = Curve(name, sides[0], sides[1], samples)
        curves.append(curve)
        source.extend(sample_curve(curve.source, samples))
        target.extend(sample_curve(curve.target, samples))
        kinds.extend([f"curve:{name}"] * samples)
        items.extend(f"curves[{index}] '{name}' sample {k}" for k in range(samples))
        origins.extend(["curve"] * samples)
    if not kinds:
        raise ConfigError(f"{where}: no pairs and no curves; a morph needs correspondences")
    meta = {**meta, "path": where, "units": "proxy" if units == "proxy" else "m", "frames": frames}
    meta["origin"] = origins
    return MorphSpec(np.array(source), np.array(target), kinds, meta, curves, items)


def _point(value: Any, where: str) -> np.ndarray:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    ):
        raise ConfigError(f"{where}: a point is [x, y, z] (three finite numbers), got {value!r}")
    return np.array(value, dtype=np.float64)


def spec_to_json(spec: MorphSpec) -> dict[str, Any]:
    """The file document of `spec` (see `save_spec`)."""
    units = "proxy" if spec.meta.get("units") == "proxy" else "m"
    curve_names = {curve.name for curve in spec.curves}
    origins = spec.meta.get("origin")
    origins = origins if isinstance(origins, list) and len(origins) == len(spec) else None
    pairs = []
    for index, kind in enumerate(spec.kinds):
        if kind.startswith("curve:") and kind[len("curve:") :] in curve_names:
            continue  # regenerated from its curve
        pair: dict[str, Any] = {
            "source": [float(v) for v in spec.source_points[index]],
            "target": [float(v) for v in spec.target_points[index]],
        }
        if kind != "pair":
            pair["kind"] = kind
        if origins is not None and origins[index] not in ("file", "curve"):
            pair["origin"] = str(origins[index])
        pairs.append(pair)
    curves = [
        {"name": c.name, "source": c.source.tolist(), "target": c.target.tolist(), "samples": int(c.samples)}
        for c in spec.curves
    ]
    meta = {k: v for k, v in spec.meta.items() if k not in ("path", "units", "frames", "origin")}
    frames = spec.meta.get("frames", {"source": "source proxy", "target": "target proxy"})
    return {"version": FORMAT_VERSION, "units": units, "frames": frames, "pairs": pairs, "curves": curves, "meta": meta}


def save_spec(spec: MorphSpec, path: str | Path) -> None:
    """Write `spec` in the documented format (metres, or "proxy" units), pairs first, curves by their control
    points (their samples are regenerated on load). StorageError when the file cannot be written."""
    path = Path(path)
    document = spec_to_json(spec)
    try:
        path.write_text(json.dumps(_json_ready(document), indent=1))
    except (OSError, TypeError, ValueError) as exc:
        raise StorageError(f"cannot write the morph spec {path}: {exc}") from None


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


# --- checks against the proxies -------------------------------------------------------------------------------------
def check_spec(
    spec: MorphSpec, source_proxy: TriangleMesh, target_proxy: TriangleMesh, tolerance: float | None = None
) -> None:
    """ConfigError naming every pair (file and item) whose source point lies farther than `tolerance` from the
    source proxy or whose target point lies farther from the target proxy (curves: their control points).
    tolerance: in the proxies' units; None = DEFAULT_TOLERANCE (2 %) of each proxy's bounding-box diagonal."""
    checks = []  # (item label, side, points)
    if spec.curves:
        plain = [i for i, kind in enumerate(spec.kinds) if not kind.startswith("curve:")]
    else:
        plain = list(range(len(spec)))
    labels = [spec.items[i] for i in plain]
    for index, curve in enumerate(spec.curves):
        labels.extend(f"curves[{index}] '{curve.name}' control point {k}" for k in range(4))
    source = np.concatenate([spec.source_points[plain], *[c.source for c in spec.curves]]).reshape(-1, 3)
    target = np.concatenate([spec.target_points[plain], *[c.target for c in spec.curves]]).reshape(-1, 3)
    for side, points, proxy in (("source", source, source_proxy), ("target", target, target_proxy)):
        limit = tolerance if tolerance is not None else DEFAULT_TOLERANCE * _diagonal(proxy)
        _, distance = closest_points(proxy, points)
        checks.extend((labels[i], side, float(distance[i]), limit) for i in np.flatnonzero(~(distance <= limit)))
    if checks:
        unit = "proxy units" if spec.meta.get("units") == "proxy" else "m"
        shown = "; ".join(
            f"{label}: {side} point {d:.4g} {unit} from the {side} proxy (tolerance {limit:.4g})"
            for label, side, d, limit in checks[:10]
        )
        more = f" (and {len(checks) - 10} more)" if len(checks) > 10 else ""
        raise ConfigError(
            f"{spec.where}: {len(checks)} point(s) lie far off their surface: {shown}{more}. Put every point on its "
            "proxy's surface, check the file's 'units', or that source and target are not swapped"
        )


def _diagonal(mesh: TriangleMesh) -> float:
    bounds = mesh.bounds()
    return float(np.linalg.norm(bounds[1] - bounds[0]))


def closest_points(mesh: TriangleMesh, points: np.ndarray, *, return_faces: bool = False) -> tuple[np.ndarray, ...]:
    """The closest surface points (N, 3) of `mesh` to `points` (N, 3) and their distances (N,) (and with
    `return_faces` the face index (N,) of each), exact: trimesh's point-triangle closest point over candidate
    triangles, those whose centroid lies within the distance to the nearest vertex plus the triangle's own radius,
    searched per size class so one large face does not make every face a candidate."""
    import trimesh.triangles

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return (np.zeros((0, 3)), np.zeros(0)) + ((np.zeros(0, np.int64),) if return_faces else ())
    index = _surface_index(mesh)
    upper, _ = index["vertices"].query(points)
    best = np.full(len(points), np.inf)
    closest = np.zeros((len(points), 3))
    owner = np.full(len(points), -1, dtype=np.int64)
    triangles = mesh.triangles
    for tree, faces, radius in index["classes"]:
        candidates = tree.query_ball_point(points, upper + radius + 1e-12)
        counts = np.array([len(c) for c in candidates])
        if counts.sum() == 0:
            continue
        query = np.repeat(np.arange(len(points)), counts)
        face = faces[np.concatenate([np.asarray(c, dtype=np.int64) for c in candidates if len(c)])]
        found = trimesh.triangles.closest_point(triangles[face], points[query])
        distance = np.linalg.norm(found - points[query], axis=1)
        order = np.lexsort((distance, query))
        first = order[np.r_[True, query[order][1:] != query[order][:-1]]]
        better = distance[first] < best[query[first]]
        best[query[first][better]] = distance[first][better]
        closest[query[first][better]] = found[first][better]
        owner[query[first][better]] = face[first][better]
    return (closest, best, owner) if return_faces else (closest, best)


_INDEXES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_CASTERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _surface_index(mesh: TriangleMesh) -> dict[str, Any]:
    if mesh not in _INDEXES:
        triangles = mesh.triangles
        centroids = triangles.mean(axis=1)
        radius = np.linalg.norm(triangles - centroids[:, None], axis=2).max(axis=1)
        size_class = np.floor(np.log2(np.maximum(radius, 1e-300))).astype(np.int64)
        classes = []
        for value in np.unique(size_class):
            faces = np.flatnonzero(size_class == value)
            classes.append((cKDTree(centroids[faces]), faces, float(radius[faces].max())))
        _INDEXES[mesh] = {"vertices": cKDTree(mesh.vertices), "classes": classes}
    return _INDEXES[mesh]


def _caster(mesh: TriangleMesh) -> RayCaster:
    if mesh not in _CASTERS:
        _CASTERS[mesh] = RayCaster(mesh)
    return _CASTERS[mesh]


# --- the paper's partner proposal -----------------------------------------------------------------------------------
def bounding_sphere(mesh: TriangleMesh) -> tuple[np.ndarray, float]:
    """(centre (3,), radius): the area-weighted centroid of the surface, and the largest vertex distance from it."""
    triangles = mesh.triangles
    area = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
    if area.sum() <= 0:
        raise ConfigError("a proxy without surface area has no centroid; check the proxy mesh")
    centre = (area[:, None] * triangles.mean(axis=1)).sum(axis=0) / area.sum()
    return centre, float(np.linalg.norm(mesh.vertices - centre, axis=1).max())


def propose_partners(
    points: np.ndarray, source_proxy: TriangleMesh, target_proxy: TriangleMesh
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `propose_partner`: partners (N, 3) and (N,) bool, True where the ray hit the target proxy
    (False: the closest target surface point to the scaled position was taken)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    source_centre, source_radius = bounding_sphere(source_proxy)
    target_centre, target_radius = bounding_sphere(target_proxy)
    offset = points - source_centre
    length = np.linalg.norm(offset, axis=1)
    if np.any(length <= 1e-12 * max(source_radius, 1e-300)):
        raise ConfigError("a point at the source proxy's centroid has no direction to project along")
    direction = offset / length[:, None]
    start = target_centre + direction * (target_radius * 1.01 + 1e-9)  # just outside the bounding sphere
    hits = _caster(target_proxy).cast(start, -direction, unit=False)
    partners = start - direction * hits.distance[:, None].astype(np.float64)
    missed = ~hits.hit
    if missed.any():  # the ray passes through a hole: the surface point nearest to the scaled position
        scaled = target_centre + offset[missed] * (target_radius / source_radius)
        partners[missed], _ = closest_points(target_proxy, scaled)
    return partners, ~missed


def propose_partner(point: np.ndarray, source_proxy: TriangleMesh, target_proxy: TriangleMesh) -> np.ndarray:
    """The paper's proposal for the partner (3,) on the target proxy of a source-proxy point (3,): project the point
    from the source centroid onto the source bounding sphere, take the same spot on the target bounding sphere,
    and cast a ray from there towards the target centroid onto the target proxy (the first surface it meets, the
    one seen from outside). Where that ray misses (it passes through a hole), the target surface point closest to
    the point's position scaled from the source sphere to the target sphere."""
    partners, _ = propose_partners(np.asarray(point, dtype=np.float64).reshape(1, 3), source_proxy, target_proxy)
    return partners[0]
