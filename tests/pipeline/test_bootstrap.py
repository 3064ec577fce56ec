"""Algorithm 1 on one view (pipeline.bootstrap.bootstrap_view): against prototypes whose correspondence is known,
and streamed through memory maps the way a model build's worker runs it - the same bytes, and a resident set that
stays that of a few prototypes however many the stack holds."""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

import pipeline.bootstrap as bootstrap
from pipeline.bootstrap import PROTOTYPES_RESIDENT, bootstrap_view, coverage_bytes

H, W = 120, 160


def shifted_prototypes(n: int, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n prototypes that show one smooth random pattern on a disc moved by t_i (uniform in +-3 px): (images
    (n, H, W, 3) float32, masks (n, H, W) bool, t (n, 2) px)."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((H * 2, W * 2, 3)).astype(np.float32), (0, 0), 3)
    base = (base - base.min()) / (base.max() - base.min())
    shifts = rng.uniform(-3, 3, (n, 2)).astype(np.float32)
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    images = np.zeros((n, H, W, 3), np.float32)
    masks = np.zeros((n, H, W), bool)
    for i, (dx, dy) in enumerate(shifts):
        # prototype i's pixel x shows the pattern's point x - t_i
        images[i] = cv2.remap(base, x - dx + W / 2, y - dy + H / 2, cv2.INTER_LINEAR)
        masks[i] = (x - dx - W / 2) ** 2 + (y - dy - H / 2) ** 2 < 40**2
    return images, masks, shifts


def test_shapes_are_the_prototypes_offsets_from_the_average() -> None:
    images, masks, shifts = shifted_prototypes(24)
    result = bootstrap_view(images, masks)
    assert result.converged and len(result.changes) <= 3
    # the average sits at the mean offset, so the reference's pixel x is prototype i's x + t_i - mean(t)
    expected = shifts - shifts.mean(axis=0)
    inside = result.reference_mask
    errors = [np.median(np.linalg.norm(result.shapes[i][inside] - expected[i], axis=-1)) for i in range(len(shifts))]
    assert max(errors) < 0.1  # px (measured 0.031)
    # every prototype brought onto the reference is the reference
    core = inside & (result.coverage.min(axis=0) > 0.99)
    assert np.abs(result.textures[:, core] - result.reference[core]).mean() < 0.01


def memmap(path: Path, array: np.ndarray, dtype=None) -> np.memmap:
    out = np.lib.format.open_memmap(path, "w+", dtype or array.dtype, array.shape)
    out[:] = array
    out.flush()
    return out


def test_memory_mapped_stacks_and_model_dtypes_give_the_same_bytes(tmp_path: Path) -> None:
    images, masks, _ = shifted_prototypes(20, seed=5)
    in_memory = bootstrap_view(images, masks)
    n = len(images)
    out = {
        "shapes": np.lib.format.open_memmap(tmp_path / "shapes.npy", "w+", np.float32, (n, H, W, 2)),
        "textures": np.lib.format.open_memmap(tmp_path / "textures.npy", "w+", np.float16, (n, H, W, 3)),
        "coverage": np.lib.format.open_memmap(tmp_path / "coverage.npy", "w+", np.uint8, (n, H, W)),
    }
    mapped = bootstrap_view(memmap(tmp_path / "i.npy", images), memmap(tmp_path / "m.npy", masks), out=out)
    assert mapped.changes == in_memory.changes and mapped.start == in_memory.start
    assert np.array_equal(mapped.reference, in_memory.reference)
    assert np.array_equal(mapped.reference_mask, in_memory.reference_mask)
    assert np.array_equal(np.asarray(out["shapes"]), in_memory.shapes)
    assert np.array_equal(np.asarray(out["textures"]), in_memory.textures.astype(np.float16))
    assert np.array_equal(np.asarray(out["coverage"]), coverage_bytes(in_memory.coverage))
    with pytest.raises(ValueError, match="float32"):
        bootstrap_view(images, masks, out={**out, "shapes": np.zeros((n, H, W, 2), np.float16)})


def _peak_resident_growth_kb(run) -> int:
    """The largest VmRSS above the start (KiB) while `run()` runs, sampled every millisecond."""

    def rss() -> int:
        with open("/proc/self/status") as handle:
            return next(int(line.split()[1]) for line in handle if line.startswith("VmRSS:"))

    start, peak, done = rss(), [0], threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], rss() - start)
            done.wait(0.001)

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        run()
    finally:
        done.set()
        sampler.join()
    return peak[0]


def test_a_streamed_view_keeps_a_few_prototypes_resident(tmp_path: Path, monkeypatch) -> None:
    """A build's worker bootstraps a view from scratch memory maps into the model's files: its resident set grows
    by a few prototypes, not by the stack (a worker of the 100-subject build grew 6.9 MiB per subject when it held
    the stacks in memory). The same run without the page drops shows the measurement sees the stack."""
    n = 64
    images, masks, _ = shifted_prototypes(n, seed=7)

    def prepared(tag: str):
        """The scratch stacks (written, then their pages dropped) and the model's slots to write."""
        out = {
            "shapes": np.lib.format.open_memmap(tmp_path / f"{tag}s.npy", "w+", np.float32, (n, H, W, 2)),
            "textures": np.lib.format.open_memmap(tmp_path / f"{tag}t.npy", "w+", np.float16, (n, H, W, 3)),
            "coverage": np.lib.format.open_memmap(tmp_path / f"{tag}c.npy", "w+", np.uint8, (n, H, W)),
        }
        stack_i, stack_m = memmap(tmp_path / f"{tag}i.npy", images), memmap(tmp_path / f"{tag}m.npy", masks)
        bootstrap.release_pages(stack_i, stack_m)
        return lambda: bootstrap_view(stack_i, stack_m, out=out)

    per_prototype_kb = (H * W * (3 * 4 + 1 + 2 * 4 + 3 * 2 + 1)) // 1024  # images, masks, shapes, textures, coverage
    bootstrap_view(images[:4], masks[:4])  # OpenCV's and numpy's first-use allocations outside the measurement
    streamed = _peak_resident_growth_kb(prepared("a"))
    run = prepared("b")
    monkeypatch.setattr(bootstrap, "release_pages", lambda *arrays, flush=True: None)
    held = _peak_resident_growth_kb(run)
    assert held > 0.8 * n * per_prototype_kb, (held, per_prototype_kb)
    assert streamed < 3 * PROTOTYPES_RESIDENT * per_prototype_kb, (streamed, per_prototype_kb)
