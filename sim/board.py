"""Calibration boards as printed textures (ChArUco with AprilTag 36h11 markers by default), on the turntable.

The spec and the board frame are `rig.boards.BoardSpec`'s.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from rig.boards import BoardSpec
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform
from sim.scene import Material, Scene, Surface


@lru_cache(maxsize=8)
def board_texture(spec: BoardSpec, pixels_per_m: float = 6000.0) -> np.ndarray:
    """(H, W, 3) float32 BGR albedo of the printed board including its margin (black 0.04, white 0.9 reflectance)."""
    width_m, height_m = spec.size_m
    size = (round(width_m * pixels_per_m), round(height_m * pixels_per_m))
    image = spec.opencv_board().generateImage(size, marginSize=0, borderBits=1)
    margin_px = round(spec.margin_m * pixels_per_m)
    image = cv2.copyMakeBorder(image, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    if spec.inverted:
        image = 255 - image
    albedo = 0.04 + (0.9 - 0.04) * (image.astype(np.float32) / 255.0)
    return np.repeat(albedo[..., None], 3, axis=2)


def board_mesh(spec: BoardSpec) -> TriangleMesh:
    """The printed sheet as two triangles in the board frame, with uv covering the texture (margin included)."""
    width_m, height_m = spec.size_m
    m = spec.margin_m
    corners = np.array([[-m, -m, 0], [width_m + m, -m, 0], [width_m + m, height_m + m, 0], [-m, height_m + m, 0]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    # Visible side is -z (the viewer looks along +z), so faces wind CCW seen from -z.
    faces = np.array([[0, 2, 1], [0, 3, 2]])
    return TriangleMesh(corners, faces, uv=uv)


def T_table_board_default(spec: BoardSpec) -> Transform:
    """The board standing upright on the table facing the array, centred on the axis at the array's height."""
    width_m, height_m = spec.size_m
    # board x -> table x, board y (down the rows) -> table -z, board z (into the board) -> table +y.
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    return Transform(R, np.array([-width_m / 2, 0.0, height_m / 2]))


def make_board_scene(spec: BoardSpec | None = None, T_table_board: Transform | None = None) -> Scene:
    """The board as a scene on the turntable (the sheet is matte)."""
    spec = spec or BoardSpec()
    pose = T_table_board or T_table_board_default(spec)
    mesh = board_mesh(spec)
    placed = TriangleMesh(pose.apply(mesh.vertices), mesh.faces, uv=mesh.uv)
    surface = Surface("board", placed, Material(texture=board_texture(spec), specular=0.02, shininess=10.0))
    metadata = {"board": spec.to_json(), "T_table_board": pose.as_matrix().tolist()}
    return Scene("board", (surface,), f"ChArUco {spec.squares_x}x{spec.squares_y} {spec.dictionary}", metadata)
