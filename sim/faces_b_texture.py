"""The look of family-B people (`sim.faces_b`): appearance draws, texture maps and their uv, the eyes' colours.

Unlike `sim.head_texture` (colours per vertex, smooth bands), the skin and hair are texture images, about 0.5 mm a
texel: the skin cylindrically mapped (u = azimuth about the z axis, the seam at the back of the head; v = height),
the hair spherically about the head's centre. Features are painted in the image: eyebrows as individual hair strokes,
freckles and moles as spots, pores, make-up (eye shadow, eyeliner, lipstick, blush), painted beards. Images are
(H, W, 3) float32 BGR in [0, 1]; colours are computed in RGB.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from rig.geometry.mesh import TriangleMesh

SKIN_SIZE = (768, 1024)  # rows (v: height), columns (u: azimuth)
HAIR_SIZE = (512, 1024)  # rows (v: polar angle from the top), columns (u: azimuth)
Z_TOP, Z_BOTTOM = 0.16, -0.26  # metres: the skin image's first and last rows
HAIR_CENTRE = np.array([0.0, 0.012, 0.0])
_CYLINDER_M = 0.085  # radius on which the skin's noise is evaluated

_SKIN_TONES = np.array([[0.95, 0.80, 0.70], [0.90, 0.74, 0.58], [0.80, 0.62, 0.45], [0.70, 0.52, 0.36],
                        [0.58, 0.42, 0.29], [0.45, 0.31, 0.21], [0.30, 0.20, 0.14]])  # fmt: skip
_UNDERTONES = {"olive": (0.96, 1.02, 0.93), "pink": (1.03, 0.96, 0.97), "golden": (1.02, 1.0, 0.88)}
_HAIR = [(0.04, 0.035, 0.03), (0.16, 0.10, 0.06), (0.33, 0.22, 0.12), (0.62, 0.48, 0.28), (0.45, 0.17, 0.06),
         (0.60, 0.59, 0.58)]  # fmt: skip
_DYES = [(0.15, 0.25, 0.70), (0.85, 0.35, 0.60), (0.20, 0.60, 0.40), (0.55, 0.20, 0.65), (0.90, 0.88, 0.80)]
_IRIS = [(0.62, 0.42, 0.15), (0.45, 0.52, 0.58), (0.35, 0.45, 0.25), (0.16, 0.09, 0.05), (0.42, 0.38, 0.50)]
_LIPSTICK = [(0.70, 0.08, 0.12), (0.55, 0.18, 0.30), (0.80, 0.40, 0.40), (0.35, 0.08, 0.15)]
_SHADOW = [(0.30, 0.40, 0.70), (0.35, 0.55, 0.35), (0.45, 0.30, 0.25), (0.55, 0.35, 0.55)]
_METAL = [(0.83, 0.69, 0.22), (0.75, 0.75, 0.78)]


def _bgr(rgb: Any) -> tuple[float, float, float]:
    r, g, b = (float(c) for c in np.clip(rgb, 0.0, 1.0))
    return (b, g, r)


def sample_appearance(rng: np.random.Generator) -> dict[str, Any]:
    """The look of one person (JSON-ready: colours BGR in [0, 1], amounts in [0, 1]), drawn from `rng`."""
    tone = rng.uniform()
    skin = np.array([np.interp(tone, np.linspace(0, 1, len(_SKIN_TONES)), _SKIN_TONES[:, i]) for i in range(3)])
    undertone = list(_UNDERTONES)[int(rng.integers(3))]
    skin = np.clip(skin * np.array(_UNDERTONES[undertone]), 0, 1)
    draws = rng.uniform(size=12)
    natural = np.array(_HAIR[int(rng.integers(len(_HAIR)))]) * (1 + rng.uniform(-0.1, 0.1))
    dyed = draws[0] < 0.18
    dye = np.array(_DYES[int(rng.integers(len(_DYES)))])
    beard = ("none", "moustache", "goatee", "stubble")[int(np.searchsorted([0.6, 0.72, 0.84], draws[1]))]
    return {
        "skin_bgr": _bgr(skin),
        "undertone": undertone,
        "freckles": float(draws[2] ** 2) if tone < 0.5 else 0.0,
        "moles": int(rng.integers(0, 4)),
        "blush": float(draws[3]) if draws[4] < 0.5 else 0.0,
        "lipstick": float(0.5 + 0.5 * draws[5]) if draws[6] < 0.4 else 0.0,
        "lipstick_bgr": _bgr(_LIPSTICK[int(rng.integers(len(_LIPSTICK)))]),
        "eye_shadow": float(0.4 + 0.5 * draws[7]) if draws[8] < 0.3 else 0.0,
        "eye_shadow_bgr": _bgr(_SHADOW[int(rng.integers(len(_SHADOW)))]),
        "eyeliner": bool(draws[9] < 0.35),
        "brow_thickness": float(rng.uniform(0.0025, 0.0055)),
        "brow_arch": float(rng.uniform(0.0, 0.006)),
        "brow_density": float(rng.uniform(0.5, 1.0)),
        "beard": beard,
        "hair_bgr": _bgr(natural),
        "hair_tips_bgr": _bgr(dye if dyed else natural * 1.15),
        "iris_bgr": _bgr(_IRIS[int(rng.integers(len(_IRIS)))]),
        "pupil_radius_m": float(rng.uniform(0.0014, 0.0028)),
        "iris_radius_m": float(rng.uniform(0.0055, 0.0063)),
        "earring_bgr": _bgr(_METAL[int(rng.integers(len(_METAL)))]),
    }


# --- uv ---------------------------------------------------------------------------------------------------------------
def skin_uv(points: np.ndarray) -> np.ndarray:
    """(N, 2) float64 uv of skin `points` (N, 3): u = azimuth about the z axis (0.5 in front, seam at the back),
    v = height from Z_TOP (0) to Z_BOTTOM (1)."""
    u = np.arctan2(points[:, 0], -points[:, 1]) / (2 * np.pi) + 0.5
    v = (Z_TOP - points[:, 2]) / (Z_TOP - Z_BOTTOM)
    return np.stack([u, np.clip(v, 0.0, 1.0)], axis=1)


def hair_uv(points: np.ndarray) -> np.ndarray:
    """(N, 2) float64 uv of hair `points` (N, 3): u = azimuth about HAIR_CENTRE (seam at the back), v = polar angle
    from straight up (0) to straight down (1)."""
    d = points - HAIR_CENTRE
    u = np.arctan2(d[:, 0], -d[:, 1]) / (2 * np.pi) + 0.5
    v = np.arccos(np.clip(d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-12), -1, 1)) / np.pi
    return np.stack([u, v], axis=1)


def with_uv(mesh: TriangleMesh, mapping: Callable[[np.ndarray], np.ndarray]) -> TriangleMesh:
    """`mesh` with uv from `mapping`; faces that straddle the seam (u jumps by more than half) get their own copies
    of the corners on the u < 0.5 side, at u = 1. The geometry is unchanged: the copies sit where the originals do
    (so the mesh is closed once vertices are merged by position)."""
    uv = mapping(mesh.vertices)
    u = uv[mesh.faces, 0]
    seam = (u.max(axis=1) - u.min(axis=1)) > 0.5
    faces = mesh.faces.copy()
    corners = seam[:, None] & (u < 0.5)
    copied = np.unique(faces[corners])
    renumber = np.full(len(mesh.vertices), -1, dtype=np.int64)
    renumber[copied] = len(mesh.vertices) + np.arange(len(copied))
    faces[corners] = renumber[faces[corners]]
    extra_uv = uv[copied].copy()
    extra_uv[:, 0] = 1.0
    vertices = np.concatenate([mesh.vertices, mesh.vertices[copied]])
    return TriangleMesh(vertices, faces, uv=np.concatenate([uv, extra_uv]))


# --- the skin ---------------------------------------------------------------------------------------------------------
def _wave_noise(points: np.ndarray, rng: np.random.Generator, shortest: float, longest: float, count: int):
    """(N,) float32 band-limited noise of unit variance over `points` (N, 3) metres (random plane waves)."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = np.exp(rng.uniform(np.log(shortest), np.log(longest), count))
    frequencies = (directions * (2 * np.pi / wavelengths)[:, None]).T.astype(np.float32)
    phases = rng.uniform(0, 2 * np.pi, count).astype(np.float32)
    return np.sin(points.astype(np.float32) @ frequencies + phases).sum(axis=1) * np.float32(np.sqrt(2.0 / count))


