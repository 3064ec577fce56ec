"""The on-disk capture store (DESIGN.md "On disk"): layout, manifest, lossless frames, atomic writes, failures."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import capture.store as store_module
from capture.store import (
    DEPTH_SCALE_M,
    CaptureStore,
    CaptureWriter,
    LocalSink,
    depth_from_png,
    depth_to_png,
    encode_png,
    read_manifest,
    verify_capture,
)
from rig.errors import CaptureExists, DiskFull, StorageError
from rig.types import CameraId, Frame, grid_ids

CAPTURE_ID_RE = re.compile(r"^\d{8}T\d{6}-[0-9a-f]{6}$")
HEIGHT, WIDTH = 12, 16


# --- helpers ------------------------------------------------------------------------------------------------------
def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def on_disk(writer: CaptureWriter) -> dict:
    return json.loads((writer.directory / "manifest.json").read_text())


def random_image(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)


def make_frame(camera: CameraId, rng: np.random.Generator, **fields: object) -> Frame:
    return Frame(camera, random_image(rng), timestamp_ns=int(rng.integers(1, 2**62)), sequence=7, **fields)


def temp_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.rglob("*") if p.name.endswith(".tmp"))


class RecordingSink(LocalSink):
    """A LocalSink that remembers, in order, every path written and the manifest content at each write."""

    def __init__(self) -> None:
        self.writes: list[tuple[str, dict | None]] = []
        self._lock = threading.Lock()

    def write(self, path: Path, data: bytes, durable: bool) -> None:
        super().write(path, data, durable)
        with self._lock:
            self.writes.append((path.name, json.loads(data) if path.name == "manifest.json" else None))


class FullDiskSink(LocalSink):
    """Writes normally until `armed`, then fails every write (or only non-manifest writes) with ENOSPC."""

    def __init__(self, manifest_too: bool) -> None:
        self.armed = False
        self.manifest_too = manifest_too

    def write(self, path: Path, data: bytes, durable: bool) -> None:
        if self.armed and (self.manifest_too or path.name != "manifest.json"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        super().write(path, data, durable)


@pytest.fixture
def store(data_root: Path) -> CaptureStore:
    result = CaptureStore(data_root, durable=False)
    yield result
    result.close()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240612)


# --- layout and the incomplete manifest -----------------------------------------------------------------------------
def test_begin_creates_subject_capture_dir_with_incomplete_manifest_first(data_root: Path) -> None:
    sink = RecordingSink()
    store = CaptureStore(data_root, sink=sink, durable=False)
    writer = store.begin(12, "lightfield", "sim", {"calibration_id": "cal-7", "note": "hello"})

    capture_id = writer.manifest["capture_id"]
    assert CAPTURE_ID_RE.match(capture_id), capture_id
    assert writer.directory == data_root / "subjects" / "0012" / "captures" / capture_id
    assert writer.directory.is_dir()
    # The very first file written is the manifest, and it says incomplete.
    assert len(sink.writes) == 1 and sink.writes[0][0] == "manifest.json"
    assert sorted(p.name for p in writer.directory.iterdir()) == ["manifest.json"]
    manifest = on_disk(writer)
    assert manifest["complete"] is False and manifest["status"] == "in_progress"
    assert manifest["finished"] is None and manifest["error"] is None
    assert manifest["subject"] == 12 and manifest["capture_id"] == capture_id
    assert manifest["backend"] == "sim" and manifest["kind"] == "lightfield"
    assert manifest["calibration_id"] == "cal-7" and manifest["note"] == "hello"
    assert manifest["framesets"] == [] and manifest["depth_scale_m"] == DEPTH_SCALE_M
    assert manifest["software"]["name"] == "rig" and manifest["software"]["version"]
    assert re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z$", manifest["created"])
    # The catalog knows about it at once, as in progress.
    row = store.catalog.capture(capture_id)
    assert row["status"] == "in_progress" and row["complete"] == 0
    assert row["path"] == f"subjects/0012/captures/{capture_id}" and row["subject"] == 12
    store.close()


def test_begin_without_subject_is_a_calibration_capture(store: CaptureStore, data_root: Path) -> None:
    writer = store.begin(None, "calibration", "sim", {})
    assert writer.directory == data_root / "calibration-captures" / writer.manifest["capture_id"]
    assert on_disk(writer)["subject"] is None and on_disk(writer)["complete"] is False
    assert not (data_root / "subjects").exists()
    assert store.catalog.capture(writer.manifest["capture_id"])["subject"] is None


def test_a_background_capture_goes_to_background_captures(store: CaptureStore, data_root: Path) -> None:
    writer = store.begin(None, "background", "sim", {})
    assert writer.directory == data_root / "background-captures" / writer.manifest["capture_id"]
    assert on_disk(writer)["kind"] == "background" and on_disk(writer)["subject"] is None
    row = store.catalog.capture(writer.manifest["capture_id"])
    assert row["kind"] == "background" and row["path"] == f"background-captures/{writer.manifest['capture_id']}"
    assert store.find(writer.manifest["capture_id"]) == writer.directory
    with pytest.raises(StorageError, match="empty rig; it has no subject"):
        store.begin(3, "background", "sim", {})


def test_latest_background_is_the_newest_complete_one(store: CaptureStore, data_root: Path) -> None:
    assert store.latest_background() is None
    older = store.begin(None, "background", "sim", {})
    older.finish()
    time.sleep(0.002)  # captures are ordered by their start time (milliseconds)
    newer = store.begin(None, "background", "sim", {})
    newer.finish()
    time.sleep(0.002)
    store.begin(None, "background", "sim", {})  # newest, but still in progress
    store.begin(5, "lightfield", "sim", {}).finish()
    store.begin(None, "calibration", "sim", {}).finish()
    assert store.latest_background() == newer.directory
    manifest = on_disk(newer)  # the manifest on disk has the last word over the catalog
    (newer.directory / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    assert store.latest_background() == older.directory
    shutil.rmtree(older.directory)  # gone from disk, still in the catalog
    assert store.latest_background() is None


def test_begin_does_not_mutate_the_callers_info(store: CaptureStore) -> None:
    info = {"calibration_id": "cal-7", "note": "x"}
    first = store.begin(1, "lightfield", "sim", info)
    second = store.begin(1, "lightfield", "sim", info)
    assert first.manifest["calibration_id"] == "cal-7"
    assert second.manifest["calibration_id"] == "cal-7"
    assert info == {"calibration_id": "cal-7", "note": "x"}


# --- frames ---------------------------------------------------------------------------------------------------------
def test_add_frame_writes_lossless_png_with_matching_sha256(store: CaptureStore, rng: np.random.Generator) -> None:
    writer = store.begin(12, "lightfield", "sim", {})
    frame = make_frame(CameraId(0, 0), rng, metadata={"exposure_us": 1000, "turntable_deg": 5.0})
    entry = writer.add_frame(0, None, frame)

    path = writer.directory / "frames" / "000" / "r0c0.png"
    assert entry["path"] == "frames/000/r0c0.png" and path.is_file()
    decoded = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.dtype == np.uint8 and decoded.shape == frame.image.shape
    np.testing.assert_array_equal(decoded, frame.image)
    assert entry["sha256"] == sha256_of(path) and entry["bytes"] == path.stat().st_size
    assert entry["timestamp_ns"] == frame.timestamp_ns and entry["sequence"] == 7
    assert entry["exposure_us"] == 1000 and "turntable_deg" not in entry  # the angle lives on the frameset
    assert writer.bytes_written == path.stat().st_size

    manifest = writer.finish()
    assert manifest["framesets"] == [{"index": 0, "turntable_deg": None, "views": {"r0c0": entry}}]
    assert on_disk(writer)["framesets"][0]["views"]["r0c0"]["sha256"] == sha256_of(path)
    assert verify_capture(writer.directory) == []


def test_frame_indices_and_views_name_the_files(store: CaptureStore, rng: np.random.Generator) -> None:
    writer = store.begin(3, "sweep", "sim", {})
    writer.add_frame(0, 0.0, make_frame(CameraId(1, 2), rng))
    writer.add_frame(11, 110.0, make_frame(CameraId(5, 7), rng))
    writer.add_frame(11, 110.0, make_frame(CameraId(0, 3), rng))
    manifest = writer.finish()
    assert (writer.directory / "frames/000/r1c2.png").is_file()
    assert (writer.directory / "frames/011/r5c7.png").is_file()
    assert [(f["index"], f["turntable_deg"]) for f in manifest["framesets"]] == [(0, 0.0), (11, 110.0)]
    assert list(manifest["framesets"][1]["views"]) == ["r0c3", "r5c7"]  # row-major order regardless of arrival


def test_encoded_frames_are_stored_byte_identical(store: CaptureStore, rng: np.random.Generator) -> None:
    ok, buffer = cv2.imencode(".jpg", random_image(rng), [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    received = buffer.tobytes()
    writer = store.begin(12, "lightfield", "sim", {})
    entry = writer.add_frame(0, None, Frame(CameraId(2, 3), None, 123, encoded=received, encoding="jpg"))

    path = writer.directory / "frames/000/r2c3.jpg"
    assert entry["path"] == "frames/000/r2c3.jpg"
    assert path.read_bytes() == received
    assert not (writer.directory / "frames/000/r2c3.png").exists()
    assert entry["sha256"] == hashlib.sha256(received).hexdigest() == sha256_of(path)


def test_depth_is_written_and_round_trips_within_half_a_step(store: CaptureStore, rng: np.random.Generator) -> None:
    depth = rng.uniform(0.25, 6.5, size=(HEIGHT, WIDTH)).astype(np.float32)
    depth[0, :4] = 0.0
    depth[1, :4] = np.nan
    writer = store.begin(12, "lightfield", "sim", {})
    entry = writer.add_frame(0, None, make_frame(CameraId(0, 1), rng, depth=depth))

    path = writer.directory / "frames/000/r0c1.depth.png"
    assert entry["depth"] == {"path": "frames/000/r0c1.depth.png", "sha256": sha256_of(path)}
    stored = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16 and stored.shape == depth.shape
    metres = depth_from_png(stored)
    assert metres.dtype == np.float32
    valid = np.isfinite(depth) & (depth > 0)
    # Quantisation to DEPTH_SCALE_M steps loses at most half a step (plus float32 rounding, ~1 ulp at 6.5 m).
    assert np.max(np.abs(metres[valid] - depth[valid])) <= DEPTH_SCALE_M / 2 + 1e-6
    assert np.all(stored[~valid] == 0)  # no surface stays "no surface"
    assert on_disk(writer)["depth_scale_m"] == DEPTH_SCALE_M
    writer.finish()
    assert verify_capture(writer.directory) == []


def test_depth_png_conversion_limits() -> None:
    # 0 and NaN mean "no surface"; negatives clip to 0 and beyond 65535 steps (6.5535 m) clips to the top.
    depth = np.array([[0.0, np.nan, -1.0, 1e-4, 0.12344, 0.12346, 6.5535, 9.0]], dtype=np.float32)
    values = depth_to_png(depth)
    assert values.dtype == np.uint16
    assert values.tolist() == [[0, 0, 0, 1, 1234, 1235, 65535, 65535]]
    np.testing.assert_allclose(
        depth_from_png(np.array([[1, 10000, 65535]], np.uint16)), [[1e-4, 1.0, 6.5535]], rtol=1e-6
    )


def test_encode_png_is_lossless_for_every_supported_kind(rng: np.random.Generator) -> None:
    images = {
        "color": random_image(rng),
        "smooth": rng.integers(0, 65536, size=(HEIGHT, WIDTH), dtype=np.uint16),
    }
    images["mask"] = (rng.random((HEIGHT, WIDTH)) > 0.5).astype(np.uint8) * 255
    for name, image in images.items():
        content = "color" if name == "color" else "smooth"
        decoded = cv2.imdecode(np.frombuffer(encode_png(image, content), np.uint8), cv2.IMREAD_UNCHANGED)
        assert decoded.dtype == image.dtype, name
        np.testing.assert_array_equal(decoded, image)


def test_ground_truth_masks_and_depth_are_listed_with_sha256(store: CaptureStore, rng: np.random.Generator) -> None:
    mask = rng.random((HEIGHT, WIDTH)) > 0.4
    depth = np.where(mask, rng.uniform(0.5, 2.0, size=(HEIGHT, WIDTH)), 0.0).astype(np.float32)
    writer = store.begin(12, "lightfield", "sim", {})
    writer.add_frame(2, 20.0, make_frame(CameraId(1, 1), rng, truth={"mask": mask, "depth": depth}))
    writer.write_json("ground_truth/cameras.json", {"cameras": {}})
    writer.write_json("notes.json", {"not": "truth"})
    manifest = writer.finish()

    files = manifest["ground_truth"]["files"]
    assert set(files) == {
        "ground_truth/masks/002/r1c1.png",
        "ground_truth/depth/002/r1c1.png",
        "ground_truth/cameras.json",
    }
    for relative, digest in files.items():
        assert digest == sha256_of(writer.directory / relative), relative
    assert on_disk(writer)["ground_truth"]["files"] == files
    stored_mask = cv2.imread(str(writer.directory / "ground_truth/masks/002/r1c1.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(stored_mask, mask.astype(np.uint8) * 255)
    stored_depth = depth_from_png(
        cv2.imread(str(writer.directory / "ground_truth/depth/002/r1c1.png"), cv2.IMREAD_UNCHANGED)
    )
    assert np.max(np.abs(stored_depth - depth)) <= DEPTH_SCALE_M / 2 + 1e-6
    assert verify_capture(writer.directory) == []


# --- ending a capture -----------------------------------------------------------------------------------------------
def test_finish_marks_complete_and_the_manifest_is_written_last(data_root: Path, rng: np.random.Generator) -> None:
    sink = RecordingSink()
    store = CaptureStore(data_root, sink=sink, durable=True)
    writer = store.begin(12, "lightfield", "sim", {})
    writer.add_frame(0, None, make_frame(CameraId(0, 0), rng, depth=np.ones((HEIGHT, WIDTH), np.float32)))
    assert on_disk(writer)["complete"] is False  # frames alone do not make it complete
    manifest = writer.finish()

    assert manifest["complete"] is True and manifest["status"] == "complete" and manifest["error"] is None
    assert manifest["finished"] is not None and manifest["finished"] >= manifest["created"]
    assert on_disk(writer) == manifest
    names = [name for name, _ in sink.writes]
    assert names[0] == "manifest.json" and names[-1] == "manifest.json"
    assert [content["complete"] for name, content in sink.writes if name == "manifest.json"] == [False, True]
    row = store.catalog.capture(manifest["capture_id"])
    assert row["complete"] == 1 and row["status"] == "complete"
    assert row["finished"] == manifest["finished"] and row["framesets"] == 1 and row["views"] == 1
    assert temp_files(data_root) == []
    store.close()


def test_fail_keeps_files_and_says_incomplete_with_the_error(store: CaptureStore, rng: np.random.Generator) -> None:
    writer = store.begin(12, "lightfield", "sim", {})
    writer.add_frame(0, None, make_frame(CameraId(0, 0), rng))
    manifest = writer.fail("aborted", "stopped by the operator")

    assert (writer.directory / "frames/000/r0c0.png").is_file()
    assert manifest is not None
    for seen in (manifest, on_disk(writer)):
        assert seen["complete"] is False and seen["status"] == "aborted"
        assert seen["error"] == "stopped by the operator" and seen["finished"] is not None
        assert list(seen["framesets"][0]["views"]) == ["r0c0"]
    row = store.catalog.capture(manifest["capture_id"])
    assert row["complete"] == 0 and row["status"] == "aborted" and row["error"] == "stopped by the operator"
    assert verify_capture(writer.directory) == []


# --- never overwrite ------------------------------------------------------------------------------------------------
def test_captures_never_share_a_directory(store: CaptureStore) -> None:
    writers = [store.begin(12, "lightfield", "sim", {}) for _ in range(20)]
    assert len({w.directory for w in writers}) == 20
    assert len({w.manifest["capture_id"] for w in writers}) == 20
    assert len(store.catalog.captures(subject=12)) == 20


def test_a_colliding_capture_id_raises_capture_exists_and_overwrites_nothing(
    store: CaptureStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(store_module, "now_iso", lambda: "2030-01-02T03:04:05.678Z")
    monkeypatch.setattr(secrets, "token_hex", lambda n=32: "ab" * n)
    first = store.begin(12, "lightfield", "sim", {"note": "first"})
    assert first.manifest["capture_id"] == "20300102T030405-ababab"
    first.write_bytes("marker.bin", b"keep me")
    before = (first.directory / "manifest.json").read_bytes()

    with pytest.raises(CaptureExists, match="already exists") as caught:
        store.begin(12, "lightfield", "sim", {"note": "second"})
    assert str(first.directory) in str(caught.value)
    assert isinstance(caught.value, FileExistsError) and isinstance(caught.value, StorageError)
    assert (first.directory / "manifest.json").read_bytes() == before
    assert (first.directory / "marker.bin").read_bytes() == b"keep me"
    assert store.catalog.capture("20300102T030405-ababab")["status"] == "in_progress"


def test_a_pre_existing_directory_is_never_reused(
    store: CaptureStore, monkeypatch: pytest.MonkeyPatch, data_root: Path
) -> None:
    monkeypatch.setattr(store_module, "now_iso", lambda: "2030-01-02T03:04:05.678Z")
    monkeypatch.setattr(secrets, "token_hex", lambda n=32: "cd" * n)
    squatter = data_root / "calibration-captures" / "20300102T030405-cdcdcd"
    squatter.mkdir(parents=True)
    (squatter / "manifest.json").write_text('{"mine": true}')
    with pytest.raises(CaptureExists):
        store.begin(None, "calibration", "sim", {})
    assert json.loads((squatter / "manifest.json").read_text()) == {"mine": True}
    assert store.catalog.captures() == []


# --- concurrency ----------------------------------------------------------------------------------------------------
def test_add_frame_is_thread_safe(store: CaptureStore) -> None:
    writer = store.begin(12, "lightfield", "sim", {})
    views = grid_ids(6, 8)
    images = {view: random_image(np.random.default_rng(view.row * 8 + view.col)) for view in views}
    barrier = threading.Barrier(8)
    errors: list[BaseException] = []

    def work(thread: int) -> None:
        try:
            barrier.wait(timeout=5)
            for view in views[thread::8]:
                writer.add_frame(0, 0.0, Frame(view, images[view], timestamp_ns=1000 + thread))
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=10)
    assert errors == []
    manifest = writer.finish()

    assert len(manifest["framesets"]) == 1
    listed = manifest["framesets"][0]["views"]
    assert list(listed) == [str(v) for v in views]  # all 48, in row-major order
    total = 0
    for view in views:
        path = writer.directory / listed[str(view)]["path"]
        np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), images[view])
        total += path.stat().st_size
    assert writer.bytes_written == total
    assert verify_capture(writer.directory) == []
    assert store.catalog.capture(manifest["capture_id"])["views"] == 48


# --- verifying and reading ------------------------------------------------------------------------------------------
def test_verify_capture_finds_a_corrupted_and_a_missing_file(store: CaptureStore, rng: np.random.Generator) -> None:
    writer = store.begin(12, "lightfield", "sim", {})
    for view in grid_ids(1, 3):
        writer.add_frame(0, None, make_frame(view, rng))
    writer.finish()
    assert verify_capture(writer.directory) == []

    corrupted = writer.directory / "frames/000/r0c1.png"
    data = bytearray(corrupted.read_bytes())
    data[len(data) // 2] ^= 0x01
    corrupted.write_bytes(bytes(data))
    (writer.directory / "frames/000/r0c2.png").unlink()

    assert verify_capture(writer.directory) == ["frames/000/r0c1.png: sha256 mismatch", "frames/000/r0c2.png: missing"]


def test_read_manifest_on_a_non_capture_directory_names_the_path(tmp_path: Path) -> None:
    with pytest.raises(StorageError) as caught:
        read_manifest(tmp_path)
    assert str(tmp_path / "manifest.json") in str(caught.value) and "not a capture directory" in str(caught.value)
    with pytest.raises(StorageError):
        verify_capture(tmp_path)


def test_read_manifest_on_truncated_json_names_the_path(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text('{"capture_id": "x", "comp')
    with pytest.raises(StorageError, match=re.escape(str(tmp_path / "manifest.json"))):
        read_manifest(tmp_path)


def test_read_manifest_on_binary_garbage_raises_storage_error(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_bytes(b"\xff\xfe\x00{garbage")
    with pytest.raises(StorageError, match=re.escape(str(tmp_path / "manifest.json"))):
        read_manifest(tmp_path)


def test_find_locates_a_capture_with_and_without_the_catalog(store: CaptureStore, data_root: Path) -> None:
    writer = store.begin(4, "lightfield", "sim", {})
    capture_id = writer.manifest["capture_id"]
    assert store.find(capture_id) == writer.directory
    background = store.begin(None, "background", "sim", {})
    store.close()
    (data_root / "catalog.sqlite").unlink()
    for suffix in ("-wal", "-shm"):
        (data_root / f"catalog.sqlite{suffix}").unlink(missing_ok=True)
    fresh = CaptureStore(data_root, durable=False)
    assert fresh.find(capture_id) == writer.directory  # found on disk when the index lacks it
    assert fresh.find(background.manifest["capture_id"]) == background.directory
    with pytest.raises(StorageError, match="'nope' is not a capture id"):
        fresh.find("nope")
    with pytest.raises(StorageError, match="'20991231T000000-abcdef'"):  # well formed, but no such capture
        fresh.find("20991231T000000-abcdef")
    with pytest.raises(StorageError, match="not a capture id"):  # never used as a glob pattern
        fresh.find("*")
    fresh.close()


# --- bad data roots -------------------------------------------------------------------------------------------------
def test_a_data_root_that_is_a_file_is_refused(tmp_path: Path) -> None:
    not_a_dir = tmp_path / "rig-data"
    not_a_dir.write_text("oops")
    with pytest.raises(StorageError, match=re.escape(str(not_a_dir))):
        CaptureStore(not_a_dir)
    assert not_a_dir.read_text() == "oops"


@pytest.mark.parametrize("below", ["sub", "sub/deeper"])
def test_a_data_root_under_a_file_is_refused(tmp_path: Path, below: str) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StorageError, match=re.escape(str(blocker / below))):
        CaptureStore(blocker / below)


def test_a_read_only_data_root_is_refused(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        pytest.skip("running as root: root ignores directory permissions, so a read-only directory is writable")
    read_only = tmp_path / "ro"
    read_only.mkdir()
    read_only.chmod(0o555)
    try:
        with pytest.raises(StorageError, match=re.escape(str(read_only))):
            CaptureStore(read_only)
        with pytest.raises(StorageError, match=re.escape(str(read_only / "sub"))):
            CaptureStore(read_only / "sub")
    finally:
        read_only.chmod(0o755)


def test_an_unwritable_data_root_is_refused_even_as_root(data_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data_root.mkdir()
    monkeypatch.setattr(store_module.os, "access", lambda path, mode: False)
    with pytest.raises(StorageError, match=re.escape(str(data_root)) + ".*not writable"):
        CaptureStore(data_root)


@pytest.mark.parametrize("code", [errno.EACCES, errno.EROFS])
def test_permission_errors_while_writing_say_what_to_do(data_root: Path, code: int) -> None:
    class DenyingSink(LocalSink):
        armed = False

        def write(self, path: Path, data: bytes, durable: bool) -> None:
            if self.armed:
                raise OSError(code, os.strerror(code), str(path))
            super().write(path, data, durable)

    sink = DenyingSink()
    store = CaptureStore(data_root, sink=sink, durable=False)
    writer = store.begin(1, "lightfield", "sim", {})
    sink.armed = True
    with pytest.raises(StorageError, match="writable --data") as caught:
        writer.add_frame(0, None, make_frame(CameraId(0, 0), np.random.default_rng(1)))
    assert not isinstance(caught.value, DiskFull)
    assert str(writer.directory / "frames/000/r0c0.png") in str(caught.value)
    store.close()


@pytest.mark.parametrize("manifest_too", [False, True], ids=["frames-fail", "everything-fails"])
def test_a_full_disk_raises_disk_full_and_the_capture_stays_incomplete(data_root: Path, manifest_too: bool) -> None:
    sink = FullDiskSink(manifest_too)
    store = CaptureStore(data_root, sink=sink, durable=False)
    writer = store.begin(12, "lightfield", "sim", {})
    writer.add_frame(0, None, make_frame(CameraId(0, 0), np.random.default_rng(2)))
    sink.armed = True

    with pytest.raises(DiskFull) as caught:
        writer.add_frame(0, None, make_frame(CameraId(0, 1), np.random.default_rng(3)))
    message = str(caught.value)
    assert f"the data root {data_root}" in message
    assert "kept" in message and "incomplete" in message
    assert isinstance(caught.value, OSError)
    assert on_disk(writer)["complete"] is False

    ended = writer.fail("failed", message)
    manifest = on_disk(writer)
    assert manifest["complete"] is False
    assert (writer.directory / "frames/000/r0c0.png").is_file()  # what was written is kept
    if manifest_too:
        assert ended is None and manifest["status"] == "in_progress"  # the earlier incomplete manifest stays
    else:
        assert ended is not None and manifest["status"] == "failed" and manifest["error"] == message
    row = store.catalog.capture(writer.manifest["capture_id"])
    assert row["status"] == "failed" and row["complete"] == 0 and row["error"] == message
    assert temp_files(data_root) == []
    store.close()


def test_disk_full_while_finishing_leaves_the_capture_incomplete(data_root: Path) -> None:
    sink = FullDiskSink(manifest_too=True)
    store = CaptureStore(data_root, sink=sink, durable=False)
    writer = store.begin(12, "lightfield", "sim", {})
    sink.armed = True
    with pytest.raises(DiskFull, match="incomplete"):
        writer.finish()
    assert on_disk(writer)["complete"] is False
    store.close()


def test_check_space(store: CaptureStore, data_root: Path) -> None:
    store.check_space(0)
    with pytest.raises(DiskFull, match=re.escape(str(data_root))):
        store.check_space(10**18)  # an exabyte


# --- LocalSink ------------------------------------------------------------------------------------------------------
def test_local_sink_writes_and_replaces_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(store_module.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    sink = LocalSink()
    target = tmp_path / "a.bin"
    sink.write(target, b"one", durable=False)
    assert synced == []
    sink.write(target, b"two-two", durable=True)
    assert len(synced) == 1
    assert target.read_bytes() == b"two-two"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_local_sink_leaves_no_temp_file_when_the_directory_is_missing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        LocalSink().write(tmp_path / "missing" / "a.bin", b"data", durable=True)
    assert list(tmp_path.iterdir()) == []


def test_local_sink_leaves_no_temp_file_when_writing_fails_midway(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    with pytest.raises(TypeError):
        LocalSink().write(target, "not bytes", durable=False)  # type: ignore[arg-type]
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]
    assert target.read_bytes() == b"old"


def test_local_sink_leaves_no_temp_file_when_the_rename_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    seen: list[Path] = []

    def failing_replace(source: str | Path, destination: str | Path) -> None:
        seen.append(Path(source))
        assert Path(source).read_bytes() == b"new"  # the data went to the temp name first
        raise OSError(errno.EIO, "rename failed")

    monkeypatch.setattr(store_module.os, "replace", failing_replace)
    with pytest.raises(OSError, match="rename failed"):
        LocalSink().write(target, b"new", durable=True)
    monkeypatch.undo()
    assert len(seen) == 1 and seen[0].parent == tmp_path and seen[0].name.startswith(".a.bin.")
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"] and target.read_bytes() == b"old"
