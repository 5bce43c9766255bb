"""Server-sent events: a broker that fans state changes out to subscribers.

Publishers are threads (the station thread, worker-pool callbacks, request
handlers); subscribers are ``GET /v1/events`` streams on the event loop.
:meth:`EventBroker.publish` is thread-safe and never blocks: each subscriber
has a bounded queue, and a subscriber that falls too far behind gets a
``resync`` event (reload everything) instead of the backlog.

Event names follow ``<component>``: ``inspection`` (``id``, ``part_id``,
``state``, ``verdict``, ``error``), ``station`` (``state``, ``reason``),
``devices`` (the device list). Wire format (text/event-stream)::

    id: 17
    event: inspection
    data: {"id": "...", "state": "done", ...}

"""

from __future__ import annotations

import asyncio
import itertools
import json
import threading

__all__ = ["EventBroker", "format_sse"]


def format_sse(event_id: int, name: str, data: dict) -> bytes:
    """One event in text/event-stream framing."""
    return f"id: {event_id}\nevent: {name}\ndata: {json.dumps(data, default=str)}\n\n".encode()


class EventBroker:
    """Fan-out of ``(id, name, data)`` events to asyncio subscribers.

    Parameters
    ----------
    backlog : int
        Events held per subscriber before it is told to resync.
    """

    def __init__(self, backlog: int = 256):
        self._backlog = backlog
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._subs: set[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = set()
        self._closed = False

    def subscribe(self) -> asyncio.Queue:
        """A new queue on the running loop; items are ``(id, name, data)`` or ``None`` (closed)."""
        q: asyncio.Queue = asyncio.Queue(self._backlog + 1)
        with self._lock:
            self._subs.add((asyncio.get_running_loop(), q))
            if self._closed:
                q.put_nowait(None)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._subs = {s for s in self._subs if s[1] is not q}

    def publish(self, name: str, data: dict) -> None:
        """Send one event to every subscriber (from any thread)."""
        item = (next(self._ids), name, data)
        with self._lock:
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(self._put, q, item)
            except RuntimeError:  # loop closed: that subscriber is gone
                self.unsubscribe(q)

    def _put(self, q: asyncio.Queue, item) -> None:
        if q.qsize() >= self._backlog:
            while not q.empty():
                q.get_nowait()
            item = (item[0], "resync", {"reason": "subscriber fell behind"})
        q.put_nowait(item)

    def close(self) -> None:
        """End every stream (server shutdown)."""
        with self._lock:
            self._closed = True
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(q.put_nowait, None)
            except RuntimeError:
                pass
