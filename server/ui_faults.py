"""Faults first: the banners at the top of the status page, each saying what to do.

Two kinds, newest first:

device fault
    while the station state is ``fault``: the rig's reason, what to do per
    faulted device kind (lights: "LED controller not answering on its serial
    port: check its USB/serial cable and its power supply"), and that the
    station retries every ``reopen_s`` seconds. It goes by itself when a
    retry succeeds. Acknowledged (the same reason), it shrinks to one line
    that still says the station is stopped; a new fault shows in full again.
failed parts
    inspections that ended ``failed`` after the last acknowledgement
    (``Shift.acked_seq``): the part, the error, and what to do for that
    error. They stay until acknowledged.

Acknowledging is a write: the form posts the API token with it
(``/ui/faults/ack``), ``POST /v1/faults/ack`` takes a Bearer token; the
acknowledgement is kept in ``shift.json`` so it survives a restart.
"""

from __future__ import annotations

import re
from html import escape

from server.job import Job

__all__ = ["faults_fragment", "DEVICE_ADVICE", "failure_advice"]

#: What an operator does about a faulted device, by device kind.
DEVICE_ADVICE = {
    "lights": "LED controller not answering on its serial port: check its USB/serial cable and its power supply",
    "imager": "camera not answering: check its cable (USB or network) and its power supply",
}

#: What to do about a failed part, by how its error starts (first match wins).
_FAILURE_ADVICE = (
    ("capture failed", "the capture failed: check the lights and the camera (the station panel shows which "
                       "device), then send the part again"),
    ("interrupted", "the daemon stopped during this part's capture: send the part again"),
    ("worker process died", "a worker process died twice on this part: send it again; if it repeats, keep the "
                            "part aside and report it with the daemon log"),
    ("worker pool unavailable", "the worker pool is down: restart the daemon (relief serve), then send the part again"),
    ("processing failed", "the part's images could not be processed: send it again; if it repeats, keep the part "
                          "aside and report the error"),
)


def _e(v) -> str:
    return escape("" if v is None else str(v))


def failure_advice(error: str | None) -> str:
    """What an operator does about a part that failed with ``error``."""
    text = (error or "").lower()
    return next((a for prefix, a in _FAILURE_ADVICE if text.startswith(prefix)),
                "send the part again; if it repeats, report it with the part id and the error")


def _form(fields: dict, label: str) -> str:
    hidden = "".join(f'<input type="hidden" name="{_e(k)}" value="{_e(v)}">' for k, v in fields.items())
    return (f'<form class="ack" method="post" action="/ui/faults/ack">{hidden}'
            '<label>API token <input type="password" name="token" autocomplete="current-password" required></label>'
            f' <button type="submit">{_e(label)}</button></form>')


def _device(st: dict, retry_s: float, acked_fault: str | None) -> str:
    if st["state"] != "fault":
        return ""
    reason = st["reason"] or "a device failed"
    if acked_fault == reason:
        return (f'<div class="fault-banner acked" role="status"><strong>FAULT (acknowledged):</strong>'
                f' station stopped: {_e(reason)}; retrying every {retry_s:g} s</div>')
    bad = [d for d in st["devices"] if not d.get("healthy")]
    advice = [DEVICE_ADVICE.get(d.get("kind"), f"{d.get('kind')} {d.get('name')} not answering: check its cable"
                                                " and power") for d in bad]
    # a rig that could not open reports no devices; its reason names the one that failed ("open lights: ...")
    advice = advice or [a for kind, a in DEVICE_ADVICE.items() if re.search(rf"\b{kind}\b", reason)]
    advice = advice or ["check the devices' cables and power"]
    return (f'<div class="fault-banner" role="alert"><strong>FAULT: station stopped</strong>'
            f' <span class="what">{_e(reason)}</span>'
            f'<ul class="todo">{"".join(f"<li>{_e(a)}</li>" for a in dict.fromkeys(advice))}</ul>'
            f'<p>The station retries every {retry_s:g} s and resumes by itself once the device answers;'
            f' parts sent meanwhile are refused (503).</p>{_form({"fault": reason}, "acknowledge")}</div>')


def _failed(failed: list[Job]) -> str:
    if not failed:
        return ""
    items = "".join(
        f'<li><a href="/inspections/{_e(j.id)}">part {_e(j.part_id)}</a>: {_e(j.error or "failed")}'
        f'<br><span class="todo">What to do: {_e(failure_advice(j.error))}</span></li>' for j in failed)
    n = len(failed)
    return (f'<div class="fault-banner failed-parts" role="alert"><strong>FAILED: {n} part{"s" if n > 1 else ""}'
            f' not inspected</strong><ul>{items}</ul>'
            f'{_form({"seq": max(j.seq for j in failed)}, "acknowledge " + ("all" if n > 1 else "it"))}</div>')


def faults_fragment(st: dict, retry_s: float, failed: list[Job], acked_fault: str | None = None) -> str:
    """The banners (device fault, then unacknowledged failed parts, newest first); empty when all is well.

    ``st`` is a ``StationPublic`` dict, ``retry_s`` the rig's reopen period,
    ``failed`` the failed inspections after the last acknowledgement and
    ``acked_fault`` the device-fault reason last acknowledged.
    """
    return _device(st, retry_s, acked_fault) + _failed(failed)
