"""The parameters of a morph stage's reconstruction (`pipeline.reconstruct`), shared by its steps: the point cloud
(`pipeline.stage_points`), the cross-view vote (`pipeline.consistency`), screened Poisson (`pipeline.poisson`) and
the mesh repair (`pipeline.mesh_repair`)."""

from __future__ import annotations

from dataclasses import dataclass

from rig.errors import ConfigError

TRIM_MODES = ("components", "faces", "none")


@dataclass(frozen=True)
class ReconstructSettings:
    """Parameters of the stage reconstruction (lengths in the lumigraph's units, metres for captures).

    poisson_depth: octree depth of screened Poisson (8: 256 cells along the 1.3x enlarged bounding box).
    poisson_scale / poisson_samples_per_node / poisson_point_weight / poisson_iterations: MeshLab's `scale`,
        `samplespernode`, `pointweight` (screening weight) and `iters`. The scale is 1.3 rather than MeshLab's 1.1:
        where the views miss a region (the poles of a sphere seen by near-horizontal cameras) Poisson's closing cap
        bulges out, and in a 1.1 box it was cut open; a surface that still leaves the box is solved again in a larger
        one (stats poisson_scale).
    poisson_threads: OpenMP threads for Poisson. 1 by default: on this 2-core VM under load 2 threads took 85 s where
        1 took 10 s (OpenMP busy-waits when the cores are shared); stages run in parallel through the executor.
    voxel_size: merge points closer than this (None: the median pixel footprint of the samples or half a Poisson
        cell, whichever is larger: finer detail is lost in Poisson anyway; 0: no merging).
    edge_threshold / edge_erosion_px: depth-edge rejection in `pipeline.stage_points.point_cloud`.
    outlier_neighbours / outlier_std_ratio: statistical outlier removal (0 neighbours: off).
    smooth_neighbours / smooth_iterations: plane-projection smoothing (0 iterations: off).
    normal_neighbours / normal_smooth_iterations: `compute_normal_for_point_clouds` k and smoothiter.
    two_sided_ratio: a point is seen from both sides when the weaker side's weight is at least this fraction of the
        stronger's; two_sided_offset_cells: how far (Poisson cells) its two copies move apart to either side.
    trim: one of TRIM_MODES; trim_density_drop: the density threshold is the median vertex density minus this
        (PoissonRecon's density is in octree-depth units: about 6.8 on well sampled surface at depth 8, 3.4 on a
        cap closing a hole); min_component_fraction: components with fewer faces than this fraction of the largest
        are dropped in every mode but "none".
    colour_neighbours: points blended for a vertex colour.
    close_radius_cells: the radius (Poisson cells) of a morphological closing of the trimmed closed mesh's solid
        (`pipeline.mesh_repair.close_handles`): tunnels and perforations thinner than about twice it are filled; 0: off.
    consistency_tolerance / consistency_max_share: `consistent_points` in `reconstruct_views` drops a point that, in
        more than this share of the views it projects into (and at least 2), lies in front of what the view saw there
        by more than the tolerance (relative depth) or (consistency_silhouette) where the view saw no surface, more than
        consistency_margin_px pixels outside its surface; 0 share turns it off.
    """

    poisson_depth: int = 8
    poisson_scale: float = 1.3
    poisson_samples_per_node: float = 1.5
    poisson_point_weight: float = 4.0
    poisson_iterations: int = 8
    poisson_threads: int = 1
    voxel_size: float | None = None
    edge_threshold: float = 0.02
    edge_erosion_px: int = 1
    outlier_neighbours: int = 16
    outlier_std_ratio: float = 3.0
    smooth_neighbours: int = 32
    smooth_iterations: int = 2
    normal_neighbours: int = 12
    normal_smooth_iterations: int = 2
    two_sided_ratio: float = 0.25
    two_sided_offset_cells: float = 1.0
    trim: str = "components"
    trim_density_drop: float = 2.0
    min_component_fraction: float = 0.01
    colour_neighbours: int = 4
    close_radius_cells: float = 0.0
    consistency_tolerance: float = 0.01
    consistency_max_share: float = 0.1
    consistency_silhouette: bool = True
    consistency_margin_px: float = 4.0

    @classmethod
    def for_morph(cls, poisson_depth: int = 8, **changes) -> ReconstructSettings:
        """The settings of a morph stage (`pipeline.morph`): the views' 2D morphs are made independently, so their
        surfaces disagree by a few millimetres (several Poisson cells at depth 8) between the correspondences, and
        Poisson fits those layers with handles. More samples per octree node (8: PoissonRecon's advice for noisy
        samples is 15-20) keep its cells coarser where the layers are."""
        settings = {"poisson_samples_per_node": 8.0, "close_radius_cells": 1.5, **changes}
        return cls(poisson_depth=poisson_depth, **settings)

    def __post_init__(self) -> None:
        if self.trim not in TRIM_MODES:
            raise ConfigError(f"reconstruction trim must be one of {', '.join(TRIM_MODES)}, got {self.trim!r}")
        if not 1 <= self.poisson_depth <= 16:
            raise ConfigError(f"poisson_depth must be in 1..16, got {self.poisson_depth}")
