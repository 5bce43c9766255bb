"""Station events: the named kinds, the one place each payload is built, and the broker.

Publishers are threads (the rig runner, the job runner's capture thread,
worker-pool callbacks, request handlers). They publish typed events
(:data:`Event`); the broker hands each one to

- **listeners** (:meth:`EventBroker.listen`): plain callables, called
  synchronously on the publishing thread with the event object itself (an
  :class:`InspectionEvent` carries the whole :class:`~server.job.Job`).
  This is the hook for in-process consumers such as an OPC UA server; a
  listener must return quickly (hand work to its own queue) and its
  exceptions are logged, never propagated to the publisher;
- **subscribers** (:meth:`EventBroker.subscribe`): asyncio queues of
  ``(id, event)``, one per ``GET /v1/events`` stream. :meth:`publish` never
  blocks on them: each has a bounded queue, and one that falls too far
  behind gets a ``resync`` event (reload everything) instead of the backlog.

Ids and resuming: every event gets an integer id, strictly increasing for
the life of the broker and across daemon restarts (the first id of a broker
is its start time in microseconds since the epoch, so a later boot starts
above every id an earlier one handed out, unless that one published more
than a million events per second of uptime). The broker keeps the last
``replay`` events; :meth:`EventBroker.subscribe` with ``after=`` (the
``Last-Event-ID`` of a reconnecting client) first delivers the buffered
events after that id, or a single ``resync`` when the id is older than the
buffer, from an earlier boot, or unknown.

Kinds (:class:`EventKind`) and their payloads on the wire:

``inspection``
    ``id``, ``part_id``, ``kind``, ``state``, ``verdict``, ``error``
    (:class:`InspectionEvent`: a job was accepted or changed state); or
    ``id`` and ``state: "deleted"`` (:class:`InspectionDeleted`).
``station``
    ``state``, ``reason`` (:class:`StationEvent`: the station state changed).
``devices``
    ``devices`` (:class:`DevicesEvent`: the device list or a device's health changed).
``calibration``
    ``kind``, ``version`` (:class:`CalibrationEvent`: a new calibration is in force).
``progress``
    ``id``, ``part_id``, ``stage``, ``done``, ``total``, ``step`` (:class:`ProgressEvent`:
    the part in flight; ``capture`` after every step of the light sequence,
    ``processing`` when it is handed to the workers and again with ``step`` at
    each pipeline stage, ``done`` when its result is in).
``shift``
    ``started_at`` (:class:`ShiftEvent`: the shift was reset or a failure
    acknowledged; the status page re-reads its shift and fault panels).
``resync``
    ``reason`` (:class:`ResyncEvent`: the subscriber missed events).

Wire format (text/event-stream)::

    id: 17
    event: inspection
    data: {"id": "...", "state": "done", ...}

A new kind is a new member of :class:`EventKind`, a frozen dataclass with ``kind`` and
``payload()``, and a member of :data:`Event`.
"""

from __future__ import annotations

import asyncio
import enum
import collections
import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, ClassVar, Union

from server.job import Job

__all__ = ["EventBroker", "format_sse", "EventKind", "Event", "InspectionEvent", "InspectionDeleted",
           "StationEvent", "DevicesEvent", "CalibrationEvent", "ProgressEvent", "ShiftEvent", "ResyncEvent",
           "Listener"]

log = logging.getLogger("relief.events")


class EventKind(str, enum.Enum):
    """The ``event:`` names of the stream."""

    INSPECTION = "inspection"
    STATION = "station"
    DEVICES = "devices"
    CALIBRATION = "calibration"
    PROGRESS = "progress"
    SHIFT = "shift"
    RESYNC = "resync"


