"""The quadric saddle fit (calibrate.saddle) on X-junctions whose corner is known exactly, and where it must refuse."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.saddle import refine_saddles

SIZE = 48
SAMPLES = 1024  # area coverage from 1024 samples a pixel, spread by the R2 sequence (no axis-aligned steps)


def _r2_offsets(count: int) -> np.ndarray:
    """(count, 2) offsets in [-0.5, 0.5)^2: Roberts' R2 low-discrepancy sequence (a regular grid of n x n samples
    would put an axis-aligned edge on steps of 1/n px)."""
    g = 1.32471795724474602596  # the plastic number
    k = np.arange(1, count + 1)[:, None]
    return np.mod(0.5 + k * np.array([1 / g, 1 / g**2]), 1.0) - 0.5


def junction(corner: tuple[float, float], angles_deg: tuple[float, float], contrast: float = 200.0) -> np.ndarray:
    """(SIZE, SIZE) float image of an X-junction: two straight edges through `corner` (x, y; pixel centres at
    integers) at the given angles, dark and light quadrants alternating, each pixel its area average (what a sensor
    integrates), to about 1/1000 of a pixel's area."""
    offsets = _r2_offsets(SAMPLES)
    ys, xs = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    xs = xs[..., None] + offsets[None, None, :, 0] - corner[0]
    ys = ys[..., None] + offsets[None, None, :, 1] - corner[1]
    sides = [np.sign(-np.sin(angle) * xs + np.cos(angle) * ys) for angle in np.radians(angles_deg)]
    light = (sides[0] * sides[1]) > 0
    return 28.0 + contrast * light.mean(axis=2)


def as_uint8(image: np.ndarray, noise: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(image + rng.normal(0.0, noise, image.shape)), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("angles", [(0.0, 90.0), (20.0, 95.0), (-30.0, 40.0), (10.0, 145.0)])
def test_the_fit_finds_the_junction_within_three_hundredths_of_a_pixel(angles: tuple[float, float]) -> None:
    """Noise-free junctions at 12 sub-pixel positions, edges orthogonal or sheared as a tilted board shows them,
    from a start 1 px off, h = 3 (what the default board gets at 640x480). Measured at worst 0.009 / 0.020 / 0.008 /
    0.016 px (h 2: up to 0.025; h 4: up to 0.018; the same with float images, so not the 8-bit rounding): what is
    left is the sampling's phase, which the pixel grid breaks the junction's point symmetry by."""
    rng = np.random.default_rng(3)
    truth = 23.0 + rng.uniform(-0.5, 0.5, (12, 2))
    for corner in truth:
        gray = as_uint8(junction(tuple(corner), angles), 0.0, 0)
        start = corner + np.array([0.7, -0.7])
        refined, ok = refine_saddles(gray, start[None], np.array([3]))
        assert ok[0], (corner, angles)
        assert np.linalg.norm(refined[0] - corner) < 0.03, (corner, refined[0], angles)


def test_with_read_noise_the_error_is_a_few_hundredths_and_unbiased() -> None:
    """Read noise 3 grey levels on a contrast of 200, 200 junctions: RMS under 0.03 px, mean offset under 0.01 px
    (measured 0.017 and 0.0005)."""
    rng = np.random.default_rng(5)
    errors = []
    for k in range(200):
        corner = 23.0 + rng.uniform(-0.5, 0.5, 2)
        angle = rng.uniform(0, 180)
        gray = as_uint8(junction(tuple(corner), (angle, angle + rng.uniform(50, 130))), 3.0, k)
        refined, ok = refine_saddles(gray, np.round(corner)[None], np.array([3]))
        assert ok[0]
        errors.append(refined[0] - corner)
    errors = np.array(errors)
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    assert rms < 0.03, rms
    assert np.abs(errors.mean(axis=0)).max() < 0.01, errors.mean(axis=0)


def test_an_edge_a_flat_patch_or_a_far_start_is_refused_and_left_where_it_was() -> None:
    """A straight edge and a flat patch have no saddle; a junction 3 px from the start is beyond the shift allowed:
    each comes back unchanged with ok False, beside a good corner that is refined in the same call."""
    edge = np.where(np.arange(SIZE)[None, :] < 24.3, 30, 220).repeat(SIZE, axis=0).astype(np.uint8)
    flat = np.full((SIZE, SIZE), 128, np.uint8)
    good = as_uint8(junction((23.3, 22.8), (0.0, 90.0)), 0.0, 0)
    for image, start in ((edge, (24.0, 24.0)), (flat, (24.0, 24.0)), (good, (26.3, 22.8))):
        canvas = np.concatenate([image, good], axis=1)
        starts = np.array([start, (SIZE + 23.0, 23.0)])
        refined, ok = refine_saddles(canvas, starts, np.array([3, 3]))
        assert ok.tolist() == [False, True]
        np.testing.assert_array_equal(refined[0], starts[0])
        assert np.linalg.norm(refined[1] - (SIZE + 23.3, 22.8)) < 0.01


def test_no_corners_and_window_sizes_are_clipped() -> None:
    """Half-sizes 0 and 50 are fitted as 1 and MAX_SADDLE_HALF_PX (6): a window of 50 would leave this 48 px image
    and be refused."""
    gray = as_uint8(junction((23.0, 23.0), (0.0, 90.0)), 0.0, 0)
    refined, ok = refine_saddles(gray, np.zeros((0, 2)), np.zeros(0, int))
    assert refined.shape == (0, 2) and ok.shape == (0,)
    refined, ok = refine_saddles(gray, np.array([[23.4, 23.4], [22.6, 23.4]]), np.array([0, 50]))
    assert ok.all() and np.abs(refined - 23.0).max() < 0.01


def test_a_window_that_leaves_the_image_is_refused() -> None:
    """A junction 2.3 px from the border: with h = 3 the window and its taps reach outside, where clamped samples
    bias the fit (this one came back 0.04 px off when they were clamped), so it is refused; 6 px in, with h = 1, the
    same junction is refined."""
    near = as_uint8(junction((2.3, 23.0), (0.0, 90.0)), 0.0, 0)
    refined, ok = refine_saddles(near, np.array([[2.0, 23.0]]), np.array([3]))
    assert not ok[0] and refined[0].tolist() == [2.0, 23.0]
    inside = as_uint8(junction((6.3, 23.0), (0.0, 90.0)), 0.0, 0)
    refined, ok = refine_saddles(inside, np.array([[6.0, 23.0]]), np.array([1]))
    assert ok[0] and np.linalg.norm(refined[0] - (6.3, 23.0)) < 0.03


def test_the_last_step_is_kept_when_the_iterations_run_out(monkeypatch: pytest.MonkeyPatch) -> None:
    """With one iteration a corner started 1 px off has not settled (its step is over the 0.002 px tolerance), yet
    the step is a saddle's and within the shift: it is kept, nearer the junction than the start."""
    import calibrate.saddle as saddle

    monkeypatch.setattr(saddle, "SADDLE_ITERATIONS", 1)
    gray = as_uint8(junction((23.3, 22.8), (20.0, 95.0)), 0.0, 0)
    start = np.array([[24.0, 22.1]])
    refined, ok = saddle.refine_saddles(gray, start, np.array([3]))
    assert ok[0]
    assert np.linalg.norm(refined[0] - (23.3, 22.8)) < 0.5 * np.linalg.norm(start[0] - (23.3, 22.8))
