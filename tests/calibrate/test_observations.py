"""BoardObservations.from_detections: the one way the three sources (captures, image folders, caliscope videos)
turn detections into observations."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from calibrate.observations import BoardObservations


def detection(ids: list[int]) -> SimpleNamespace:
    return SimpleNamespace(ids=np.array(ids, dtype=np.int32), corners=np.array([[i + 0.5, 2.0 * i] for i in ids]))


def test_detections_are_indexed_by_view_and_frame_name() -> None:
    board = np.zeros((6, 3))
    observations = BoardObservations.from_detections(
        ("a", "b"),
        ("000", "001"),
        {"a": (10, 10), "b": (10, 10)},
        board,
        [("b", "001", detection([1, 4])), ("a", "000", detection([])), ("a", "001", detection([5]))],
    )
    assert observations.count == 3
    assert observations.camera.tolist() == [1, 1, 0] and observations.frame.tolist() == [1, 1, 1]
    assert observations.corner.tolist() == [1, 4, 5] and observations.camera.dtype == np.int64
    np.testing.assert_array_equal(observations.pixel, [[1.5, 2.0], [4.5, 8.0], [5.5, 10.0]])


def test_no_detection_gives_empty_observations() -> None:
    observations = BoardObservations.from_detections(("a",), ("000",), {"a": (4, 4)}, np.zeros((1, 3)), [])
    assert observations.count == 0 and observations.pixel.shape == (0, 2)
