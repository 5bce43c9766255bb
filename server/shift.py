"""The shift: pass / fail counters since the start of the shift, persisted across restarts.

A shift starts when the daemon first runs on a data folder and again at
every reset (``POST /v1/shift/reset`` with the API token, or the status
page's reset form, which asks for the token). The counters count
**inspections** (captures at the station; uploaded analyses are not parts
of the line) that finished after the shift started:

``pass`` / ``fail``
    ``done`` with that verdict;
``no_verdict``
    ``done`` but no rule could be checked;
``error``
    ``failed`` (the capture or the processing failed: the part was not judged).

Yield is ``pass / (pass + fail + no_verdict + error)``: every part that
left the station unjudged counts against it. The state lives in
``<data>/shift.json``, rewritten atomically (temporary file + rename) at
every count, so a restart (or a crash) keeps the shift; a part is counted
once (its id is remembered until the shift is reset). The state also keeps
``acked_seq``: failed inspections up to that store sequence number have been
acknowledged on the status page (``server.ui_faults``), and ``acked_fault``:
the device-fault reason last acknowledged.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from server.events import EventBroker, InspectionEvent, ShiftEvent
from server.job import Job

__all__ = ["Shift", "COUNTS", "Part", "TREND_PARTS"]

log = logging.getLogger("relief.shift")

#: The counters, in display order.
COUNTS = ("pass", "fail", "no_verdict", "error")

#: Finished inspections kept in memory for the trend charts.
TREND_PARTS = 200

#: Ids of counted parts remembered (a part finishing twice, e.g. reprocessed after a crash, counts once).
_REMEMBER = 1000


def _limit(job: Job, rule: str):
    return next((c.get("limit") for c in (job.metrics or {}).get("checks", []) if c.get("rule") == rule), None)


@dataclass(frozen=True)
class Part:
    """What the trend charts need of one finished inspection (mm, s, fraction 0..1; ``None``: not measured).

    ``process_s`` is the pipeline's own time (``metrics.timings.pipeline``),
    else the job's process time; the limits are the ones its verdict used.
    """

    id: str
    state: str
    verdict: str | None
    finished_at: float | None
    misalignment_mm: float | None
    misalignment_limit: float | None
    process_s: float | None
    valid_fraction: float | None
    valid_limit: float | None

    @classmethod
    def of(cls, job: Job) -> "Part":
        m = job.metrics or {}
        pipe = (m.get("timings") or {}).get("pipeline")
        return cls(job.id, job.state, job.verdict, job.finished_at, m.get("foil_misalignment_mm"),
                   _limit(job, "max_foil_misalignment_mm"), pipe if pipe is not None else job.timings()["process_s"],
                   m.get("valid_fraction"), _limit(job, "min_valid_fraction"))


class Shift:
    """Counters of the current shift, kept up to date from the broker's inspection events.

    Parameters
    ----------
    data_dir : Path
        Holds ``shift.json``.
    broker : EventBroker
        Its ``done`` / ``failed`` inspection events are counted; a reset
        publishes a :class:`~server.events.ShiftEvent`.
    history : callable, optional
        ``() -> jobs, newest first`` (``JobStore.list``): read once, to start
        the trend of the last :data:`TREND_PARTS` parts after a restart;
        from then on the trend follows the events (no store read per page).
    """

    def __init__(self, data_dir: str | Path, broker: EventBroker, history: Callable[[], list[Job]] | None = None):
        self.path = Path(data_dir) / "shift.json"
        self.broker = broker
        self._lock = threading.Lock()
        self._state = self._load() or self._fresh(time.time(), acked_seq=0)
        self._save()
        done = [j for j in (history() if history is not None else [])
                if j.kind == "inspection" and j.state in ("done", "failed")]
        self._trail: collections.deque[Part] = collections.deque((Part.of(j) for j in done[:TREND_PARTS][::-1]),
                                                                 maxlen=TREND_PARTS)
        self._stop = broker.listen(self._on_event)

    @staticmethod
    def _fresh(started_at: float, *, acked_seq: int) -> dict:
        return {"started_at": started_at, "counts": dict.fromkeys(COUNTS, 0), "counted": [], "acked_seq": acked_seq,
                "acked_fault": None}

    def _load(self) -> dict | None:
        try:
            state = json.loads(self.path.read_text())
            counts = {k: int(state["counts"].get(k, 0)) for k in COUNTS}
            return {"started_at": float(state["started_at"]), "counts": counts,
                    "counted": [str(i) for i in state.get("counted", [])][-_REMEMBER:],
                    "acked_seq": int(state.get("acked_seq", 0)),
                    "acked_fault": None if state.get("acked_fault") is None else str(state["acked_fault"])}
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            log.warning("%s is unreadable (%s): a new shift starts", self.path, exc)
            return None

    def _save(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self._state))
        os.replace(tmp, self.path)

    def close(self) -> None:
        """Stop counting (daemon shutdown)."""
        self._stop()

    # -- reading ---------------------------------------------------------
    @property
    def started_at(self) -> float:
        return self._state["started_at"]

    @property
    def acked_seq(self) -> int:
        return self._state["acked_seq"]

    @property
    def acked_fault(self) -> str | None:
        return self._state["acked_fault"]

    def recent(self) -> list[Part]:
        """The last :data:`TREND_PARTS` finished inspections, oldest first."""
        with self._lock:
            return list(self._trail)

    def snapshot(self) -> dict:
        """``started_at`` (Unix s), ``counts`` (:data:`COUNTS`), ``parts``, ``yield`` (0..1 or ``None``)."""
        with self._lock:
            counts = dict(self._state["counts"])
            started = self._state["started_at"]
        parts = sum(counts.values())
        return {"started_at": started, "counts": counts, "parts": parts,
                "yield": counts["pass"] / parts if parts else None}

    # -- writing ---------------------------------------------------------
    def _on_event(self, event) -> None:
        if not isinstance(event, InspectionEvent):
            return
        job = event.job
        if job.kind != "inspection" or job.state not in ("done", "failed"):
            return
        if job.state == "failed":
            key = "error"
        else:
            key = job.verdict if job.verdict in ("pass", "fail") else "no_verdict"
        with self._lock:
            if job.id in self._state["counted"]:
                return
            if not any(p.id == job.id for p in list(self._trail)[-8:]):
                self._trail.append(Part.of(job))
            if (job.finished_at or time.time()) < self._state["started_at"]:
                return
            self._state["counts"][key] += 1
            self._state["counted"] = (self._state["counted"] + [job.id])[-_REMEMBER:]
            self._save()

    def reset(self, now: float | None = None) -> dict:
        """Start a new shift now: counters to zero (acknowledgements kept); returns :meth:`snapshot`."""
        with self._lock:
            acked = self._state
            self._state = self._fresh(time.time() if now is None else now, acked_seq=acked["acked_seq"])
            self._state["acked_fault"] = acked["acked_fault"]
            self._save()
        snap = self.snapshot()
        self.broker.publish(ShiftEvent(snap["started_at"]))
        return snap

    def acknowledge(self, *, seq: int | None = None, fault: str | None = None) -> dict:
        """An operator saw the failed inspections up to store sequence ``seq`` and/or the device fault
        whose reason is ``fault``; returns ``{"acked_seq", "acked_fault"}``."""
        with self._lock:
            if seq is not None and seq > self._state["acked_seq"]:
                self._state["acked_seq"] = int(seq)
            if fault is not None:
                self._state["acked_fault"] = fault
            self._save()
            out = {"acked_seq": self._state["acked_seq"], "acked_fault": self._state["acked_fault"]}
        self.broker.publish(ShiftEvent(self.started_at))
        return out
