"""The average's inter-view correspondence A from the prototypes' own views (pipeline.model.prototype_interview):
against prototypes whose motion between two views is known, and against the flow between the average's views."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.grid_shapes import NEIGHBOURS
from pipeline.model import PrototypeInterviewTask, prototype_interview

H, W = 120, 160


def pattern(seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((H * 2, W * 2)).astype(np.float32), (0, 0), 2.5)
    return (base - base.min()) / (base.max() - base.min())


def shifted(base: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """The pattern moved by (dx, dy) on a disc, on black, as uint8 grey (what the build stores)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    image = cv2.remap(base, x - dx + W / 2, y - dy + H / 2, cv2.INTER_LINEAR)
    disc = (x - dx - W / 2) ** 2 + (y - dy - H / 2) ** 2 < 45**2
    return np.round(image * disc * 255).astype(np.uint8)


def test_a_is_the_prototypes_mean_motion(tmp_path: Path) -> None:
    """Two views side by side; prototype i sits at t_i in the left view and moves by its own disparity d_i to the
    right one. With its shapes S_i = t_i - mean(t) at the left view, A(left -> right) is the mean disparity."""
    rng = np.random.default_rng(5)
    n = 12
    t = rng.uniform(-4, 4, (n, 2)).astype(np.float32)
    d = np.array([-6.0, 0.5], np.float32) + rng.normal(0, 0.4, (n, 2)).astype(np.float32)
    base = pattern()
    greys = np.zeros((2, n, H, W), np.uint8)
    shapes = np.zeros((2, n, H, W, 2), np.float32)
    for i in range(n):
        greys[0, i] = shifted(base, *t[i])
        greys[1, i] = shifted(base, *(t[i] + d[i]))
        shapes[0, i] = t[i] - t.mean(axis=0)
        shapes[1, i] = (t[i] + d[i]) - (t + d).mean(axis=0)
    np.save(tmp_path / "greys.npy", greys)
    np.save(tmp_path / "view_shapes.npy", shapes)
    around = tuple(1 if step == (0, 1) else None for step in NEIGHBOURS)
    view, flows = prototype_interview(PrototypeInterviewTask("r0c0", 0, around, tmp_path, "dis"))
    assert view == "r0c0" and flows.shape == (len(NEIGHBOURS), H, W, 2)
    right = flows[NEIGHBOURS.index((0, 1))]
    y, x = np.mgrid[0:H, 0:W]
    core = (x - W / 2) ** 2 + (y - H / 2) ** 2 < 30**2  # the average's disc, away from its edge
    error = np.linalg.norm(right[core] - d.mean(axis=0), axis=-1)
    assert np.median(error) < 0.1, np.median(error)  # px (measured 0.02)
    others = [k for k, step in enumerate(NEIGHBOURS) if step != (0, 1)]
    assert not flows[others].any()  # no neighbour there: zeros