class _SkinCanvas:
    """Texel coordinates of the skin image and the local metres about a landmark."""

    def __init__(self) -> None:
        h, w = SKIN_SIZE
        self.theta = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
        self.z = Z_TOP - (np.arange(h) + 0.5) / h * (Z_TOP - Z_BOTTOM)

    def local(self, point: Any) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) metres right (x-like) and up of every texel from `point` (3,) on the surface."""
        point = np.asarray(point, dtype=np.float64)
        rho = np.hypot(point[0], point[1])
        theta = np.arctan2(point[0], -point[1])
        return ((self.theta - theta) * rho)[None, :].astype(np.float32), (self.z - point[2])[:, None].astype(np.float32)

    def texel(self, point: Any, dx: np.ndarray, dz: np.ndarray) -> np.ndarray:
        """(N, 2) float (column, row) of the points `dx`, `dz` (N,) metres from `point` (3,)."""
        h, w = SKIN_SIZE
        point = np.asarray(point, dtype=np.float64)
        rho = np.hypot(point[0], point[1])
        theta = np.arctan2(point[0], -point[1]) + dx / rho
        column = (theta / (2 * np.pi) + 0.5) * w - 0.5
        row = (Z_TOP - (point[2] + dz)) / (Z_TOP - Z_BOTTOM) * h - 0.5
        return np.stack([column, row], axis=1)


def _mix(image: np.ndarray, color: Any, weight: np.ndarray) -> None:
    """In place: image (H, W, 3) moved towards `color` (3,) by `weight` (H, W) (or broadcastable) in [0, 1]."""
    weight = np.clip(weight, 0.0, 1.0)[..., None].astype(np.float32)
    image += (np.asarray(color, dtype=np.float32) - image) * weight


def _gauss(dx: np.ndarray, dz: np.ndarray, sx: float, sz: float) -> np.ndarray:
    return np.exp(-((dx / sx) ** 2) - (dz / sz) ** 2)


def skin_texture(p: Any, rng: np.random.Generator, landmarks: dict[str, np.ndarray]) -> np.ndarray:
    """(H, W, 3) float32 BGR skin image (SKIN_SIZE) of family-B person `p` (its `FaceBParameters`), its features
    painted about `landmarks` (named (3,) points on the skin, metres)."""
    look = p.appearance
    h, w = SKIN_SIZE
    canvas = _SkinCanvas()
    theta, z = np.meshgrid(canvas.theta, canvas.z)
    cylinder = np.stack([_CYLINDER_M * np.sin(theta), -_CYLINDER_M * np.cos(theta), z], axis=-1)
    skin = np.array(look["skin_bgr"][::-1], dtype=np.float32)
    # Mottling: smooth noise over the head (evaluated at 1/8 resolution); pores: blurred white noise per texel.
    coarse = cylinder.reshape(h, w, 3)[4::8, 4::8].reshape(-1, 3)
    mottling = _wave_noise(coarse, rng, 0.015, 0.06, 8).reshape(h // 8, w // 8)
    mottling = cv2.resize(mottling, (w, h), interpolation=cv2.INTER_LINEAR)
    pores = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 0.8)
    pores /= np.float32(pores.std() + 1e-9)
    shade = (1 + 0.05 * mottling + 0.03 * pores).reshape(-1)
    image = (skin[None, :] * shade[:, None]).reshape(h, w, 3)
    hair = np.array(look["hair_bgr"][::-1], dtype=np.float32)

    for side in ("right", "left"):
        cheek_dx, cheek_dz = canvas.local(landmarks[f"{side}_cheek"])
        image *= 1 + (look["blush"] * 0.25 * _gauss(cheek_dx, cheek_dz, 0.02, 0.016))[..., None] * np.array(
            [0.08, -0.10, -0.08], np.float32
        )
        ear_dx, ear_dz = canvas.local(landmarks[f"{side}_ear"])
        image *= 1 + (0.5 * _gauss(ear_dx, ear_dz, 0.03, 0.04))[..., None] * np.array([0.05, -0.05, -0.05], np.float32)
        _paint_eye(image, canvas, p, rng, landmarks[f"{side}_eye"], 1.0 if side == "left" else -1.0, hair)
    spots = np.zeros((h, w), np.float32)
    if look["freckles"] > 0:
        count = int(400 * look["freckles"]) + 20
        dx, dz = rng.uniform(-0.06, 0.06, count), rng.uniform(-0.045, 0.02, count)
        keep = (dx / 0.06) ** 2 + ((dz + 0.012) / 0.033) ** 2 < 1
        _splat(spots, canvas.texel(landmarks["nose_tip"], dx[keep], dz[keep]), rng.uniform(1.2, 2.6, keep.sum()))
    _mix(image, skin * np.array([0.62, 0.50, 0.45], np.float32), 0.7 * spots)
    moles = np.zeros((h, w), np.float32)
    for _ in range(look["moles"]):
        anchor = landmarks["nose_tip"]
        _splat(moles, canvas.texel(anchor, rng.uniform(-0.07, 0.07, 1), rng.uniform(-0.12, 0.04, 1)),
               rng.uniform(2.0, 3.6, 1))  # fmt: skip
    _mix(image, np.array([0.22, 0.13, 0.09], np.float32), moles)
    _paint_mouth(image, canvas, p, landmarks)
    _paint_beard(image, canvas, p, rng, landmarks, hair)
    tip_dx, tip_dz = canvas.local(landmarks["nose_tip"])
    for sign in (-1.0, 1.0):
        nostril = _gauss(tip_dx - sign * 0.0055, tip_dz + 0.0085, 0.0028, 0.0018)
        image *= (1 - 0.75 * nostril)[..., None]
    image *= np.where(canvas.z < -0.2435, 0.55, 1.0).astype(np.float32)[:, None, None]  # the neck's cut
    return np.ascontiguousarray(np.clip(image[..., ::-1], 0, 1), dtype=np.float32)


def _splat(target: np.ndarray, texels: np.ndarray, radii_px: np.ndarray) -> None:
    """In place: round anti-aliased spots of `radii_px` (N,) texels at `texels` (N, 2) (column, row) into
    `target` (H, W) float32 (their maximum)."""
    shift = 4
    for (column, row), radius in zip(texels, radii_px, strict=True):
        spot = np.zeros_like(target)
        centre = (round(column * (1 << shift)), round(row * (1 << shift)))
        cv2.circle(spot, centre, round(radius * (1 << shift)), 1.0, -1, cv2.LINE_AA, shift)
        np.maximum(target, spot, out=target)


def _paint_eye(image: np.ndarray, canvas: _SkinCanvas, p: Any, rng: np.random.Generator, eye: Any, sign: float,
               hair: np.ndarray) -> None:  # fmt: skip
    """Eye shadow, eyeliner and the eyebrow (strokes) about `eye` (3,) (sign +1: the left eye at +x)."""
    look = p.appearance
    dx, dz = canvas.local(eye)
    across = sign * dx  # positive towards the temple
    tilt = p.canthal_tilt * across
    ring = np.sqrt((dx / 0.0135) ** 2 + ((dz - 0.0005 - tilt) / p.eye_half_height) ** 2)
    if look["eye_shadow"] > 0:
        lid = np.exp(-(((dz - 0.007) / 0.005) ** 2)) * np.exp(-((dx / 0.017) ** 4)) * (ring > 1.0)
        _mix(image, np.array(look["eye_shadow_bgr"][::-1], np.float32), look["eye_shadow"] * lid)
    liner = np.exp(-(((ring - 1.08) / (0.18 if look["eyeliner"] else 0.08)) ** 2)) * (dz > -0.001 - tilt)
    _mix(image, np.array([0.05, 0.04, 0.04], np.float32), (0.95 if look["eyeliner"] else 0.6) * liner)
    # The eyebrow: short dark strokes rooted along a curve, steep at the inner end, flat at the tail.
    count = int(260 * look["brow_density"])
    t = rng.uniform(0, 1, count)
    along = -0.021 + 0.041 * t  # from the inner end (near the nose) to the tail, metres from the eye
    height = 0.014 + look["brow_arch"] * np.sin(np.pi * t**0.8) - 0.004 * t**2
    height = height + rng.uniform(-0.5, 0.5, count) * look["brow_thickness"] * (1 - 0.5 * t)
    angle = np.radians(70 - 55 * t + rng.normal(0, 8, count))
    length = rng.uniform(0.003, 0.006, count)
    start = canvas.texel(eye, sign * along, height)
    end = canvas.texel(eye, sign * (along + length * np.cos(angle)), height + length * np.sin(angle))
    strokes = np.zeros(image.shape[:2], np.float32)
    shift = 4
    for a, b in zip(start, end, strict=True):
        cv2.line(strokes, tuple(int(v) for v in np.round(a * 16)), tuple(int(v) for v in np.round(b * 16)), 1.0, 1,
                 cv2.LINE_AA, shift)  # fmt: skip
    brow = hair * (0.8 if hair.mean() > 0.3 else 1.0) + 0.02
    _mix(image, brow, 0.85 * np.clip(strokes, 0, 1))


def _paint_mouth(image: np.ndarray, canvas: _SkinCanvas, p: Any, landmarks: dict[str, np.ndarray]) -> None:
    """The lips' red (or lipstick) and the dark line between them."""
    look = p.appearance
    mouth = landmarks["mouth"]
    dx, dz = canvas.local(mouth)
    across = np.clip(1 - (dx / p.mouth_half_width) ** 2, 0, 1)
    upper = (0.0028 + p.lip_upper) * across**0.8 + 0.001 * np.exp(-(((np.abs(dx) - 0.005) / 0.003) ** 2))
    lower = (0.0035 + p.lip_lower) * across**0.7
    lips = np.where(dz > 0, np.clip((upper - dz) / 0.0008, 0, 1), np.clip((lower + dz) / 0.001, 0, 1)) * (across > 0)
    skin = np.array(look["skin_bgr"][::-1], np.float32)
    natural = skin * np.array([0.88, 0.60, 0.62], np.float32)
    color = natural if look["lipstick"] == 0 else np.array(look["lipstick_bgr"][::-1], np.float32)
    _mix(image, color, lips * (0.85 if look["lipstick"] == 0 else look["lipstick"]))
    image *= (1 - 0.65 * np.exp(-((dz / 0.0011) ** 2)) * (np.abs(dx) < p.mouth_half_width * 0.95))[..., None]