@dataclass(frozen=True)
class InspectionEvent:
    """A job was accepted or changed state; ``job`` is the job as stored after the change.

    For a listener, ``job.state`` tells the lifecycle step: ``queued``
    (accepted), ``capturing`` (the rig started on it), ``processing``
    (frames stored, handed to the workers), ``done`` (result ready:
    ``job.verdict``, ``job.metrics``, ``job.artifacts``), ``failed``
    (``job.error``), ``cancelled``.
    """

    job: Job
    kind: ClassVar[EventKind] = EventKind.INSPECTION

    def payload(self) -> dict:
        j = self.job
        return {"id": j.id, "part_id": j.part_id, "kind": j.kind, "state": j.state, "verdict": j.verdict,
                "error": j.error}


@dataclass(frozen=True)
class InspectionDeleted:
    """A finished job was deleted (by a client or by retention)."""

    id: str
    kind: ClassVar[EventKind] = EventKind.INSPECTION

    def payload(self) -> dict:
        return {"id": self.id, "state": "deleted"}


@dataclass(frozen=True)
class StationEvent:
    """The station state (``idle``, ``capturing``, ``processing``, ``calibrating``, ``fault``) changed."""

    state: str
    reason: str | None = None
    kind: ClassVar[EventKind] = EventKind.STATION

    def payload(self) -> dict:
        return {"state": self.state, "reason": self.reason}


@dataclass(frozen=True)
class DevicesEvent:
    """The rig's device list (identity, health) changed; items as in ``StationPublic.devices``."""

    devices: tuple[dict, ...]
    kind: ClassVar[EventKind] = EventKind.DEVICES

    def payload(self) -> dict:
        return {"devices": list(self.devices)}


@dataclass(frozen=True)
class CalibrationEvent:
    """A calibration of ``kind`` (``chrome`` or ``flat-field``) was stored as ``version`` and is in force."""

    calibration: str
    version: int
    kind: ClassVar[EventKind] = EventKind.CALIBRATION

    def payload(self) -> dict:
        return {"kind": self.calibration, "version": self.version}


@dataclass(frozen=True)
class ProgressEvent:
    """Progress of inspection ``id``: ``stage`` is ``capture`` (``done`` of ``total``
    sequence steps, dark and ambient frames included), ``processing`` or ``done``
    (``done == total == 1``). ``processing`` first carries ``done = 0, total = 1``
    and ``step = None`` (handed to the workers); then, as the worker starts each
    pipeline stage (:data:`algorithms.pipeline.STAGES`), ``step`` names it
    (``solve``, ``views``, ``depth``, ``foil``, ``verdict``; ``dehighlight``
    first when asked for) with ``done`` = the stages before it and ``total`` =
    the stages the run can announce."""

    id: str
    part_id: str
    stage: str
    done: int
    total: int
    step: str | None = None
    kind: ClassVar[EventKind] = EventKind.PROGRESS

    def payload(self) -> dict:
        return {"id": self.id, "part_id": self.part_id, "stage": self.stage, "done": self.done,
                "total": self.total, "step": self.step}


@dataclass(frozen=True)
class ShiftEvent:
    """The shift (``server.shift``) was reset, or failed parts were acknowledged; ``started_at`` in Unix s."""

    started_at: float
    kind: ClassVar[EventKind] = EventKind.SHIFT

    def payload(self) -> dict:
        return {"started_at": self.started_at}


@dataclass(frozen=True)
class ResyncEvent:
    """The subscriber lost events; it should reload its state."""

    reason: str
    kind: ClassVar[EventKind] = EventKind.RESYNC

    def payload(self) -> dict:
        return {"reason": self.reason}


Event = Union[InspectionEvent, InspectionDeleted, StationEvent, DevicesEvent, CalibrationEvent, ProgressEvent,
              ShiftEvent, ResyncEvent]
Listener = Callable[[Event], None]


def format_sse(event_id: int, event: Event) -> bytes:
    """One event in text/event-stream framing."""
    data = json.dumps(event.payload(), default=str)
    return f"id: {event_id}\nevent: {event.kind.value}\ndata: {data}\n\n".encode()


