"""Frames matched to trigger pulses (rig.drivers.trigger_sync) on generated streams: a drifting board crystal, serial
report latency with batching, frame delay and jitter, dropped frames, a double-fired frame, lost reports, and a
free-running camera that must not match."""

from __future__ import annotations

import numpy as np
import pytest

from rig.drivers.trigger import Pulse
from rig.drivers.trigger_sync import (
    estimate_delay_ns,
    fit_board_clock,
    frame_trigger_metadata,
    match_frames,
    pulse_host_times_ns,
)
from rig.errors import ConfigError

RATE_HZ = 30.0
PERIOD_NS = round(1e9 / RATE_HZ)
HOST_ZERO_NS = 5_000_000_000  # the host's monotonic time at board time 0
DRIFT_PPM = 40.0  # the board's crystal runs 40 ppm fast (a typical 16 MHz crystal is within +-50 ppm)


def board_train(count: int, rng: np.random.Generator) -> tuple[list[Pulse], np.ndarray]:
    """`count` pulses at 30 Hz: reports as the driver sees them (host read time = true edge time + a serial latency
    of 0.3 .. 3 ms, batched reports sharing a read time) and the edges' true host times (ns)."""
    board_us = 100_000 + np.floor(np.arange(1, count + 1) * 1e6 / RATE_HZ).astype(np.int64)
    true_host = HOST_ZERO_NS + board_us * 1000.0 / (1 + DRIFT_PPM * 1e-6)
    latency = rng.uniform(0.3e6, 3e6, count)
    read = true_host + latency
    batched = rng.random(count) < 0.2  # read with the next report, in one line
    for index in np.flatnonzero(batched[:-1]):
        read[index] = read[index + 1] = max(read[index], read[index + 1])
    pulses = [Pulse(i + 1, int(board_us[i]), int(read[i])) for i in range(count)]
    return pulses, true_host


def test_the_clock_fit_follows_the_edges_not_the_report_latency() -> None:
    rng = np.random.default_rng(3)
    pulses, true_host = board_train(900, rng)  # 30 s
    fit = fit_board_clock(pulses)
    assert fit.drift_ppm == pytest.approx(DRIFT_PPM, abs=2.0)
    error_ns = pulse_host_times_ns(fit, pulses) - true_host
    # The envelope is the fastest report (>= 0.3 ms latency here): every edge within 0.6 ms, none after its report.
    assert error_ns.min() >= 0 and error_ns.max() < 0.6e6
    assert np.all(pulse_host_times_ns(fit, pulses) <= [p.host_time_ns for p in pulses])
    assert 0.3e6 < fit.latency_p50_ns < 2.5e6


def test_frames_with_drops_jitter_and_a_double_fire_match_their_pulses() -> None:
    rng = np.random.default_rng(11)
    pulses, true_host = board_train(300, rng)
    delay_ns, jitter_ns = 8_300_000, 150_000  # exposure + readout + USB; jitter 150 us (1 sigma)
    dropped = set(rng.choice(300, 12, replace=False).tolist())
    exposed = [i for i in range(300) if i not in dropped]
    frames = true_host[exposed] + delay_ns + rng.normal(0, jitter_ns, len(exposed))
    frames = np.append(frames, true_host[40] + delay_ns + 4_000_000)  # a second frame 4 ms after pulse 41's
    frames = frames.astype(np.int64)
    shuffled = rng.permutation(frames.size)
    fit = fit_board_clock(pulses)
    edges = pulse_host_times_ns(fit, pulses)
    delay = estimate_delay_ns(frames, edges, PERIOD_NS)
    # The fitted edges sit up to 0.6 ms after the true ones (the fastest report's latency): the delay is as much short,
    # give or take the median of 288 jittered frames (150 us / sqrt(288) * 1.25 = 11 us; 0.1 ms allowed).
    assert delay_ns - 0.7e6 < delay < delay_ns + 0.1e6
    association = match_frames(frames[shuffled], edges, tolerance_ns=PERIOD_NS // 4, delay_ns=delay)
    pulse_of = association.pulse_of()
    truth = {position: (exposed[index] if index < len(exposed) else None) for position, index in enumerate(shuffled)}
    for frame, pulse in pulse_of.items():
        assert truth[frame] == pulse or (truth[frame] is None and pulse == 40)
    assert len(association.matches) == len(exposed)  # every exposed frame, once
    assert sorted(association.unmatched_pulses) == sorted(dropped)  # the dropped frames' pulses
    assert len(association.unmatched_frames) == 1  # the double fire lost to the closer frame of pulse 41
    assert truth[association.unmatched_frames[0]] is None
    assert max(abs(m.error_ns) for m in association.matches) < 5 * jitter_ns + 1e6


def test_lost_reports_leave_their_frames_unmatched_and_a_free_running_camera_matches_by_chance_only() -> None:
    rng = np.random.default_rng(5)
    pulses, true_host = board_train(200, rng)
    kept = [p for p in pulses if p.id not in range(50, 55)]  # five reports lost on the line (the driver's `missing`)
    fit = fit_board_clock(kept)
    frames = (true_host + 8e6 + rng.normal(0, 1e5, 200)).astype(np.int64)
    association = match_frames(frames, pulse_host_times_ns(fit, kept), tolerance_ns=2_000_000, delay_ns=8_000_000)
    assert sorted(association.unmatched_frames) == list(range(49, 54)) and association.unmatched_pulses == ()
    # A webcam free-running at 30.2 fps beside a 30 Hz train: its frames drift through the pulses, so only the few
    # that happen to fall within the tolerance match; the tolerance keeps that a minority, not a sync.
    webcam = (HOST_ZERO_NS + 0.1e9 + np.arange(200) * (1e9 / 30.2)).astype(np.int64)
    chance = match_frames(webcam, pulse_host_times_ns(fit, kept), tolerance_ns=2_000_000, delay_ns=8_000_000)
    assert len(chance.matches) < 0.25 * 200


def test_refusals_and_the_recorded_metadata() -> None:
    with pytest.raises(ConfigError, match="at least two"):
        fit_board_clock([Pulse(1, 10, 10)])
    with pytest.raises(ConfigError, match="same board time"):
        fit_board_clock([Pulse(1, 10, 10), Pulse(2, 10, 20)])
    with pytest.raises(ConfigError, match="positive"):
        match_frames([1], [1], tolerance_ns=0)
    with pytest.raises(ConfigError, match="needs frames and pulses"):
        estimate_delay_ns([], [1], PERIOD_NS)
    empty = match_frames([5, 6], [], tolerance_ns=10)
    assert empty.unmatched_frames == (0, 1) and empty.matches == ()
    assert frame_trigger_metadata(Pulse(7, 1234, 99), -150) == {
        "trigger_pulse_id": 7,
        "trigger_board_time_us": 1234,
        "trigger_error_ns": -150,
    }
