"""Registering two lumigraphs reconstructed in unrelated frames (pipeline.register): a sim chair's lumigraph moved
by a known similarity is carried back onto the original, the frame check tells the two cases apart, and a morph of
the moved lumigraph without registration stops with the cause named."""

from __future__ import annotations

import numpy as np
import pytest

from capture.plans import sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore
from pipeline.lumigraph_build import build
from pipeline.register import Similarity, in_one_frame, proxy_frame, register, transform_lumigraph
from rig.geometry.transforms import rotation_about_axis
from sim.rig import build_sim_rig
from tests.conftest import small_config

# an SfM model's frame: another scale (its units are arbitrary), turned about a tilted axis, far from the origin
MOVE = Similarity(
    3.7,
    rotation_about_axis(np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]), np.radians(127.0)),
    np.array([4.0, -2.5, 9.0]),
)


@pytest.fixture(scope="module")
def chair(tmp_path_factory: pytest.TempPathFactory):
    """The sim chair every 60 deg on a 2x3 rig at 160x120, its ground-truth proxy."""
    store = CaptureStore(tmp_path_factory.mktemp("register") / "data", durable=False)
    try:
        with build_sim_rig(small_config(width=160, height=120), "chair") as devices:
            directory = Runner(devices, store).run(sweep_plan(0, 360, 60), 4, {"scene": {"name": "chair"}}).capture_dir
    finally:
        store.close()
    return build(directory).lumigraph


def test_a_moved_lumigraph_is_carried_back_onto_the_original(chair) -> None:
    moved = transform_lumigraph(chair, MOVE)
    # the move keeps every image: each camera sees the moved proxy where it saw the original
    for before, after in zip(chair.cameras[:3], moved.cameras[:3], strict=True):
        points = chair.proxy.vertices[::97]
        a, _ = before.project(points)
        b, _ = after.project(MOVE.apply(points))
        np.testing.assert_allclose(a, b, atol=1e-6)
    same, figures = in_one_frame(chair, moved)
    assert not same and figures["size_ratio"] > 3, figures
    assert in_one_frame(chair, chair)[0]

    found = register(chair, moved)
    back = found.similarity.apply(moved.proxy.vertices)
    _, radius = proxy_frame(chair.proxy)
    error = np.linalg.norm(back - chair.proxy.vertices, axis=1)
    print(f"registration: RMS residual {found.rms:.4f} of the radius, vertex error max {error.max() / radius:.4f}")
    assert found.rms < 0.01
    assert error.max() < 0.01 * radius, error.max() / radius
    assert abs(found.similarity.scale * MOVE.scale - 1) < 0.002
    registered = transform_lumigraph(moved, found.similarity)
    assert in_one_frame(chair, registered)[0]
    for before, after in zip(chair.cameras, registered.cameras, strict=True):
        np.testing.assert_allclose(after.center_rig, before.center_rig, atol=0.01 * radius)


def test_a_morph_of_unregistered_lumigraphs_names_the_cause_and_registers_by_default(chair, tmp_path) -> None:
    """`rig morph` of a lumigraph and another in an unrelated frame: with --register none it stops before any
    morphing, saying the two are not in one frame and naming --register auto (it used to fail at stage 1 with
    "almost no surface ... (check them, or use --correspondences auto)" though auto was used); by default the
    target is registered, recorded in morph.json, and the morph's first stage is the source."""
    from pipeline.mesh_metrics import chamfer
    from pipeline.morph import MorphSettings, run_morph
    from rig.errors import ConfigError

    moved = transform_lumigraph(chair, MOVE)
    with pytest.raises(ConfigError, match=r"not in one frame.*--register auto"):
        run_morph(chair, moved, "auto", tmp_path / "none", MorphSettings(stages=2, volume_cells=96, register="none"))
    document = run_morph(chair, moved, "auto", tmp_path / "auto", MorphSettings(stages=2, volume_cells=96, workers=1))
    registration = document["registration"]
    assert registration["registered"] and not registration["in_one_frame"]
    assert abs(registration["scale"] * MOVE.scale - 1) < 0.002
    from pipeline.lumigraph import load

    first = load(tmp_path / "auto" / "stages" / "00").proxy
    _, radius = proxy_frame(chair.proxy)
    distance = chamfer(first, chair.proxy)["mean"]
    print(f"stage 0 against the source proxy: Chamfer {distance / radius:.4f} of the radius")
    assert distance < 0.05 * radius


def test_pairs_that_cannot_give_a_frame_are_refused() -> None:
    from pipeline.morph_spec import MorphSpec
    from pipeline.register import start_from_pairs
    from rig.errors import ConfigError

    line = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    with pytest.raises(ConfigError, match="at least 3 pairs not on one line"):
        start_from_pairs(MorphSpec(line, line, ["pair"] * 3, {"path": "pairs.json"}))
    points = np.random.default_rng(0).normal(size=(5, 3))
    found = start_from_pairs(MorphSpec(MOVE.apply(points), points, ["pair"] * 5))
    np.testing.assert_allclose(found.apply(points), MOVE.apply(points), atol=1e-9)


