"""The real caliscope recording (four free-running webcams, a hand-held inverted ChArUco board): the joint solve with
the moving-board model meets the issue's 0.5 px (bench/calibration_real.py has the full comparison)."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.caliscope import caliscope_board, caliscope_cameras, caliscope_recording
from calibrate.solver import calibrate_rig
from tests.calibrate.test_detect import DATA, EXTRINSIC


@pytest.fixture(scope="module")
def recording():
    if not all((EXTRINSIC / f"cam_{n}.mp4").is_file() for n in range(4)):
        pytest.skip(f"real data absent: {EXTRINSIC}/cam_{{0..3}}.mp4")
    recording = caliscope_recording(DATA)
    if recording.images_with_board == 0:
        pytest.skip("this OpenCV build cannot decode the caliscope videos")
    return recording


def test_caliscope_project_files_are_read() -> None:
    if not (DATA / "camera_array.toml").is_file():
        pytest.skip(f"real data absent: {DATA}")
    spec = caliscope_board(DATA)
    assert (spec.squares_x, spec.squares_y, spec.dictionary, spec.inverted) == (4, 5, "4x4_1000", True)
    assert spec.square_m == pytest.approx(0.054) and spec.marker_m == pytest.approx(0.054 * 0.75)
    cameras = caliscope_cameras(DATA)
    assert list(cameras) == ["cam_0", "cam_1", "cam_2", "cam_3"]
    assert cameras["cam_1"].K[0, 0] == pytest.approx(760.33, abs=0.01) and cameras["cam_1"].image_size == (1280, 720)


def test_moving_board_model_meets_half_a_pixel_on_the_real_recording(recording) -> None:
    observations = recording.observations
    assert (recording.images, len(observations.frames)) == (228, 57)
    assert recording.images_with_board >= 200
    result = calibrate_rig(observations, reference="cam_0", frame_times_s=recording.frame_times_s)
    summary = f"RMS {result.rms_px:.3f} px, per camera {result.per_camera_rms_px}, {result.time_offset_summary()}"
    print(summary)
    assert result.rms_px <= 0.5, summary  # the target (a plain joint solve of the same corners: 1.09 px)
    assert max(result.per_camera_rms_px.values()) <= 0.5, summary
    assert (~result.inlier).mean() < 0.02, summary  # outliers like mrcal reports on real data (1-1.4 %)
    offsets = result.time_offset_summary()["cameras"]
    assert -150 < offsets["cam_1"]["median_ms"] < -90, summary  # cam_1 exposes ~0.1 s before cam_0
    # Modelling the motion also brings cam_1's focal length to caliscope's own (760 px; the plain solve: 917 px).
    theirs = caliscope_cameras(DATA)
    assert result.cameras["cam_1"].K[0, 0] == pytest.approx(theirs["cam_1"].K[0, 0], rel=0.03)
    baseline = np.linalg.norm(result.cameras["cam_1"].T_cam_rig.t)
    assert baseline == pytest.approx(1.149, rel=0.03)  # caliscope's cam_0-cam_1 distance
