"""Request and response bodies of the HTTP API (pydantic, shown in ``/docs``).

Split by direction (input ``*Create``, output ``*Public``). Times are Unix
seconds (float, UTC); durations are seconds.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SkipValidation, model_validator

from server.api.solver_params import SolverParamsBody

__all__ = [
    "ErrorBody", "InspectionCreate", "AnalysisParams", "Links", "InspectionAccepted", "ArtifactPublic",
    "Timings", "InspectionPublic", "InspectionsPublic", "StationPublic", "LightTest", "LightTestResult",
    "CalibrateRequest", "CALIBRATE_DOC", "ChromeFigures", "FlatFieldFigures", "CalibrationPublic",
    "StationCalibrationPublic",
    "Ready",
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
    # the schema shows every solver's parameters; the solvers' contracts validate them (server.api.solver_params)
    params: SkipValidation[SolverParamsBody | None] = Field(
        None, examples=[{"robust": {"shadow_threshold": 0.05}}],
        description="solver parameters per method run, e.g. {\"l2\": {\"shadow_threshold\": 0.05}}; names and "
                    "values are checked by each solver's parameter contract -> 422 naming params.<method>.<name>")
    foil: bool | None = Field(None, description="extract the foil and measure its misalignment (default: profile)")
    outputs: list[str] | None = Field(None, description="artifact kinds (algorithms.pipeline.ARTIFACT_KINDS); default all")
    profile: str | None = Field(None, max_length=200, description="station profile (a shipped name) whose processing and verdict apply")


class InspectionCreate(_Processing):
    """``POST /v1/inspections``: capture and process one part."""

    part_id: str = PartId
    recipe: str | None = Field(None, max_length=64, pattern=r"^[A-Za-z0-9_.-]{1,64}$",
                               description="a recipe of the station profile ([recipes.NAME]: processing and verdict "
                                           "limits; methods/foil/params given here override its processing); "
                                           "unknown -> 422 unknown_recipe")


class AnalysisParams(_Processing):
    """The ``params`` JSON field of ``POST /v1/analyses``."""

    part_id: str = Field("upload", min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:/ -]*$")
    depth: bool | None = None
    gif: bool = True
    pixel_size_mm: float | None = Field(None, gt=0, le=100, allow_inf_nan=False,
                                         description="pixel pitch on the part (mm, at most 100), for mm-valued metrics")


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
    bytes: int | None = Field(description="file size; null while the view is still being encoded (a station "
                                          "capture is done at its verdict; a GET of it waits for the file)")
    href: str


class Timings(BaseModel):
    queue_s: float | None = None
    capture_s: float | None = None
    process_s: float | None = None
    total_s: float | None = None


class InspectionSummary(BaseModel):
    """One item of a list: what a line controller or the status page needs to pick a part;
    the options and the artifact list are one ``links.self`` / ``links.artifacts`` away."""

    id: str
    kind: Literal["inspection", "analysis"]
    part_id: str
    profile: str | None
    state: State
    error: str | None
    created_at: float
    timings: Timings
    verdict: Literal["pass", "fail"] | None
    links: Links
    artifact_count: int = Field(description="artifacts listed at links.artifacts")


class InspectionPublic(InspectionSummary):
    """One inspection or analysis: the summary plus its metrics, options and artifacts."""

    metrics: dict
    options: dict
    artifacts: list[ArtifactPublic]


class InspectionsPublic(BaseModel):
    items: list[InspectionSummary]
    count: int
    next_cursor: str | None = Field(None, description="pass as ?cursor= for the next (older) page")


class StationPublic(BaseModel):
    state: Literal["idle", "capturing", "processing", "calibrating", "fault"]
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
    """``POST /v1/station/lights``: light one LED for a moment, then all off.

    Give exactly one of ``light`` or ``channel``.
    """

    model_config = ConfigDict(extra="forbid")

    light: int | None = Field(None, ge=0, le=255, strict=True, description=(
        "light index in capture order, 0..k-1 (frame NN.png of a capture: 'light 3 of 4' is 2); mapped to the "
        "controller channel through the profile's lights.channels; out of range for the profile -> 422"))
    channel: int | None = Field(None, ge=0, le=255, strict=True, description=(
        "controller channel instead (0..23 ring LEDs, 24..27 strips), e.g. to check wiring of a channel "
        "the profile does not use; a channel the controller does not have -> 422"))
    level: int = Field(255, ge=0, le=255, strict=True, description="drive level, 0..255")
    duration_s: float = Field(1.0, gt=0, le=30, allow_inf_nan=False, description="seconds the light stays on, (0, 30]")

    @model_validator(mode="after")
    def _one_of(self):
        if (self.light is None) == (self.channel is None):
            raise ValueError("give exactly one of light (index in capture order) or channel (controller channel)")
        return self


class LightTestResult(BaseModel):
    light: int | None = Field(description="light index in capture order (None: a channel no light of the profile uses)")
    channel: int = Field(description="controller channel that was lit")
    level: int
    duration_s: float


class CalibrateRequest(BaseModel):
    """``POST /v1/station/calibrate``: capture a calibration target and make the result the profile's calibration.

    Place the target first (simulated stations show it by themselves):
    ``chrome`` — a chrome sphere on a dark background, filling most of the
    field (distant-light profiles only: the measured directions replace the
    profile's); ``flat-field`` — a flat white card filling the field (every
    profile: each frame is divided by its light's gain map).
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["chrome", "flat-field"]
    threshold: float = Field(0.8, gt=0, lt=1, allow_inf_nan=False, description="chrome: highlight = pixels >= threshold x the image's peak")
    grid: int = Field(64, ge=4, le=512, description="flat-field: long side of the gain map grid, cells")


#: OpenAPI description of ``POST /v1/station/calibrate``
CALIBRATE_DOC = """Capture a calibration target with the profile's own sequence, on the station thread
(between captures: the station state is ``calibrating`` and queued inspections wait), compute the
calibration, store it as the next version in ``<data>/calibration/<profile>/`` and put it in force.

* ``chrome``: a chrome sphere; the light directions from its highlights replace the profile's nominal
  directions. Only for distant-light profiles (scanner4); a near-field profile gets 422.
* ``flat-field``: a flat white card; per-light gain maps relative to the light model in force
  (run it after ``chrome``); every later frame is divided by its light's map.

Every later inspection's ``report.json`` and ``metrics`` name the calibration versions applied.
Errors: 409 another calibration is running; 422 bad body, wrong kind for the profile, or the target
was not found in the images (the reason says which); 503 station faulted or the capture failed."""


class ChromeFigures(BaseModel):
    directions: list[list[float]] = Field(
        description="unit light directions in capture order (x right, y up, z to camera)")
    nominal_difference_deg: list[float] = Field(
        description="angle of each light to the profile's nominal direction, deg")
    mean_difference_deg: float
    max_difference_deg: float
    sphere_centre_px: list[float] = Field(description="(x, y) = (column, row), pixels")
    sphere_radius_px: float
    disc_iou: float = Field(description="overlap of the segmented sphere with the fitted disc")
    highlights_px: list[list[float]] = Field(description="highlight (x, y) per light, pixels")


class FlatFieldFigures(BaseModel):
    relative_intensity: list[float] = Field(description="median gain per light (1: as the light model says)")
    p05: list[float] = Field(description="5th percentile of each light's gain map")
    p95: list[float] = Field(description="95th percentile of each light's gain map")
    grid: list[int] = Field(description="gain map grid [rows, cols]")
    scale: float = Field(description="white card response relative to the light model (gain x exposure x albedo)")
    lights_from: str = Field(description="light model the gains are relative to ('profile' or 'chrome vN')")


class CalibrationPublic(BaseModel):
    """One stored calibration record."""

    version: int = Field(description="per-profile sequence number over both kinds")
    kind: Literal["chrome", "flat-field"]
    profile: str
    created_at: float
    duration_s: float
    shape: list[int] = Field(description="[h, w] of the frames it was measured on")
    chrome: ChromeFigures | None = None
    flat_field: FlatFieldFigures | None = None

    @classmethod
    def from_record(cls, r: dict) -> "CalibrationPublic":
        figures = {"chrome": ChromeFigures, "flat-field": FlatFieldFigures}[r["kind"]](**r["figures"])
        return cls(version=r["version"], kind=r["kind"], profile=r["profile"], created_at=r["created_at"],
                   duration_s=r["duration_s"], shape=r["shape"],
                   **{("chrome" if r["kind"] == "chrome" else "flat_field"): figures})


class StationCalibrationPublic(BaseModel):
    """``GET /v1/station/calibration``: the calibration in force for the station's profile."""

    profile: str
    chrome: CalibrationPublic | None = Field(None, description="newest chrome record: its lights replace the profile's")
    flat_field: CalibrationPublic | None = Field(
        None, description="newest flat-field record: frames are divided by its gains")


class Ready(BaseModel):
    """``/readyz``: the checks; when not ready (503) also the error shape's ``error`` and ``detail``."""

    ready: bool
    checks: dict[str, bool | str]
    error: str | None = Field(None, description="not_ready when a check fails")
    detail: str | None = Field(None, description="the failing checks, in plain words")
