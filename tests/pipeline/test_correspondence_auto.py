"""Automatic correspondences (pipeline.correspondence_auto) on two sim heads against the ground truth: every
subject's skin is one template mesh deformed, so a point at barycentric (b0, b1, b2) of skin face f on person 20
corresponds to the same barycentric point of face f on person 22."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.correspondence_auto import auto_correspondences
from pipeline.lumigraph import Lumigraph
from pipeline.morph_spec import closest_points, propose_partners
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import look_at
from sim.heads import make_head
from sim.render import SceneRenderer

SIZE = (320, 240)
FOCAL = SIZE[0] / 2 / np.tan(np.radians(30) / 2)  # 597 px: at 0.6 m one pixel spans 1.0 mm


def _cameras() -> list[CameraModel]:
    K = np.array([[FOCAL, 0, (SIZE[0] - 1) / 2], [0, FOCAL, (SIZE[1] - 1) / 2], [0, 0, 1]])
    centre = np.array([0.0, 0.0, -0.03])
    cameras = []
    for azimuth in (-60, -30, 0, 30, 60):
        for elevation in (-15, 15):
            a, e = np.radians(azimuth), np.radians(elevation)
            eye = centre + 0.6 * np.array([np.sin(a) * np.cos(e), -np.cos(a) * np.cos(e), np.sin(e)])
            cameras.append(CameraModel(SIZE, K, np.zeros(5), look_at(eye, centre, np.array([0.0, 0.0, 1.0]))))
    return cameras


def _lumigraph(subject: int, cameras: list[CameraModel]):
    scene = make_head(subject)
    renderer = SceneRenderer(scene)
    images, depths = [], []
    for camera in cameras:
        view = renderer.render(camera, camera.T_cam_rig, np.eye(3))
        images.append(np.clip(view.color * 255 + 0.5, 0, 255).astype(np.uint8))
        depths.append(view.depth)
    skin = next(s.mesh for s in scene.surfaces if s.name == "skin")
    names = [f"v{i}" for i in range(len(cameras))]
    return Lumigraph(scene.combined_mesh(), names, cameras, images, depths), skin


@pytest.fixture(scope="module")
def heads():
    """Persons 20 and 22 (bald, no beard, no glasses: the skin is what the cameras see), ten views each."""
    cameras = _cameras()
    (source, source_skin), (target, target_skin) = _lumigraph(20, cameras), _lumigraph(22, cameras)
    spec = auto_correspondences(source, target, max_pairs=400)
    return source, source_skin, target, target_skin, spec


def _true_partners(source_skin, target_skin, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(true target points (N, 3), on the source skin (N,) bool): the same template barycentric point."""
    closest, distance, face = closest_points(source_skin, points, return_faces=True)
    corners = source_skin.triangles[face]
    e1, e2, d = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], closest - corners[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    b1 = (d22 * (d * e1).sum(1) - d12 * (d * e2).sum(1)) / (d11 * d22 - d12**2)
    b2 = (d11 * (d * e2).sum(1) - d12 * (d * e1).sum(1)) / (d11 * d22 - d12**2)
    target = target_skin.triangles[face]
    truth = (1 - b1 - b2)[:, None] * target[:, 0] + b1[:, None] * target[:, 1] + b2[:, None] * target[:, 2]
    return truth, distance < 1e-3


def test_proposals_against_the_template_ground_truth(heads) -> None:
    source, source_skin, target, target_skin, spec = heads
    origin = np.array(spec.meta["origin"])
    stats = spec.meta["auto"]
    assert 300 <= len(spec) <= 400 and stats["feature"] >= 20
    assert len(origin) == len(spec) == len(spec.meta["support"])
    truth, on_skin = _true_partners(source_skin, target_skin, spec.source_points)
    error = np.linalg.norm(spec.target_points - truth, axis=1)
    sphere, _ = propose_partners(spec.source_points, source.proxy, target.proxy)  # the paper's proposal
    sphere_error = np.linalg.norm(sphere - truth, axis=1)
    feature = (origin == "feature") & on_skin
    assert feature.sum() >= 0.8 * (origin == "feature").sum()  # a bald head: features are on the skin
    # Feature pairs: one pixel spans 1.0 mm at 0.6 m; a SIFT keypoint at its scale (sigma 1.6-3 px in the
    # octaves that match here) is placed to about a pixel, and the features shared by two people (brows, lids,
    # lips, nostrils: placed by the template) differ in extent, which moves the matched point by about as much
    # again: median within 3 px = 3 mm. Measured: 2.0 mm, against 6.1 mm for the bounding-sphere proposal.
    assert np.median(error[feature]) <= 3e-3
    assert np.median(error[feature]) < 0.6 * np.median(sphere_error[feature])
    # Every pair (the coverage samples corrected by nearby features' residuals): better than the paper's
    # proposal for the same points (measured 2.3 against 3.6 mm).
    assert np.median(error[on_skin]) < 0.8 * np.median(sphere_error[on_skin])
    interpolated = (origin == "interpolated") & on_skin
    assert np.median(error[interpolated]) < np.median(sphere_error[interpolated])
    # feature pairs were seen consistently in at least two views
    assert min(s for s, o in zip(spec.meta["support"], origin, strict=True) if o == "feature") >= 2


def test_proposals_spread_over_the_surface(heads) -> None:
    source, _, _, _, spec = heads
    spacing = spec.meta["auto"]["spacing"]
    distance, _ = cKDTree(spec.source_points).query(spec.source_points, 2)
    # thinned and farthest-point sampled at `spacing` (the feature points moved onto the proxy by < 1 mm)
    assert distance[:, 1].min() >= spacing - 2e-3
    _, off_source = closest_points(source.proxy, spec.source_points)
    assert off_source.max() < 1e-6
    back = spec.source_points[:, 1] > 0.05  # behind the ears: no camera sees it, covered by the fill alone
    assert back.sum() > 50


def test_lumigraphs_must_be_aligned(heads) -> None:
    source, _, target, _, _ = heads
    with pytest.raises(ConfigError, match="aligned lumigraphs: 10 source views, 9 target views"):
        auto_correspondences(source, target.subset(target.names[:9]))
    moved = [c.with_pose(c.T_cam_rig) for c in target.cameras]
    K = moved[3].K.copy()
    K[0, 0] *= 1.01
    moved[3] = CameraModel(SIZE, K, moved[3].dist, moved[3].T_cam_rig)
    other = Lumigraph(target.proxy, target.names, moved, target.images, target.depths)
    with pytest.raises(ConfigError, match="view v3 has different cameras"):
        auto_correspondences(source, other)
