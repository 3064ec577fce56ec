"""The matched person's own correspondence (pipeline.person_views.person_flows) against one known in closed form:
an average that translates between the views, a person whose deviation from it is a shift that changes with the
view (a disparity relative to the average's)."""

from __future__ import annotations

import numpy as np

from pipeline.person_views import person_flows
from pipeline.warp import flow_map

H, W = 40, 56
VIEWS = ["r0c0", "r0c1", "r0c2"]
STEP = np.array([3.0, 0.5], np.float32)  # the average moves by this per column step
BASE = np.array([1.5, -1.0], np.float32)  # the person's deviation at the input's view (c = e_0)
CHANGE = np.array([0.4, 0.0], np.float32)  # ... and its change per column step: a disparity relative to the average


class TranslatingModel:
    """Enough of LightFieldModel for person_flows: the average translates by STEP per column; prototype 0 deviates
    from it by BASE + col * CHANGE, prototype 1 not at all."""

    views = VIEWS

    def view_shape(self, index: int, c: np.ndarray) -> np.ndarray:
        deviation = (BASE + index * CHANGE) * np.float32(c[0])
        return np.broadcast_to(deviation, (H, W, 2)).astype(np.float32)

    def path_flows_to(self, target: str) -> list[np.ndarray]:
        k = VIEWS.index(target)
        return [np.broadcast_to((k - t) * STEP, (H, W, 2)).astype(np.float32) for t in range(len(VIEWS))]


def test_person_flows_follow_the_persons_disparity() -> None:
    model = TranslatingModel()
    index = 1  # the image is the person's view r0c1
    c = np.array([1.0, 0.0], np.float32)
    novel_shape = np.broadcast_to(BASE + index * CHANGE, (H, W, 2)).astype(np.float32)  # measured, exact
    valid = np.ones((H, W), bool)
    inner = (slice(8, H - 8), slice(12, W - 12))
    for weight, expected_change in ((1.0, CHANGE), (0.0, np.zeros(2, np.float32))):
        flows = person_flows(model, index, c, novel_shape, valid, weight)
        for t in range(len(VIEWS)):
            # the person's pixel y of view t: the average's point y - deviation_t, which the image shows at
            # that point + (index - t) STEP + the deviation at the image's view
            deviation_t = BASE + index * CHANGE + (t - index) * expected_change
            expected = (index - t) * STEP + (BASE + index * CHANGE) - deviation_t
            np.testing.assert_allclose(flows[t][inner], np.broadcast_to(expected, flows[t][inner].shape), atol=0.02)
    # with the disparity change, the person's pixels move 0.4 px per column step more than along the average
    along_average = model.path_flows_to(VIEWS[index])
    flows = person_flows(model, index, c, novel_shape, valid, 1.0)
    difference = flow_map(flows[0])[inner] - flow_map(along_average[0])[inner]
    np.testing.assert_allclose(difference, np.broadcast_to(CHANGE, difference.shape), atol=0.02)