def _paint_beard(image: np.ndarray, canvas: _SkinCanvas, p: Any, rng: np.random.Generator,
                 landmarks: dict[str, np.ndarray], hair: np.ndarray) -> None:  # fmt: skip
    """A painted moustache, goatee or stubble: many small dark dots in its region."""
    kind = p.appearance["beard"]
    if kind == "none":
        return
    mouth = landmarks["mouth"]
    count = {"moustache": 900, "goatee": 1300, "stubble": 4000}[kind]
    dx = rng.uniform(-0.055, 0.055, count)
    dz = rng.uniform(-0.06, 0.03, count)
    if kind == "moustache":
        keep = (np.abs(dx) < p.mouth_half_width + 0.004) & (dz > 0.006) & (dz < 0.016)
    elif kind == "goatee":
        keep = (np.abs(dx) < 0.018) & (((dz > 0.006) & (dz < 0.015)) | ((dz < -0.011) & (dz > -0.05)))
    else:
        keep = (dz < 0.016) & ~((np.abs(dx) < p.mouth_half_width) & (np.abs(dz) < 0.009))
    dots = np.zeros(image.shape[:2], np.float32)
    _splat(dots, canvas.texel(mouth, dx[keep], dz[keep]), rng.uniform(0.5, 1.1, keep.sum()))
    _mix(image, hair * 0.7, (0.9 if kind != "stubble" else 0.55) * dots)


