"""Aligning two lumigraphs for the morph (seed 001, section 5: "resampling one of the targets so that the camera
angles and projected views matched"): view i of both must be seen by the same camera K_i.

`resample(lumigraph, names, cameras)` re-renders a lumigraph from other cameras: colour by unstructured lumigraph
rendering (`pipeline.ulr.render`, k nearest cameras), depth ray cast from its proxy. `align(source, target)` keeps
the source's views and resamples the target at them where the views differ; with `add_views=True` the target's own
views are added to both (the source resampled there), so neither loses its sampling of the surface.

Both lumigraphs must be in one frame (two turntable captures each in their table frame; lumigraphs imported from
separate SfM models must be registered first). Per-view rendering is independent and goes through
`pipeline.executor.run_tasks`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.executor import run_tasks
from pipeline.lumigraph import Lumigraph, render_depth
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh

_POSE_TOLERANCE = 1e-9  # relative: cameras equal to this are the same camera (float round trips through JSON)
ADDED_SUFFIX = "_target"  # an added target view whose name the source already uses


@dataclass(eq=False)
class _RenderTask:
    """A picklable lumigraph (no ray caster in it) and the cameras one worker renders."""

    proxy: TriangleMesh
    names: list[str]
    cameras: list[CameraModel]
    images: list[np.ndarray]
    depths: list[np.ndarray]
    targets: list[CameraModel]
    k: int


def resample(
    lumigraph: Lumigraph,
    names: Sequence[str],
    cameras: Sequence[CameraModel],
    *,
    k: int = 4,
    workers: int | None = None,
    scheduler: str | None = None,
) -> Lumigraph:
    """`lumigraph` seen by other cameras (T_cam_rig in its proxy's frame), one view per (name, camera).

    Colour: ULR of the k nearest source cameras, black where no source camera sees the proxy; depth: the proxy ray
    cast through each camera (0 where it misses), kept only where some source camera saw the surface, so depth
    and colour describe the same pixels. workers / scheduler: see `pipeline.executor.run_tasks` (None: one worker
    process per core; 1: this process).
    ConfigError when the lumigraph has no proxy faces or no views, or names and cameras differ in number.
    """
    names, cameras = list(names), list(cameras)
    if len(names) != len(cameras):
        raise ConfigError(f"resample: {len(names)} view names for {len(cameras)} cameras; give one name per camera")
    _check_resamplable(lumigraph, "the lumigraph to resample")
    if lumigraph.depths is None:
        lumigraph = render_depth(lumigraph)
    chunks = _chunks(len(cameras), workers)
    tasks = [
        _RenderTask(
            lumigraph.proxy,
            lumigraph.names,
            lumigraph.cameras,
            lumigraph.images,
            lumigraph.depths,  # type: ignore[arg-type]
            [cameras[i] for i in chunk],
            k,
        )
        for chunk in chunks
    ]
    rendered: list[tuple[np.ndarray, np.ndarray]] = [None] * len(cameras)  # type: ignore[list-item]
    for index, results in run_tasks(_render_task, tasks, scheduler, workers):
        for position, result in zip(chunks[index], results, strict=True):
            rendered[position] = result
    return Lumigraph(
        lumigraph.proxy, names, cameras, [image for image, _ in rendered], [depth for _, depth in rendered]
    )


def align(
    source: Lumigraph,
    target: Lumigraph,
    *,
    add_views: bool = False,
    k: int = 4,
    workers: int | None = None,
    scheduler: str | None = None,
) -> tuple[Lumigraph, Lumigraph]:
    """Both lumigraphs with the same names and cameras, in the source's order, each with depth images.

    Views whose name and camera agree in both are kept as they are; the target is resampled at every other source
    view. add_views: also add the target's views that the source lacks (named as in the target, or with
    ADDED_SUFFIX where the source already uses the name), resampling the source there. ConfigError when the views
    differ and the lumigraph to resample has no proxy faces or no views.
    """
    source = source if source.depths is not None else render_depth(source)
    target = target if target.depths is not None else render_depth(target)
    if _same_views(source, target):
        return source, target
    _check_resamplable(target, "the target lumigraph")
    aligned_target = _merge_views(source, target, k, workers, scheduler)
    if not add_views:
        return source, aligned_target
    extra = [
        i
        for i, (name, camera) in enumerate(zip(target.names, target.cameras, strict=True))
        if not _has_view(source, name, camera)
    ]
    if not extra:
        return source, aligned_target
    _check_resamplable(source, "the source lumigraph")
    used = set(source.names)
    extra_names = [target.names[i] if target.names[i] not in used else target.names[i] + ADDED_SUFFIX for i in extra]
    extra_cameras = [target.cameras[i] for i in extra]
    added_source = resample(source, extra_names, extra_cameras, k=k, workers=workers, scheduler=scheduler)
    added_target = target.subset([target.names[i] for i in extra])
    return (
        _concatenate(source, added_source),
        _concatenate(
            aligned_target,
            Lumigraph(target.proxy, extra_names, extra_cameras, added_target.images, added_target.depths),
        ),
    )


def same_camera(a: CameraModel, b: CameraModel, tolerance: float = _POSE_TOLERANCE) -> bool:
    """Whether two cameras are the same: image size, intrinsics, distortion and pose equal to `tolerance`
    (relative to the larger magnitude; translation relative to the camera's distance from the origin + 1)."""
    if a.image_size != b.image_size:
        return False
    scale_K = max(np.abs(a.K).max(), 1.0)
    scale_t = max(np.linalg.norm(a.T_cam_rig.t), 1.0)
    dist_a, dist_b = np.pad(a.dist, (0, 14 - a.dist.size)), np.pad(b.dist, (0, 14 - b.dist.size))
    return bool(
        np.allclose(a.K, b.K, rtol=0, atol=tolerance * scale_K)
        and np.allclose(dist_a, dist_b, rtol=0, atol=tolerance)
        and np.allclose(a.T_cam_rig.R, b.T_cam_rig.R, rtol=0, atol=tolerance)
        and np.allclose(a.T_cam_rig.t, b.T_cam_rig.t, rtol=0, atol=tolerance * scale_t)
    )


# --- internals ------------------------------------------------------------------------------------------------------
def _render_task(task: _RenderTask) -> list[tuple[np.ndarray, np.ndarray]]:
    from pipeline.ulr import render

    lumigraph = Lumigraph(task.proxy, task.names, task.cameras, task.images, task.depths)
    results = []
    for camera in task.targets:
        image, seen = render(lumigraph, camera, k=task.k)
        depth = lumigraph.caster.render(camera, camera.T_cam_rig).depth
        results.append((image, np.where(seen, depth, 0).astype(np.float32)))
    return results


def _chunks(count: int, workers: int | None) -> list[list[int]]:
    """Camera indices split into one contiguous chunk per worker (a task carries the whole lumigraph, so fewer,
    larger tasks pickle it fewer times)."""
    from pipeline.executor import default_workers

    parts = max(1, min(count, default_workers() if workers is None else max(workers, 1)))
    return [list(chunk) for chunk in np.array_split(np.arange(count), parts) if len(chunk)]


def _check_resamplable(lumigraph: Lumigraph, what: str) -> None:
    if len(lumigraph) == 0:
        raise ConfigError(f"the views differ and {what} has no views to render new ones from; no way to resample")
    if len(lumigraph.proxy.faces) == 0:
        raise ConfigError(
            f"the views differ and {what} has no proxy geometry (0 faces) to render new views with; give it a "
            "proxy mesh (a visual hull, photogrammetry or a mesh file)"
        )


def _has_view(lumigraph: Lumigraph, name: str, camera: CameraModel) -> bool:
    return name in lumigraph.names and same_camera(lumigraph.cameras[lumigraph.index(name)], camera)


def _same_views(source: Lumigraph, target: Lumigraph) -> bool:
    return source.names == target.names and all(
        same_camera(a, b) for a, b in zip(source.cameras, target.cameras, strict=True)
    )


def _merge_views(source: Lumigraph, target: Lumigraph, k: int, workers: int | None, scheduler: str | None) -> Lumigraph:
    """The target at the source's views: its own image and depth where it has the same view, resampled elsewhere."""
    missing = [
        i for i, (n, c) in enumerate(zip(source.names, source.cameras, strict=True)) if not _has_view(target, n, c)
    ]
    rendered = (
        resample(
            target,
            [source.names[i] for i in missing],
            [source.cameras[i] for i in missing],
            k=k,
            workers=workers,
            scheduler=scheduler,
        )
        if missing
        else None
    )
    images, depths = [], []
    position = {index: j for j, index in enumerate(missing)}
    for i, name in enumerate(source.names):
        if i in position:
            images.append(rendered.images[position[i]])  # type: ignore[union-attr]
            depths.append(rendered.depths[position[i]])  # type: ignore[union-attr,index]
        else:
            j = target.index(name)
            images.append(target.images[j])
            depths.append(target.depths[j])  # type: ignore[index]
    return Lumigraph(target.proxy, source.names, source.cameras, images, depths)


def _concatenate(first: Lumigraph, second: Lumigraph) -> Lumigraph:
    """The views of `first` then `second`, with first's proxy."""
    return Lumigraph(
        first.proxy,
        first.names + second.names,
        first.cameras + second.cameras,
        first.images + second.images,
        (first.depths or []) + (second.depths or []),
    )
