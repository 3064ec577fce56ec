"""Software synchronisation of free-running cameras: frames grouped into framesets by monotonic timestamp.

Free-running cameras (UVC webcams, OAK devices without a sync cable) expose at the same nominal rate but each at its
own phase. The approximate-time policy here groups them into framesets:

- Framesets are windows `[reference - tolerance, reference + tolerance]` one frame period apart; each view
  contributes the one frame in the window nearest the reference. The tolerance defaults to half the frame period (and
  may not be more), so a frameset spans at most one period: the array is in sync to about +-1/2 frame (16.7 ms at
  30 fps). Hardware triggering is good to under 10 us; this is not that.
- The first window is placed so that its edges fall in the largest gap between the cameras' phases (least sensitive
  to jitter); each later window is one period on, nudged a quarter of the way towards the middle of the previous
  complete frameset, so slow drift of the cameras' clocks is followed without one frame's jitter moving the edges.
- A frame is never used twice: a frame in a window but not chosen, or older than every window, is `skipped`.
- Drops are found from gaps in each view's sequence numbers, and reported with the frameset that takes (or skips)
  the first frame after the gap.
- A frameset lacking a view (a dropped frame, a stalled or unplugged camera) is emitted with that view in `missing`
  once the other views are two periods (`late_ns`) past the window: incomplete framesets are reported, never
  silently padded.

`ApproximateTimeGrouper` is the pure algorithm (push frames, get framesets); `SoftwareSync` is its thread-safe shell
that the streaming cameras share: reader threads push, `request()` hands a trigger the view's frame of the next
frameset.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any

from rig.errors import ConfigError, DeviceError, FrameDropped
from rig.protocols import Status
from rig.types import Frame

SOFTWARE_SYNC = "software grouping"
RECENTRE_GAIN = 0.25  # share of the gap between a complete frameset's middle and its reference taken per frameset


@dataclass(frozen=True)
class StampedFrame:
    """One frame as the grouper sees it: its view, monotonic timestamp (ns), sequence number and payload."""

    view: Hashable
    timestamp_ns: int
    sequence: int
    item: Any = None


@dataclass(frozen=True)
class GroupedFrameset:
    """One software frameset.

    members: view -> the frame chosen for this window; missing: views with no frame in it.
    drops: view -> frames lost (sequence gaps) just before the frames this frameset takes (or skips) and not reported
    yet; skipped: view -> frames delivered but not
    used since the previous frameset (outside every window, or a second frame in one window).
    """

    index: int
    reference_ns: int
    tolerance_ns: int
    members: dict[Hashable, StampedFrame]
    missing: tuple[Hashable, ...] = ()
    drops: dict[Hashable, int] = field(default_factory=dict)
    skipped: dict[Hashable, int] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return not self.missing

    @property
    def spread_ns(self) -> int:
        """Latest minus earliest member timestamp (0 for fewer than two members)."""
        stamps = [m.timestamp_ns for m in self.members.values()]
        return max(stamps) - min(stamps) if len(stamps) > 1 else 0

    @property
    def earliest_ns(self) -> int:
        return min((m.timestamp_ns for m in self.members.values()), default=self.reference_ns)


def phase_centre(offsets_ns: Iterable[int], period_ns: int) -> int:
    """The centre (in [0, period)) of the shortest arc of the phase circle holding every offset: the middle of the
    complement of the largest gap between consecutive phases."""
    phases = sorted(int(o) % period_ns for o in offsets_ns)
    if not phases:
        return 0
    gaps = [(phases[(i + 1) % len(phases)] - phases[i]) % period_ns for i in range(len(phases))]
    if len(phases) == 1:
        return phases[0]
    widest = max(range(len(gaps)), key=lambda i: gaps[i])
    start = phases[(widest + 1) % len(phases)]  # the arc starts after the widest gap ...
    length = period_ns - gaps[widest]  # ... and ends where that gap begins
    return (start + length // 2) % period_ns


class ApproximateTimeGrouper:
    """Groups per-view timestamp streams into framesets (see the module docstring for the policy).

    views: every view expected in a frameset. period_ns: the nominal frame period. tolerance_ns: a member's largest
    distance from its frameset's reference, default half the period (at most half). late_ns: how far the other views
    may run ahead of a view's window before that view is declared missing from it (and before grouping starts
    without a view that has not delivered yet), default two periods; it must exceed the spread of the cameras'
    delivery latencies. max_pending: frames kept per view before grouping starts (older ones are skipped).
    Frames of one view must be pushed in capture order; views may interleave in any order.
    """

    def __init__(
        self,
        views: Iterable[Hashable],
        period_ns: int,
        tolerance_ns: int | None = None,
        late_ns: int | None = None,
        max_pending: int = 8,
    ):
        self.views = tuple(views)
        if not self.views:
            raise ConfigError("software sync needs at least one camera")
        if period_ns <= 0:
            raise ConfigError(f"software sync: the frame period must be positive (got {period_ns} ns)")
        self.period_ns = int(period_ns)
        self.tolerance_ns = self.period_ns // 2 if tolerance_ns is None else int(tolerance_ns)
        if not 0 < self.tolerance_ns <= self.period_ns // 2:
            raise ConfigError(
                f"software sync tolerance {self.tolerance_ns} ns must be > 0 and at most half the frame period "
                f"({self.period_ns // 2} ns), or one frame could belong to two framesets"
            )
        self.late_ns = 2 * self.period_ns if late_ns is None else int(late_ns)
        self.max_pending = max_pending
        self._pending: dict[Hashable, deque[StampedFrame]] = {v: deque() for v in self.views}
        self._last_sequence: dict[Hashable, int] = {}
        self._last_stamp: dict[Hashable, int] = {}
        self._drops = dict.fromkeys(self.views, 0)
        self._skipped = dict.fromkeys(self.views, 0)
        self._gap_before: dict[tuple[Hashable, int], int] = {}
        self._latest_ns: int | None = None
        self._reference_ns: int | None = None
        self._index = 0
        self.totals = {"frames": 0, "used": 0, "skipped": 0, "drops": 0, "framesets": 0, "incomplete": 0}

    # --- input ------------------------------------------------------------------------------------------------------
    def push(self, frame: StampedFrame) -> list[GroupedFrameset]:
        """Add one frame; returns the framesets this completes (oldest first)."""
        view = frame.view
        if view not in self._pending:
            raise ConfigError(
                f"software sync: unknown view {view!r} (expected one of {', '.join(map(str, self.views))})"
            )
        self.totals["frames"] += 1
        last_stamp = self._last_stamp.get(view)
        if last_stamp is not None and frame.timestamp_ns < last_stamp:  # out of order: never matched, but counted
            self._skip(view, [frame])
            return []
        last_sequence = self._last_sequence.get(view)
        if last_sequence is not None and frame.sequence > last_sequence + 1:
            gap = frame.sequence - last_sequence - 1
            self._gap_before[(view, frame.sequence)] = gap  # reported with the frameset that takes this frame
            self.totals["drops"] += gap
        self._last_sequence[view] = frame.sequence  # a sequence that goes back (a restarted stream) counts no drops
        self._last_stamp[view] = frame.timestamp_ns
        self._latest_ns = frame.timestamp_ns if self._latest_ns is None else max(self._latest_ns, frame.timestamp_ns)
        pending = self._pending[view]
        pending.append(frame)
        if self._reference_ns is None:
            while len(pending) > self.max_pending:
                self._skip(view, [pending.popleft()])
            self._maybe_start()
        return self._emit_ready()

    def flush(self) -> list[GroupedFrameset]:
        """End of the streams: emit the windows that hold frames still pending (views without one are missing);
        frames left over are skipped."""
        out: list[GroupedFrameset] = []
        if self._reference_ns is None:
            self._maybe_start(force=True)
        while self._reference_ns is not None and any(self._pending.values()):
            self._skip_empty_windows()
            frameset = self._emit(self._reference_ns)
            if frameset is not None:
                out.append(frameset)
        return out

    def unreported(self) -> dict[str, dict[Hashable, int]]:
        """Drops and skipped frames counted since the last frameset (reported with the next one, if any comes)."""
        return {
            "drops": {v: n for v, n in self._drops.items() if n},
            "skipped": {v: n for v, n in self._skipped.items() if n},
        }

    # --- the policy -------------------------------------------------------------------------------------------------
    def _skip(self, view: Hashable, frames: Iterable[StampedFrame] = ()) -> None:
        count = 0
        for frame in frames:
            self._take(frame)
            count += 1
        self._skipped[view] += count
        self.totals["skipped"] += count

    def _take(self, frame: StampedFrame) -> StampedFrame:
        """A frame leaves the pending queue: the drops found before it now count."""
        self._drops[frame.view] += self._gap_before.pop((frame.view, frame.sequence), 0)
        return frame

    def _maybe_start(self, force: bool = False) -> None:
        heads = {v: q[0].timestamp_ns for v, q in self._pending.items() if q}
        if not heads:
            return
        span = self._latest_ns - min(heads.values()) if self._latest_ns is not None else 0
        if len(heads) < len(self.views) and not force and span <= self.late_ns:
            return  # wait for every view's first frame, unless the others are late_ns ahead
        newest = max(heads.values())
        centre = phase_centre((t - newest for t in heads.values()), self.period_ns)
        reference = newest + centre
        while reference - self.tolerance_ns > newest:  # the first window must hold the newest head
            reference -= self.period_ns
        while reference + self.tolerance_ns < newest:
            reference += self.period_ns
        self._reference_ns = reference

    def _closed(self, view: Hashable, reference: int) -> bool:
        """No frame of `view` can still arrive in the window at `reference`."""
        end = reference + self.tolerance_ns
        pending = self._pending[view]
        if pending and pending[-1].timestamp_ns > end:
            return True
        return self._latest_ns is not None and self._latest_ns > end + self.late_ns  # the view is late: missing

    def _emit_ready(self) -> list[GroupedFrameset]:
        out = []
        while self._reference_ns is not None:
            self._skip_empty_windows()
            if not all(self._closed(v, self._reference_ns) for v in self.views):
                break
            frameset = self._emit(self._reference_ns)
            if frameset is not None:
                out.append(frameset)
        return out

    def _skip_empty_windows(self) -> None:
        """Move the reference on by whole periods past windows no view has a frame in (after a pause of every
        stream, or a clock jump), instead of emitting empty framesets."""
        assert self._reference_ns is not None
        heads = [q[0].timestamp_ns for q in self._pending.values() if q]
        if heads and min(heads) > self._reference_ns + self.tolerance_ns:
            windows = (min(heads) - (self._reference_ns - self.tolerance_ns)) // self.period_ns
            self._reference_ns += windows * self.period_ns

    def _emit(self, reference: int) -> GroupedFrameset | None:
        """Close the window at `reference`; None (and no frameset index used) when no view has a frame in it."""
        start, end = reference - self.tolerance_ns, reference + self.tolerance_ns
        members: dict[Hashable, StampedFrame] = {}
        for view in self.views:
            pending = self._pending[view]
            while pending and pending[0].timestamp_ns < start:
                self._skip(view, [pending.popleft()])
            candidates = []
            while pending and pending[0].timestamp_ns <= end:
                candidates.append(self._take(pending.popleft()))
            if candidates:
                chosen = min(candidates, key=lambda f: abs(f.timestamp_ns - reference))
                members[view] = chosen
                self._skip(view, [f for f in candidates if f is not chosen])
        if not members:
            self._reference_ns = reference + self.period_ns
            return None
        missing = tuple(v for v in self.views if v not in members)
        frameset = GroupedFrameset(
            index=self._index,
            reference_ns=reference,
            tolerance_ns=self.tolerance_ns,
            members=members,
            missing=missing,
            drops={v: n for v, n in self._drops.items() if n},
            skipped={v: n for v, n in self._skipped.items() if n},
        )
        self._drops = dict.fromkeys(self.views, 0)
        self._skipped = dict.fromkeys(self.views, 0)
        self._index += 1
        self.totals["framesets"] += 1
        self.totals["used"] += len(members)
        self.totals["incomplete"] += bool(missing)
        if not missing:  # follow the array's own clock (its drift), from complete framesets only, smoothed so that
            # one frame's jitter at the edge of the phases does not move the window edges
            stamps = [m.timestamp_ns for m in members.values()]
            reference += round(RECENTRE_GAIN * ((min(stamps) + max(stamps)) // 2 - reference))
        self._reference_ns = reference + self.period_ns
        return frameset


def sync_description(fps: float, tolerance_ns: int | None = None) -> dict[str, Any]:
    """What the manifest records about software sync: its kind, the tolerance and the accuracy in words."""
    period_ns = round(1e9 / fps)
    tolerance = period_ns // 2 if tolerance_ns is None else tolerance_ns
    return {
        "kind": SOFTWARE_SYNC,
        "policy": "approximate time",
        "period_ns": period_ns,
        "tolerance_ns": tolerance,
        "accuracy": f"+-1/2 frame ({tolerance / 1e6:.1f} ms at {fps:g} fps); a hardware trigger is < 10 us",
    }


class _Epoch:
    """One trigger of the array: every request made while it waits is served by the same frameset."""

    def __init__(self, created_ns: int):
        self.created_ns = created_ns
        self.requests: dict[Hashable, Status] = {}


class SoftwareSync:
    """Thread-safe software sync shared by the free-running cameras of one rig.

    Reader threads `push(view, frame)` every frame they receive; `request(view)` (a camera's trigger) returns a
    Status that completes with that view's frame of the first frameset exposed wholly after the request. Requests made
    while an earlier one still waits join it, so triggering every camera in a loop gets one frameset. A view missing
    from that frameset fails its request with FrameDropped (a retry gets a later frameset).
    Frames handed out carry `metadata["sync"]` and the frameset's reference, spread and drops.
    """

    def __init__(self, views: Iterable[Hashable], fps: float, tolerance_ns: int | None = None):
        self.fps = float(fps)
        self.grouper = ApproximateTimeGrouper(views, round(1e9 / fps), tolerance_ns)
        self._lock = threading.Lock()
        self._epochs: list[_Epoch] = []
        self._subscribers: list[Callable[[GroupedFrameset], None]] = []
        self._failed: dict[Hashable, BaseException] = {}

    @property
    def views(self) -> tuple[Hashable, ...]:
        return self.grouper.views

    def describe(self) -> dict[str, Any]:
        return sync_description(self.fps, self.grouper.tolerance_ns)

    def subscribe(self, callback: Callable[[GroupedFrameset], None]) -> None:
        """Call `callback(frameset)` for every frameset (from a reader thread; it must be quick and not raise)."""
        with self._lock:
            self._subscribers.append(callback)

    def push(self, view: Hashable, frame: Frame) -> None:
        """A reader thread delivers one frame of `view`."""
        stamped = StampedFrame(view, int(frame.timestamp_ns), int(frame.sequence), frame)
        with self._lock:
            self._failed.pop(view, None)
            framesets = self.grouper.push(stamped)
            served = [self._serve(fs) for fs in framesets]
            subscribers = list(self._subscribers)
        for frameset, completions in zip(framesets, served, strict=True):
            for status, result in completions:
                if isinstance(result, BaseException):
                    status.set_exception(result)
                else:
                    status.set_finished(result)
            for callback in subscribers:
                callback(frameset)

    def request(self, view: Hashable, now_ns: int | None = None) -> Status:
        """The frame of `view` in the next frameset (see the class docstring)."""
        status = Status(f"camera {view} software-synchronised frame")
        now = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            failure = self._failed.get(view)
            if failure is not None:
                status.set_exception(failure)
                return status
            epoch = self._epochs[-1] if self._epochs and view not in self._epochs[-1].requests else None
            if epoch is None:
                epoch = _Epoch(now)
                self._epochs.append(epoch)
            epoch.requests[view] = status
        return status

    def fail(self, view: Hashable, error: BaseException) -> None:
        """A camera's stream ended with `error`: its waiting requests (and new ones, until it delivers again) fail."""
        with self._lock:
            self._failed[view] = error
            waiting = [e.requests.pop(view) for e in self._epochs if view in e.requests]
            self._epochs = [e for e in self._epochs if e.requests]
        for status in waiting:
            status.set_exception(error)

    def _serve(self, frameset: GroupedFrameset) -> list[tuple[Status, Any]]:
        """The completions `frameset` brings (called under the lock; completed outside it)."""
        if not self._epochs or frameset.earliest_ns < self._epochs[0].created_ns:
            return []
        epoch = self._epochs.pop(0)
        out: list[tuple[Status, Any]] = []
        for view, status in epoch.requests.items():
            member = frameset.members.get(view)
            if member is None:
                why = "it dropped a frame" if frameset.drops.get(view) else "no frame of it fell in the window"
                out.append(
                    (
                        status,
                        FrameDropped(
                            f"camera {view} has no frame in software frameset {frameset.index} ({why}); "
                            "a retry takes the next frameset"
                        ),
                    )
                )
                continue
            frame = member.item
            if not isinstance(frame, Frame):
                out.append((status, DeviceError(f"camera {view}: the sync received {type(frame).__name__}")))
                continue
            metadata = {
                **frame.metadata,
                "sync": SOFTWARE_SYNC,
                "sync_frameset": frameset.index,
                "sync_reference_ns": frameset.reference_ns,
                "sync_offset_ns": member.timestamp_ns - frameset.reference_ns,
                "sync_spread_ns": frameset.spread_ns,
                "drops": frameset.drops.get(view, 0),
            }
            out.append((status, replace(frame, metadata=metadata)))
        return out
