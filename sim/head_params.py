"""The parameters of one synthetic head (`sim.heads.head_parameters(N)` draws subject N's), in a module of their
own so that the head's parts and texture can name the type without importing `sim.heads`."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class HeadParameters:
    """What makes subject N look like N. Lengths in metres, angles in radians, colours BGR in [0, 1].

    Heights (`*_z`) are of the landmarks on the face in the table frame; `nose_*`, `lip_*`, `brow_ridge`,
    `cheekbones`, `cheek_fullness`, `jaw_angle`, `chin_protrusion` are bump heights over the base head;
    `face_width_scale` widens (or narrows) the front of the face by that fraction; `blush`, `freckles` and
    `hair_recession` are amounts in [0, 1]; `texture_seed` seeds the skin, hair and eye noise.
    """

    head_width: float
    head_length: float
    crown_z: float
    forehead_slope: float
    jaw_width: float
    jaw_length: float
    face_width_scale: float
    nasion_z: float
    nose_tip_z: float
    subnasale_z: float
    mouth_z: float
    chin_z: float
    brow_ridge: float
    cheekbones: float
    cheek_fullness: float
    jaw_angle: float
    chin_protrusion: float
    nose_bridge: float
    nose_projection: float
    nose_hump: float
    nose_width: float
    nose_tip_size: float
    lip_upper: float
    lip_lower: float
    mouth_half_width: float
    eye_half_height: float
    eye_setback: float
    canthal_tilt: float
    ear_height: float
    ear_width: float
    ear_protrusion: float
    ear_tilt: float
    neck_radius: float
    neck_tilt: float
    skin_bgr: tuple[float, float, float]
    blush: float
    freckles: float
    hair_style: str  # "bald", "horseshoe", "short", "long"
    hair_bgr: tuple[float, float, float]
    hair_recession: float
    hair_thickness: float
    eyebrow_thickness: float
    eyebrow_arch: float
    iris_bgr: tuple[float, float, float]
    iris_radius: float
    pupil_radius: float
    lip_bgr: tuple[float, float, float]
    beard: str  # "none", "stubble", "beard"
    glasses: bool
    frame_bgr: tuple[float, float, float]
    lens_half_width: float
    lens_half_height: float
    frame_radius: float
    texture_seed: int
