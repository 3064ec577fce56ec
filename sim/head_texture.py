"""The look of a synthetic person: appearance parameters, where hair grows, and the vertex colours of every part.

Colours are computed in RGB and returned as (N, 3) float32 BGR in [0, 1] (the image convention). Template
coordinates (u, v) are metres on the canonical head seen from the front (x and z, see `sim.heads`); azimuth and
elevation are radians of the template direction (azimuth 0 towards -y, positive towards +x).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.interpolate import PchipInterpolator

if TYPE_CHECKING:
    from sim.head_params import HeadParameters

# Display-referred albedos (RGB), ordered pale to dark / by kind.
_SKIN_TONES = np.array(
    [
        [0.97, 0.84, 0.77],
        [0.93, 0.76, 0.65],
        [0.85, 0.65, 0.51],
        [0.75, 0.54, 0.40],
        [0.63, 0.44, 0.31],
        [0.48, 0.32, 0.22],
        [0.34, 0.22, 0.15],
        [0.24, 0.15, 0.11],
    ]
)
_HAIR = {
    "black": (0.05, 0.045, 0.04),
    "dark-brown": (0.13, 0.085, 0.055),
    "brown": (0.27, 0.17, 0.10),
    "light-brown": (0.43, 0.31, 0.19),
    "blond": (0.72, 0.58, 0.36),
    "red": (0.52, 0.22, 0.09),
    "grey": (0.56, 0.55, 0.53),
    "white": (0.80, 0.79, 0.76),
}
_IRIS = [(0.22, 0.12, 0.06), (0.38, 0.22, 0.10), (0.45, 0.36, 0.17), (0.32, 0.42, 0.24), (0.32, 0.47, 0.66),
         (0.48, 0.53, 0.57)]  # fmt: skip
_FRAMES = [(0.04, 0.04, 0.045), (0.20, 0.11, 0.05), (0.05, 0.07, 0.17), (0.15, 0.15, 0.16), (0.26, 0.05, 0.07)]
_SCLERA = np.array([0.88, 0.85, 0.81])
_V_BROW, _V_TIP, _V_SUBNASALE, _V_MOUTH, _U_EYE = 0.021, -0.035, -0.045, -0.067, 0.032
# Hairline: elevation (degrees) above which hair grows, at |azimuth| (degrees); "front" and "temple" are replaced.
_HAIRLINE_AZIMUTH = [0, 12, 30, 45, 60, 75, 88, 100, 115, 140, 165, 180]
_HAIRLINE_SHORT = [0, 0, 0, 0, 13, 0, -3, 9, -6, -23, -31, -33]
_HAIRLINE_LONG = [17, 17, 15, 10, 4, -6, -10, 9, -30, -46, -53, -55]
_HORSESHOE_TOP = [-90, -90, -90, -90, -60, 14, 24, 28, 30, 30, 30, 30]
_EAR_ZONE = (104.0, -6.0, 11.0, 21.0)  # azimuth, elevation centre and half sizes (degrees) kept free of hair


def _bgr(rgb: Any) -> tuple[float, float, float]:
    r, g, b = (float(c) for c in np.clip(rgb, 0.0, 1.0))
    return (b, g, r)


def sample_appearance(rng: np.random.Generator, male: float, age: float) -> dict[str, Any]:
    """The texture fields of HeadParameters, drawn from `rng` (always the same number of draws, in order)."""
    tone = rng.uniform() ** 1.25
    skin = np.array([np.interp(tone, np.linspace(0, 1, len(_SKIN_TONES)), _SKIN_TONES[:, i]) for i in range(3)])
    skin = skin * (1 + rng.uniform(-0.04, 0.04, 3))
    draws = rng.uniform(size=12)
    if age > 0.78 and draws[0] < 0.75:
        hair = "white" if draws[1] < 0.3 else "grey"
    elif tone > 0.55:
        hair = "black" if draws[1] < 0.7 else "dark-brown"
    else:
        kinds = ["black", "dark-brown", "brown", "light-brown", "blond", "red"]
        hair = kinds[int(np.searchsorted(np.cumsum([0.16, 0.24, 0.22, 0.14, 0.16, 0.08]), draws[1] * 0.9999))]
    bald_chance = 0.55 * male * age
    if draws[2] < bald_chance * 0.45:
        style = "bald"
    elif draws[2] < bald_chance:
        style = "horseshoe"
    elif draws[3] < 0.25 + 0.5 * (1 - male):
        style = "long"
    else:
        style = "short"
    beard = "none" if male < 0.55 or draws[4] > 0.6 else ("stubble" if draws[5] < 0.55 else "beard")
    lip = skin * np.array([0.86, 0.58, 0.60]) + np.array([0.05, 0.0, 0.01]) * (1 - tone)
    return {
        "skin_bgr": _bgr(skin),
        "blush": float(draws[6]),
        "freckles": float(draws[7] ** 3 * (tone < 0.35)),
        "hair_style": style,
        "hair_bgr": _bgr(np.array(_HAIR[hair]) * (1 + rng.uniform(-0.08, 0.08))),
        "hair_recession": float(draws[8] * male),
        "hair_thickness": float({"long": 0.007, "short": 0.0028, "horseshoe": 0.0018}.get(style, 0.0) * (1 + draws[9])),
        "eyebrow_thickness": float(rng.uniform(0.0022, 0.0042) * (1 + 0.2 * male)),
        "eyebrow_arch": float(rng.uniform(0.0015, 0.0055)),
        "iris_bgr": _bgr(_IRIS[int(rng.integers(len(_IRIS)))] if tone < 0.45 else _IRIS[int(rng.integers(2))]),
        "iris_radius": float(rng.uniform(0.0056, 0.0062)),
        "pupil_radius": float(rng.uniform(0.0015, 0.0026)),
        "lip_bgr": _bgr(lip),
        "beard": beard,
        "glasses": bool(draws[10] < 0.3),
        "frame_bgr": _bgr(_FRAMES[int(rng.integers(len(_FRAMES)))]),
        "lens_half_width": float(rng.uniform(0.022, 0.027)),
        "lens_half_height": float(rng.uniform(0.015, 0.020)),
        "frame_radius": float(rng.uniform(0.0013, 0.0024)),
        "texture_seed": int(rng.integers(2**31)),
    }


def smooth_noise(points: np.ndarray, rng: np.random.Generator, shortest: float, longest: float, count: int = 12):
    """(N,) float64 band-limited noise of unit variance over `points` (N, 3) metres, wavelengths in [shortest,
    longest] metres: a sum of `count` plane waves of random direction, wavelength and phase."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = np.exp(rng.uniform(np.log(shortest), np.log(longest), count))
    phases = rng.uniform(0, 2 * np.pi, count)
    frequencies = (directions * (2 * np.pi / wavelengths)[:, None]).T.astype(np.float32)
    waves = np.sin(points.astype(np.float32) @ frequencies + phases.astype(np.float32))
    return waves.sum(axis=1, dtype=np.float64) * np.sqrt(2.0 / count)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _hairline(p: HeadParameters, azimuth: np.ndarray) -> np.ndarray:
    """(N,) radians: the elevation above which scalp hair grows at each azimuth."""
    if p.hair_style == "long":
        line = list(_HAIRLINE_LONG)
    else:
        front = 30.0 + 14.0 * p.hair_recession
        line = list(_HAIRLINE_SHORT)
        line[:4] = [front, front, front - 2 + 10 * p.hair_recession, 21 + 20 * p.hair_recession]
    return np.radians(PchipInterpolator(_HAIRLINE_AZIMUTH, line)(np.degrees(np.abs(azimuth))))


