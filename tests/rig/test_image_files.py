"""rig.image_files.read_image: the image, or a StorageError naming the file and what is wrong."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.errors import StorageError
from rig.image_files import read_image


def test_reads_colour_grey_and_16_bit(tmp_path: Path) -> None:
    colour = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    cv2.imwrite(str(tmp_path / "c.png"), colour)
    np.testing.assert_array_equal(read_image(tmp_path / "c.png"), colour)
    assert read_image(tmp_path / "c.png", cv2.IMREAD_GRAYSCALE).shape == (4, 5)
    depth = np.full((3, 2), 40000, np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), depth)
    assert read_image(tmp_path / "d.png", cv2.IMREAD_UNCHANGED).dtype == np.uint16


def test_missing_empty_and_broken_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(StorageError, match=r"^photos\.txt:3: image .*gone\.png does not exist; put it back$"):
        read_image(tmp_path / "gone.png", where="photos.txt:3", hint="put it back")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_text("not an image")
    for name in ("empty.png", "text.png"):
        with pytest.raises(StorageError, match=f"{name} could not be decoded"):
            read_image(tmp_path / name)
