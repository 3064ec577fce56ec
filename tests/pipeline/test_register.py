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
        run_morph(chair, moved, "auto", tmp_path / "none", MorphSettings(stages=2, poisson_depth=6, register="none"))
    document = run_morph(chair, moved, "auto", tmp_path / "auto", MorphSettings(stages=2, poisson_depth=6, workers=1))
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
