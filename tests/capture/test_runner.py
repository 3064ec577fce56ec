"""The runner on the simulated rig: complete captures, sweeps, retries, failures, abort, a full disk."""

from __future__ import annotations

import json
import threading
import time

import cv2
import numpy as np
import pytest

from capture.plans import background_plan, light_field_plan, sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore, LocalSink, read_manifest, verify_capture
from rig.errors import CameraErrors, CaptureAborted, DiskFull, StorageError, TurntableAlarm
from sim.faults import QuotaSink
from sim.rig import build_sim_rig
from tests.conftest import small_config


def run(config, data_root, plan=None, scene="sphere", sink=None, **runner_options):
    events = []
    store = CaptureStore(data_root, sink=sink)
    with build_sim_rig(config, scene) as devices:
        runner = Runner(devices, store, on_event=events.append, **runner_options)
        result = runner.run(plan or light_field_plan(), 12, {"scene": {"name": scene}})
    return result, events, store


def test_background_capture_of_the_empty_rig(config, data_root) -> None:
    """Background plates: the subject capture's layout under background-captures/, ground truth with no surface."""
    store = CaptureStore(data_root)
    with build_sim_rig(config, "empty") as devices:
        result = Runner(devices, store).run(background_plan(), None, {"scene": {"name": "empty"}})
    manifest = read_manifest(result.capture_dir)
    assert result.capture_dir.parent == data_root / "background-captures"
    assert manifest["kind"] == "background" and manifest["complete"] and manifest["subject"] is None
    assert sorted(manifest["framesets"][0]["views"]) == sorted(str(v) for v in config.views)
    assert verify_capture(result.capture_dir) == []
    masks = sorted((result.capture_dir / "ground_truth/masks/000").glob("*.png"))
    assert len(masks) == len(config.views)
    assert all(not cv2.imread(str(path), cv2.IMREAD_UNCHANGED).any() for path in masks)
    scene = json.loads((result.capture_dir / "ground_truth/scene.json").read_text())
    assert scene["name"] == "empty" and scene["mesh_faces"] == 0
    assert store.latest_background() == result.capture_dir
    assert store.catalog.capture(result.capture_id)["kind"] == "background"
    with build_sim_rig(config, "empty") as devices, pytest.raises(StorageError, match="no subject"):
        Runner(devices, store).run(background_plan(), 12)
    swept = background_plan((0.0, 90.0, 45.0))
    assert swept.kind == "background" and swept.angles() == [0.0, 45.0] and swept.needs_turntable
    store.close()


def test_light_field_capture_is_complete_with_checksums_and_ground_truth(config, data_root) -> None:
    result, events, store = run(config, data_root)
    manifest = read_manifest(result.capture_dir)
    assert manifest["complete"] is True and manifest["status"] == "complete"
    assert result.capture_dir.parent == data_root / "subjects" / "0012" / "captures"
    (frameset,) = manifest["framesets"]
    assert sorted(frameset["views"]) == sorted(str(v) for v in config.views)
    for required in (
        "subject",
        "capture_id",
        "backend",
        "created",
        "complete",
        "calibration_id",
        "camera_settings",
        "software",
        "framesets",
    ):
        assert required in manifest
    assert set(manifest["camera_settings"]) == set(frameset["views"])
    assert verify_capture(result.capture_dir) == []
    cameras = json.loads((result.capture_dir / "ground_truth/cameras.json").read_text())
    assert set(cameras["cameras"]) == set(frameset["views"])
    assert {"K", "dist", "R_cam_rig", "t_cam_rig", "image_size"} <= set(cameras["cameras"]["r0c0"])
    mask = cv2.imread(str(result.capture_dir / "ground_truth/masks/000/r0c0.png"), cv2.IMREAD_UNCHANGED)
    image = cv2.imread(str(result.capture_dir / frameset["views"]["r0c0"]["path"]))
    assert mask.shape == image.shape[:2] and 0 < (mask > 0).mean() < 1
    assert (result.capture_dir / "ground_truth/scene.ply").stat().st_size > 1000
    kinds = [e.kind for e in events]
    assert kinds[0] == "start" and kinds[-1] == "done" and kinds.count("frame") == len(config.views)
    assert events[-1].frames_done == events[-1].frames_total == len(config.views)
    row = store.catalog.capture(result.capture_id)
    assert row["complete"] == 1 and row["views"] == len(config.views)


