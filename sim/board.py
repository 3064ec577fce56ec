"""Calibration boards as printed textures (ChArUco with AprilTag 36h11 markers by default, or Kalibr's AprilGrid), on
the turntable.

The specs and the board frames are `rig.boards.BoardSpec`'s and `rig.boards.AprilGridSpec`'s (Kalibr's frame: y up,
z towards the viewer). The AprilGrid's texture is its printed rectangles (`AprilGridSpec.sheet_black_rects_m`, the ones
`rig calibrate board` prints) with each texel's exact area coverage (`AprilGridSpec.ink_coverage`), so its edges are
where the spec puts them.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from rig.boards import AnyBoard, AprilGridSpec, BoardSpec
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform
from sim.scene import Material, Scene, Surface


@lru_cache(maxsize=8)
def board_texture(spec: AnyBoard, pixels_per_m: float = 6000.0) -> np.ndarray:
    """(H, W, 3) float32 BGR albedo of the printed board including its margin (black 0.04, white 0.9 reflectance)."""
    if isinstance(spec, AprilGridSpec):
        sheet_w, sheet_h = spec.sheet_size_m
        ink = spec.ink_coverage((round(sheet_w * pixels_per_m), round(sheet_h * pixels_per_m)))
        albedo = 0.9 - (0.9 - 0.04) * ink
        return np.repeat(albedo[..., None], 3, axis=2)
    width_m, height_m = spec.size_m
    size = (round(width_m * pixels_per_m), round(height_m * pixels_per_m))
    image = spec.opencv_board().generateImage(size, marginSize=0, borderBits=1)
    margin_px = round(spec.margin_m * pixels_per_m)
    image = cv2.copyMakeBorder(image, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    if spec.inverted:
        image = 255 - image
    albedo = 0.04 + (0.9 - 0.04) * (image.astype(np.float32) / 255.0)
    return np.repeat(albedo[..., None], 3, axis=2)


def board_mesh(spec: AnyBoard) -> TriangleMesh:
    """The printed sheet as two triangles in the board frame, with uv covering the texture (margin included)."""
    if isinstance(spec, AprilGridSpec):
        width_m, height_m = spec.sheet_size_m
        left, bottom = -spec.gap_m - spec.margin_m, -spec.gap_m - spec.margin_m
        # Kalibr's frame has y up: the texture's top row is the sheet's top edge, at the largest board y.
        corners = np.array(
            [
                [left, bottom + height_m, 0],
                [left + width_m, bottom + height_m, 0],
                [left + width_m, bottom, 0],
                [left, bottom, 0],
            ]
        )
    else:
        width_m, height_m = spec.size_m
        m = spec.margin_m
        corners = np.array([[-m, -m, 0], [width_m + m, -m, 0], [width_m + m, height_m + m, 0], [-m, height_m + m, 0]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    # ChArUco: the visible side is -z (the viewer looks along +z), and the faces wind CCW seen from -z. AprilGrid: the
    # visible side is +z, and the same faces of its corners (turned by 180 deg about x) wind CCW seen from +z.
    faces = np.array([[0, 2, 1], [0, 3, 2]])
    return TriangleMesh(corners, faces, uv=uv)


def board_centre_m(spec: AnyBoard) -> np.ndarray:
    """(3,) the centre of the printed pattern in the board frame, metres."""
    width_m, height_m = spec.size_m
    if isinstance(spec, AprilGridSpec):
        return np.array([width_m / 2 - spec.gap_m, height_m / 2 - spec.gap_m, 0.0])
    return np.array([width_m / 2, height_m / 2, 0.0])


def T_table_board_default(spec: AnyBoard) -> Transform:
    """The board standing upright on the table facing the array, centred on the axis at the array's height."""
    if isinstance(spec, AprilGridSpec):
        # board x -> table x, board y (up the rows) -> table +z, board z (towards the viewer) -> table -y.
        R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    else:
        # board x -> table x, board y (down the rows) -> table -z, board z (into the board) -> table +y.
        R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    return Transform(R, -R @ board_centre_m(spec))


def make_board_scene(spec: AnyBoard | None = None, T_table_board: Transform | None = None) -> Scene:
    """The board as a scene on the turntable (the sheet is matte)."""
    spec = spec or BoardSpec()
    pose = T_table_board or T_table_board_default(spec)
    mesh = board_mesh(spec)
    placed = TriangleMesh(pose.apply(mesh.vertices), mesh.faces, uv=mesh.uv)
    surface = Surface("board", placed, Material(texture=board_texture(spec), specular=0.02, shininess=10.0))
    metadata = {"board": spec.to_json(), "T_table_board": pose.as_matrix().tolist()}
    if isinstance(spec, AprilGridSpec):
        description = f"AprilGrid {spec.tag_cols}x{spec.tag_rows} tags of {spec.tag_size_m * 1000:g} mm"
    else:
        description = f"ChArUco {spec.squares_x}x{spec.squares_y} {spec.dictionary}"
    return Scene("board", (surface,), description, metadata)
