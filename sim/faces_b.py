"""A second family of synthetic people ("family B", the `person-b` scene), built unlike `sim.heads` on purpose: for
testing that what was designed on `sim.heads` generalizes.

Frame as in `sim.heads`: the table frame, metres, z up, the face looking towards -y, the origin between the ears at
eye height. Nothing is shared with `sim.heads` but that frame: the skin is the zero set of an implicit field (a
boxy superellipsoid cranium, face, jaw, flared neck, nose, lips, brow, cheekbones and the ears, all smoothly blended
into one closed surface, eye openings and nostrils carved in) meshed by marching cubes, so its triangulation is
irregular and its vertex count differs from subject to subject; there is no template and no correspondence between
subjects beyond the named landmarks in the scene's metadata. The skin and hair are texture mapped (sim.heads colours
vertices), the hair is a volume of its own (up to an afro's 4 cm), the eyes are icospheres, and some subjects wear
earrings (tori: genus 1). Proportions are drawn from ranges of their own (docs/sim.md compares them).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import trimesh.creation

from rig.geometry.mesh import TriangleMesh
from sim import faces_b_texture as texture
from sim import implicit
from sim.scene import Material, Scene, Surface

__all__ = ["NECK_CUT_Z", "SCENE_NAME", "FaceBParameters", "face_b_parameters", "make_face_b"]

SCENE_NAME = "person-b"
NECK_CUT_Z = -0.245
VOXEL_M = 0.002  # marching-cubes grid of the skin (the hair's is 1.25 x coarser)
_SEED = 0xFACEB
_HAIR_STYLES = ("bald", "crop", "bob", "afro", "bun", "ponytail")
_HAIR_CHANCES = (0.10, 0.25, 0.20, 0.15, 0.15, 0.15)


@dataclass(frozen=True)
class FaceBParameters:
    """What makes family-B subject N look like N: lengths in metres, angles in radians; the look (`appearance`,
    colours and amounts, see `sim.faces_b_texture.sample_appearance`) and the texture seed."""

    head_width: float
    head_length: float
    crown_z: float
    cranium_exponent: float
    face_width: float
    jaw_width: float
    eye_half_spacing: float
    eye_radius: float
    eye_half_height: float
    canthal_tilt: float
    socket_depth: float
    nasion_z: float
    nose_tip_z: float
    nose_projection: float
    nose_tip_radius: float
    alar_half_width: float
    mouth_z: float
    mouth_half_width: float
    lip_upper: float
    lip_lower: float
    chin_z: float
    chin_protrusion: float
    cheekbones: float
    brow_ridge: float
    ear_height: float
    ear_width: float
    ear_protrusion: float
    neck_radius: float
    neck_flare: float
    hair_style: str
    earrings: bool
    appearance: dict
    texture_seed: int


def face_b_parameters(subject: int) -> FaceBParameters:
    """The parameters of family-B person `subject` (an int >= 1), from its own deterministic stream."""
    if isinstance(subject, bool) or not isinstance(subject, int | np.integer) or subject < 1:
        raise ValueError(f"subject must be an integer >= 1, got {subject!r}")
    rng = np.random.default_rng([int(subject), _SEED])
    u = rng.uniform

    nose_tip_z = float(u(-0.050, -0.036))
    mouth_z = nose_tip_z - 0.011 - float(u(0.012, 0.020))  # the subnasale, then the philtrum
    chin_z = mouth_z - float(u(0.038, 0.050))
    shape = {
        "head_width": float(u(0.150, 0.168)),
        "head_length": float(u(0.166, 0.184)),
        "crown_z": float(u(0.098, 0.120)),
        "cranium_exponent": float(u(2.2, 2.9)),
        "face_width": float(u(0.056, 0.068)),
        "jaw_width": float(u(0.046, 0.060)),
        "eye_half_spacing": float(u(0.029, 0.036)),
        "eye_radius": float(u(0.0115, 0.0125)),
        "eye_half_height": float(u(0.0040, 0.0062)),
        "canthal_tilt": float(u(-0.08, 0.16)),
        "socket_depth": float(u(0.002, 0.005)),
        "nasion_z": float(u(0.006, 0.016)),
        "nose_tip_z": nose_tip_z,
        "nose_projection": float(u(0.012, 0.022)),
        "nose_tip_radius": float(u(0.0075, 0.0105)),
        "alar_half_width": float(u(0.013, 0.019)),
        "mouth_z": mouth_z,
        "mouth_half_width": float(u(0.020, 0.028)),
        "lip_upper": float(u(0.003, 0.0055)),
        "lip_lower": float(u(0.0035, 0.006)),
        "chin_z": chin_z,
        "chin_protrusion": float(u(0.0, 0.008)),
        "cheekbones": float(u(0.001, 0.006)),
        "brow_ridge": float(u(0.0, 0.004)),
        "ear_height": float(u(0.050, 0.066)),
        "ear_width": float(u(0.028, 0.036)),
        "ear_protrusion": float(u(0.15, 0.55)),
        "neck_radius": float(u(0.040, 0.048)),
        "neck_flare": float(u(0.010, 0.025)),
        "hair_style": _HAIR_STYLES[int(np.searchsorted(np.cumsum(_HAIR_CHANCES), u() * 0.9999))],
        "earrings": bool(u() < 0.35),
    }
    appearance = texture.sample_appearance(rng)
    return FaceBParameters(**shape, appearance=appearance, texture_seed=int(rng.integers(2**31)))


@functools.lru_cache(maxsize=8, typed=True)
def make_face_b(subject: int) -> Scene:
    """Family-B person `subject` (an int >= 1) as a Scene named "person-b-NNNN" in the table frame (see module doc).

    Surfaces: "skin" (texture mapped), "hair" (texture mapped; not for bald subjects), "eye-right", "eye-left", and
    for about 35% of subjects "earring-right", "earring-left". metadata["landmarks"]: named points (metres, table
    frame) of the subject's face: eyes, nose tip, nasion, mouth corners, chin, ears.
    """
    p = face_b_parameters(subject)
    rng = np.random.default_rng(p.texture_seed)
    head = _Head(p)
    skin = implicit.mesh_level_set(head.skin, np.array([-0.13, -0.16, NECK_CUT_Z - 0.01]),
                                   np.array([0.13, 0.13, p.crown_z + 0.03]), VOXEL_M)  # fmt: skip
    skin_image = texture.skin_texture(p, rng, head.landmarks)
    surfaces = [
        Surface(
            "skin",
            texture.with_uv(skin, texture.skin_uv),
            Material(color=p.appearance["skin_bgr"], texture=skin_image, specular=0.07, shininess=14.0),
        )
    ]
    if p.hair_style != "bald":
        hair = implicit.mesh_level_set(head.hair, np.array([-0.15, -0.17, -0.2]),
                                       np.array([0.15, 0.2, p.crown_z + 0.09]), 1.25 * VOXEL_M)  # fmt: skip
        hair_image = texture.hair_texture(p, rng)
        material = Material(color=p.appearance["hair_bgr"], texture=hair_image, specular=0.14, shininess=28.0)
        surfaces.append(Surface("hair", texture.with_uv(hair, texture.hair_uv), material))
    for side, centre in (("right", head.eyes[0]), ("left", head.eyes[1])):
        surfaces.append(
            Surface(f"eye-{side}", _eye(p, rng, centre, head.gaze), Material(specular=0.6, shininess=120.0))
        )
    if p.earrings:
        metal = p.appearance["earring_bgr"]
        for side, lobe in (("right", head.landmarks["right_earlobe"]), ("left", head.landmarks["left_earlobe"])):
            ring = _torus(np.asarray(lobe) + np.array([0.0, 0.0, -0.009]), 0.0075, 0.0011)
            surfaces.append(Surface(f"earring-{side}", ring, Material(color=metal, specular=0.9, shininess=60.0)))
    description = f"synthetic person {subject} of family B: {p.hair_style} hair, earrings {p.earrings}"
    landmarks = {name: [round(float(c), 6) for c in point] for name, point in head.landmarks.items()}
    return Scene(f"{SCENE_NAME}-{subject:04d}", tuple(surfaces), description, {"family": "B", "landmarks": landmarks})


# --- the implicit head ------------------------------------------------------------------------------------------------
class _Head:
    """Subject `p`'s skin and hair fields, and where its features are (placed on the base surface as it comes out)."""

    def __init__(self, p: FaceBParameters):
        self.p = p
        self.cranium_centre = np.array([0.0, 0.012, 0.018])
        self.cranium_axes = np.array([p.head_width / 2, p.head_length / 2, p.crown_z - 0.018])
        e = p.eye_half_spacing
        eye_front = self.front_y(np.array([-e, e]), np.zeros(2))
        self.lid_front = eye_front
        setback = 0.0035
        self.eyes = np.array([[-e, eye_front[0] + setback + p.eye_radius, 0.0],
                              [e, eye_front[1] + setback + p.eye_radius, 0.0]])  # fmt: skip
        self.gaze = np.array([0.0, -1.0, 0.0])
        base_tip = self.front_y(np.zeros(1), np.array([p.nose_tip_z]))[0]
        self.nasion = np.array([0.0, self.front_y(np.zeros(1), np.array([p.nasion_z]))[0] + 0.003, p.nasion_z])
        self.tip = np.array([0.0, base_tip - p.nose_projection, p.nose_tip_z])
        alar_z = p.nose_tip_z - 0.004
        alar_y = self.front_y(np.full(2, p.alar_half_width), np.full(2, alar_z))[0] - 0.002
        self.alae = np.array([[-p.alar_half_width, alar_y, alar_z], [p.alar_half_width, alar_y, alar_z]])
        subnasale_z = p.nose_tip_z - 0.011
        self.subnasale = np.array([0.0, self.front_y(np.zeros(1), np.array([subnasale_z]))[0], subnasale_z])
        lips = self.front_y(np.zeros(2), np.array([p.mouth_z + 0.005, p.mouth_z - 0.006]))
        self.lip_upper = np.array([0.0, lips[0] + 0.004, p.mouth_z + 0.005])  # fronts lip_* ahead of the face
        self.lip_lower = np.array([0.0, lips[1] + 0.004, p.mouth_z - 0.006])
        chin_y = self.front_y(np.zeros(1), np.array([p.chin_z + 0.013]))[0]
        self.chin = np.array([0.0, chin_y + 0.009 - p.chin_protrusion, p.chin_z + 0.013])
        cheek_y = self.front_y(np.full(1, 0.045), np.full(1, -0.022))[0]
        self.cheeks = np.array([[-0.045, cheek_y + 0.011 - p.cheekbones, -0.022],
                                [0.045, cheek_y + 0.011 - p.cheekbones, -0.022]])  # fmt: skip
        brow_y = self.front_y(np.zeros(1), np.array([0.022]))[0]
        self.brow_y = brow_y + 0.009 - p.brow_ridge
        side = self.side_x(np.array([0.006]), np.array([-0.004]))[0]
        self.ear_root = np.array([side - 0.004, 0.006, -0.004])
        self.landmarks = self._landmarks()

    # the base surface: cranium, face, jaw and neck
    def base(self, x: np.ndarray) -> np.ndarray:
        p = self.p
        cranium = implicit.superellipsoid(x, self.cranium_centre, self.cranium_axes, p.cranium_exponent)
        face = implicit.ellipsoid(x, np.array([0.0, -0.018, -0.028]), np.array([p.face_width, 0.062, 0.068]))
        jaw = implicit.ellipsoid(x, np.array([0.0, -0.026, -0.076]), np.array([p.jaw_width, 0.052, 0.046]),
                                 _rotation_x(0.35))  # fmt: skip
        neck = implicit.capsule(x, np.array([0.0, 0.012, -0.07]), np.array([0.0, 0.022, -0.30]),
                                p.neck_radius, p.neck_radius + p.neck_flare)  # fmt: skip
        f = implicit.smooth_union(cranium, face, 0.02)
        f = implicit.smooth_union(f, jaw, 0.015)
        f = implicit.smooth_union(f, neck, 0.02)
        return np.maximum(f, NECK_CUT_Z - x[:, 2])

    def skin(self, x: np.ndarray) -> np.ndarray:
        """(N,) the skin's field at `x` (N, 3): the base with every feature blended in or carved out. Each feature
        is evaluated only within its reach (elsewhere it is far outside, which leaves the field as it is)."""
        p = self.p
        f = self.base(x)
        brow = (np.array([-0.045, self.brow_y, 0.021]), np.array([0.045, self.brow_y, 0.021]))
        f = implicit.smooth_union(f, _near(x, 0.5 * (brow[0] + brow[1]), 0.075,
                                           lambda q: implicit.capsule(q, *brow, 0.009, 0.009)), 0.012)  # fmt: skip
        cheek_axes = np.array([0.019, 0.013, 0.012])
        for cheek in self.cheeks:
            cheekbone = _near(x, cheek, 0.045, lambda q, c=cheek: implicit.ellipsoid(q, c, cheek_axes))
            f = implicit.smooth_union(f, cheekbone, 0.018)
        chin_axes = np.array([0.017, 0.012, 0.012])
        f = implicit.smooth_union(f, _near(x, self.chin, 0.03, lambda q: implicit.ellipsoid(q, self.chin, chin_axes)),
                                  0.008)  # fmt: skip
        nose_centre = 0.5 * (self.nasion + self.tip)
        f = implicit.smooth_union(f, _near(x, nose_centre, 0.05, self._nose), 0.005)
        mouth_centre = np.array([0.0, self.lip_upper[1], p.mouth_z])
        f = _near_blend(f, x, mouth_centre, p.mouth_half_width + 0.02, self._mouth)
        for eye, lid in zip(self.eyes, self.lid_front, strict=True):
            f = _near_blend(
                f, x, np.array([eye[0], lid, 0.0]), 0.04, lambda q, g, e=eye, y=lid: self._eye_hole(q, g, e, y)
            )
        for sign in (-1.0, 1.0):
            root = self.ear_root * np.array([sign, 1.0, 1.0])
            reach = 0.5 * self.p.ear_height + self.p.ear_width + 0.01
            f = implicit.smooth_union(f, _near(x, root, reach, lambda q, s=sign: self._ear(q, s)), 0.004)
        return f

    def _nose(self, x: np.ndarray) -> np.ndarray:
        """(N,) the nose's field (before it is blended into the face): the bridge (nasion to tip), the tip, and the
        lower nose and alae as convex blobs that each reach into the face (the nostrils are painted: carved, and
        with a separate columella, they opened tunnels under the tip)."""
        p = self.p
        nose = implicit.capsule(x, self.nasion, self.tip, 0.0055, p.nose_tip_radius)
        depth = 0.5 * (self.subnasale[1] - self.tip[1])
        for k in (1, 2, 3, 4):  # a solid wedge back into the face: a bridge alone left a tunnel under it
            back = k / 4 * np.array([0.0, 0.008, 0.0]), k / 4 * np.array([0.0, 2 * depth + 0.004, 0.0])
            nose = implicit.smooth_union(nose, implicit.capsule(x, self.nasion + back[0], self.tip + back[1], 0.006,
                                                                0.008), 0.003)  # fmt: skip
        lower = np.array([0.0, self.tip[1] + depth, self.tip[2] - 0.004])
        axes = np.array([0.8 * p.alar_half_width, depth + 0.004, 0.0075])
        nose = implicit.smooth_union(nose, implicit.ellipsoid(x, lower, axes), 0.004)
        for ala in self.alae:
            nose = implicit.smooth_union(nose, implicit.ellipsoid(x, ala, np.array([0.0075, 0.0085, 0.0065])), 0.004)
        return nose

    def _mouth(self, x: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(N,) field `f` at `x` with the lips blended in and the slit between them carved."""
        p = self.p
        for centre, depth in ((self.lip_upper, p.lip_upper), (self.lip_lower, p.lip_lower)):
            axes = np.array([p.mouth_half_width, 0.004 + depth, 0.0058])
            f = implicit.smooth_union(f, implicit.ellipsoid(x, centre, axes), 0.003)
        mouth_front = min(self.lip_upper[1] - 0.004 - p.lip_upper, self.lip_lower[1] - 0.004 - p.lip_lower)
        slit = implicit.ellipsoid(x, np.array([0.0, mouth_front + 0.003, p.mouth_z]),
                                  np.array([0.95 * p.mouth_half_width, 0.006, 0.0015]))  # fmt: skip
        return implicit.smooth_subtract(f, slit, 0.0008)

    def _eye_hole(self, x: np.ndarray, f: np.ndarray, eye: np.ndarray, lid: float) -> np.ndarray:
        """(N,) field `f` at `x` with the orbit's hollow and the almond opening onto the eyeball carved."""
        p = self.p
        socket = implicit.ellipsoid(x, np.array([eye[0], lid - 0.009 + p.socket_depth, 0.003]),
                                    np.array([0.021, 0.011, 0.015]))  # fmt: skip
        f = implicit.smooth_subtract(f, socket, 0.006)
        tilt = _rotation_y(-np.sign(eye[0]) * p.canthal_tilt)
        # Shallow enough to end inside the eyeball (deeper, it broke through at the temples of narrow heads).
        opening = implicit.ellipsoid(x, np.array([eye[0], lid + 0.004, 0.0005]),
                                     np.array([0.0135, 0.008, p.eye_half_height]), tilt)  # fmt: skip
        return implicit.smooth_subtract(f, opening, 0.0012)

    def _ear(self, x: np.ndarray, sign: float) -> np.ndarray:
        """(N,) field of one ear (sign +1: the left ear at +x): a thick disc leaning out at the back, bowl carved."""
        p = self.p
        a = p.ear_protrusion
        normal = np.array([sign * np.cos(a), -np.sin(a), 0.0])
        along = np.array([sign * np.sin(a), np.cos(a), 0.0])
        R = np.stack([normal, along, [0.0, 0.0, 1.0]], axis=1)
        root = self.ear_root * np.array([sign, 1.0, 1.0])
        centre = root + 0.45 * p.ear_width * along + 0.004 * normal
        disc = implicit.ellipsoid(x, centre, np.array([0.0045, p.ear_width / 2, p.ear_height / 2]), R)
        bowl = implicit.ellipsoid(x, centre + 0.0085 * normal + np.array([0, 0, 0.002]),
                                  np.array([0.0065, 0.3 * p.ear_width, 0.24 * p.ear_height]), R)  # fmt: skip
        return implicit.smooth_subtract(disc, bowl, 0.002)

    def hair(self, x: np.ndarray) -> np.ndarray:
        """(N,) the hair volume's field at `x` (N, 3) (it reaches into the head; only its outside shows)."""
        p = self.p
        style = p.hair_style
        cranium = implicit.superellipsoid(x, self.cranium_centre, self.cranium_axes, p.cranium_exponent)
        thickness = {"crop": 0.003, "bob": 0.011, "afro": 0.0, "bun": 0.004, "ponytail": 0.005}[style]
        if style == "afro":
            volume = implicit.superellipsoid(x, self.cranium_centre + np.array([0.0, 0.01, 0.02]),
                                             self.cranium_axes + np.array([0.035, 0.035, 0.03]), 2.3)  # fmt: skip
        else:
            volume = cranium - thickness
        if style == "bob":
            curtain = implicit.capsule(x, np.array([0.0, 0.02, 0.0]), np.array([0.0, 0.03, -0.05]),
                                       p.head_width / 2 + 0.011, p.head_width / 2 + 0.004)  # fmt: skip
            volume = implicit.smooth_union(volume, curtain, 0.01)
        if style == "bun":
            top = self.cranium_centre + np.array([0.0, 0.055, self.cranium_axes[2] - 0.01])
            volume = implicit.smooth_union(volume, implicit.ellipsoid(x, top, np.array([0.032, 0.03, 0.028])), 0.008)
        if style == "ponytail":
            back = self.cranium_centre[1] + self.cranium_axes[1]
            tail = implicit.capsule(x, np.array([0.0, back - 0.01, 0.03]), np.array([0.0, back + 0.025, -0.13]),
                                    0.018, 0.009)  # fmt: skip
            volume = implicit.smooth_union(volume, tail, 0.01)
        region = self._hairline(x)
        return implicit.smooth_intersect(volume, region, 0.002)

    def _hairline(self, x: np.ndarray) -> np.ndarray:
        """(N,) negative where hair grows: above a line that runs round the head (its height by azimuth), clear of
        the face and, for short styles, of the ears."""
        p = self.p
        azimuth = np.degrees(np.abs(np.arctan2(x[:, 0], -(x[:, 1] - 0.01))))
        knots = [0.0, 25.0, 50.0, 75.0, 95.0, 120.0, 150.0, 180.0]
        lines = {
            "crop": [0.062, 0.060, 0.050, 0.032, 0.026, 0.020, -0.02, -0.05],
            "bob": [0.032, 0.034, 0.030, 0.0, -0.07, -0.08, -0.08, -0.08],
            "afro": [0.058, 0.056, 0.045, 0.03, 0.02, 0.0, -0.04, -0.06],
            "bun": [0.064, 0.062, 0.052, 0.034, 0.028, 0.022, -0.02, -0.05],
            "ponytail": [0.060, 0.058, 0.048, 0.032, 0.026, 0.020, -0.02, -0.06],
        }[p.hair_style]
        line = np.interp(azimuth, knots, lines) + 0.04 * (p.crown_z - 0.109)
        region = line - x[:, 2]
        if p.hair_style != "bob":  # the ears stay clear
            for sign in (-1.0, 1.0):
                ear = np.linalg.norm((x - self.ear_root * [sign, 1, 1] - [0, 0.012, 0]) / [1.0, 1.0, 1.1], axis=1)
                region = np.maximum(region, 0.028 - ear)
        return region

    # where the surface is
    def front_y(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N,) y of the base surface seen from the front (-y) at each (x, z) (N,), metres."""
        ys = np.linspace(-0.2, 0.05, 501)
        points = np.stack(np.broadcast_arrays(x[:, None], ys[None, :], z[:, None]), axis=-1).reshape(-1, 3)
        values = self.base(points).reshape(len(x), len(ys))
        return _first_crossing(ys, values)

    def side_x(self, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N,) x of the base surface seen from the +x side at each (y, z) (N,), metres."""
        xs = np.linspace(0.2, 0.0, 401)
        points = np.stack(np.broadcast_arrays(xs[None, :], y[:, None], z[:, None]), axis=-1).reshape(-1, 3)
        return _first_crossing(xs, self.base(points).reshape(len(y), len(xs)))

    def _landmarks(self) -> dict[str, np.ndarray]:
        p = self.p
        lips_front = min(self.lip_upper[1] - 0.004 - p.lip_upper, self.lip_lower[1] - 0.004 - p.lip_lower)
        mouth_y = lips_front + 0.008  # the bottom of the slit between the lips
        ear = self.ear_root + np.array([0.012, 0.45 * p.ear_width, 0.0])
        lobe = self.ear_root + np.array([0.01, 0.35 * p.ear_width, -0.43 * p.ear_height])
        return {
            "right_eye": self.eyes[0] - [0, p.eye_radius, 0],
            "left_eye": self.eyes[1] - [0, p.eye_radius, 0],
            "nasion": self.nasion - [0, 0.0055, 0],
            "nose_tip": self.tip - [0, p.nose_tip_radius, 0],
            "subnasale": self.subnasale.copy(),
            "mouth": np.array([0.0, mouth_y, p.mouth_z]),
            "right_mouth_corner": np.array([-0.9 * p.mouth_half_width, mouth_y + 0.012, p.mouth_z]),
            "left_mouth_corner": np.array([0.9 * p.mouth_half_width, mouth_y + 0.012, p.mouth_z]),
            "chin": self.chin - [0, 0.012, 0],
            "right_cheek": self.cheeks[0] - [0, 0.013, 0],
            "left_cheek": self.cheeks[1] - [0, 0.013, 0],
            "right_ear": ear * [-1, 1, 1],
            "left_ear": ear,
            "right_earlobe": lobe * [-1, 1, 1],
            "left_earlobe": lobe,
        }


def _near(x: np.ndarray, centre: np.ndarray, reach: float, field: implicit.Field) -> np.ndarray:
    """(N,) `field` at the points of `x` (N, 3) within `reach` metres of `centre` (3,); 1 m (far outside) elsewhere."""
    out = np.ones(len(x))
    inside = np.einsum("ij,ij->i", x - centre, x - centre) < reach * reach
    out[inside] = field(x[inside])
    return out


def _near_blend(f: np.ndarray, x: np.ndarray, centre: np.ndarray, reach: float, edit) -> np.ndarray:
    """(N,) field `f` at `x` (N, 3), changed by `edit(points, f) -> f` at the points within `reach` of `centre`."""
    inside = np.einsum("ij,ij->i", x - centre, x - centre) < reach * reach
    out = f.copy()
    out[inside] = edit(x[inside], f[inside])
    return out


def _first_crossing(grid: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(N,) the first position along `grid` (M,) where each row of `values` (N, M) goes from outside to inside,
    linearly interpolated; ValueError when a row never does."""
    inside = values <= 0
    if not inside.any(axis=1).all():
        raise ValueError("faces_b: a feature's ray misses the head (parameters out of range)")
    k = np.argmax(inside, axis=1)
    rows = np.arange(len(k))
    before = np.maximum(k - 1, 0)
    f0, f1 = values[rows, before], values[rows, k]
    t = np.where(f0 != f1, f0 / np.where(f0 != f1, f0 - f1, 1.0), 0.0)
    return grid[before] + t * (grid[k] - grid[before])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# --- separate parts ---------------------------------------------------------------------------------------------------
def _eye(p: FaceBParameters, rng: np.random.Generator, centre: np.ndarray, gaze: np.ndarray) -> TriangleMesh:
    """An eyeball of p.eye_radius about `centre` (3,): an icosphere (10,242 vertices) coloured by angle from `gaze`."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=p.eye_radius)
    local = np.asarray(sphere.vertices)
    polar = np.arccos(np.clip(local @ gaze / p.eye_radius, -1.0, 1.0))
    side = np.cross(gaze, [0.0, 0.0, 1.0])
    around = np.arctan2(local[:, 2], local @ side)
    colors = texture.eye_colors(p, rng, polar, around)
    return TriangleMesh(local + centre, np.asarray(sphere.faces), colors)


def _torus(centre: np.ndarray, major: float, minor: float) -> TriangleMesh:
    """A closed ring about `centre` (3,) in the plane x = centre x (an earring hanging from the lobe), genus 1."""
    ring = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=48, minor_sections=12)
    vertices = np.asarray(ring.vertices)[:, [2, 0, 1]]  # its axis (z) turned to x: a cyclic permutation keeps winding
    return TriangleMesh(vertices + centre, np.asarray(ring.faces))
