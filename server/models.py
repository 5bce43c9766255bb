"""Request and response bodies of the HTTP API (pydantic, shown in ``/docs``).

Split by direction (input ``*Create``, output ``*Public``). Times are Unix
seconds (float, UTC); durations are seconds.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "ErrorBody", "InspectionCreate", "AnalysisParams", "Links", "InspectionAccepted", "ArtifactPublic",
    "Timings", "InspectionPublic", "InspectionsPublic", "StationPublic", "LightTest", "LightTestResult",
    "CalibrateRequest", "Ready",
]

State = Literal["queued", "capturing", "processing", "done", "failed", "cancelled"]
PartId = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:/ -]*$",
               description="the part's identifier on the line (letters, digits, _ . : / - space)")


class ErrorBody(BaseModel):
    """Every error response: a stable machine code and a sentence for people."""

    error: str = Field(description="machine-readable code, e.g. queue_full, not_found, invalid_request")
    detail: str = Field(description="what went wrong, in plain words")


class _Processing(BaseModel):
    model_config = ConfigDict(extra="forbid")

    methods: list[str] | None = Field(None, min_length=1, max_length=8,
                                      description="normal solvers (default: the profile's)")
    foil: bool | None = Field(None, description="extract the foil and measure its misalignment (default: profile)")
    outputs: list[str] | None = Field(None, description="artifact kinds (algorithms.pipeline.ARTIFACT_KINDS); default all")
    profile: str | None = Field(None, max_length=200, description="station profile whose processing and verdict apply")


class InspectionCreate(_Processing):
    """``POST /v1/inspections``: capture and process one part."""

    part_id: str = PartId


class AnalysisParams(_Processing):
    """The ``params`` JSON field of ``POST /v1/analyses``."""

    part_id: str = Field("upload", min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:/ -]*$")
    depth: bool | None = None
    gif: bool = True
    pixel_size_mm: float | None = Field(None, gt=0, description="pixel pitch on the part (mm), for mm-valued metrics")


class Links(BaseModel):
    self: str
    artifacts: str


class InspectionAccepted(BaseModel):
    """``202`` answer to a create: poll ``links.self`` or listen on ``/v1/events``."""

    id: str
    state: State
    links: Links


class ArtifactPublic(BaseModel):
    name: str
    media_type: str
    bytes: int
    href: str


class Timings(BaseModel):
    queue_s: float | None = None
    capture_s: float | None = None
    process_s: float | None = None
    total_s: float | None = None


class InspectionPublic(BaseModel):
    """One inspection or analysis."""

    id: str
    kind: Literal["inspection", "analysis"]
    part_id: str
    profile: str | None
    state: State
    error: str | None
    created_at: float
    timings: Timings
    verdict: Literal["pass", "fail"] | None
    metrics: dict
    options: dict
    artifacts: list[ArtifactPublic]
    links: Links


class InspectionsPublic(BaseModel):
    items: list[InspectionPublic]
    count: int
    next_cursor: str | None = Field(None, description="pass as ?cursor= for the next (older) page")


class StationPublic(BaseModel):
    state: Literal["idle", "capturing", "processing", "fault"]
    reason: str | None = Field(None, description="why the station is faulted")
    profile: str
    devices: list[dict]
    queue_depth: int
    queue_size: int
    processing: int
    workers: int
    worker_pool: Literal["local", "dask"]
    pipelined: bool
    versions: dict


class LightTest(BaseModel):
    """``POST /v1/station/lights``: light one channel for a moment."""

    model_config = ConfigDict(extra="forbid")

    channel: int = Field(ge=0, le=255, description="light channel (LED index in capture order)")
    level: int = Field(255, ge=0, le=255, description="drive level, 0..255")
    duration_s: float = Field(1.0, gt=0, le=30)


class LightTestResult(BaseModel):
    channel: int
    level: int
    duration_s: float
    result: dict | None = None


class CalibrateRequest(BaseModel):
    """``POST /v1/station/calibrate``."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["chrome-sphere", "flat-field"]


class Ready(BaseModel):
    ready: bool
    checks: dict[str, bool | str]