def _box_lumigraph(chair, half: float = 0.06):
    """A lumigraph whose proxy is a closed box standing on the table (a real cube's proxy, flat faces), seen by the
    chair's cameras (images are not used by the registration)."""
    from pipeline.lumigraph import Lumigraph

    return Lumigraph(trimesh_box(2 * half, lift=half), chair.names, chair.cameras, chair.images, None)


def test_another_object_is_registered_upright_at_its_size(chair) -> None:
    """A chair in an unrelated frame registered onto a box (two different objects, as a bunny onto the real cube):
    it keeps the box's size and stays upright. Before, the free turn tipped it 12.4 degrees to fit the box a little
    better (the bunny lay on its side on the cube). The other failure of two different objects, ICP on the
    target's distances alone shrinking the bunny onto one face of the real cube's proxy (scale -9e-17, "RMS"
    8e-17), needs those two proxies: `bench/real_morph.py` reproduces it; a chair onto a box did not shrink."""
    from pipeline.register import SAME_SHAPE_RMS, camera_up

    box = _box_lumigraph(chair)
    moved = transform_lumigraph(chair, MOVE)
    found = register(box, moved)
    _, radius_box = proxy_frame(box.proxy)
    _, radius_chair = proxy_frame(chair.proxy)
    expected = radius_box / radius_chair / MOVE.scale  # the scale that gives the chair the box's RMS radius
    ratio = found.similarity.scale / expected
    registered = transform_lumigraph(moved, found.similarity)
    tilt = np.degrees(np.arccos(np.clip(camera_up(registered) @ camera_up(box), -1, 1)))
    print(
        f"box <- chair: scale {ratio:.3f} of the radii's ratio, RMS {found.rms:.3f} of the radius, tilt {tilt:.2f} deg"
    )
    assert 0.7 < ratio < 1.4, ratio
    assert found.rms > SAME_SHAPE_RMS  # two shapes: the fit says so
    assert tilt < 1.0, tilt
    centre_box, _ = proxy_frame(box.proxy)
    centre, _ = proxy_frame(registered.proxy)
    # two shapes' centres need not meet (the chair's back): 0.43 of the box's radius measured; at the box, not beside it
    assert np.linalg.norm(centre - centre_box) < radius_box


def test_the_up_of_photos_taken_from_one_side_looking_down_is_level() -> None:
    """Cameras on a 60-degree arc on one side, looking down at 45 degrees: their mean image-up leans 45 degrees
    towards them; the direction perpendicular to their image-right axes is the true up."""
    from pipeline.lumigraph import Lumigraph
    from pipeline.register import camera_up
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import Transform

    cameras = []
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    for azimuth in np.radians(np.linspace(-30, 30, 7)):
        centre = 2.0 * np.array([np.sin(azimuth), -np.cos(azimuth), 1.0]) / np.sqrt(2)  # 45 deg above the object
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])  # rows: the camera's x, y, z in the world
        cameras.append(CameraModel((640, 480), K, np.zeros(5), Transform(R, -R @ centre)))
    box = trimesh_box()
    lumigraph = Lumigraph(box, [f"v{k}" for k in range(7)], cameras, [np.zeros((480, 640, 3), np.uint8)] * 7, None)
    mean_up = -np.mean([c.T_cam_rig.R[1] for c in cameras], axis=0)
    mean_up /= np.linalg.norm(mean_up)
    assert np.degrees(np.arccos(mean_up[2])) > 40  # what the mean alone gives
    up = camera_up(lumigraph)
    assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 0.01, up


def trimesh_box(size: float = 0.1, lift: float = 0.0):
    """A closed cube `size` across as a TriangleMesh, centred `lift` above the origin."""
    import trimesh

    from rig.geometry.mesh import TriangleMesh

    box = trimesh.creation.box(extents=(size, size, size))
    box.apply_translation((0.0, 0.0, lift))
    return TriangleMesh(box.vertices, box.faces)


def test_a_registered_target_still_unseen_names_what_to_check(chair) -> None:
    """When the target is registered and still (almost) unseen by the source's cameras, the error gives the
    registration's figures and what to check (proxies that hold a whole tabletop scene), not only "outside"."""
    from pipeline.lumigraph import Lumigraph
    from pipeline.morph import _check_target_seen
    from rig.errors import ConfigError

    empty = Lumigraph(chair.proxy, chair.names, chair.cameras, chair.images, [np.zeros_like(d) for d in chair.depths])
    registration = {"in_one_frame": False, "registered": True, "scale": 0.0211, "rms_share_of_radius": 0.30}
    with pytest.raises(
        ConfigError, match=r"registered \(scale 0\.0211, residual 0\.3 .*objects alone.*rig lumigraph crop.*FILE"
    ):
        _check_target_seen(empty, registration)
    _check_target_seen(chair, registration)  # seen: no error