class EventBroker:
    """Fan-out of typed events to listeners (sync callables) and asyncio subscribers.

    Parameters
    ----------
    backlog : int
        Events held per subscriber before it is told to resync.

    replay : int
        Events kept for clients that reconnect with ``Last-Event-ID``.
    """

    def __init__(self, backlog: int = 256, replay: int = 1024):
        if backlog < 1 or replay < 1:
            raise ValueError(f"backlog ({backlog}) and replay ({replay}) must be at least 1")
        self._backlog = backlog
        self.first_id = time.time_ns() // 1000
        self._last_id = self.first_id - 1
        self._buffer: collections.deque[tuple[int, Event]] = collections.deque(maxlen=replay)
        self._lock = threading.Lock()
        self._subs: set[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = set()
        self._listeners: list[Listener] = []
        self._closed = False

    def listen(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(event)`` for every event from now on; returns a function that stops it.

        The listener runs on the publishing thread, in publication order for
        that thread; it must not block, and what it raises is logged and dropped.
        """
        with self._lock:
            self._listeners.append(listener)

        def stop() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return stop

    @property
    def last_id(self) -> int:
        """The id of the latest event published (``first_id - 1`` before the first)."""
        return self._last_id

    def subscribe(self, after: int | None = None) -> asyncio.Queue:
        """A new queue on the running loop; items are ``(id, event)`` or ``None`` (closed).

        Parameters
        ----------
        after : int, optional
            The last event id the client saw (``Last-Event-ID``). The queue
            then starts with the buffered events after it, or with one
            ``(last_id, ResyncEvent)`` when they are no longer all buffered
            (or ``after`` is from another boot, or in the future).
        """
        q: asyncio.Queue = asyncio.Queue(self._backlog + 1)
        with self._lock:  # the same lock as publish: nothing is both replayed and delivered, nothing lost
            if after is not None:
                for item in self._missed(after):
                    q.put_nowait(item)
            self._subs.add((asyncio.get_running_loop(), q))
            if self._closed:
                q.put_nowait(None)
        return q

    def _missed(self, after: int) -> list[tuple[int, Event]]:
        """Buffered events after id ``after``, or one resync item (call with the lock held)."""
        if after == self._last_id:
            return []
        oldest = self._buffer[0][0] if self._buffer else self._last_id + 1
        if after < self.first_id - 1:
            reason = f"event {after} is from an earlier run of the daemon"
        elif after > self._last_id:
            reason = f"event {after} was never sent (the latest is {self._last_id})"
        elif after < oldest - 1:
            reason = f"events after {after} are no longer buffered (the oldest kept is {oldest})"
        else:
            missed = [item for item in self._buffer if item[0] > after]
            if len(missed) < self._backlog:
                return missed
            reason = f"{len(missed)} events were missed, more than a subscriber holds"
        return [(self._last_id, ResyncEvent(reason))]

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._subs = {s for s in self._subs if s[1] is not q}

    def publish(self, event: Event) -> None:
        """Send one event to every listener and subscriber (from any thread).

        Subscribers get their events in id order: the id is drawn and the
        hand-over to each subscriber's loop scheduled under one lock.
        """
        gone = []
        with self._lock:
            self._last_id += 1
            item = (self._last_id, event)
            self._buffer.append(item)
            listeners = list(self._listeners)
            for loop, q in self._subs:
                try:
                    loop.call_soon_threadsafe(self._put, q, item)
                except RuntimeError:  # loop closed: that subscriber is gone
                    gone.append(q)
        for q in gone:
            self.unsubscribe(q)
        for listener in listeners:
            try:
                listener(event)
            except Exception:  # a consumer's bug must not stop the station
                log.exception("event listener %r failed on %s", listener, event.kind.value)

    def _put(self, q: asyncio.Queue, item) -> None:
        if q.qsize() >= self._backlog:
            while not q.empty():
                q.get_nowait()
            item = (item[0], ResyncEvent("subscriber fell behind"))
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