def scalp_hair(p: HeadParameters, azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1]: how much scalp hair covers the template directions."""
    if p.hair_style == "bald":
        return np.zeros_like(azimuth)
    cover = _smoothstep((elevation - _hairline(p, azimuth)) / np.radians(6.0) + 0.5)
    if p.hair_style == "horseshoe":
        top = np.radians(PchipInterpolator(_HAIRLINE_AZIMUTH, _HORSESHOE_TOP)(np.degrees(np.abs(azimuth))))
        cover *= _smoothstep((top - elevation) / np.radians(4.0) + 0.5)
    return cover * _off_ear(azimuth, elevation, 0.6)


def _off_ear(azimuth: np.ndarray, elevation: np.ndarray, margin: float) -> np.ndarray:
    """(N,) 0 over the ears, rising to 1 within `margin` (in units of the ear zone's half sizes) outside them."""
    a0, e0, half_a, half_e = np.radians(_EAR_ZONE)
    return _smoothstep((np.hypot((np.abs(azimuth) - a0) / half_a, (elevation - e0) / half_e) - 1.0) / margin)


def beard_region(p: HeadParameters, u: np.ndarray, v: np.ndarray, azimuth: np.ndarray, neck: np.ndarray):
    """(N,) in [0, 1]: where a beard (or stubble) grows on the lower face and under the jaw, lips left bare."""
    au = np.abs(u)
    cheek = -0.047 + 0.3 * np.maximum(au - 0.035, 0.0)
    top = np.maximum(cheek, np.where(au < 0.028, _V_SUBNASALE - 0.003, -1.0))
    below_top = _smoothstep((top - v) / 0.006)
    above_bottom = _smoothstep((0.75 - neck) / 0.4)
    front = _smoothstep((np.radians(86.0) - np.abs(azimuth)) / 0.25)
    lips = _smoothstep((p.mouth_half_width + 0.004 - au) / 0.003) * _smoothstep((0.010 - np.abs(v - _V_MOUTH)) / 0.003)
    return below_top * above_bottom * front * (1 - lips)


def hair_cover(
    p: HeadParameters, azimuth: np.ndarray, elevation: np.ndarray, u: np.ndarray, v: np.ndarray, neck: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """How much hair (and beard) covers the template directions, (N,) in [0, 1], and its thickness over the skin,
    (N,) metres: 0 where no hair shell grows, a fraction of a millimetre at the shell's fringe."""
    cover = np.zeros_like(azimuth)
    thickness = np.zeros_like(azimuth)
    if p.hair_style != "bald":
        cover = scalp_hair(p, azimuth, elevation)
        ramp = _smoothstep((elevation - _hairline(p, azimuth)) / np.radians(9.0)) * _off_ear(azimuth, elevation, 1.4)
        volume = 0.75 + 0.25 * np.sin(elevation) if p.hair_style == "long" else 1.0
        thickness = np.where(cover > 0.02, p.hair_thickness * (0.015 + 0.985 * ramp * _smoothstep(cover)) * volume, 0.0)
    if p.beard == "beard":
        beard = beard_region(p, u, v, azimuth, neck)
        thickness = np.maximum(thickness, np.where(beard > 0.02, 0.0045 * (0.03 + 0.97 * _smoothstep(beard)), 0.0))
        cover = np.maximum(cover, beard)
    return cover, thickness


def _mix(colors: np.ndarray, target: np.ndarray, weight: np.ndarray) -> np.ndarray:
    return colors + (np.asarray(target) - colors) * np.clip(weight, 0.0, 1.0)[:, None]


def _bump(u: np.ndarray, v: np.ndarray, u0: float, v0: float, su: float, sv: float) -> np.ndarray:
    return np.exp(-(((u - u0) / su) ** 2) - ((v - v0) / sv) ** 2)


def _eyebrows(p: HeadParameters, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1]: the two eyebrows, thick at the inner end, arched, thin at the tail."""
    t = (np.abs(u) - 0.011) / 0.042
    centre = _V_BROW - 0.001 + p.eyebrow_arch * np.sin(np.pi * np.clip(t, 0, 1) ** 0.8) - 0.004 * np.clip(t, 0, 1) ** 2
    half = p.eyebrow_thickness * (1 - 0.55 * np.clip(t, 0, 1))
    ends = _smoothstep(t / 0.08 + 0.3) * _smoothstep((1.04 - t) / 0.1)
    return ends * np.exp(-(((v - centre) / half) ** 4))


def _lips(p: HeadParameters, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1]: the red of the lips (vermilion), with a cupid's bow."""
    across = np.clip(1 - (u / p.mouth_half_width) ** 2, 0.0, 1.0)
    upper = (0.0040 + 0.6 * p.lip_upper) * across**0.9 + 0.0009 * np.exp(-(((np.abs(u) - 0.005) / 0.003) ** 2))
    lower = (0.0056 + 0.8 * p.lip_lower) * across**0.8
    dv = v - _V_MOUTH
    return np.where(dv > 0, _smoothstep((upper - dv) / 0.0009), _smoothstep((lower + dv) / 0.0012)) * (across > 0)


def skin_colors(p: HeadParameters, rng: np.random.Generator, points: np.ndarray, template: Any, opening: np.ndarray):
    """(V, 3) float32 BGR skin colours at skin `points` (V, 3) metres, given the template (its azimuth, elevation, u, v,
    neck arrays (V,)) and the eye-opening signed distance `opening` (V,) metres (positive inside)."""
    skin = np.array(p.skin_bgr[::-1])
    hair = np.array(p.hair_bgr[::-1])
    shade = 1 + 0.035 * smooth_noise(points, rng, 0.02, 0.08, 6) + 0.025 * smooth_noise(points, rng, 0.004, 0.015, 10)
    shade += 0.02 * rng.standard_normal(len(points))
    colors = skin[None, :] * shade[:, None]
    strands = smooth_noise(points, rng, 0.0015, 0.004, 10)
    face = np.nonzero(np.abs(template.azimuth) < np.radians(80))[0]
    colors[face] = _face_colors(p, rng, colors[face], points[face], template.u[face], template.v[face],
                                opening[face], strands[face])  # fmt: skip
    colors = _mix(colors, hair * 0.8, scalp_hair(p, template.azimuth, template.elevation))
    if p.beard != "none":
        beard = beard_region(p, template.u, template.v, template.azimuth, template.neck)
        amount = 0.95 if p.beard == "beard" else 0.35 * (0.6 + 0.4 * np.clip(strands, -1, 1))
        colors = _mix(colors, hair * 0.7, beard * amount)
    colors *= np.where(points[:, 2] < -0.2195, 0.55, 1.0)[:, None]  # the neck's cut
    return np.clip(colors[:, ::-1], 0.0, 1.0).astype(np.float32)


def _face_colors(
    p: HeadParameters,
    rng: np.random.Generator,
    colors: np.ndarray,
    points: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    opening: np.ndarray,
    strands: np.ndarray,
) -> np.ndarray:
    """(N, 3) RGB `colors` (N, 3) of face vertices with blush, freckles, lips, nostrils, eyelids and eyebrows."""
    skin = np.array(p.skin_bgr[::-1])
    hair = np.array(p.hair_bgr[::-1])
    au = np.abs(u)
    red = p.blush * (_bump(au, v, 0.040, -0.032, 0.018, 0.015) + 0.7 * _bump(u, v, 0.0, _V_TIP, 0.009, 0.008))
    colors *= 1 + (red * skin.mean() ** 0.5)[:, None] * np.array([0.05, -0.09, -0.07])
    colors *= 1 - (0.07 * _bump(au, v, _U_EYE, -0.011, 0.014, 0.005))[:, None]
    if p.freckles > 0:
        spots = np.clip(smooth_noise(points, rng, 0.0025, 0.006, 16) - 1.0, 0, 1) * _bump(u, v, 0, -0.03, 0.06, 0.03)
        colors *= 1 - (0.3 * p.freckles * spots)[:, None] * np.array([0.6, 1.0, 1.3])
    colors = _mix(colors, np.array(p.lip_bgr[::-1]), _lips(p, u, v))
    colors *= 1 - (0.5 * np.exp(-(((v - _V_MOUTH) / 0.0011) ** 2)) * (au < p.mouth_half_width))[:, None]
    colors *= 1 - (0.75 * _bump(au, v, 0.0062, _V_TIP - 0.0085, 0.0032, 0.0024))[:, None]  # nostrils
    colors = _mix(colors, skin * np.array([0.55, 0.3, 0.3]), _smoothstep(opening / 0.0008))  # inside the lids
    lash = np.exp(-(((opening + 0.0006) / 0.0008) ** 2)) * np.where(v > 0, 1.0, 0.35)
    colors = _mix(colors, hair * 0.4 + 0.02, 0.9 * lash)
    brow_color = hair * (0.7 if hair.mean() > 0.3 else 1.0) + 0.02
    return _mix(colors, brow_color * (1 + 0.15 * strands[:, None]), 0.9 * _eyebrows(p, u, v))


def hair_colors(
    p: HeadParameters, rng: np.random.Generator, points: np.ndarray, cover: np.ndarray, skin_bgr: np.ndarray
) -> np.ndarray:
    """(N, 3) float32 BGR of the hair shell at `points` (N, 3): strands of the hair colour where `cover` (N,) is
    full, fading to the colour of the skin below, `skin_bgr` (N, 3), at the shell's fringe."""
    hair = np.array(p.hair_bgr[::-1])
    shade = 1 + 0.16 * smooth_noise(points, rng, 0.0012, 0.004, 12) + 0.08 * smooth_noise(points, rng, 0.01, 0.05, 6)
    strands = hair[None, :] * shade[:, None]
    colors = _mix(skin_bgr[:, ::-1].astype(np.float64), strands, _smoothstep(1.6 * cover))
    return np.clip(colors[:, ::-1], 0.0, 1.0).astype(np.float32)


def eye_colors(p: HeadParameters, rng: np.random.Generator, axial: np.ndarray, around: np.ndarray, polar: np.ndarray):
    """(N, 3) float32 BGR of an eyeball: pupil, iris and sclera by distance from the optical axis `axial` (N,) metres
    on the front half (`polar` (N,) radians from the axis), with radial iris streaks by `around` (N,) radians."""
    iris = np.array(p.iris_bgr[::-1])
    streaks = np.sin(around * 37 + rng.uniform(0, 6)) * 0.5 + np.sin(around * 23 + rng.uniform(0, 6)) * 0.5
    ring = (axial - p.pupil_radius) / (p.iris_radius - p.pupil_radius)
    iris_color = iris[None, :] * (0.85 + 0.2 * streaks[:, None] + 0.25 * np.exp(-(((ring - 0.3) / 0.15) ** 2))[:, None])
    iris_color *= (1 - 0.45 * _smoothstep((ring - 0.75) / 0.25))[:, None]  # the dark limbal ring
    sclera = _mix(np.tile(_SCLERA, (len(axial), 1)), np.array([0.88, 0.72, 0.70]), _smoothstep((polar - 0.9) / 0.7))
    colors = np.where((axial < p.iris_radius)[:, None] & (polar < np.pi / 2)[:, None], iris_color, sclera)
    colors = np.where(((axial < p.pupil_radius) & (polar < np.pi / 2))[:, None], 0.02, colors)
    return np.clip(colors[:, ::-1], 0.0, 1.0).astype(np.float32)


def ear_colors(p: HeadParameters, rng: np.random.Generator, points: np.ndarray, bowl: np.ndarray) -> np.ndarray:
    """(N, 3) float32 BGR of an ear at `points` (N, 3): the skin, a little redder, darker in the bowl (`bowl` (N,)
    metres, negative where the concha is deep)."""
    skin = np.array(p.skin_bgr[::-1]) * np.array([1.03, 0.95, 0.95])
    shade = 1 + 0.03 * smooth_noise(points, rng, 0.003, 0.012) + 0.02 * rng.standard_normal(len(points))
    shade *= 1 + 30 * np.minimum(bowl, 0.0)
    return np.clip((skin[None, :] * shade[:, None])[:, ::-1], 0.0, 1.0).astype(np.float32)
