"""Observations from a plain image folder (`DIR/<camera>/<frame>.png`): real caliscope frames, synthetic errors."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.from_images import natural_key, observations_from_image_folder
from calibrate.solver import calibrate_rig
from calibrate.targets import board_png
from rig.boards import BoardSpec
from rig.errors import ConfigError
from tests.calibrate.test_detect import EXTRINSIC, caliscope_spec

SPEC = BoardSpec()  # 7x5 apriltag_36h11
# Where the board sheet's corners land in the canvas, as fractions of (width, height): a few perspective views.
QUADS = [
    [(0.10, 0.12), (0.88, 0.08), (0.92, 0.90), (0.06, 0.86)],
    [(0.15, 0.20), (0.80, 0.10), (0.85, 0.80), (0.12, 0.92)],
    [(0.05, 0.05), (0.75, 0.15), (0.70, 0.85), (0.08, 0.95)],
]


def synthetic_view(size: tuple[int, int] = (480, 360), quad: int = 0) -> np.ndarray:
    """(H, W) uint8: the board sheet warped by a homography onto a grey canvas of `size` (width, height)."""
    sheet = board_png(SPEC, dpi=60)
    h, w = sheet.shape
    source = np.float32([(0, 0), (w, 0), (w, h), (0, h)])
    target = np.float32([(x * size[0], y * size[1]) for x, y in QUADS[quad]])
    H = cv2.getPerspectiveTransform(source, target)
    return cv2.warpPerspective(sheet, H, size, flags=cv2.INTER_AREA, borderValue=128)


def write(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def test_natural_sort_and_frames_matched_by_stem(tmp_path: Path) -> None:
    for camera in ("cam_10", "cam_2", "cam_1"):
        for quad, frame in enumerate(("f10", "f2", "f9")):
            write(tmp_path / camera / f"{frame}.png", synthetic_view(quad=quad))
    observations, counts = observations_from_image_folder(tmp_path, SPEC)
    assert observations.views == ("cam_1", "cam_2", "cam_10")
    assert observations.frames == ("f2", "f9", "f10")
    assert counts["images"] == counts["images_with_board"] == 9
    assert counts["cameras"] == {c: {"images": 3, "images_with_board": 3} for c in observations.views}
    assert observations.image_sizes == {c: (480, 360) for c in observations.views}
    assert observations.per_camera_frames() == {c: {0, 1, 2} for c in range(3)}
    # Identical images under the same stem: the same corners in the same frame, whichever camera.
    for f in range(3):
        per_camera = [observations.pixel[(observations.frame == f) & (observations.camera == c)] for c in range(3)]
        assert len(per_camera[0]) >= 20
        for other in per_camera[1:]:
            np.testing.assert_allclose(other, per_camera[0])
    assert sorted(["cam_10", "cam_2", "Cam_1", "cam"], key=natural_key) == ["cam", "Cam_1", "cam_2", "cam_10"]


def test_non_images_are_ignored_and_suffixes_any_case(tmp_path: Path) -> None:
    write(tmp_path / "left" / "a.PNG", synthetic_view(quad=0))
    write(tmp_path / "left" / "b.jpeg", synthetic_view(quad=1))
    write(tmp_path / "right" / "a.JPG", synthetic_view(quad=0))
    write(tmp_path / "right" / "b.png", synthetic_view(quad=1))
    (tmp_path / "left" / "notes.txt").write_text("not an image")
    (tmp_path / "right" / "b.png.bak").write_bytes(b"\x89PNG broken")
    (tmp_path / "README.md").write_text("top-level files are not cameras")
    observations, counts = observations_from_image_folder(tmp_path, SPEC)
    assert observations.views == ("left", "right") and observations.frames == ("a", "b")
    assert counts["images"] == 4 and counts["cameras"]["left"]["images"] == 2


def test_images_without_the_board_are_skipped_and_counted(tmp_path: Path) -> None:
    for camera in ("a", "b"):
        write(tmp_path / camera / "1.png", synthetic_view(quad=0))
        write(tmp_path / camera / "2.png", synthetic_view(quad=1))
    write(tmp_path / "b" / "3.png", np.full((360, 480), 128, np.uint8))
    observations, counts = observations_from_image_folder(tmp_path, SPEC)
    assert counts["images"] == 5 and counts["images_with_board"] == 4
    assert counts["cameras"]["b"] == {"images": 3, "images_with_board": 2}
    assert observations.frames == ("1", "2", "3") and 2 not in observations.frame


def test_mismatched_sizes_within_a_camera(tmp_path: Path) -> None:
    write(tmp_path / "cam_a" / "0.png", synthetic_view((480, 360), 0))
    write(tmp_path / "cam_a" / "1.png", synthetic_view((320, 240), 1))
    write(tmp_path / "cam_b" / "0.png", synthetic_view((320, 240), 0))  # another camera may have another size
    with pytest.raises(ConfigError) as info:
        observations_from_image_folder(tmp_path, SPEC)
    message = str(info.value)
    assert "cam_a" in message and "480x360" in message and "320x240" in message, message


def test_empty_camera_folder(tmp_path: Path) -> None:
    write(tmp_path / "cam_0" / "0.png", synthetic_view())
    (tmp_path / "cam_empty").mkdir()
    (tmp_path / "cam_empty" / "notes.txt").write_text("only a note")
    with pytest.raises(ConfigError, match="cam_empty"):
        observations_from_image_folder(tmp_path, SPEC)
    with pytest.raises(ConfigError, match="no camera sub-directories"):
        observations_from_image_folder(tmp_path / "cam_empty", SPEC)
    with pytest.raises(ConfigError, match="does not exist"):
        observations_from_image_folder(tmp_path / "missing", SPEC)


def test_camera_that_never_sees_the_board(tmp_path: Path) -> None:
    for frame in range(3):
        write(tmp_path / "seeing" / f"{frame}.png", synthetic_view(quad=frame))
    write(tmp_path / "blind" / "0.png", np.full((360, 480), 200, np.uint8))
    with pytest.raises(ConfigError, match="blind"):
        observations_from_image_folder(tmp_path, SPEC)


def test_unreadable_image_names_the_file(tmp_path: Path) -> None:
    write(tmp_path / "cam" / "0.png", synthetic_view())
    (tmp_path / "cam" / "1.png").write_bytes(b"not a png at all")
    with pytest.raises(ConfigError, match=r"1\.png"):
        observations_from_image_folder(tmp_path, SPEC)


def test_wrong_spec_is_the_board_spec_error(tmp_path: Path) -> None:
    write(tmp_path / "cam" / "0.png", synthetic_view())
    with pytest.raises(ConfigError, match="--board"):
        observations_from_image_folder(tmp_path, BoardSpec(dictionary="4x4_1000"))


REAL_STEP = 3  # every 3rd sync index


@pytest.fixture(scope="module")
def real_folder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[int]]]:
    """The caliscope recording's extrinsic videos as `DIR/cam_N/<sync>.png` for every 3rd sync index, and the sync
    indices written per camera."""
    if not (EXTRINSIC / "timestamps.csv").is_file() or not all(
        (EXTRINSIC / f"cam_{n}.mp4").is_file() for n in range(4)
    ):
        pytest.skip(f"real data absent: {EXTRINSIC}/cam_{{0..3}}.mp4 and timestamps.csv")
    with (EXTRINSIC / "timestamps.csv").open() as f:
        rows = list(csv.DictReader(f))
    all_syncs = sorted({int(row["sync_index"]) for row in rows})
    wanted = set(all_syncs[::REAL_STEP])
    folder = tmp_path_factory.mktemp("caliscope-images")
    written: dict[str, list[int]] = {}
    for n in range(4):
        # The k-th frame of cam_N.mp4 is the k-th row with cam_id N in timestamps.csv.
        syncs = [int(row["sync_index"]) for row in rows if row["cam_id"] == str(n)]
        capture = cv2.VideoCapture(str(EXTRINSIC / f"cam_{n}.mp4"))
        written[f"cam_{n}"] = []
        for sync in syncs:
            ok, image = capture.read()
            if not ok:
                break
            if sync in wanted:
                # Grey PNGs encode and decode ~3x faster than colour; cam_0 stays colour to cover BGR files too.
                write(folder / f"cam_{n}" / f"{sync}.png", image if n == 0 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
                written[f"cam_{n}"].append(sync)
        capture.release()
        if not written[f"cam_{n}"]:
            pytest.skip(f"this OpenCV build cannot decode cam_{n}.mp4")
    return folder, written


def test_real_caliscope_folder_calibrates(real_folder: tuple[Path, dict[str, list[int]]]) -> None:
    folder, written = real_folder
    observations, counts = observations_from_image_folder(folder, caliscope_spec())
    assert observations.views == ("cam_0", "cam_1", "cam_2", "cam_3")
    total = sum(len(syncs) for syncs in written.values())
    assert counts["images"] == total
    assert set(counts["cameras"]) == set(written)
    for camera, syncs in written.items():
        assert counts["cameras"][camera]["images"] == len(syncs)
        assert counts["cameras"][camera]["images_with_board"] >= 0.5 * len(syncs), counts
    assert counts["images_with_board"] == sum(c["images_with_board"] for c in counts["cameras"].values())
    assert observations.frames == tuple(str(s) for s in sorted({s for syncs in written.values() for s in syncs}))
    assert observations.image_sizes == {camera: (1280, 720) for camera in written}
    # The same stem is the same frame index in every camera.
    seen = observations.per_camera_frames()
    for c, camera in enumerate(observations.views):
        stems = {observations.frames[f] for f in seen[c]}
        assert stems <= {str(s) for s in written[camera]}
    shared = set.intersection(*seen.values())
    assert len(shared) >= 3, f"only {len(shared)} frames show the board in all four cameras"
    result = calibrate_rig(observations)
    per_camera = {k: round(v, 3) for k, v in result.per_camera_rms_px.items()}
    summary = (
        f"RMS {result.rms_px:.3f} px over {observations.count} corners in {counts['images_with_board']} of "
        f"{counts['images']} images; per camera {per_camera}"
    )
    print(summary)
    assert np.isfinite(result.rms_px) and result.rms_px < 2.0, summary
