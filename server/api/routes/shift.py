"""``/v1/shift``: the shift's counters (read) and its reset; ``/v1/faults/ack``: acknowledge the status
page's fault banners (writes: ``Authorization: Bearer``)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field, StrictInt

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


class FaultsAck(BaseModel):
    """What was seen: failed inspections up to store sequence ``seq``, and/or the device fault ``fault``."""

    model_config = ConfigDict(extra="forbid")

    seq: StrictInt | None = Field(None, ge=0, description="the newest failed inspection's seq acknowledged")
    fault: str | None = Field(None, min_length=1, max_length=2000, description="the device-fault reason acknowledged")


@router.post("/faults/ack", dependencies=[WriteAuth])
def ack_faults(body: FaultsAck, daemon: DaemonDep) -> dict:
    """Acknowledge the status page's fault banners; answers ``{"acked_seq", "acked_fault"}``."""
    return daemon.shift.acknowledge(seq=body.seq, fault=body.fault)
