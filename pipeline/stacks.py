"""Reductions over a model's per-view stacks that may be memory maps: the Gram matrix of the prototypes'
deviations (for the PCA) and the sha256 of a view's part of an array (the resume journal's check). Both read the
stack a part at a time and drop a memory map's pages as they go (`pipeline.executor.release_pages`), so neither
the build's workers nor its main process hold a whole view of the model: with 100 subjects at 320x240 one view's
float16 textures are 46 MB and its float32 per-view flows 61 MB.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np

from pipeline.executor import release_pages

HASH_BLOCK_BYTES = 1 << 24  # read (and released) between two drops of a map's pages while hashing


GRAM_CHUNK_BYTES = 1 << 23  # float64 bytes of one chunk of the n prototypes' values


def deviation_gram(stack: np.ndarray, chunk: int | None = None) -> np.ndarray:
    """The (n, n) Gram matrix, in float64, of n prototypes' deviations from their mean (`stack`: (n, ...)), summed
    over chunks of `chunk` values a prototype (default: GRAM_CHUNK_BYTES for all n together): a float64 copy of the
    whole stack was 4x a float16 texture stack's bytes (0.3 GB a view for 100 subjects at 320x240), and a fixed
    65536 values a prototype still grew with n (50 MB for 100)."""
    n = stack.shape[0]
    chunk = chunk or max(256, GRAM_CHUNK_BYTES // (8 * n))
    flat = stack.reshape(n, -1)
    gram = np.zeros((n, n))
    for start in range(0, flat.shape[1], chunk):
        part = np.asarray(flat[:, start : start + chunk], np.float64)
        part -= part.mean(axis=0)
        gram += part @ part.T
        release_pages(stack, flush=False)  # read only
    return gram


def array_sha256(array: np.ndarray) -> str:
    """sha256 of a C-contiguous array's bytes (the same digest as over the whole buffer at once), read along its
    first axis a block at a time."""
    digest = hashlib.sha256()
    if array.ndim == 0 or array.size == 0:
        digest.update(np.ascontiguousarray(array).data)
        return digest.hexdigest()
    rows = max(1, HASH_BLOCK_BYTES // max(1, array[0].nbytes))
    for start in range(0, len(array), rows):
        digest.update(np.ascontiguousarray(array[start : start + rows]).data)
        release_pages(array, flush=False)  # read only
    return digest.hexdigest()


def slot_hashes(arrays: Mapping[str, np.ndarray], index: int) -> dict[str, str]:
    """sha256 of view `index`'s part of every array."""
    return {name: array_sha256(a[index]) for name, a in arrays.items()}


def slots_match(arrays: Mapping[str, np.ndarray], index: int, recorded: Mapping[str, str]) -> bool:
    """Whether view `index`'s parts of `arrays` are the ones the journal recorded (same names, same digests)."""
    return set(recorded) == set(arrays) and slot_hashes(arrays, index) == dict(recorded)
