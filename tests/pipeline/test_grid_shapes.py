"""Shapes fitted over the camera grid (pipeline.grid_shapes): the path flows chain the neighbour flows, the fit
recovers a deviation that is affine in the grid position from noisy per-view flows, and the consistency measure
reads what it should."""

from __future__ import annotations

import numpy as np

from pipeline.grid_shapes import NEIGHBOURS, fit_anchor, path_flows_from, shape_consistency

ROWS, COLS, H, W = 3, 4, 24, 32
VIEWS = tuple(f"r{r}c{c}" for r in range(ROWS) for c in range(COLS))
SHIFT = np.array([1.5, -0.5], np.float32)  # the average moves by (col * SHIFT[0], row * SHIFT[1]) px between views


def interview_of_shift() -> np.ndarray:
    """Neighbour flows of an average that translates by SHIFT per grid step: (V, 8, H, W, 2)."""
    flows = np.zeros((len(VIEWS), 8, H, W, 2), np.float32)
    for k, (dr, dc) in enumerate(NEIGHBOURS):
        flows[:, k, ..., 0] = dc * SHIFT[0]
        flows[:, k, ..., 1] = dr * SHIFT[1]
    return flows


def test_path_flows_chain_the_neighbours() -> None:
    flows = path_flows_from(interview_of_shift(), VIEWS, "r1c1")
    for view, flow in flows.items():
        r, c = int(view[1]), int(view[3])
        expected = np.array([(c - 1) * SHIFT[0], (r - 1) * SHIFT[1]], np.float32)
        np.testing.assert_allclose(flow[H // 2, W // 2], expected, atol=1e-5)


def affine_shapes(rng: np.random.Generator, noise_px: float) -> np.ndarray:
    """Two prototypes whose deviation at view (r, c) at the average's point p is s(p) + c * g(p) + r * h(p)
    (smooth fields), sampled on each view's grid (the average translates by SHIFT), plus Gaussian noise per view:
    (V, 2, H, W, 2)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    s = np.stack([np.stack([np.sin(x / 7) + 0.5, np.cos(y / 5)], -1), np.stack([0.2 * x / W, -0.3 + 0 * y], -1)])
    g = np.stack([np.stack([0.2 + 0.1 * np.sin(y / 4), 0 * x], -1), np.stack([-0.15 + 0 * x, 0.02 * y / H], -1)])
    h = 0.5 * g[:, ..., ::-1]
    shapes = np.zeros((len(VIEWS), 2, H, W, 2), np.float32)
    for v, view in enumerate(VIEWS):
        r, c = int(view[1]), int(view[3])
        # view (r, c)'s pixel q is the average's point p = q - (c * SHIFT[0], r * SHIFT[1]) of view r0c0
        px, py = x - c * SHIFT[0], y - r * SHIFT[1]
        for i in range(2):
            field = _at(s[i] + c * g[i] + r * h[i], px, py)
            shapes[v, i] = field + rng.normal(0, noise_px, field.shape)
    return shapes


def _at(field: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(field, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_fit_recovers_the_affine_deviation_from_noisy_flows() -> None:
    rng = np.random.default_rng(3)
    noise = 0.8
    shapes = affine_shapes(rng, noise)
    masks = np.ones((len(VIEWS), H, W), bool)
    interview = interview_of_shift()
    anchor = "r1c2"
    # sigma large: every view counts alike, the noise falls by about sqrt(V / 3)
    fitted = fit_anchor(shapes, interview, masks, VIEWS, anchor, sigma=100.0, ridge=0.0)
    index = VIEWS.index(anchor)
    clean = affine_shapes(np.random.default_rng(0), 0.0)
    inner = (slice(None), slice(4, H - 4), slice(6, W - 6))
    error_fit = np.abs(fitted - clean[index])[inner]
    error_raw = np.abs(shapes[index] - clean[index])[inner]
    # per component, the median |error| of the per-view flows is 0.67 noise; the fit's, with s one of three
    # unknowns over 12 views, about 0.67 noise * sqrt(1 / 12 + the grid's leverage) ~ 0.25 noise
    assert np.median(error_raw) > 0.6 * noise
    assert np.median(error_fit) < 0.3 * noise
    # and the views' shapes now agree up to the true change between neighbours (g per column step)
    fitted_all = np.stack([fit_anchor(shapes, interview, masks, VIEWS, v, sigma=100.0, ridge=0.0) for v in VIEWS])
    raw = shape_consistency(shapes, interview, masks, VIEWS)["median_px"]
    fitted_consistency = shape_consistency(fitted_all, interview, masks, VIEWS)["median_px"]
    clean_consistency = shape_consistency(clean, interview, masks, VIEWS)["median_px"]
    assert raw > 0.9 * noise
    assert fitted_consistency < clean_consistency + 0.25 * noise


def test_fit_in_chunks_into_a_memory_mapped_slot_gives_the_same_shapes(tmp_path) -> None:
    """What a build's worker does: the anchor's fit written PROTOTYPE_CHUNK prototypes at a time into the model's
    float16 shapes file, from memory-mapped inputs; the same values as the fit of the whole stack in memory."""
    from pipeline.grid_shapes import PROTOTYPE_CHUNK

    rng = np.random.default_rng(11)
    n = 2 * PROTOTYPE_CHUNK + 5
    shapes = np.concatenate([affine_shapes(rng, 0.5) for _ in range(-(-n // 2))], axis=1)[:, :n]
    masks = np.zeros((len(VIEWS), H, W), bool)
    masks[:, 3:-3, 4:-4] = True  # a silhouette: the fit covers its box, the anchor's own flow the rest
    interview = interview_of_shift()
    fmt = np.lib.format
    mapped = fmt.open_memmap(tmp_path / "view_shapes.npy", "w+", np.float32, shapes.shape)
    mapped[:] = shapes
    out = fmt.open_memmap(tmp_path / "shapes.npy", "w+", np.float16, shapes.shape)
    in_memory = fit_anchor(shapes, interview, masks, VIEWS, "r1c2")
    fit_anchor(mapped, interview, masks, VIEWS, "r1c2", out=out[VIEWS.index("r1c2")])
    assert np.array_equal(np.asarray(out[VIEWS.index("r1c2")]), in_memory.astype(np.float16))
    assert not np.asarray(out[0]).any()  # other anchors' slots untouched
    assert np.array_equal(in_memory[:, 0], shapes[VIEWS.index("r1c2"), :, 0])  # outside the box: the anchor's flow
