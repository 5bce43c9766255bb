"""``GET /v1/events``: server-sent events (see :mod:`server.events`).

A fresh stream opens with ``retry:`` (the reconnect delay a browser's
``EventSource`` uses when the daemon goes away) and a ``station`` snapshot,
then carries every event with its ``id:``. A client that reconnects with
``Last-Event-ID`` (``EventSource`` does so by itself) first gets the events
it missed from the broker's buffer, or a ``resync`` when the gap is too old
(or the daemon restarted in between); every ``resync`` is followed by a
fresh ``station`` snapshot. A comment line every ``KEEPALIVE_S`` seconds
keeps proxies from closing the stream.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Header, Query
from fastapi.responses import StreamingResponse

from server.api.deps import DaemonDep, ReadAuth
from server.errors import ApiError
from server.events import ResyncEvent, StationEvent, format_sse

router = APIRouter(tags=["events"])

KEEPALIVE_S = 15.0
#: Milliseconds a browser waits before reconnecting (the ``retry:`` field).
RETRY_MS = 1000


def _last_event_id(value: str | None) -> int | None:
    if value is None or not value.strip():
        return None
    try:
        return int(value.strip())
    except ValueError:
        raise ApiError(400, "bad_request", f"Last-Event-ID must be an event id (an integer), got {value[:40]!r}")


@router.get("/events", dependencies=[ReadAuth], response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}}},
                       400: {"description": "Last-Event-ID is not an event id"}})
async def events(daemon: DaemonDep, last_event_id: str | None = Header(None, alias="Last-Event-ID"),
                 after_id: str | None = Query(None, alias="after", max_length=40)):
    """Inspection, station, device, calibration and progress events, as text/event-stream.

    With ``Last-Event-ID`` the stream resumes after that event (replay from
    a bounded buffer), or starts with ``resync`` when it cannot. ``?after=``
    does the same for a first connection (the status page passes the id it
    was rendered at, so it needs no re-fetch); the header wins when both are sent.
    """
    after = _last_event_id(last_event_id if last_event_id and last_event_id.strip() else after_id)
    snapshot_id = daemon.broker.last_id
    q = daemon.broker.subscribe(after)

    def snapshot(event_id: int) -> bytes:
        return format_sse(event_id, StationEvent(daemon.jobs.state, daemon.rig.fault_reason))

    async def stream():
        try:
            yield f"retry: {RETRY_MS}\n\n".encode()
            if after is None:
                yield snapshot(snapshot_id)
            while True:
                try:
                    item = await asyncio.wait_for(q.get(), KEEPALIVE_S)
                except asyncio.TimeoutError:
                    yield b": keepalive\n\n"
                    continue
                if item is None:
                    return
                yield format_sse(*item)
                if isinstance(item[1], ResyncEvent):
                    yield snapshot(item[0])
        finally:
            daemon.broker.unsubscribe(q)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
