"""A capture on the trigger firmware itself (firmware/trigger/ in simavr, tests/firmware/trigger_board_harness.c):
cameras whose frames arrive at the simulated board's real D9 edges (read as a logic analyser would, put on the host's
clock) plus a known delay and jitter, wrapped by rig.drivers.triggered as rigctl.backends wires them, run by the
runner. The tags are checked against the edges: pulse ids, board times; frames that no pulse explains are flagged;
the board is stopped after the capture and after an abort."""

from __future__ import annotations

import collections
import threading
import time

import pytest

from capture.runner import Runner
from capture.store import CaptureStore, read_manifest
from rig.drivers.sync import SoftwareSync
from rig.drivers.trigger import TriggerBoard
from rig.drivers.triggered import wrap_triggered_cameras
from rig.errors import CaptureAborted
from rig.protocols import RigDevices
from rig.types import CameraId
from tests.firmware.conftest import CYCLES_PER_US, TriggerHarness
from tests.rig.test_triggered import (
    DELAY_NS,
    FPS,
    DirectPulsedCamera,
    PulsedCamera,
    plan,
    trigger_config,
)

pytestmark = pytest.mark.slow
EDGE_CYCLES = 5  # simavr's edges land up to one instruction (5 cycles) after the compare unit's tick


class EdgeWatcher:
    """The harness's D9 rising edges as pulses: (id, edge on the host's monotonic clock, ns). Ids count the rises
    since the watcher started (the board was opened, and so reset, just before: its ids start at 1).

    The cycle counter is put on the host clock as a board's crystal would be: one line, host = offset + cycle / 16
    MHz, its offset the lower envelope of (the midpoint of a `cycle` query - its cycle) over the last POLLS polls.
    The simulation keeps its time to the wall clock (at most 0.5 ms ahead), but a busy host can hold its process up
    for milliseconds: such a poll reads a late cycle, and mapped on its own it would put the edges that late (10 ms
    was measured with three busy processes beside the suite on 2 cores), which no crystal does."""

    POLLS = 32  # 0.3 s of polls: a lagging stretch is outlasted, a rebased simulation (> 0.5 s behind) is followed

    def __init__(self, harness: TriggerHarness):
        self.harness = harness
        self.rises: list[int] = []  # cycles
        self._pulses: list[tuple[int, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._offsets: collections.deque[float] = collections.deque(maxlen=self.POLLS)
        harness.edges()  # what happened before (nothing fires while idle)
        self.reset_cycle = harness.cycle()[1]
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.wait(0.01):
            before = time.monotonic_ns()
            cycle_now = self.harness.cycle()[0]
            host_now = (before + time.monotonic_ns()) / 2
            self._offsets.append(host_now - cycle_now * 1000 / CYCLES_PER_US)
            offset = min(self._offsets)
            rises = [cycle for pin, level, cycle in self.harness.edges() if pin == 0 and level == 1]
            with self._lock:
                for cycle in rises:
                    self.rises.append(cycle)
                    self._pulses.append((len(self.rises), round(offset + cycle * 1000 / CYCLES_PER_US)))

    def pulses(self) -> list[tuple[int, int]]:
        with self._lock:
            return list(self._pulses)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def test_a_capture_tags_frames_with_the_firmware_pulses_and_stops_the_board(
    trigger_harness: TriggerHarness, tmp_path
) -> None:
    config = trigger_config(["r0c0", "r0c1", "r0c2"], cols=3, delay_us=DELAY_NS / 1000)
    config = config.with_updates(trigger={"port": trigger_harness.port})
    board = TriggerBoard(trigger_harness.port, timeout_s=2.0, banner_timeout_s=3.0)
    watcher = EdgeWatcher(trigger_harness)
    sync = SoftwareSync(config.views, FPS)
    cameras = {
        CameraId(0, 0): PulsedCamera(CameraId(0, 0), sync, watcher.pulses, seed=1),
        CameraId(0, 1): PulsedCamera(CameraId(0, 1), sync, watcher.pulses, seed=2),
        # its frames come 14 ms later than trigger.delay_us says (a longer exposure): 14 ms after one pulse and 19
        # before the next, beyond the tolerance (8.3 ms) with room for the fitted edges' lateness (the report line's
        # transmission, ~1.3 ms here) and this watcher's own error (~1 ms), so none is matched. (A free-running
        # double, as in tests/rig/test_triggered.py, would drift against these pulses: simavr's time runs slower
        # than the host's when the machine is busy.)
        CameraId(0, 2): PulsedCamera(CameraId(0, 2), sync, watcher.pulses, delay_ns=DELAY_NS + 14_000_000, seed=3),
    }
    wrapped, session = wrap_triggered_cameras(cameras, board, config.trigger, config.cameras.fps)
    devices = RigDevices("v4l2", wrapped, None, on_close=session.close)
    store = CaptureStore(tmp_path / "rig-data")
    try:
        result = Runner(devices, store).run(plan(4), 1)
        assert board.status().state == "idle"  # stopped when the cameras were unstaged
        stopped_rises = len(watcher.rises)
        time.sleep(0.15)
        assert len(watcher.rises) == stopped_rises  # no pulse after the capture

        holder: dict[str, Runner] = {}

        def on_event(event) -> None:
            if event.kind == "frameset" and event.data.get("index") == 1:
                threading.Thread(target=holder["runner"].abort, args=("test abort",)).start()

        runner = holder["runner"] = Runner(devices, store, on_event=on_event)
        with pytest.raises(CaptureAborted):
            runner.run(plan(50), 1)
        assert board.status().state == "idle"
        aborted_rises = len(watcher.rises)
        assert aborted_rises > stopped_rises  # the second capture armed it again
        time.sleep(0.15)
        assert len(watcher.rises) == aborted_rises
    finally:
        watcher.stop()
        store.close()
        devices.close()
    manifest = read_manifest(result.capture_dir)
    assert manifest["complete"]
    ids = []
    offsets = []
    for frameset in manifest["framesets"]:
        views = frameset["views"]
        assert frameset["trigger_unmatched"] == ["r0c2"], frameset
        assert views["r0c2"]["trigger_unmatched"] is True
        for view in ("r0c0", "r0c1"):
            entry = views[view]
            assert "trigger_pulse_id" in entry, (view, entry, frameset["index"])
            assert entry["trigger_pulse_id"] == entry["true_pulse_id"]  # the edge that exposed the frame
            assert abs(entry["trigger_error_ns"]) < session.settings.tolerance_ns
            rise = watcher.rises[entry["trigger_pulse_id"] - 1]
            offsets.append((rise - watcher.reset_cycle) / CYCLES_PER_US - entry["trigger_board_time_us"])
        assert views["r0c0"]["trigger_pulse_id"] == views["r0c1"]["trigger_pulse_id"]
        ids.append(views["r0c0"]["trigger_pulse_id"])
    assert ids == sorted(set(ids)) and len(ids) == 4
    # The board time each frame records is its edge's time on the board's clock: one offset for every frame (the
    # harness's reset cycle against the firmware's clock start), to the board's microsecond and simavr's edge lag.
    assert max(offsets) - min(offsets) <= 1.0 + EDGE_CYCLES / CYCLES_PER_US


def test_consecutive_triggers_take_consecutive_firmware_pulses(trigger_harness: TriggerHarness) -> None:
    config = trigger_config(["r0c0"], cols=1, delay_us=DELAY_NS / 1000)
    config = config.with_updates(trigger={"port": trigger_harness.port})
    board = TriggerBoard(trigger_harness.port, timeout_s=2.0, banner_timeout_s=3.0)
    watcher = EdgeWatcher(trigger_harness)
    camera = DirectPulsedCamera(CameraId(0, 0), watcher.pulses, seed=3)
    wrapped, session = wrap_triggered_cameras({camera.view: camera}, board, config.trigger, config.cameras.fps)
    triggered = wrapped[camera.view]
    try:
        triggered.stage()
        frames = [triggered.trigger().wait(2.0) for _ in range(16)]
        triggered.unstage()
        assert board.status().state == "idle"
    finally:
        watcher.stop()
        session.close()
    assert all("trigger_pulse_id" in frame.metadata for frame in frames), [frame.metadata for frame in frames]
    ids = [frame.metadata["trigger_pulse_id"] for frame in frames]
    assert ids == [frame.metadata["true_pulse_id"] for frame in frames]
    assert ids == list(range(ids[0], ids[0] + 16))  # frames of consecutive pulses, tagged with consecutive ids
    assert not any(frame.metadata.get("trigger_pulse_inferred") for frame in frames) and board.missing == []