def test_sweep_turns_the_table_between_framesets(config, data_root) -> None:
    result, events, _ = run(config, data_root, sweep_plan(0, 90, 30))
    manifest = read_manifest(result.capture_dir)
    assert [f["turntable_deg"] for f in manifest["framesets"]] == [0, 30, 60]
    # the angle the table confirmed it reached is kept beside the commanded one
    assert [f["turntable_confirmed_deg"] for f in manifest["framesets"]] == [0, 30, 60]
    scene = json.loads((result.capture_dir / "ground_truth/scene.json").read_text())
    assert list(scene["framesets"]) == ["000", "001", "002"]
    T0 = np.array(scene["framesets"]["000"]["T_rig_table"])
    T1 = np.array(scene["framesets"]["001"]["T_rig_table"])
    angle = np.degrees(np.arccos((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2))
    assert angle == pytest.approx(30.0)
    first = cv2.imread(str(result.capture_dir / "frames/000/r0c0.png")).astype(int)
    second = cv2.imread(str(result.capture_dir / "frames/001/r0c0.png")).astype(int)
    assert np.abs(first - second).mean() > 1.0  # the textured sphere turned
    assert sum(e.kind == "move" for e in events) >= 3


def test_dropped_frames_are_retried(data_root) -> None:
    config = small_config(sim={"timing": {"drop_rate": 0.3}})
    result, events, _ = run(config, data_root, sweep_plan(0, 90, 30), retries=6)  # 18 triggers, ~5 drops
    manifest = read_manifest(result.capture_dir)
    assert manifest["complete"] and verify_capture(result.capture_dir) == []
    retries = sum(f["retries"] for f in manifest["framesets"])
    assert retries == sum(e.kind == "retry" for e in events) > 0


def test_a_disconnected_camera_fails_the_capture_naming_it(data_root) -> None:
    config = small_config(sim={"faults": {"disconnect": ["r1c2", "r0c0"]}})
    with pytest.raises(CameraErrors) as error:
        run(config, data_root)
    assert error.value.failures.keys() == {"r0c0", "r1c2"}
    assert "r0c0" in str(error.value) and "r1c2" in str(error.value)
    manifest = read_manifest(error.value.capture_dir)
    assert manifest["complete"] is False and manifest["status"] == "failed" and "r1c2" in manifest["error"]


def test_turntable_alarm_mid_sweep_leaves_an_incomplete_capture(data_root) -> None:
    config = small_config(sim={"faults": {"turntable_alarm_deg": 45.0}})
    with pytest.raises(TurntableAlarm) as error:
        run(config, data_root, sweep_plan(0, 90, 30))
    manifest = read_manifest(error.value.capture_dir)
    assert manifest["complete"] is False
    assert [f["index"] for f in manifest["framesets"]] == [0, 1]  # what was captured before the alarm is kept


def test_full_disk_fails_cleanly_and_the_next_capture_works(config, data_root) -> None:
    with pytest.raises(DiskFull) as error:
        run(config, data_root, sink=QuotaSink(LocalSink(), 60_000))
    assert str(data_root) in str(error.value) and "incomplete" in str(error.value)
    manifest = read_manifest(error.value.capture_dir)
    assert manifest["complete"] is False
    result, _, _ = run(config, data_root)
    assert read_manifest(result.capture_dir)["complete"]


def test_abort_from_another_thread(data_root) -> None:
    config = small_config(sim={"timing": {"degrees_per_s": 60.0}})
    store = CaptureStore(data_root)
    with build_sim_rig(config, "sphere") as devices:
        runner = Runner(devices, store)
        threading.Timer(0.3, runner.abort, args=("operator pressed stop",)).start()
        with pytest.raises(CaptureAborted, match="operator pressed stop") as error:
            runner.run(sweep_plan(0, 360, 30), 12)
    assert "complete: false" in str(error.value)
    (directory,) = (data_root / "subjects/0012/captures").iterdir()
    manifest = read_manifest(directory)
    assert manifest["status"] == "aborted" and manifest["complete"] is False
    assert len(manifest["framesets"]) < 12


def test_abort_while_frames_are_being_written_never_marks_the_capture_complete(data_root) -> None:
    """abort() from the frameset event: the frames are exposed but their writes may not have happened yet."""
    for attempt in range(3):  # the race has several outcomes; none may end complete
        store = CaptureStore(data_root)
        with build_sim_rig(small_config(rows=3, cols=4), "sphere") as devices:
            runner = Runner(devices, store)
            runner.on_event = lambda event, r=runner: event.kind == "frameset" and r.abort("stop pressed")
            with pytest.raises(CaptureAborted, match="stop pressed"):
                runner.run(light_field_plan(), 20 + attempt)
        (directory,) = (data_root / f"subjects/{20 + attempt:04d}/captures").iterdir()
        manifest = read_manifest(directory)
        assert manifest["complete"] is False and manifest["status"] == "aborted"


def test_verify_reports_frames_missing_from_the_manifest(config, data_root) -> None:
    result, _, _ = run(config, data_root)
    path = result.capture_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["framesets"][0]["views"]["r1c2"]
    path.write_text(json.dumps(manifest))
    problems = verify_capture(result.capture_dir)
    assert problems == ["frameset 0: no frame from r1c2"]


def test_a_new_turntable_move_replaces_the_one_in_progress(config) -> None:
    config = config.with_updates(sim={"timing": {"degrees_per_s": 200.0}})
    with build_sim_rig(config, "sphere") as devices:
        table = devices.turntable
        table.home().wait(1)
        first = table.set(300)
        second = table.set(20)
        with pytest.raises(CaptureAborted):
            first.wait(2)
        assert second.wait(2) == 20
        import time

        time.sleep(0.1)  # the replaced move's thread must not move the table any more
        assert table.locate() == pytest.approx(20)


def test_an_operator_plan_keeps_only_the_framesets_its_judge_keeps(config, data_root) -> None:
    """The guided capture's path through the runner: steps from a source, frames judged before any is stored, a
    dropped frameset leaves nothing on disk, the plan's own manifest fields and settings are recorded."""
    from capture.plans import Acquire, Kept, OperatorPlan

    seen: list[int] = []

    def source():
        for _ in range(3):
            yield Acquire(len(plan.kept))

    def judge(index: int, frames: dict) -> Kept | None:
        seen.append(index)
        if len(seen) == 2:  # the second attempt is dropped
            return None
        return Kept({"note": len(seen)}, {"board": float(len(seen))})

    plan = OperatorPlan("calibration", "judged", source(), judge, lambda: {"judged": len(plan.kept)}, {"x": 1})
    result, events, store = run(config, data_root, plan, scene="sphere")
    store.close()
    manifest = read_manifest(result.capture_dir)
    assert seen == [0, 1, 1] and result.framesets == 2 and manifest["complete"]
    assert [f["index"] for f in manifest["framesets"]] == [0, 1]
    assert [f["note"] for f in manifest["framesets"]] == [1, 3]
    assert manifest["judged"] == 2 and manifest["plan"]["framesets"] == 2 and manifest["plan"]["x"] == 1
    assert sorted(p.name for p in (result.capture_dir / "frames").iterdir()) == ["000", "001"]
    assert [e.kind for e in events].count("skipped") == 1
    scene = json.loads((result.capture_dir / "ground_truth" / "scene.json").read_text())
    assert [f["settings"]["board"] for f in scene["framesets"].values()] == [1.0, 3.0]
    assert verify_capture(result.capture_dir) == []


def test_a_sweep_settles_after_each_move_and_stores_the_frames_after_the_discarded_ones(data_root) -> None:
    """turntable.settle_s and cameras.discard_frames: after every move the runner waits, triggers each camera twice
    and drops those frames; the manifest records both, and the stored frames are the third exposure after each move
    (sim sequence numbers 2, 5, 8), exposed after the settle (sim timestamps: the trigger time, no jitter)."""
    config = small_config(rows=1, cols=2, sim={"timing": {"jitter_us": 0.0}})
    config = config.with_updates(turntable={"settle_s": 0.2}, cameras={"discard_frames": 2})
    settling: list[int] = []
    store = CaptureStore(data_root)

    def on_event(event) -> None:
        if "settle_s" in event.data:
            settling.append(time.monotonic_ns())

    with build_sim_rig(config, "sphere") as devices:
        runner = Runner(devices, store, on_event=on_event, rig_info=config.rig_info())
        result = runner.run(sweep_plan(0, 90, 30), 12)
    manifest = read_manifest(result.capture_dir)
    assert manifest["complete"] and verify_capture(result.capture_dir) == []
    assert manifest["rig"]["settle_s"] == 0.2 and manifest["rig"]["discard_frames"] == 2
    assert len(settling) == 3
    for k, frameset in enumerate(manifest["framesets"]):
        assert 0.2 <= frameset["settled_s"] < 0.2 + 0.5  # measured; 0.5 s leaves room for a loaded machine
        assert frameset["discarded"] == {"r0c0": 2, "r0c1": 2}
        for entry in frameset["views"].values():
            assert entry["sequence"] == 3 * k + 2
            assert entry["timestamp_ns"] >= settling[k] + 200_000_000
    store.close()
    # without a settle configured the manifest has none, and each move's first exposure is stored
    unsettled = small_config(rows=1, cols=2)
    plain, _, _ = run(unsettled, data_root, sweep_plan(0, 60, 30), rig_info=unsettled.rig_info())
    framesets = read_manifest(plain.capture_dir)["framesets"]
    assert all("settled_s" not in f and "discarded" not in f for f in framesets)
    assert [sorted({v["sequence"] for v in f["views"].values()}) for f in framesets] == [[0], [1]]


def test_abort_during_the_settle_ends_the_capture_at_once(data_root) -> None:
    config = small_config(rows=1, cols=2).with_updates(turntable={"settle_s": 30.0})
    store = CaptureStore(data_root)
    with build_sim_rig(config, "sphere") as devices:
        runner = Runner(devices, store, rig_info=config.rig_info())
        threading.Timer(0.3, runner.abort, args=("operator pressed stop",)).start()
        started = time.monotonic()
        with pytest.raises(CaptureAborted, match="operator pressed stop"):
            runner.run(sweep_plan(0, 90, 30), 12)
    assert time.monotonic() - started < 5.0  # not the 30 s settle
    store.close()
