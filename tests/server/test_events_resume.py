"""``/v1/events`` resumes: ids, ``Last-Event-ID`` replay from the broker's buffer, ``resync`` when it cannot."""

from __future__ import annotations

import asyncio
import json

import httpx

from server.events import EventBroker, ResyncEvent, StationEvent


def _drain(q: asyncio.Queue) -> list:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


def test_broker_replays_what_a_client_missed_and_resyncs_when_it_cannot():
    async def scenario():
        broker = EventBroker(backlog=8, replay=4)
        assert broker.last_id == broker.first_id - 1
        for i in range(6):
            broker.publish(StationEvent(f"s{i}"))
        ids = [broker.first_id + i for i in range(6)]
        assert broker.last_id == ids[-1]
        # within the buffer (the last 4): exactly the missed ones, in order
        got = _drain(broker.subscribe(after=ids[3]))
        assert [(i, e.state) for i, e in got] == [(ids[4], "s4"), (ids[5], "s5")]
        assert [e.state for _, e in _drain(broker.subscribe(after=ids[1]))] == ["s2", "s3", "s4", "s5"]
        assert _drain(broker.subscribe(after=ids[-1])) == []  # up to date
        # older than the buffer, from an earlier boot, from the future: one resync at the latest id
        for after, why in ((ids[0], "no longer buffered"), (17, "earlier run"), (ids[-1] + 5, "never sent")):
            (item,) = _drain(broker.subscribe(after=after))
            assert item[0] == ids[-1] and isinstance(item[1], ResyncEvent) and why in item[1].reason
        # a later broker (a restarted daemon) starts above every id of this one
        later = EventBroker()
        assert later.first_id > ids[-1]
        # a fresh subscriber gets only what comes next
        q = broker.subscribe()
        broker.publish(StationEvent("next"))
        await asyncio.sleep(0)
        assert [(i, e.state) for i, e in _drain(q)] == [(ids[-1] + 1, "next")]

    asyncio.run(scenario())


def _read(lines, until) -> list[tuple[int | None, str, dict]]:
    """SSE events ``(id, name, data)`` from the line iterator until ``until(events)`` is true."""
    out, cur = [], {}
    for line in lines:
        if line.startswith("id: "):
            cur["id"] = int(line[4:])
        elif line.startswith("event: "):
            cur["name"] = line[7:]
        elif line.startswith("data: "):
            cur["data"] = json.loads(line[6:])
        elif line.startswith("retry: "):
            out.append((None, "retry", {"ms": int(line[7:])}))
        elif line == "" and "name" in cur:
            out.append((cur.get("id"), cur["name"], cur["data"]))
            cur = {}
            if until(out):
                return out
    raise AssertionError(f"stream ended early: {out}")


def _stream(live, last_id=None):
    headers = {} if last_id is None else {"Last-Event-ID": str(last_id)}
    return httpx.stream("GET", f"{live.url}/v1/events", headers=headers, timeout=120)


def test_a_reconnect_with_last_event_id_gets_exactly_what_it_missed(live):
    with _stream(live) as r:
        r = r.iter_lines()
        opening = _read(r, lambda ev: any(n == "station" for _, n, _ in ev))
        assert opening[0] == (None, "retry", {"ms": 1000})
        snap_id = opening[1][0]
        job = live.client.post("/v1/inspections", json={"part_id": "resume-1"}).json()["id"]
        seen = _read(r, lambda ev: any(n == "progress" and d["id"] == job and d["stage"] == "done"
                                       for _, n, d in ev))
    ids = [i for i, _, _ in seen]
    assert ids == sorted(ids) and len(set(ids)) == len(ids) and ids[0] > snap_id
    states = [d["state"] for _, n, d in seen if n == "inspection" and d.get("id") == job]
    assert states[0] == "queued" and states[-1] == "done" and "capturing" in states
    # the part's progress: every capture step in order, then processing, then done
    prog = [d for _, n, d in seen if n == "progress" and d["id"] == job]
    steps = [(d["done"], d["total"]) for d in prog if d["stage"] == "capture"]
    total = steps[-1][1]
    assert total >= 24 and steps == [(i, total) for i in range(1, total + 1)]
    # then handed to the workers, each pipeline stage as the worker starts it, then done
    after = [(d["stage"], d["step"], d["done"], d["total"]) for d in prog[len(steps):]]
    assert after[0] == ("processing", None, 0, 1) and after[-1] == ("done", None, 1, 1)
    from algorithms.pipeline import STAGES

    run = STAGES[1:]  # no dehighlight asked for
    expected = [s for s in run if s != "foil"]  # nor foil
    assert [a[1] for a in after[1:-1]] == expected
    assert [a[2:] for a in after[1:-1]] == [(run.index(s), len(run)) for s in expected]  # done = stages before it
    assert prog[0]["part_id"] == "resume-1"

    # resume after the first event seen: the rest again, same ids and payloads, no snapshot first
    with _stream(live, ids[0]) as r:
        rest = _read(r.iter_lines(), lambda ev: len([e for e in ev if e[1] != "retry"]) >= len(seen) - 1)
    replayed = [e for e in rest if e[1] != "retry"]
    assert replayed[: len(seen) - 1] == seen[1:]

    # an id from an earlier run of the daemon: resync, then a station snapshot
    with _stream(live, 5) as r:
        ev = _read(r.iter_lines(), lambda ev: any(n == "station" for _, n, _ in ev))
    assert [n for _, n, _ in ev] == ["retry", "resync", "station"]
    assert "earlier run" in ev[1][2]["reason"] and ev[1][0] == ev[2][0] >= ids[-1]


def test_last_event_id_that_is_not_an_id_is_refused_with_the_reason(live):
    r = live.client.get("/v1/events", headers={"Last-Event-ID": "yesterday"})
    assert r.status_code == 400
    assert "Last-Event-ID" in r.json()["detail"] and "yesterday" in r.json()["detail"]
