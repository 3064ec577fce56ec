"""The software sync grouper on simulated timestamp streams: free-running cameras at random phases, jitter, dropped
frames, late and dead cameras. Property tests (hypothesis) plus the runtime shell that cameras share."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig.drivers.sync import ApproximateTimeGrouper, SoftwareSync, StampedFrame, phase_centre
from rig.errors import ConfigError, FrameDropped
from rig.types import CameraId, Frame

PERIOD = 33_333_333  # 30 fps


def simulate(
    views: int, frames: int, seed: int, jitter_ns: int, drop_rate: float, latency_periods: float = 1.5
) -> tuple[list[StampedFrame], set[tuple[int, int]]]:
    """Free-running streams: each view at a random phase, uniform bounded jitter, interior frames dropped at random,
    delivered in per-view order after a per-view latency of up to `latency_periods` (so views interleave in any
    order). Returns the frames in delivery order and the (view, sequence) pairs that were dropped."""
    rng = np.random.default_rng(seed)
    t0 = 10**12
    phases = rng.integers(0, PERIOD, views)
    latency = rng.uniform(0, latency_periods * PERIOD, views)
    delivered, dropped = [], set()
    for view in range(views):
        for k in range(frames):
            if 0 < k < frames - 1 and rng.random() < drop_rate:
                dropped.add((view, k))
                continue
            stamp = t0 + int(phases[view]) + k * PERIOD + int(rng.integers(-jitter_ns, jitter_ns + 1))
            delivered.append((stamp + latency[view], StampedFrame(view, stamp, k)))
    delivered.sort(key=lambda pair: pair[0])
    return [frame for _, frame in delivered], dropped


def run(grouper: ApproximateTimeGrouper, frames: list[StampedFrame]) -> list:
    out = []
    for frame in frames:
        out += grouper.push(frame)
    return out + grouper.flush()


streams = st.fixed_dictionaries(
    {
        "views": st.integers(1, 8),
        "frames": st.integers(3, 40),
        "seed": st.integers(0, 2**32 - 1),
        "jitter_ns": st.integers(0, PERIOD // 8),
        "drop_rate": st.sampled_from([0.0, 0.05, 0.3]),
        "latency_periods": st.sampled_from([0.0, 1.5, 5.0]),  # 5: beyond late_ns, views are declared missing
        "tolerance_ns": st.one_of(st.none(), st.integers(PERIOD // 20, PERIOD // 2)),
    }
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(streams)
def test_no_frame_is_used_twice_every_member_is_within_tolerance_and_every_frame_is_accounted_for(case) -> None:
    frames, dropped = simulate(
        case["views"], case["frames"], case["seed"], case["jitter_ns"], case["drop_rate"], case["latency_periods"]
    )
    grouper = ApproximateTimeGrouper(range(case["views"]), PERIOD, case["tolerance_ns"])
    framesets = run(grouper, frames)
    tolerance = grouper.tolerance_ns
    used = [(view, member.sequence) for fs in framesets for view, member in fs.members.items()]
    assert len(used) == len(set(used)), "a frame was used in two framesets"
    for frameset in framesets:
        for member in frameset.members.values():
            assert abs(member.timestamp_ns - frameset.reference_ns) <= tolerance
        assert frameset.spread_ns <= 2 * tolerance
        assert set(frameset.members) | set(frameset.missing) == set(range(case["views"]))
        assert frameset.complete == (not frameset.missing)  # an incomplete frameset says who is missing
    assert [fs.index for fs in framesets] == list(range(len(framesets)))
    totals = grouper.totals
    assert totals["frames"] == len(frames)
    assert totals["used"] + totals["skipped"] == totals["frames"]
    left = grouper.unreported()
    assert sum(sum(fs.skipped.values()) for fs in framesets) + sum(left["skipped"].values()) == totals["skipped"]
    # every dropped frame is found from the sequence gaps and reported in a frameset (or, after the last one, by
    # unreported())
    reported = sum(sum(fs.drops.values()) for fs in framesets) + sum(left["drops"].values())
    assert reported == totals["drops"] == len(dropped)
    per_view = {v: sum(fs.drops.get(v, 0) for fs in framesets) + left["drops"].get(v, 0) for v in range(case["views"])}
    assert per_view == {v: sum(1 for d in dropped if d[0] == v) for v in range(case["views"])}


@settings(max_examples=100, deadline=None)
@given(views=st.integers(1, 8), frames=st.integers(4, 40), seed=st.integers(0, 2**32 - 1))
def test_without_drops_and_with_small_jitter_every_frame_after_the_start_is_grouped(views, frames, seed) -> None:
    """With a common rate and delivery latencies within late_ns, the window edges sit in the widest phase gap: each
    view has exactly one frame per window, so all but the first and last framesets are complete and spread less than
    one period."""
    jitter = PERIOD // (8 * views)  # below the margin the phase gap leaves (>= period / 2n minus 2 jitters)
    delivered, _ = simulate(views, frames, seed, jitter, 0.0)
    grouper = ApproximateTimeGrouper(range(views), PERIOD)
    framesets = run(grouper, delivered)
    complete = [fs for fs in framesets if fs.complete]
    assert len(complete) >= frames - 2
    assert all(not fs.missing for fs in framesets[1:-1])
    assert max(fs.spread_ns for fs in complete) < PERIOD


def test_a_dropped_frame_leaves_that_view_missing_and_is_reported() -> None:
    frames = []
    for k in range(6):
        frames.append(StampedFrame("a", k * PERIOD, k))
        if k != 3:
            frames.append(StampedFrame("b", k * PERIOD + 2_000_000, k))
    grouper = ApproximateTimeGrouper(["a", "b"], PERIOD)
    framesets = run(grouper, frames)
    by_a = {fs.members["a"].sequence: fs for fs in framesets if "a" in fs.members}
    assert by_a[3].missing == ("b",)
    assert by_a[4].drops == {"b": 1}  # found from b's sequence gap, reported with the frameset that takes frame 4
    assert sum(sum(fs.drops.values()) for fs in framesets) == 1
    assert all(fs.complete for k, fs in by_a.items() if k != 3)
    assert max(fs.spread_ns for fs in framesets) == 2_000_000


def test_a_dead_camera_does_not_stall_the_others() -> None:
    grouper = ApproximateTimeGrouper(["a", "b"], PERIOD)
    out = []
    for k in range(10):
        out += grouper.push(StampedFrame("a", k * PERIOD, k))
        if k < 3:
            out += grouper.push(StampedFrame("b", k * PERIOD + 1000, k))
    late = [fs for fs in out if fs.members["a"].sequence >= 3]
    assert late and all(fs.missing == ("b",) for fs in late)  # emitted one period after the window, not held back
    assert [fs.members["a"].sequence for fs in out] == list(range(len(out)))


def test_a_camera_that_starts_late_does_not_block_the_start() -> None:
    grouper = ApproximateTimeGrouper(["a", "b"], PERIOD)
    out = []
    for k in range(8):
        out += grouper.push(StampedFrame("a", k * PERIOD, k))
    assert out and all(fs.missing == ("b",) for fs in out)
    for k in range(8, 12):
        out += grouper.push(StampedFrame("a", k * PERIOD, k))
        out += grouper.push(StampedFrame("b", k * PERIOD + 5_000_000, k - 8))
    assert any(fs.complete for fs in out)


def test_tolerance_above_half_a_period_is_refused() -> None:
    with pytest.raises(ConfigError, match="at most half the frame period"):
        ApproximateTimeGrouper(["a"], PERIOD, PERIOD // 2 + 1)
    with pytest.raises(ConfigError, match="unknown view"):
        ApproximateTimeGrouper(["a"], PERIOD).push(StampedFrame("z", 0, 0))


def test_phase_centre_is_the_middle_of_the_occupied_arc() -> None:
    assert phase_centre([0, 10, 20], 100) == 10
    assert phase_centre([90, 95, 5], 100) == 97  # the arc wraps around 0: from 90 to 5
    assert phase_centre([], 100) == 0


def _frame(view: CameraId, stamp: int, sequence: int) -> Frame:
    return Frame(camera=view, image=None, timestamp_ns=stamp, sequence=sequence, encoded=b"x", encoding="jpg")


def test_software_sync_serves_one_frameset_to_every_camera_triggered_together() -> None:
    views = [CameraId(0, c) for c in range(3)]
    sync = SoftwareSync(views, fps=30.0)
    t0 = 10**12
    requests = {v: sync.request(v, now_ns=t0) for v in views}
    offsets = {views[0]: 1_000_000, views[1]: 9_000_000, views[2]: 4_000_000}
    for k in range(4):
        for view in views:
            if view == views[2] and k == 1:
                continue  # r0c2 drops its frame 1 ...
            sync.push(view, _frame(view, t0 + k * PERIOD + offsets[view], k))
    frames = {v: s.wait(1) for v, s in requests.items()}
    indices = {f.metadata["sync_frameset"] for f in frames.values()}
    assert len(indices) == 1
    assert all(f.timestamp_ns >= t0 for f in frames.values())  # exposed after the trigger
    assert {f.metadata["sync"] for f in frames.values()} == {"software grouping"}
    assert frames[views[0]].metadata["sync_spread_ns"] == 8_000_000
    # a retry after the drop: the next request of r0c2 alone gets a later frameset
    retry = sync.request(views[2], now_ns=t0 + 1 * PERIOD)
    for k in range(4, 6):
        for view in views:
            sync.push(view, _frame(view, t0 + k * PERIOD + offsets[view], k))
    again = retry.wait(1)
    assert again.metadata["sync_frameset"] > frames[views[2]].metadata["sync_frameset"]


def test_a_camera_missing_from_the_frameset_fails_its_request_with_frame_dropped() -> None:
    views = ["a", "b"]
    sync = SoftwareSync(views, fps=30.0)
    t0 = 10**12
    for k in range(6):
        if k == 2:
            requests = {v: sync.request(v, now_ns=t0 + 2 * PERIOD - 1000) for v in views}
        sync.push("a", _frame(CameraId(0, 0), t0 + k * PERIOD, k))
        if k != 2:
            sync.push("b", _frame(CameraId(0, 1), t0 + k * PERIOD + 100, k))
    assert requests["a"].wait(1).sequence == 2
    with pytest.raises(FrameDropped, match="camera b has no frame"):
        requests["b"].wait(1)


def test_a_failed_stream_fails_waiting_and_new_requests_until_it_delivers() -> None:
    sync = SoftwareSync(["a"], fps=30.0)
    waiting = sync.request("a")
    error = ConnectionError("gone")
    threading.Thread(target=sync.fail, args=("a", error)).start()
    with pytest.raises(ConnectionError):
        waiting.wait(1)
    with pytest.raises(ConnectionError):
        sync.request("a").wait(0)
