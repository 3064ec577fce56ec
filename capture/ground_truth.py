"""Writing a simulated backend's ground truth into a capture's `ground_truth/` folder."""

from __future__ import annotations

import io

import numpy as np

from capture.store import CaptureWriter
from rig.protocols import GroundTruthSource


def mesh_to_ply(vertices: np.ndarray, faces: np.ndarray, colors_bgr: np.ndarray | None) -> bytes:
    """Binary little-endian PLY bytes. vertices (V, 3) metres, faces (F, 3), colors_bgr (V, 3) float in [0, 1]."""
    import trimesh

    rgb = None if colors_bgr is None else np.clip(np.asarray(colors_bgr)[:, ::-1] * 255 + 0.5, 0, 255).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=rgb, process=False)
    buffer = io.BytesIO()
    mesh.export(buffer, file_type="ply", encoding="binary")
    return buffer.getvalue()


def write_ground_truth(writer: CaptureWriter, source: GroundTruthSource, angles: list[float | None]) -> None:
    """cameras.json (calibration.json schema), the scene mesh in the table frame, the table pose per frameset."""
    writer.write_json("ground_truth/cameras.json", source.calibration_json())
    mesh = source.scene_mesh()
    writer.write_bytes("ground_truth/scene.ply", mesh_to_ply(mesh.vertices, mesh.faces, mesh.vertex_colors))
    poses = {
        f"{index:03d}": {
            "turntable_deg": angle,
            "T_rig_table": source.T_rig_table(angle or 0.0).as_matrix().tolist(),
        }
        for index, angle in enumerate(angles)
    }
    writer.write_json(
        "ground_truth/scene.json",
        {**source.scene_info(), "mesh": "ground_truth/scene.ply", "frame": "table", "framesets": poses},
    )
    writer.manifest["ground_truth"] = {
        "cameras": "ground_truth/cameras.json",
        "scene": "ground_truth/scene.json",
        "mesh": "ground_truth/scene.ply",
    }
