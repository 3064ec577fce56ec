"""Cameras on the trigger board (rig.drivers.triggered) through the real byte protocol: the TriggerBoard on the
emulator (trigger-emu://), cameras whose frames arrive at the emulator's pulses plus a known delay and jitter (with
dropped frames, lost reports, a camera left free-running), the runner's captures and the composition root's wiring."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from capture.plans import Acquire, CapturePlan
from capture.runner import Runner
from capture.store import CaptureStore, read_manifest
from rig.config import RigConfig
from rig.drivers.stream import StreamingCamera
from rig.drivers.sync import SoftwareSync
from rig.drivers.trigger import TriggerBoard
from rig.drivers.triggered import TriggeredCamera, TriggerSettings, wrap_triggered_cameras
from rig.errors import CaptureAborted, ConfigError, DeviceError
from rig.protocols import RigDevices, Status
from rig.types import CameraId, Frame
from sim.emulators import register

register()

FPS = 30.0
PERIOD_NS = round(1e9 / FPS)
DELAY_NS = 3_000_000  # pulse to frame timestamp: exposure, readout, transfer
JITTER_NS = 100_000  # 1 sigma
# A pulse source: every pulse fired so far as (id, rising edge on the host's monotonic clock, ns).
PulseSource = Callable[[], list[tuple[int, int]]]


def emulator_pulses(board: TriggerBoard) -> PulseSource:
    """The emulator's own record of the pulses it fired (the truth the camera doubles expose on)."""
    emulator = board._link.serial.device

    def pulses() -> list[tuple[int, int]]:
        with emulator._cond:
            fired = list(emulator.fired)
        return [(pulse_id, round(emulator._host_time(board_us) * 1e9)) for pulse_id, board_us in fired]

    return pulses


