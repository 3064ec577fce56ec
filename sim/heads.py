"""Synthetic people for the simulated rig: subject N's head and neck as a Scene (skin, hair, eyes, ears, glasses).

Frame: the table frame, metres, z up, the face looking towards -y, x to the right as seen from the array. The centre
of the head (between the ears, at eye height) is at the origin; the neck ends in a flat cap at z = NECK_CUT_Z.

Correspondence: every subject's skin is one template mesh, deformed. The template is a latitude-longitude grid of
directions from the origin (denser over the face); a subject's skin is a radial graph over it (a soft union of
ellipsoids plus smooth bumps whose places are fixed in the template), mapped through a smooth invertible warp of
space that sets the facial heights and widths. So all skins have the same vertex count and faces, and skin vertex i is
the same anatomical point on every subject (`skin_landmarks()` names a few): ground truth for the morph and the
morphable model. A radial graph under an orientation-preserving diffeomorphism cannot fold or cut itself, and its
faces stay counter-clockwise seen from outside. Eyes, ears and glasses are separate surfaces of fixed topology (built
in `sim.head_parts`); the hair shell (hair and beard, a few millimetres outside the skin) has the faces its style needs.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

from rig.geometry.mesh import TriangleMesh
from sim import head_texture as texture
from sim.head_params import HeadParameters
from sim.head_parts import EYE_RADIUS, ear_surfaces, eye_surfaces, glasses_surfaces, sphere_faces
from sim.scene import Material, Scene, Surface

__all__ = ["EYE_RADIUS", "NECK_CUT_Z", "HeadParameters", "head_parameters", "make_head", "skin_landmarks"]

NECK_CUT_Z = -0.22
_SEED = 0x5EAD  # second word of every subject's seed, so subject streams differ from other sims' streams
_N_AZIMUTH, _N_ELEVATION = 208, 148
_SOFT_UNION = 170.0  # 1/m: the soft-max sharpness that blends the ellipsoids (about 6 mm of blend)
# Template (canonical) heights of the facial landmarks, metres; each subject's warp moves them to its own.
_V_BROW, _V_NASION, _V_TIP, _V_SUBNASALE, _V_MOUTH, _V_CHIN = 0.021, 0.006, -0.035, -0.045, -0.067, -0.116
_U_EYE = 0.032
_SOCKET = 0.003  # depth of the eye socket at the eye's centre; the cornea sits eye_setback behind the lids
_EAR_DIRECTION = (np.radians(97.0), np.radians(-7.0))  # (azimuth, elevation) of the right ear's front attachment


def head_parameters(subject: int) -> HeadParameters:
    """The parameters of synthetic person `subject` (an int >= 1), drawn from its own deterministic stream."""
    if isinstance(subject, bool) or not isinstance(subject, int | np.integer) or subject < 1:
        raise ValueError(f"subject must be an integer >= 1, got {subject!r}")
    rng = np.random.default_rng([int(subject), _SEED])
    male, age = rng.uniform(), rng.uniform()

    def span(lo: float, hi: float, bias: float = 0.5, weight: float = 0.0) -> float:
        """A value in [lo, hi]; `weight` of it follows `bias` (in [0, 1]) rather than chance."""
        return float(lo + (hi - lo) * ((1 - weight) * rng.uniform() + weight * bias))

    nasion_z = span(0.002, 0.010)
    subnasale_z = nasion_z - span(0.045, 0.056, male, 0.3)
    mouth_z = subnasale_z - span(0.018, 0.025, male, 0.3)
    chin_z = mouth_z - span(0.041, 0.052, male, 0.4)
    shape = {
        "head_width": span(0.142, 0.155, male, 0.3),
        "head_length": span(0.176, 0.197, male, 0.3),
        "crown_z": chin_z + span(0.2165, 0.2345, male, 0.3),
        "forehead_slope": span(0.0, 0.16, male, 0.4),
        "jaw_width": span(0.052, 0.064, male, 0.5),
        "jaw_length": span(0.090, 0.100),
        "face_width_scale": span(-0.05, 0.05),
        "nasion_z": nasion_z,
        "nose_tip_z": subnasale_z + span(0.007, 0.011),
        "subnasale_z": subnasale_z,
        "mouth_z": mouth_z,
        "chin_z": chin_z,
        "brow_ridge": span(0.0005, 0.0055, male, 0.6),
        "cheekbones": span(0.001, 0.007),
        "cheek_fullness": span(-0.003, 0.006),
        "jaw_angle": span(0.003, 0.011, male, 0.5),
        "chin_protrusion": span(0.001, 0.008),
        "nose_bridge": span(0.002, 0.010),
        "nose_projection": span(0.014, 0.024, male, 0.3),
        "nose_hump": span(-0.002, 0.0035, male, 0.3),
        "nose_width": span(0.010, 0.0175),
        "nose_tip_size": span(0.0045, 0.0075),
        "lip_upper": span(0.0015, 0.0045, 1 - male, 0.3),
        "lip_lower": span(0.002, 0.005, 1 - male, 0.3),
        "mouth_half_width": span(0.021, 0.027),
        "eye_half_height": span(0.0044, 0.0056),
        "eye_setback": span(0.0008, 0.0022),
        "canthal_tilt": span(-0.0008, 0.0022),
        "ear_height": span(0.054, 0.068, male, 0.4),
        "ear_width": span(0.029, 0.037),
        "ear_protrusion": span(0.18, 0.55),
        "ear_tilt": span(0.10, 0.30),
        "neck_radius": span(0.045, 0.055, male, 0.6),
        "neck_tilt": span(0.05, 0.2),
    }
    return HeadParameters(**shape, **texture.sample_appearance(rng, male, age))


def skin_landmarks() -> dict[str, int]:
    """Skin vertex index of named anatomical points, the same for every subject ("right" = the subject's right, -x)."""
    return dict(_template().landmarks)


@functools.lru_cache(maxsize=16, typed=True)
def make_head(subject: int) -> Scene:
    """Synthetic person `subject` (an int >= 1) as a Scene named "person-NNNN" in the table frame (see module doc).

    Surfaces: "skin" (the template mesh, vertex colours), "hair" (unless bald and beardless), "eye-right",
    "eye-left", "ear-right", "ear-left", and for about 30% of subjects "glasses-frame", "lens-right", "lens-left".
    """
    p = head_parameters(subject)
    rng = np.random.default_rng(p.texture_seed)
    tmpl = _template()
    warp = _Warp(p)
    radius, opening = _skin_radius(p, tmpl.directions, tmpl.u, tmpl.v)
    skin_points = warp.forward(radius[:, None] * tmpl.directions)
    cover, hair_thickness = texture.hair_cover(p, tmpl.azimuth, tmpl.elevation, tmpl.u, tmpl.v, tmpl.neck)
    colors = texture.skin_colors(p, rng, skin_points, tmpl, opening)
    skin = TriangleMesh(skin_points, tmpl.faces, colors)
    surfaces = [Surface("skin", skin, Material(color=p.skin_bgr, specular=0.12, shininess=20.0))]
    hair = _hair_shell(p, rng, tmpl, warp, radius, hair_thickness, cover, colors)
    if hair is not None:
        surfaces.append(Surface("hair", hair, Material(color=p.hair_bgr, specular=0.08, shininess=12.0)))
    eyes = np.array([_eye_centre(p, tmpl, warp, sign) for sign in (-1.0, 1.0)])
    surfaces += eye_surfaces(p, rng, eyes)
    ears = ear_surfaces(p, rng, _ear_attachment(p, warp))
    surfaces += ears
    if p.glasses:
        surfaces += glasses_surfaces(p, eyes, [ear.mesh for ear in ears], _HeadShape(p, warp))
    description = f"synthetic person {subject}: {p.hair_style} hair, beard {p.beard}, glasses {p.glasses}"
    return Scene(f"person-{subject:04d}", tuple(surfaces), description)


# --- the template ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Template:
    """The shared skin grid. directions: (V, 3) unit; azimuth, elevation: (V,) radians (azimuth 0 = -y, +x positive);
    u, v: (V,) metres, where the direction meets the canonical head, seen from the front (x and z); neck: (V,) in
    [0, 1], how much of the canonical head there is neck; faces: (F, 3) int32."""

    directions: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    u: np.ndarray
    v: np.ndarray
    neck: np.ndarray
    faces: np.ndarray
    landmarks: dict[str, int]


def _direction(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """(..., 3) unit vectors: azimuth from -y towards +x, elevation up from the horizontal."""
    azimuth, elevation = np.broadcast_arrays(azimuth, elevation)
    ce = np.cos(elevation)
    return np.stack([ce * np.sin(azimuth), -ce * np.cos(azimuth), np.sin(elevation)], axis=-1)


def _quantile_nodes(grid: np.ndarray, density: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Positions along `grid` that split the integral of `density` at `fractions` (in [0, 1])."""
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(grid))])
    return np.interp(fractions, cdf / cdf[-1], grid)


@functools.cache
def _template() -> _Template:
    canonical = _canonical_parameters()
    azimuth_grid = np.linspace(-np.pi, np.pi, 2001)
    azimuth_nodes = _quantile_nodes(
        azimuth_grid, 1.0 + 1.7 * np.exp(-((azimuth_grid / 0.85) ** 4)), np.arange(_N_AZIMUTH) / _N_AZIMUTH
    )
    # Rows are spaced by arc length of the canonical head (so the neck is not stretched), denser over the face.
    elevation_grid = np.linspace(-np.pi / 2, np.pi / 2, 721)
    grid_dirs = _direction(np.linspace(-np.pi, np.pi, 48)[:, None], elevation_grid[None, :])
    r = _base_radius(canonical, grid_dirs.reshape(-1, 3)).reshape(grid_dirs.shape[:2])
    arc = np.sqrt(r**2 + np.gradient(r, elevation_grid, axis=1) ** 2).mean(axis=0)
    face = 1.0 + 1.3 * np.exp(-(((elevation_grid + 0.25) / 0.75) ** 4))
    fractions = 1.0 - np.arange(1, _N_ELEVATION + 1) / (_N_ELEVATION + 1)  # north to south
    elevation_nodes = _quantile_nodes(elevation_grid, arc * face, fractions)
    el, az = np.meshgrid(elevation_nodes, azimuth_nodes, indexing="ij")
    azimuth = np.concatenate([[0.0], az.ravel(), [0.0]])
    elevation = np.concatenate([[np.pi / 2], el.ravel(), [-np.pi / 2]])
    directions = _direction(azimuth, elevation)
    u, v, neck = _frontal(directions)
    front = directions[:, 1] < -0.4
    named = {
        "nose_tip": (0.0, _V_TIP + 0.001), "nasion": (0.0, _V_NASION), "subnasale": (0.0, _V_SUBNASALE),
        "mouth": (0.0, _V_MOUTH), "chin": (0.0, _V_CHIN + 0.006), "right_eye": (-_U_EYE, 0.0),
        "left_eye": (_U_EYE, 0.0), "right_mouth_corner": (-0.024, _V_MOUTH), "left_mouth_corner": (0.024, _V_MOUTH),
    }  # fmt: skip
    landmarks = {
        name: int(np.argmin(np.where(front, (u - x) ** 2 + (v - z) ** 2, np.inf))) for name, (x, z) in named.items()
    }
    faces = sphere_faces(_N_ELEVATION, _N_AZIMUTH)
    return _Template(directions, azimuth, elevation, u, v, neck, faces, landmarks)


def _frontal(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Template coordinates of unit `directions` (N, 3): u, v (N,) metres (x and z where they meet the canonical
    head) and neck (N,) in [0, 1] (the neck ellipsoid's share of the canonical head there)."""
    terms = _base_terms(_canonical_parameters(), directions)
    radius = _soft_union(terms)
    u, v = radius * directions[:, 0], radius * directions[:, 2]
    return u, v, np.exp(_SOFT_UNION * (terms[2] - radius))


@functools.cache
def _canonical_parameters() -> HeadParameters:
    """A middle-of-the-range head: the template's frontal coordinates are measured on it."""
    p = head_parameters(1)
    middle = {"head_width": 0.149, "head_length": 0.187, "crown_z": 0.110, "forehead_slope": 0.08, "jaw_width": 0.058}
    return HeadParameters(**{**p.__dict__, **middle, "jaw_length": 0.095, "neck_radius": 0.05, "neck_tilt": 0.12})


# --- the skin's shape -----------------------------------------------------------------------------------------------
def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ellipsoid_exit(directions: np.ndarray, centre: np.ndarray, axes: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N,) distance from the origin (inside the ellipsoid) along `directions` (N, 3) to its surface."""
    origin = -(centre @ R) / axes
    k = (directions @ R) / axes
    a, b, c = np.einsum("ij,ij->i", k, k), 2 * k @ origin, origin @ origin - 1.0
    return (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)


def _base_terms(p: HeadParameters, directions: np.ndarray) -> np.ndarray:
    """(3, N) metres: distances along unit `directions` (N, 3) to the cranium, the jaw and the neck ellipsoids (the
    neck is a long leaning ellipsoid, cut flat at NECK_CUT_Z); the origin lies inside all three."""
    cranium = _ellipsoid_exit(
        directions,
        np.array([0.0, 0.004, 0.012]),
        np.array([p.head_width / 2, p.head_length / 2, p.crown_z - 0.012]),
        _rotation_x(-p.forehead_slope),
    )
    jaw = _ellipsoid_exit(
        directions, np.array([0.0, -0.003, -0.047]), np.array([p.jaw_width, p.jaw_length, 0.050]), _rotation_x(0.55)
    )
    neck_centre = np.array([0.0, 0.004 + 0.14 * np.tan(p.neck_tilt), -0.26])
    neck_axes = np.array([1.1, 1.0, 0.32 / p.neck_radius]) * p.neck_radius
    neck = _ellipsoid_exit(directions, neck_centre, neck_axes, _rotation_x(p.neck_tilt))
    down = -directions[:, 2]
    neck = np.minimum(neck, np.where(down > 1e-9, -NECK_CUT_Z / np.maximum(down, 1e-9), np.inf))
    return np.stack([cranium, jaw, neck])


def _base_radius(p: HeadParameters, directions: np.ndarray) -> np.ndarray:
    """(N,) metres: the smooth base head (a soft union of the base ellipsoids) along unit `directions` (N, 3)."""
    return _soft_union(_base_terms(p, directions))


def _soft_union(radii: np.ndarray) -> np.ndarray:
    """(N,) a smooth maximum of `radii` (K, N) metres over its first axis."""
    top = radii.max(axis=0)
    return top + np.log(np.exp(_SOFT_UNION * (radii - top)).sum(axis=0)) / _SOFT_UNION


def _bump(u: np.ndarray, v: np.ndarray, u0: float, v0: float, su: float, sv: float) -> np.ndarray:
    return np.exp(-(((u - u0) / su) ** 2) - ((v - v0) / sv) ** 2)


def _eye_opening(p: HeadParameters, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) metres: how far inside the almond of the eye opening a template point lies (negative outside)."""
    du = np.abs(u) - _U_EYE
    half_width = np.where(du > 0, 0.0118, 0.0136)  # the outer corner is nearer the iris than the inner one
    dv = v + 0.0008 - p.canthal_tilt * du / half_width
    half_height = p.eye_half_height * np.clip(1 - (du / half_width) ** 2, 0.0, 1.0) ** 0.65
    inside = np.where(dv > 0, half_height, 0.85 * half_height) - np.abs(dv)
    return np.minimum(inside, 0.5 * (half_width - np.abs(du)))


def _nose(p: HeadParameters, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) radial height of the nose over the base head, in template coordinates (metres)."""
    t = np.clip((_V_NASION - v) / (_V_NASION - _V_TIP), 0.0, 1.0)
    height = p.nose_bridge + (p.nose_projection - p.nose_bridge) * t**1.6 + p.nose_hump * np.sin(np.pi * t) ** 2
    above = np.exp(-((np.maximum(v - _V_NASION, 0) / 0.0065) ** 2))
    below = np.exp(-((np.maximum(_V_TIP - v, 0) / 0.0042) ** 2))
    width = 0.0065 + (0.6 * p.nose_width - 0.0065) * t**1.4
    dorsum = height * above * below * np.exp(-((u / width) ** 2))
    alae = 0.5 * p.nose_projection * _bump(np.abs(u), v, p.nose_width * 0.7, _V_TIP - 0.004, 0.0068, 0.005)
    tip = 0.25 * p.nose_projection * _bump(u, v, 0.0, _V_TIP + 0.0015, p.nose_tip_size, p.nose_tip_size)
    return np.maximum(dorsum, alae) + tip * below


def _face_offset(p: HeadParameters, u: np.ndarray, v: np.ndarray, opening: np.ndarray) -> np.ndarray:
    """(N,) radial offsets (metres) of the facial features, before the front-of-head mask."""
    au = np.abs(u)
    mouth = np.clip(1 - (au / p.mouth_half_width) ** 4, 0.0, 1.0)
    brow_line = _V_BROW - 0.004 * ((au - 0.015) / 0.035) ** 2
    offset = (
        _nose(p, u, v)
        + p.brow_ridge * np.exp(-(((v - brow_line) / 0.008) ** 2) - (u / 0.058) ** 6)
        + 0.4 * p.brow_ridge * _bump(u, v, 0.0, _V_NASION + 0.013, 0.012, 0.009)
        - _SOCKET * _bump(au, v, _U_EYE, 0.001, 0.017, 0.011)
        - 0.0012 * _bump(au, v, _U_EYE - 0.002, 0.0095, 0.011, 0.0022)  # upper lid crease
        - 0.013 * np.clip(opening / 0.0011 + 0.5, 0.0, 1.0)
        + p.cheekbones * _bump(au, v, 0.044, -0.022, 0.016, 0.012)
        + p.cheek_fullness * _bump(au, v, 0.040, -0.056, 0.019, 0.018)
        + 0.004 * _bump(u, v, 0.0, -0.062, 0.026, 0.018)  # the teeth under the lips
        + 0.004 * _bump(u, v, 0.0, -0.034, 0.032, 0.016)  # the maxilla
        - 0.002 * _bump(au, v, 0.022, -0.045, 0.006, 0.012)  # the nasolabial groove beside the alae
        + p.lip_upper * mouth * np.exp(-(((v - _V_MOUTH - 0.0045) / 0.0036) ** 2))
        + p.lip_lower * mouth * np.exp(-(((v - _V_MOUTH + 0.0058) / 0.0042) ** 2))
        - 0.0012 * mouth * np.exp(-(((v - _V_MOUTH) / 0.0011) ** 2))
        - 0.0022 * _bump(u, v, 0.0, _V_MOUTH - 0.019, 0.016, 0.005)  # the groove above the chin
        + p.chin_protrusion * _bump(u, v, 0.0, _V_CHIN + 0.013, 0.017, 0.012)
    )
    return offset


def _skin_radius(
    p: HeadParameters, directions: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Skin radius (N,) metres along unit `directions` (N, 3) with template coordinates u, v (N,), before the warp;
    and the eye-opening signed distance (N,) metres (positive inside the opening)."""
    base = _base_radius(p, directions)
    front = np.clip((-directions[:, 1] - 0.15) / 0.35, 0.0, 1.0) ** 2
    face = np.nonzero(front > 0)[0]
    opening = np.full(len(base), -1.0)
    opening[face] = _eye_opening(p, u[face], v[face])
    radius = base.copy()
    radius[face] += front[face] * _face_offset(p, u[face], v[face], opening[face])
    points = base[:, None] * directions
    sides = (
        p.jaw_angle * _gauss3(points, (0.05, 0.0, -0.072), (0.018, 0.03, 0.022))
        - 0.003 * _gauss3(points, (0.066, -0.045, 0.035), (0.012, 0.018, 0.018))  # temples
        + 0.003 * _gauss3(points, (0.0, 0.09, -0.005), (0.045, 0.02, 0.03))  # occiput
        + 0.006 * _gauss3(points, (0.058, 0.02, 0.065), (0.03, 0.045, 0.03))  # parietal eminences
    )
    return radius + sides, opening


def _gauss3(points: np.ndarray, centre: tuple[float, float, float], sigma: tuple[float, float, float]) -> np.ndarray:
    """(N,) Gaussian of `points` (N, 3) about `centre`, mirrored in x (features come in left-right pairs or lie on
    the midline)."""
    x, y, z = ((np.abs(points[:, 0]) - centre[0]) / sigma[0], (points[:, 1] - centre[1]) / sigma[1],
               (points[:, 2] - centre[2]) / sigma[2])  # fmt: skip
    return np.exp(-(x * x + y * y + z * z))


# --- the warp that sets facial proportions --------------------------------------------------------------------------
class _Warp:
    """x' = x (1 + s g(y)), y' = y, z' = Z(z): Z a monotone spline through the landmark heights, g a smooth weight of
    the face's front; an orientation-preserving diffeomorphism of space."""

    def __init__(self, p: HeadParameters):
        canonical = [-1.0, NECK_CUT_Z, _V_CHIN, _V_MOUTH, _V_SUBNASALE, _V_TIP, _V_NASION, _V_BROW, 0.06, 1.0]
        brow = _V_BROW + 0.5 * (p.nasion_z - _V_NASION)
        subject = [-1.0, NECK_CUT_Z, p.chin_z, p.mouth_z, p.subnasale_z, p.nose_tip_z, p.nasion_z, brow, 0.06, 1.0]
        self._z = PchipInterpolator(canonical, subject)
        grid = np.linspace(-1.0, 1.0, 40001)
        self._z_grid, self._z_image = grid, self._z(grid)
        self._scale = p.face_width_scale

    def _front(self, y: np.ndarray) -> np.ndarray:
        t = np.clip((-y - 0.02) / 0.06, 0.0, 1.0)
        return t * t * (3 - 2 * t)

    def forward(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) warped `points` (N, 3), metres."""
        x, y, z = points.T
        return np.stack([x * (1 + self._scale * self._front(y)), y, self._z(z)], axis=1)

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) the points that `forward` maps to `points` (N, 3)."""
        x, y, z = points.T
        return np.stack([x / (1 + self._scale * self._front(y)), y, np.interp(z, self._z_image, self._z_grid)], axis=1)


@dataclass(frozen=True, eq=False)
class _HeadShape:
    """Subject `p`'s skin and hair under `warp`, as the `sim.head_parts.HeadShape` that the glasses keep clear of."""

    p: HeadParameters
    warp: _Warp

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """(N,) metres: how far each of warped `points` (N, 3) lies radially (in the template) outside the skin and
        hair."""
        q = self.warp.inverse(points)
        r = np.linalg.norm(q, axis=1)
        d = q / r[:, None]
        u, v, neck = _frontal(d)
        skin, _ = _skin_radius(self.p, d, u, v)
        azimuth, elevation = np.arctan2(d[:, 0], -d[:, 1]), np.arcsin(np.clip(d[:, 2], -1, 1))
        return r - skin - texture.hair_cover(self.p, azimuth, elevation, u, v, neck)[1]

    def push_out(self, points: np.ndarray, clearance: float) -> np.ndarray:
        """(N, 3) `points` (N, 3), each moved radially (in the template) to at least `clearance` metres off the head."""
        q = self.warp.inverse(points)
        d = q / np.linalg.norm(q, axis=1)[:, None]
        q += np.maximum(clearance - self.clearance(points), 0.0)[:, None] * d
        return self.warp.forward(q)


# --- separate parts -------------------------------------------------------------------------------------------------
def _hair_shell(
    p: HeadParameters,
    rng: np.random.Generator,
    tmpl: _Template,
    warp: _Warp,
    radius: np.ndarray,
    thickness: np.ndarray,
    cover: np.ndarray,
    skin_bgr: np.ndarray,
) -> TriangleMesh | None:
    """The hair (and beard) as the skin grid's faces where hair grows, lifted by `thickness` (V,) metres off the skin
    radius (V,) metres; coloured by `cover` (V,) between the hair and the skin's colours (V, 3)."""
    grows = thickness > 0
    faces = tmpl.faces[grows[tmpl.faces].all(axis=1)]
    if len(faces) == 0:
        return None
    used = np.zeros(len(radius), dtype=bool)
    used[faces] = True
    used = np.nonzero(used)[0]
    renumber = np.full(len(radius), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    points = warp.forward((radius[used] + thickness[used])[:, None] * tmpl.directions[used])
    colors = texture.hair_colors(p, rng, points, cover[used], skin_bgr[used])
    return TriangleMesh(points, renumber[faces], colors)


def _eye_centre(p: HeadParameters, tmpl: _Template, warp: _Warp, sign: float) -> np.ndarray:
    """(3,) the centre of an eyeball: behind the base head at the template's eye, by the setback and the radius."""
    index = tmpl.landmarks["left_eye" if sign > 0 else "right_eye"]
    d = tmpl.directions[index][None, :]
    surface = warp.forward(_base_radius(p, d)[:, None] * d)[0]
    return surface + np.array([0.0, _SOCKET + p.eye_setback + EYE_RADIUS, 0.0])


def _ear_attachment(p: HeadParameters, warp: _Warp) -> np.ndarray:
    """(3,) the skin point where the right ear's front edge attaches (the left ear's is its mirror image in x)."""
    d = _direction(np.array([_EAR_DIRECTION[0]]), np.array([_EAR_DIRECTION[1]]))
    radius, _ = _skin_radius(p, d, np.zeros(1), np.zeros(1))
    return warp.forward(radius[:, None] * d)[0]
