"""Writing a simulated backend's ground truth into a capture's `ground_truth/` folder."""

from __future__ import annotations

import numpy as np

from capture.store import CaptureWriter
from rig.protocols import GroundTruthSource


def mesh_to_ply(vertices: np.ndarray, faces: np.ndarray, colors_bgr: np.ndarray | None) -> bytes:
    """Binary little-endian PLY bytes (what trimesh, MeshLab and Open3D read). Written here rather than through
    trimesh's exporter, whose first call in a process took 190 ms on the capture's serial tail (this: 4 ms).

    vertices: (V, 3) metres (stored as float32); faces: (F, 3) int; colors_bgr: optional (V, 3) float in [0, 1],
    stored as RGB uchar.
    """
    vertices = np.asarray(vertices, dtype="<f4")
    faces = np.asarray(faces, dtype="<i4")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors_bgr is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex_rows = np.empty(len(vertices), dtype=fields)
    vertex_rows["x"], vertex_rows["y"], vertex_rows["z"] = vertices.T
    if colors_bgr is not None:
        rgb = np.clip(np.asarray(colors_bgr)[:, ::-1] * 255 + 0.5, 0, 255).astype(np.uint8)
        vertex_rows["red"], vertex_rows["green"], vertex_rows["blue"] = rgb.T
    face_rows = np.empty(len(faces), dtype=[("count", "u1"), ("corners", "<i4", (3,))])
    face_rows["count"] = 3
    face_rows["corners"] = faces
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    header += [f"property {names[kind]} {name}" for name, kind in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vertex_rows.tobytes() + face_rows.tobytes()


def write_ground_truth(
    writer: CaptureWriter, source: GroundTruthSource, angles: list[float | None], settings: list[dict] | None = None
) -> None:
    """cameras.json (calibration.json schema), the scene mesh in its own frame (no faces for the empty rig), per
    frameset the table pose and (when a device such as the board holder moved the scene) the scene's pose on the
    table."""
    writer.write_json("ground_truth/cameras.json", source.calibration_json())
    mesh = source.scene_mesh()
    writer.write_bytes("ground_truth/scene.ply", mesh_to_ply(mesh.vertices, mesh.faces, mesh.vertex_colors))
    settings = settings or [{} for _ in angles]
    poses = {}
    for index, (angle, setting) in enumerate(zip(angles, settings, strict=True)):
        poses[f"{index:03d}"] = {
            "turntable_deg": angle,
            "T_rig_table": source.T_rig_table(angle or 0.0).as_matrix().tolist(),
            "T_table_scene": source.T_table_scene(setting).as_matrix().tolist(),
            "settings": setting,
        }
    writer.write_json(
        "ground_truth/scene.json",
        {
            **source.scene_info(),
            "mesh": "ground_truth/scene.ply",
            "mesh_faces": len(mesh.faces),  # 0 for the empty rig (a valid PLY with no elements)
            "frame": "scene",
            "framesets": poses,
        },
    )
    writer.manifest["ground_truth"] = {
        "cameras": "ground_truth/cameras.json",
        "scene": "ground_truth/scene.json",
        "mesh": "ground_truth/scene.ply",
    }