class PulsedCamera(StreamingCamera):
    """A camera with a trigger input: one frame per pulse, timestamped `delay_ns` (+ seeded jitter) after the pulse's
    edge and delivered then; the pulses in `misses` expose nothing (a missed trigger). Each frame carries the pulse
    that made it (`true_pulse_id`) for the tests to check the tag against."""

    def __init__(
        self,
        view: CameraId,
        sync: SoftwareSync,
        pulses: PulseSource,
        *,
        delay_ns: int = DELAY_NS,
        jitter_ns: int = JITTER_NS,
        misses: Callable[[int], bool] = lambda pulse_id: False,
        seed: int = 0,
    ):
        super().__init__(view, sync, read_timeout_s=2.0, where=f"camera {view} (test double)")
        self.pulses, self.delay_ns, self.jitter_ns, self.misses = pulses, delay_ns, jitter_ns, misses
        self.rng = np.random.default_rng(seed)
        self.seen = 0
        self.sequence = 0
        self.opened = False
        self.missed: list[int] = []

    def _open(self) -> None:
        self.seen = len(self.pulses())  # pulses before the stream started expose nothing
        self.opened = True

    def _close(self) -> None:
        self.opened = False

    def _configuration(self) -> dict:
        return {"width": 8, "height": 8, "fps": FPS, "trigger_input": True}

    def _next_frame(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            fired = self.pulses()
            while self.seen < len(fired):
                pulse_id, edge_ns = fired[self.seen]
                self.seen += 1
                if self.misses(pulse_id):
                    self.missed.append(pulse_id)
                    continue
                stamp = edge_ns + self.delay_ns + round(self.rng.normal(0.0, self.jitter_ns))
                time.sleep(max(stamp - time.monotonic_ns(), 0) / 1e9)
                self.sequence += 1
                image = np.full((8, 8, 3), pulse_id % 256, np.uint8)
                return Frame(self.view, image, stamp, self.sequence, metadata={"true_pulse_id": pulse_id})
            time.sleep(0.002)
        raise TimeoutError


class DirectPulsedCamera:
    """A triggered camera read per trigger with a queue of buffers (no software grouping): it exposes at every pulse
    from staging on, timestamped `DELAY_NS` (+ jitter) after the edge, and each `trigger()` takes the oldest frame
    not handed out yet (or waits for the next) (rig.protocols.Camera)."""

    def __init__(self, view: CameraId, pulses: PulseSource, seed: int = 0):
        self.view, self.pulses = view, pulses
        self.rng = np.random.default_rng(seed)
        self._frames: list[Frame] = []
        self._waiting: list[Status] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.name = f"direct-{view}"

    @property
    def camera_id(self) -> CameraId:
        return self.view

    def stage(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._expose, args=(len(self.pulses()),), daemon=True)
        self._thread.start()

    def unstage(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def trigger(self) -> Status:
        status = Status(f"camera {self.view} exposure")
        with self._lock:
            frame = self._frames.pop(0) if self._frames else None
            if frame is None:
                self._waiting.append(status)
        if frame is not None:
            status.set_finished(frame)
        return status

    def read(self) -> Frame:
        raise DeviceError("not used")

    def read_configuration(self) -> dict:
        return {"width": 8, "height": 8, "read_timeout_s": 2.0}

    def _expose(self, seen: int) -> None:
        while not self._stop.wait(0.002):
            fired = self.pulses()
            for pulse_id, edge_ns in fired[seen:]:
                stamp = edge_ns + DELAY_NS + round(self.rng.normal(0.0, JITTER_NS))
                time.sleep(max(stamp - time.monotonic_ns(), 0) / 1e9)
                frame = Frame(
                    self.view, np.zeros((8, 8, 3), np.uint8), stamp, pulse_id, metadata={"true_pulse_id": pulse_id}
                )
                with self._lock:
                    waiting = self._waiting.pop(0) if self._waiting else None
                    if waiting is None:
                        self._frames.append(frame)
                if waiting is not None:
                    waiting.set_finished(frame)
            seen = len(fired)


class FreeRunningCamera(StreamingCamera):
    """A camera left free-running at the train's rate, `offset_ns` after the pulses' phase (its frames are caused by
    no pulse)."""

    def __init__(self, view: CameraId, sync: SoftwareSync, pulses: PulseSource, offset_ns: int):
        super().__init__(view, sync, read_timeout_s=2.0, where=f"camera {view} (free-running double)")
        self.pulses, self.offset_ns = pulses, offset_ns
        self.next_ns = 0
        self.sequence = 0

    def _open(self) -> None:
        self.next_ns = 0

    def _close(self) -> None:
        pass

    def _configuration(self) -> dict:
        return {"width": 8, "height": 8, "fps": FPS}

    def _next_frame(self, timeout_s: float) -> Frame:
        if not self.next_ns:
            fired = self.pulses()
            if not fired:
                time.sleep(min(timeout_s, 0.01))
                raise TimeoutError
            self.next_ns = fired[-1][1] + self.offset_ns
        stamp, self.next_ns = self.next_ns, self.next_ns + PERIOD_NS
        time.sleep(max(stamp - time.monotonic_ns(), 0) / 1e9)
        self.sequence += 1
        return Frame(self.view, np.zeros((8, 8, 3), np.uint8), stamp, self.sequence)


def trigger_config(views: list[str], rows: int = 1, cols: int = 4, **trigger) -> RigConfig:
    return RigConfig().with_updates(
        rig={"backend": "v4l2", "rows": rows, "cols": cols, "name": "trigger-test"},
        cameras={"fps": FPS},
        turntable={"enabled": False},
        trigger={"enabled": True, "port": "trigger-emu://", "views": views, **trigger},
    )


def make_rig(config: RigConfig, board: TriggerBoard, make_camera: Callable[..., StreamingCamera]) -> RigDevices:
    """The config's cameras (make_camera(view, sync, pulses)) wrapped as rigctl.backends wires them."""
    sync = SoftwareSync(config.views, FPS)
    pulses = emulator_pulses(board)
    cameras = {view: make_camera(view, sync, pulses) for view in config.views}
    wrapped, session = wrap_triggered_cameras(cameras, board, config.trigger, config.cameras.fps)

    def close() -> None:
        for camera in wrapped.values():
            camera.unstage()
        session.close()

    devices = RigDevices("v4l2", wrapped, None, on_close=close)
    devices.session = session  # type: ignore[attr-defined]
    return devices


def plan(framesets: int) -> CapturePlan:
    return CapturePlan("lightfield", tuple(Acquire(i) for i in range(framesets)), f"{framesets} framesets")


def capture(devices: RigDevices, tmp_path, framesets: int, **runner_options) -> dict:
    store = CaptureStore(tmp_path / "rig-data")
    try:
        result = Runner(devices, store, **runner_options).run(plan(framesets), 1)
        return read_manifest(result.capture_dir)
    finally:
        store.close()


def test_triggered_views_carry_their_pulse_in_the_manifest_and_the_others_are_untouched(tmp_path) -> None:
    config = trigger_config(["r0c0", "r0c1", "r0c2"], delay_us=DELAY_NS / 1000)
    board = TriggerBoard("trigger-emu://?drift_ppm=40", timeout_s=1.0)
    emulator = board._link.serial.device

    def camera(view, sync, pulses):
        if view == CameraId(0, 3):  # a webcam without a trigger input: free-running, not in trigger.views
            return FreeRunningCamera(view, sync, pulses, offset_ns=6_000_000)
        return PulsedCamera(view, sync, pulses, seed=view.col)

    with make_rig(config, board, camera) as devices:
        assert isinstance(devices.cameras[CameraId(0, 0)], TriggeredCamera)
        assert not isinstance(devices.cameras[CameraId(0, 3)], TriggeredCamera)
        manifest = capture(devices, tmp_path, 4)
        assert not emulator.armed and board.status().state == "idle"  # stopped when the cameras were unstaged
        fired = dict(emulator_pulses(board)())
        reported = {p.id: p.host_time_ns for p in devices.session._pulses}  # type: ignore[attr-defined]
    assert manifest["complete"]
    settings = manifest["camera_settings"]
    assert settings["r0c0"]["sync"]["kind"] == "hardware trigger" and settings["r0c0"]["sync"]["rate_hz"] == FPS
    assert settings["r0c3"]["sync"]["kind"] != "hardware trigger"
    ids = []
    for frameset in manifest["framesets"]:
        views = frameset["views"]
        assert frameset["trigger_unmatched"] == []
        pulse_ids = {views[v]["trigger_pulse_id"] for v in ("r0c0", "r0c1", "r0c2")}
        assert len(pulse_ids) == 1, frameset  # one pulse exposed the frameset's triggered views
        for view in ("r0c0", "r0c1", "r0c2"):
            entry = views[view]
            assert entry["trigger_pulse_id"] == entry["true_pulse_id"]
            assert entry["sync"] == "hardware trigger" and entry["trigger_delay_ns"] == DELAY_NS
            # The pulse's edge on the host clock, from the fitted board clock, against the emulator's truth: the fit
            # is the lower envelope of the reports, so the edge is put no later than its own report was read (on a
            # busy machine the emulator's thread wakes up to milliseconds late), and not before the edge itself.
            pulse_id = entry["trigger_pulse_id"]
            late_ns = entry["trigger_host_time_ns"] - fired[pulse_id]
            assert -200_000 <= late_ns <= reported[pulse_id] - fired[pulse_id]
            # The match error is the frame's jitter seen through the fitted clock: what is left once the fit's own
            # lateness (above) is taken out is the jitter alone. (Not the error itself against a fixed allowance for
            # the lateness: two test workers on 2 cores hold the emulator's reports up by more than 1 ms.)
            assert abs(entry["trigger_error_ns"] + late_ns) < 5 * JITTER_NS
            assert "trigger_unmatched" not in entry
        assert not any(key.startswith("trigger_") for key in views["r0c3"])  # the free-running webcam: untouched
        ids.append(pulse_ids.pop())
    assert ids == sorted(ids) and len(set(ids)) == 4


def test_consecutive_triggers_take_consecutive_pulses_and_lost_reports_are_interpolated() -> None:
    config = trigger_config(["r0c0", "r0c1"], cols=2, delay_us=DELAY_NS / 1000)
    lost = set(range(6, 40, 4))
    board = TriggerBoard("trigger-emu://?drop=" + ",".join(map(str, sorted(lost))), timeout_s=1.0)
    with make_rig(config, board, lambda view, sync, pulses: DirectPulsedCamera(view, pulses, seed=view.col)) as rig:
        camera, other = rig.cameras[CameraId(0, 0)], rig.cameras[CameraId(0, 1)]
        camera.stage()
        other.stage()
        frames = []
        for _ in range(24):
            statuses = [camera.trigger(), other.trigger()]
            frames.append([status.wait(2.0) for status in statuses])
        other.unstage()
        assert rig.session.armed  # type: ignore[attr-defined]
        camera.unstage()
        assert not rig.session.armed  # type: ignore[attr-defined]
    first = [pair[0].metadata for pair in frames]
    assert all(m["trigger_pulse_id"] == m["true_pulse_id"] for pair in frames for m in (p.metadata for p in pair))
    ids = [m["trigger_pulse_id"] for m in first]
    assert ids == list(range(ids[0], ids[0] + 24))  # frames of consecutive pulses, tagged with consecutive ids
    inferred = {m["trigger_pulse_id"] for m in first if m.get("trigger_pulse_inferred")}
    assert inferred == lost & set(ids) and inferred  # the board's missing reports, still tagged
    assert set(board.missing) >= inferred


def test_dropped_frames_and_a_free_running_camera_in_trigger_views(tmp_path) -> None:
    """r0c1 misses every third pulse (its stream has gaps; a frameset that falls on one is retried on a later pulse);
    r0c3 is listed in trigger.views but was left free-running 10 ms off the pulses: flagged unmatched, per frame and
    per frameset. The delay is measured (delay_us unset)."""
    config = trigger_config(["r0c0", "r0c1", "r0c2", "r0c3"])

    def camera(view, sync, pulses):
        if view == CameraId(0, 3):
            return FreeRunningCamera(view, sync, pulses, offset_ns=DELAY_NS + 10_000_000)
        misses = (lambda pulse_id: pulse_id % 3 == 0) if view == CameraId(0, 1) else (lambda pulse_id: False)
        return PulsedCamera(view, sync, pulses, misses=misses, seed=view.col)

    board = TriggerBoard("trigger-emu://", timeout_s=1.0)
    with make_rig(config, board, camera) as devices:
        manifest = capture(devices, tmp_path, 6, retries=3)
        assert not devices.session.armed  # type: ignore[attr-defined]
        missed = devices.cameras[CameraId(0, 1)].camera.missed
        assert missed, "the double missed no pulse"
        fired = dict(emulator_pulses(board)())
    for frameset in manifest["framesets"]:
        views = frameset["views"]
        assert frameset["trigger_unmatched"] == ["r0c3"]
        assert (
            views["r0c3"]["trigger_unmatched"] is True and "no trigger pulse within" in views["r0c3"]["trigger_reason"]
        )
        for view in ("r0c0", "r0c1", "r0c2"):
            assert views[view]["trigger_pulse_id"] == views[view]["true_pulse_id"]
            # The delay is measured against the fitted clock, which is late by the reports' fastest latency (the
            # test's truth: the fitted edge against the emulator's): the measured delay is the true one less that.
            late_ns = views[view]["trigger_host_time_ns"] - fired[views[view]["true_pulse_id"]]
            assert views[view]["trigger_delay_ns"] == pytest.approx(DELAY_NS - late_ns, abs=500_000)  # median
        assert views["r0c1"]["trigger_pulse_id"] % 3 != 0 and views["r0c1"]["trigger_pulse_id"] not in missed


def test_the_board_is_stopped_after_an_abort_and_after_a_camera_that_fails_to_stage(tmp_path) -> None:
    config = trigger_config(["r0c0", "r0c1"], cols=2, delay_us=DELAY_NS / 1000)
    board = TriggerBoard("trigger-emu://", timeout_s=1.0)
    emulator = board._link.serial.device
    with make_rig(config, board, lambda view, sync, pulses: PulsedCamera(view, sync, pulses)) as devices:
        holder: dict[str, Runner] = {}

        def on_event(event) -> None:
            if event.kind == "frameset" and event.data.get("index") == 1:
                threading.Thread(target=holder["runner"].abort, args=("test abort",)).start()

        store = CaptureStore(tmp_path / "rig-data")
        runner = holder["runner"] = Runner(devices, store, on_event=on_event)
        with pytest.raises(CaptureAborted):
            runner.run(plan(50), 1)
        store.close()
        count = len(emulator.fired)
        assert not emulator.armed and board.status().state == "idle"
        time.sleep(0.1)
        assert len(emulator.fired) == count  # no pulse after the stop

        failing = devices.cameras[CameraId(0, 1)]
        assert isinstance(failing, TriggeredCamera)

        def broken_open() -> None:
            raise DeviceError("camera r0c1 (test double): VIDIOC_STREAMON failed")

        failing.camera._open = broken_open  # type: ignore[method-assign]
        store = CaptureStore(tmp_path / "rig-data-2")
        with pytest.raises(DeviceError, match="STREAMON"):
            Runner(devices, store).run(plan(1), 1)
        store.close()
        assert not emulator.armed  # r0c0 armed it; the runner unstaged r0c0 and that stopped it
    assert not board._link.serial.is_open  # closing the rig closed the board's port


def test_settings_from_the_config_and_their_errors() -> None:
    section = trigger_config(["r0c0"], rate_hz=50.0, tolerance_us=4000.0, width_us=200).trigger
    settings = TriggerSettings.from_section(section, FPS)
    assert (settings.rate_hz, settings.width_us, settings.delay_ns, settings.tolerance_ns) == (50.0, 200, None, 4e6)
    defaults = TriggerSettings.from_section(trigger_config(["r0c0"]).trigger, FPS)
    assert defaults.rate_hz == FPS and defaults.tolerance_ns == round(PERIOD_NS / 4)  # a quarter period
    with pytest.raises(ConfigError, match=r"trigger.tolerance_us = 20000 us is not under half the pulse period"):
        TriggerSettings.from_section(trigger_config(["r0c0"], tolerance_us=20000.0).trigger, FPS)


def test_the_composition_root_wires_the_board_for_the_hardware_backends() -> None:
    from rigctl.backends import _hardware_rig

    config = trigger_config(["r0c1"], cols=2)
    sync = SoftwareSync(config.views, FPS)
    cameras = {view: FreeRunningCamera(view, sync, lambda: [], 0) for view in config.views}
    devices = _hardware_rig(config, dict(cameras))
    wrapped = devices.cameras[CameraId(0, 1)]
    assert isinstance(wrapped, TriggeredCamera) and wrapped.camera is cameras[CameraId(0, 1)]
    assert devices.cameras[CameraId(0, 0)] is cameras[CameraId(0, 0)]
    board = wrapped.session.board
    assert board.read_configuration()["firmware"] == "LFTRIG 1.0"
    devices.close()
    assert not board._link.serial.is_open
    bad = trigger_config(["r0c1"], cols=2)
    with pytest.raises(ConfigError, match=r"trigger.views names r0c1, which the rig has no camera for"):
        _hardware_rig(bad, {CameraId(0, 0): cameras[CameraId(0, 0)]})


@pytest.mark.parametrize("hold_s", [0.03, 0.2])
def test_first_reports_held_up_by_the_link_still_tag_every_frame(hold_s: float) -> None:
    """The link holds the train's first reports (a busy host, simavr's UART under load) and then delivers them at
    once: the clock fitted from them alone puts the first pulses late. The first frames wait for the reports that
    follow instead of being flagged unmatched, and every frame gets its own pulse."""
    config = trigger_config(["r0c0"], cols=1, delay_us=DELAY_NS / 1000)
    board = TriggerBoard(f"trigger-emu://?hold_s={hold_s}", timeout_s=1.0)
    with make_rig(config, board, lambda view, sync, pulses: DirectPulsedCamera(view, pulses, seed=1)) as rig:
        camera = rig.cameras[CameraId(0, 0)]
        camera.stage()
        frames = [camera.trigger().wait(3.0) for _ in range(16)]
        camera.unstage()
    assert all("trigger_pulse_id" in f.metadata for f in frames), [f.metadata.get("trigger_reason") for f in frames]
    assert [f.metadata["trigger_pulse_id"] for f in frames] == [f.metadata["true_pulse_id"] for f in frames]
