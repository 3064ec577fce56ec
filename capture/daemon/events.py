"""The event hub behind the daemon's Server-Sent Events stream (`GET /api/events`).

Publishers (the worker thread) call `publish(kind, data)` from any thread; each event gets the next id and is kept
in a ring of the last `keep` events, so a client that reconnects with `Last-Event-ID` (or `?since=N`) misses nothing
that is still in the ring. Subscribers are asyncio queues on the server's event loop; a subscriber that stops
reading and falls `max_backlog` events behind is dropped (its stream ends; an EventSource reconnects and replays).

Event kinds: `status` (daemon state), `job` (a job's state changed), `progress` (a runner event of the running job:
frames_done, frames_total, kind, message), `thumbnail` (a view's thumbnail changed: view, version).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Event:
    id: int
    kind: str
    data: dict[str, Any]
    time: float

    def sse(self) -> bytes:
        """The event in the text/event-stream format."""
        return f"id: {self.id}\nevent: {self.kind}\ndata: {json.dumps(self.data, default=str)}\n\n".encode()


class _Subscriber:
    def __init__(self, loop: asyncio.AbstractEventLoop, job: int | None, max_backlog: int):
        self.loop = loop
        self.job = job
        self.queue: asyncio.Queue[Event | None] = asyncio.Queue()
        self.max_backlog = max_backlog
        self.dropped = False

    def wants(self, event: Event) -> bool:
        return self.job is None or event.data.get("job_id") in (None, self.job)

    def offer(self, event: Event | None) -> None:  # runs on the loop
        if self.dropped:
            return
        if event is not None and self.queue.qsize() >= self.max_backlog:
            self.dropped = True
            event = None
        self.queue.put_nowait(event)


class EventHub:
    def __init__(self, keep: int = 4096, max_backlog: int = 2048):
        self._lock = threading.Lock()
        self._ring: deque[Event] = deque(maxlen=keep)
        self._next_id = 1
        self._subscribers: set[_Subscriber] = set()
        self._max_backlog = max_backlog
        self.closed = False

    @property
    def last_id(self) -> int:
        with self._lock:
            return self._next_id - 1

    def publish(self, kind: str, data: dict[str, Any]) -> Event:
        """Record an event and hand it to every subscriber (thread-safe, never blocks)."""
        with self._lock:
            event = Event(self._next_id, kind, data, time.time())
            self._next_id += 1
            self._ring.append(event)
            subscribers = [s for s in self._subscribers if s.wants(event)]
        for subscriber in subscribers:
            with contextlib.suppress(RuntimeError):  # the loop is closed: the server is gone
                subscriber.loop.call_soon_threadsafe(subscriber.offer, event)
        return event

    def since(self, last_id: int, job: int | None = None) -> list[Event]:
        """The kept events after `last_id` (of one job, plus the daemon-wide ones, when `job` is given)."""
        with self._lock:
            events = [e for e in self._ring if e.id > last_id]
        return [e for e in events if job is None or e.data.get("job_id") in (None, job)]

    def close(self) -> None:
        """End every stream (daemon shutdown); thread-safe."""
        with self._lock:
            self.closed = True
            subscribers = list(self._subscribers)
        for subscriber in subscribers:
            with contextlib.suppress(RuntimeError):
                subscriber.loop.call_soon_threadsafe(subscriber.offer, None)

    async def stream(self, last_id: int | None, job: int | None, heartbeat_s: float = 10.0) -> AsyncIterator[bytes]:
        """The text/event-stream body: the kept events after `last_id` (None: only new ones), then live events,
        with a comment line every `heartbeat_s` so proxies and clients see the connection alive."""
        subscriber = _Subscriber(asyncio.get_running_loop(), job, self._max_backlog)
        with self._lock:
            closed = self.closed
            if not closed:
                self._subscribers.add(subscriber)
            start = self._next_id - 1 if last_id is None else last_id
            if start > self._next_id - 1:  # an id of a previous daemon (a page open across a restart): all is new
                start = 0
        try:
            yield b"retry: 1000\n\n"
            sent = start
            for event in self.since(start, job):
                yield event.sse()
                sent = event.id
            if closed:
                return
            while True:
                try:
                    event = await asyncio.wait_for(subscriber.queue.get(), heartbeat_s)
                except TimeoutError:
                    yield b": keepalive\n\n"
                    continue
                if event is None:
                    return
                if event.id > sent:  # an event both replayed and queued is sent once
                    yield event.sse()
                    sent = event.id
        finally:
            with self._lock:
                self._subscribers.discard(subscriber)
