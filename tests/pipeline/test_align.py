"""Aligning two lumigraphs whose views differ: a torus captured at other table angles than a sphere is re-rendered
(ULR colour, proxy depth) at the sphere's cameras and compared with a real capture of the torus at those angles."""

from __future__ import annotations

import numpy as np
import pytest

from capture.plans import sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore
from pipeline.align import ADDED_SUFFIX, align, resample, same_camera
from pipeline.evaluate import masked_psnr
from pipeline.lumigraph import Lumigraph
from pipeline.lumigraph_build import build
from pipeline.ulr import blend_equal
from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh
from sim.rig import build_sim_rig
from tests.conftest import small_config


@pytest.fixture(scope="module")
def lumigraphs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Sphere every 90 deg from 0; torus every 30 deg from 15 (the views to resample); torus every 90 deg from 0
    (the truth at the sphere's views). A 2x3 rig at 320x240, ground-truth proxies."""
    store = CaptureStore(tmp_path_factory.mktemp("align") / "data", durable=False)
    config = small_config(width=320, height=240)
    directories = {}
    try:
        for key, scene, plan in (
            ("sphere", "sphere", sweep_plan(0, 360, 90)),
            ("torus", "torus", sweep_plan(15, 375, 30)),
            ("torus_truth", "torus", sweep_plan(0, 360, 90)),
        ):
            with build_sim_rig(config, scene) as devices:
                directories[key] = Runner(devices, store).run(plan, 4, {"scene": {"name": scene}}).capture_dir
    finally:
        store.close()
    return {key: build(directory) for key, directory in directories.items()}


def psnr(truth, truth_mask, image, mask) -> float:
    return masked_psnr(truth.astype(np.float32) / 255, truth_mask, image.astype(np.float32) / 255, mask)


def test_the_target_is_resampled_at_the_source_views(lumigraphs) -> None:
    views = [f"f{k:03d}_{camera}" for k in range(4) for camera in ("r0c0", "r1c2")]  # 8 of the 24, for speed
    source = lumigraphs["sphere"].lumigraph.subset(views)
    target = lumigraphs["torus"].lumigraph
    truth = lumigraphs["torus_truth"].lumigraph.subset(views)
    truth_masks = [lumigraphs["torus_truth"].masks[lumigraphs["torus_truth"].lumigraph.index(v)] for v in views]
    aligned_source, aligned_target = align(source, target, workers=1)
    assert aligned_source is source and aligned_target.names == source.names
    assert all(a is b for a, b in zip(aligned_target.cameras, source.cameras, strict=True))
    assert aligned_target.proxy is target.proxy
    gains = []
    for index, name in enumerate(source.names):
        assert name == truth.names[index] and same_camera(source.cameras[index], truth.cameras[index])
        image, depth = aligned_target.images[index], aligned_target.depths[index]
        seen = depth > 0
        # depth is the proxy (the true torus) ray cast through the source camera: the capture's own depth there
        both = seen & (truth.depths[index] > 0)
        assert both.sum() > 0.95 * truth_masks[index].sum()
        assert np.abs(depth[both] - truth.depths[index][both]).max() < 1e-3, name
        ulr = psnr(truth.images[index], truth_masks[index], image, seen)
        equal, equal_mask = blend_equal(target, source.cameras[index])
        gains.append(ulr - psnr(truth.images[index], truth_masks[index], equal, equal_mask & seen))
        # 15 deg from the nearest target views, with specular highlights that move: measured 26.5-28.2 dB
        assert ulr > 25.0, (name, ulr)
    # ULR's angular weighting beats weighting every camera that sees the point equally (measured +3.8..+6.3 dB)
    assert min(gains) > 2.0, gains


def test_same_views_are_kept_and_reordered_views_are_not_rendered(lumigraphs) -> None:
    source = lumigraphs["sphere"].lumigraph
    target = lumigraphs["torus_truth"].lumigraph
    first, second = align(source, target, workers=1)
    assert first is source and second is target  # identical views: nothing to do
    reversed_target = target.subset(target.names[::-1])
    _, aligned = align(source, reversed_target, workers=1)
    assert aligned.names == source.names
    assert all(a is b for a, b in zip(aligned.images, target.images, strict=True))  # taken, not re-rendered


def test_add_views_gives_both_the_union(lumigraphs) -> None:
    source = lumigraphs["sphere"].lumigraph.subset(["f000_r0c1", "f001_r0c1"])
    target = lumigraphs["torus"].lumigraph.subset(["f000_r0c1", "f002_r1c1"])
    aligned_source, aligned_target = align(source, target, add_views=True, workers=1)
    expected = ["f000_r0c1", "f001_r0c1", "f000_r0c1" + ADDED_SUFFIX, "f002_r1c1"]
    assert aligned_source.names == aligned_target.names == expected
    for a, b in zip(aligned_source.cameras, aligned_target.cameras, strict=True):
        assert same_camera(a, b)
    assert aligned_target.images[2] is target.images[0]  # the target's own views are kept as captured
    assert (aligned_source.depths[3] > 0).sum() > 1000  # and the sphere rendered where the torus was seen


def test_workers_give_the_same_result(lumigraphs) -> None:
    target = lumigraphs["torus"].lumigraph
    cameras = lumigraphs["sphere"].lumigraph.cameras[:4]
    names = [f"v{i}" for i in range(4)]
    local = resample(target, names, cameras, workers=1)
    pooled = resample(target, names, cameras, workers=2)
    for a, b, c, d in zip(local.images, pooled.images, local.depths, pooled.depths, strict=True):
        assert np.array_equal(a, b) and np.array_equal(c, d)


def test_no_way_to_resample_is_a_config_error(lumigraphs) -> None:
    source = lumigraphs["sphere"].lumigraph
    target = lumigraphs["torus"].lumigraph
    empty = TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    without_proxy = Lumigraph(empty, target.names, target.cameras, target.images, target.depths)
    with pytest.raises(ConfigError, match="no proxy geometry"):
        align(source, without_proxy)
    nothing = Lumigraph(target.proxy, [], [], [], [])
    with pytest.raises(ConfigError, match="no views to render"):
        align(source, nothing)
    with pytest.raises(ConfigError, match="2 view names for 1 cameras"):
        resample(target, ["a", "b"], target.cameras[:1])
