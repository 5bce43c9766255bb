"""``/v1/shift``: the shift's counters (read) and its reset (a write: ``Authorization: Bearer``)."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import DaemonDep, ReadAuth, WriteAuth

router = APIRouter(tags=["shift"])


@router.get("/shift", dependencies=[ReadAuth])
def get_shift(daemon: DaemonDep) -> dict:
    """Counters since the start of the shift: ``started_at`` (Unix s), ``counts`` (``pass``, ``fail``,
    ``no_verdict``, ``error``), ``parts``, ``yield`` (pass / parts, ``null`` before the first part)."""
    return daemon.shift.snapshot()


@router.post("/shift/reset", dependencies=[WriteAuth])
def reset_shift(daemon: DaemonDep) -> dict:
    """Start a new shift now (counters to zero); answers the new shift as ``GET /v1/shift`` does."""
    return daemon.shift.reset()