# --- hair and eyes ----------------------------------------------------------------------------------------------------
def hair_texture(p: Any, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float32 BGR hair image (HAIR_SIZE): strands that run down from the crown (curls for an afro), a
    sheen band, natural roots and, for dyed hair, the dye towards the tips."""
    look = p.appearance
    h, w = HAIR_SIZE
    polar = (np.arange(h) + 0.5) / h * np.pi
    azimuth = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    a, t = np.meshgrid(azimuth, polar)
    if p.hair_style == "afro":
        points = np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], axis=-1).reshape(-1, 3) * 0.1
        strands = _wave_noise(points, rng, 0.0015, 0.005, 32).reshape(h, w)
    else:
        strands = np.zeros((h, w), np.float32)
        for _ in range(24):  # sin(cycles a + wave(t)), as a sum of two outer products
            cycles = int(rng.integers(150, 700))
            wave = 40 / cycles * rng.uniform(0, 0.4) * np.sin(polar * rng.uniform(2, 9) + rng.uniform(0, 6.3))
            phase = cycles * azimuth + rng.uniform(0, 6.3)
            shift = cycles * wave
            strands += (np.cos(shift)[:, None] * np.sin(phase)[None, :]).astype(np.float32)
            strands += (np.sin(shift)[:, None] * np.cos(phase)[None, :]).astype(np.float32)
        strands *= np.float32(np.sqrt(2.0 / 24))
    natural = np.array(look["hair_bgr"][::-1], np.float32)
    tips = np.array(look["hair_tips_bgr"][::-1], np.float32)
    base = natural + (tips - natural) * np.clip((t - 0.35) / 0.6, 0, 1)[..., None].astype(np.float32)
    sheen = 1 + 0.25 * np.exp(-(((t - 0.6) / 0.12) ** 2))
    image = base * (0.72 + 0.22 * np.clip(strands, -1.5, 1.5))[..., None] * sheen[..., None].astype(np.float32)
    return np.ascontiguousarray(np.clip(image[..., ::-1], 0, 1), dtype=np.float32)


def eye_colors(p: Any, rng: np.random.Generator, polar: np.ndarray, around: np.ndarray) -> np.ndarray:
    """(N, 3) float32 BGR of an eyeball's vertices at `polar` (N,) radians from the gaze and `around` (N,) radians
    about it: pupil, an iris with crypts, a light collarette and a dark limbal ring, and a sclera reddening to the
    back."""
    look = p.appearance
    radius = p.eye_radius
    distance = radius * np.sin(np.minimum(polar, np.pi / 2))
    iris_r, pupil_r = look["iris_radius_m"], look["pupil_radius_m"]
    ring = (distance - pupil_r) / (iris_r - pupil_r)
    crypts = sum(np.sin(around * k + rng.uniform(0, 6.3)) for k in (11, 17, 29)) / 3
    iris = np.array(look["iris_bgr"][::-1]) * (0.8 + 0.25 * crypts[:, None] * np.sin(ring * 9)[:, None])
    iris *= 1 + 0.35 * np.exp(-(((ring - 0.35) / 0.1) ** 2))[:, None]
    iris *= 1 - 0.5 * np.clip((ring - 0.8) / 0.2, 0, 1)[:, None]
    sclera = np.array([0.90, 0.87, 0.84]) + np.clip((polar - 0.8) / 1.2, 0, 1)[:, None] * np.array([-0.05, -0.2, -0.2])
    front = polar < np.pi / 2
    colors = np.where((front & (distance < iris_r))[:, None], iris, sclera)
    colors = np.where((front & (distance < pupil_r))[:, None], 0.015, colors)
    return np.clip(colors[:, ::-1], 0, 1).astype(np.float32)
