"""The station profile as pydantic models: one frozen model per TOML table, :class:`StationProfile` for the file.

Every table forbids unknown keys (a typo is an error naming the key); every
key is documented in ``docs/rig.md``. Units: millimetres for lengths,
milliseconds for ``settle_ms`` and ``exposure``, seconds for every ``*_s``
timeout.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from algorithms.lights import DistantLights, LightModel, NearFieldLights, ring_positions

__all__ = [
    "ProfileError",
    "StationProfile",
    "LightsConfig",
    "ImagerConfig",
    "GeometryConfig",
    "RingSpec",
    "SequenceSpec",
    "ProcessingConfig",
    "VerdictConfig",
    "StationConfig",
    "OpcUaConfig",
    "Recipe",
    "VerdictLimits",
    "SimulationConfig",
    "DefectsConfig",
]

PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class ProfileError(ValueError):
    """A station profile is missing, unreadable or invalid.

    Parameters
    ----------
    message : str
        What is wrong; for validation errors one line per bad key, each
        starting with the dotted key (``sequence.exposure: ...``).
    path : str or Path, optional
        The profile file concerned.
    """

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.reason = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class _Table(BaseModel):
    """Base of every table: unknown keys are errors (catches typos)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class LightsConfig(_Table):
    """``[lights]``: the LED controller."""

    kind: Literal["simulated", "serial"] = "simulated"
    port: str | None = Field(None, description="serial device or pyserial URL (socket://, loop://, rfc2217://)")
    baud: int = Field(115200, gt=0)
    channels: list[Annotated[int, Field(ge=0, le=255)]] | None = Field(
        None, description="controller channel of each light, in light order (default 0..k-1)")
    level: int = Field(255, ge=1, le=255, description="drive level of a lit channel (0..255)")
    watchdog_s: PosFloat = Field(2.0, description="controller switches all off after this much host silence")
    timeout_s: PosFloat = Field(1.0, description="per-command reply timeout")

    @field_validator("channels")
    @classmethod
    def _unique(cls, v):
        if v is not None and len(set(v)) != len(v):
            raise ValueError(f"channels must be distinct, got {v}")
        if v is not None and not v:
            raise ValueError("channels must not be empty")
        return v

    @model_validator(mode="after")
    def _port_for_serial(self):
        if self.kind == "serial" and not self.port:
            raise ValueError("kind = 'serial' needs port (a device path or pyserial URL)")
        return self


class ImagerConfig(_Table):
    """``[imager]``: the camera or scanner."""

    kind: Literal["simulated", "opencv", "replay", "sane", "aravis"] = "simulated"
    device: str | int | None = Field(
        None, description="OpenCV index/path/URL, SANE device name, or Aravis device id / serial / IP address")
    path: str | None = Field(None, description="dataset folder for kind = 'replay'")
    exposure: PosFloat = Field(10.0, description="default exposure in ms")
    gain: PosFloat = Field(1.0, description="analogue gain (linear factor)")
    bits: Literal[8, 10, 12, 14, 16] = Field(12, description="ADC bit depth")
    roi: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=4, max_length=4)] | None = Field(
        None, description="[x, y, w, h] crop in sensor pixels (x from the left, y from the top row)")
    size: Annotated[list[Annotated[int, Field(ge=8, le=8192)]], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[w, h] sensor size, simulated imager only")
    resolution_dpi: int | None = Field(None, gt=0, description="SANE scan resolution")
    mode: Literal["Gray", "Color"] = "Gray"
    flush_frames: int = Field(2, ge=0, le=30, description="frames discarded after a light change (OpenCV)")
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="extra backend options (SANE --option=value)")
    pixel_format: Literal["Mono8", "Mono12", "Mono16"] | None = Field(
        None, description="GenICam pixel format (aravis; default from bits)")
    trigger: Literal["software", "line1"] = Field(
        "software", description="aravis: TriggerSoftware, or the LED controller's trigger output on Line1")
    packet_size: int | None = Field(None, ge=576, le=16384,
                                    description="aravis GVSP packet size, bytes (default: negotiated)")

    @model_validator(mode="after")
    def _kind_needs(self):
        if self.kind == "replay" and not self.path:
            raise ValueError("kind = 'replay' needs path (a dataset folder)")
        if self.kind == "opencv" and self.device is None:
            raise ValueError("kind = 'opencv' needs device (camera index, /dev/videoN, video file or image pattern)")
        if self.kind == "aravis":
            fmt = {8: "Mono8", 12: "Mono12", 16: "Mono16"}.get(self.bits)
            if self.pixel_format is None and fmt is None:
                raise ValueError(f"kind = 'aravis' reads Mono8/Mono12/Mono16, not {self.bits}-bit; "
                                 "set bits or pixel_format")
            if self.pixel_format is not None and "bits" in self.model_fields_set and fmt != self.pixel_format:
                raise ValueError(f"pixel_format {self.pixel_format} does not match bits = {self.bits}")
        if self.kind == "simulated" and self.size is None:
            raise ValueError("kind = 'simulated' needs size = [w, h]")
        if self.roi is not None and (self.roi[2] < 1 or self.roi[3] < 1):
            raise ValueError(f"roi = [x, y, w, h] needs w, h >= 1, got {self.roi}")
        if self.roi is not None and self.size is not None and (
                self.roi[0] + self.roi[2] > self.size[0] or self.roi[1] + self.roi[3] > self.size[1]):
            raise ValueError(f"roi {self.roi} does not fit in size {self.size}")
        return self

    def genicam_pixel_format(self) -> str:
        """The aravis pixel format: ``pixel_format``, else ``Mono<bits>``."""
        return self.pixel_format or f"Mono{self.bits}"

    def frame_shape(self) -> tuple[int, int] | None:
        """``(h, w)`` of a delivered frame when known from the profile (ROI, else size)."""
        if self.roi is not None:
            return self.roi[3], self.roi[2]
        if self.size is not None:
            return self.size[1], self.size[0]
        return None


class RingSpec(_Table):
    """``geometry.ring``: ``n`` LEDs evenly on a circle around the optical axis."""

    n: int = Field(ge=1, le=256)
    radius_mm: PosFloat
    height_mm: float = Field(0.0, description="the LED plane is at z = -height_mm (0: flush with the lens)")
    phase_deg: float = Field(0.0, description="angle of LED 0, counter-clockwise from +x")


class GeometryConfig(_Table):
    """``[geometry]``: where the lights are; exactly one of ring / positions_mm / directions."""

    model: Literal["near", "distant"] = "near"
    ring: RingSpec | None = None
    positions_mm: list[Vec3] | None = None
    directions: list[Vec3] | None = None
    working_distance_mm: PosFloat | None = None
    pixel_size_mm: PosFloat
    mu: NonNegFloat = Field(0.0, description="LED anisotropy: emission ~ cos(angle)^mu")
    intensities: list[PosFloat] | None = None

    @model_validator(mode="after")
    def _one_source(self):
        given = [n for n in ("ring", "positions_mm", "directions") if getattr(self, n) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of ring, positions_mm, directions (got {given or 'none'})")
        if self.model == "near" and self.directions is not None:
            raise ValueError("model = 'near' needs LED positions (ring or positions_mm), not directions")
        if self.working_distance_mm is None and (self.model == "near" or self.directions is None):
            raise ValueError("working_distance_mm is required unless model = 'distant' with directions")
        if self.intensities is not None and len(self.intensities) != self.k:
            raise ValueError(f"intensities has {len(self.intensities)} values for {self.k} lights")
        if self.positions_mm is not None or self.ring is not None:
            z = self.positions()[:, 2]
            if np.any(z <= -self.working_distance_mm):
                raise ValueError("every LED must lie above the part plane (z > -working_distance_mm)")
        return self

    @property
    def k(self) -> int:
        if self.ring is not None:
            return self.ring.n
        return len(self.positions_mm if self.positions_mm is not None else self.directions)

    def positions(self) -> np.ndarray:
        """``(k, 3)`` LED positions in mm (ring or positions_mm)."""
        if self.ring is not None:
            r = self.ring
            return ring_positions(r.n, r.radius_mm, r.height_mm, r.phase_deg)
        if self.positions_mm is None:
            raise ValueError("geometry gives directions, not positions")
        return np.asarray(self.positions_mm, dtype=np.float64)

    def light_model(self) -> LightModel:
        """The light model: near-field LEDs, or distant directions.

        A distant model given by positions uses the directions from the image
        centre (the part point on the optical axis) to each LED.
        """
        inten = None if self.intensities is None else np.asarray(self.intensities)
        if self.model == "near":
            return NearFieldLights(self.positions(), self.working_distance_mm, self.pixel_size_mm,
                                   inten, self.mu)
        if self.directions is not None:
            return DistantLights(np.asarray(self.directions, dtype=np.float64), inten)
        d = self.positions() - np.array([0.0, 0.0, -self.working_distance_mm])
        return DistantLights(d, inten)


class SequenceSpec(_Table):
    """``[sequence]``: the capture sequence (mapped onto ``drivers.rig.SequenceConfig``)."""

    settle_ms: NonNegFloat = Field(20.0, description="wait after a light change before grabbing")
    dark_frame: bool = Field(True, description="grab an all-off frame and subtract it")
    ambient_frame: bool = Field(False, description="grab a general-light frame (all lights on)")
    exposure: PosFloat | list[PosFloat] | None = Field(
        None, description="exposure in ms, one value or one per light (default: imager.exposure)")
    grab_timeout_s: PosFloat = 2.0
    timeout_s: PosFloat = Field(60.0, description="the whole sequence must finish within this")
    retries: int = Field(1, ge=0, le=10, description="extra attempts of a failed step")


def _known_methods(v: list[str]) -> list[str]:
    """``v`` if every name is a normal solver (``algorithms.normals.available()``) listed once."""
    from algorithms.normals import available

    unknown = [m for m in v if m not in available()]
    if unknown:
        raise ValueError(f"unknown normal method(s) {unknown}; available: {available()}")
    if len(set(v)) != len(v):
        raise ValueError(f"methods listed twice: {v}")
    return v


class ProcessingConfig(_Table):
    """``[processing]``: what the workers compute (read by the daemon / pipeline)."""

    methods: list[str] = Field(default_factory=lambda: ["auto"], min_length=1)
    foil: bool = True
    foil_method: str = "stack"
    depth: bool = True

    @field_validator("methods")
    @classmethod
    def _known(cls, v):
        return _known_methods(v)


Fraction = Annotated[float, Field(ge=0, le=1)]


class VerdictConfig(_Table):
    """``[verdict]``: pass/fail thresholds (read by the daemon / pipeline)."""

    max_foil_misalignment_mm: NonNegFloat = 0.2
    foil_area_mm2: Annotated[list[NonNegFloat], Field(min_length=2, max_length=2)] | None = None
    foil_coverage: Annotated[list[Fraction], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[min, max] share of the part's pixels the foil covers (scale-free; catches a "
                          "partly stamped foil)")
    min_valid_fraction: float = Field(0.9, ge=0, le=1)
    max_dent_depth_mm: NonNegFloat | None = Field(
        None, description="deepest dent allowed in the embossing under the foil, mm (algorithms.dents: the pit "
                          "below the height map's closing by 6 mm segments); none: not checked")

    @field_validator("foil_area_mm2", "foil_coverage")
    @classmethod
    def _ordered(cls, v, info):
        if v is not None and v[0] > v[1]:
            raise ValueError(f"{info.field_name} = [min, max] needs min <= max, got {v}")
        return v


class StationConfig(_Table):
    """``[station]``: daemon capacity (read by the daemon)."""

    workers: int = Field(2, ge=1, le=64)
    queue_size: int = Field(16, ge=1, le=10000)
    retention: int = Field(500, ge=1, description="finished jobs kept on disk")
    scheduler: str | None = Field(None, description="Dask scheduler address; local process pool when absent")


Range = Annotated[list[NonNegFloat], Field(min_length=2, max_length=2)]


class DefectsConfig(_Table):
    """``[simulation.defects]``: a seeded mix of bad parts on a simulated line
    (:mod:`algorithms.render.defects`); shares are probabilities per part, the rest are good parts."""

    seed: int = Field(0, description="seed of the sequence of parts")
    foil_shift: Fraction = Field(0.0, description="share with the foil shifted by shift_mm")
    foil_missing: Fraction = Field(0.0, description="share with the embossing but no foil")
    foil_partial: Fraction = Field(0.0, description="share with partial_fraction of the foil cut off")
    dent: Fraction = Field(0.0, description="share with a dent in the embossing")
    skew: Fraction = Field(0.0, description="share placed rotated by skew_deg (still a good part)")
    shift_mm: Range = Field(default_factory=lambda: [0.5, 1.0], description="[min, max] foil shift, mm")
    partial_fraction: Range = Field(default_factory=lambda: [0.3, 0.6],
                                    description="[min, max] share of the foil area missing, (0, 1]")
    dent_depth_mm: Range = Field(default_factory=lambda: [0.1, 0.2], description="[min, max] dent depth, mm")
    dent_radius_mm: Range = Field(default_factory=lambda: [1.0, 2.5], description="[min, max] dent radius, mm")
    skew_deg: Range = Field(default_factory=lambda: [2.0, 6.0], description="[min, max] rotation, degrees")

    @model_validator(mode="after")
    def _valid_mix(self):
        self.mix()  # the renderer's own checks (shares sum, ranges), as one error
        return self

    def mix(self):
        """The :class:`algorithms.render.defects.DefectMix` of this table."""
        from algorithms.render.defects import DEFECT_KINDS, DefectMix

        return DefectMix(shares={k: getattr(self, k) for k in DEFECT_KINDS if getattr(self, k) > 0}, seed=self.seed,
                         shift_mm=tuple(self.shift_mm), partial_fraction=tuple(self.partial_fraction),
                         dent_depth_mm=tuple(self.dent_depth_mm), dent_radius_mm=tuple(self.dent_radius_mm),
                         skew_deg=tuple(self.skew_deg))


class SimulationConfig(_Table):
    """``[simulation]``: the synthetic part seen by simulated imagers."""

    scene: Literal["carton"] = "carton"
    foil_shape: str = "rect"
    foil_offset_mm: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [0.0, 0.0], description="[dx, dy] misalignment of the foil, mm")
    seed: int = 0
    noise_sigma: NonNegFloat = Field(0.002, description="sensor read noise, fraction of full scale")
    full_well: NonNegFloat = Field(50000.0, description="electrons at full scale (shot noise); 0: none")
    black_level: float = Field(0.01, ge=0, lt=1, description="dark offset, fraction of full scale")
    light_gains: list[PosFloat] | None = Field(
        None, description="true relative intensity of each simulated light, in light order (LED non-uniformity "
                          "that flat-field calibration measures); default: as [geometry]")
    directions: list[Vec3] | None = Field(
        None, description="true directions of the simulated distant lights when they differ from [geometry] "
                          "(what chrome-sphere calibration measures)")
    defects: DefectsConfig | None = Field(None, description="a seeded mix of bad parts (none: every part good)")


class VerdictLimits(_Table):
    """``[recipes.NAME.verdict]``: a recipe's own pass/fail limits; an unset key takes the profile's ``[verdict]``.

    Keys and units as :class:`VerdictConfig`: ``max_foil_misalignment_mm`` (mm),
    ``foil_area_mm2`` (``[min, max]``, mm2), ``foil_coverage`` (``[min, max]``, share of the
    part's pixels), ``min_valid_fraction`` (0..1).
    """

    max_foil_misalignment_mm: NonNegFloat | None = None
    foil_area_mm2: Annotated[list[NonNegFloat], Field(min_length=2, max_length=2)] | None = None
    foil_coverage: Annotated[list[Fraction], Field(min_length=2, max_length=2)] | None = None
    min_valid_fraction: float | None = Field(None, ge=0, le=1)


class Recipe(_Table):
    """``[recipes.NAME]``: a processing recipe, named by ``RecipeId`` in OPC UA's ``StartSingleJob`` and by
    ``recipe`` in ``POST /v1/inspections``.

    Unset processing keys take the profile's ``[processing]``; unset verdict keys its ``[verdict]``.
    """

    methods: list[str] | None = Field(None, min_length=1, max_length=8, description="normal solvers")
    foil: bool | None = Field(None, description="extract the foil and measure its misalignment")
    params: dict[str, dict[str, float | int | list[float] | None]] | None = Field(
        None, description="solver parameters per method, as the REST body's params")
    verdict: VerdictLimits = Field(default_factory=VerdictLimits, description="pass/fail limits of this recipe")
    description: str = ""

    @field_validator("methods")
    @classmethod
    def _known(cls, v):
        return v if v is None else _known_methods(v)


#: recipe names: what a PLC may send as ``RecipeId`` (also the REST ``recipe`` field)
RecipeName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]


class OpcUaConfig(_Table):
    """``[opcua]``: the OPC UA Machine Vision (OPC 40100) server of ``relief serve`` (see docs/opcua.md)."""

    endpoint: str = Field(pattern=r"^opc\.tcp://[^/:]+:\d{1,5}(/.*)?$",
                          description="opc.tcp://HOST:PORT/PATH the server listens on")
    allow_anonymous: bool = Field(False, description="also offer security policy None with anonymous access "
                                                     "(loopback test stations only)")
    trust_all_clients: bool = Field(False, description="accept any client certificate on Basic256Sha256 "
                                                       "(default: only those in <data>/opcua/pki/trusted)")
    recipes: dict | None = Field(None, description="moved: recipes are the profile's top-level [recipes.NAME]")

    @field_validator("recipes")
    @classmethod
    def _moved(cls, v):
        if v is not None:
            raise ValueError("recipes moved out of [opcua]: write [recipes.NAME] (used by REST and OPC UA alike)")
        return v


class StationProfile(_Table):
    """A whole station; see the module docstring and ``docs/rig.md``."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    lights: LightsConfig = Field(default_factory=LightsConfig)
    imager: ImagerConfig
    geometry: GeometryConfig
    sequence: SequenceSpec = Field(default_factory=SequenceSpec)
    processing: ProcessingConfig = Field(default_factory=ProcessingConfig)
    verdict: VerdictConfig = Field(default_factory=VerdictConfig)
    station: StationConfig = Field(default_factory=StationConfig)
    simulation: SimulationConfig | None = None
    opcua: OpcUaConfig | None = None
    recipes: dict[RecipeName, Recipe] = Field(
        default_factory=dict, description="processing recipes by name (RecipeId, REST recipe); none: [processing]")

    _source: Path | None = PrivateAttr(None)
    _text: str | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _consistent(self):
        k = self.geometry.k
        if self.lights.channels is not None and len(self.lights.channels) != k:
            raise ValueError(f"lights.channels has {len(self.lights.channels)} entries for {k} lights in geometry")
        exp = self.sequence.exposure
        if isinstance(exp, list) and len(exp) != k:
            raise ValueError(f"sequence.exposure has {len(exp)} values for {k} lights")
        if self.imager.kind == "simulated" and self.simulation is None:
            object.__setattr__(self, "simulation", SimulationConfig())
        sim = self.simulation
        if sim is not None and sim.light_gains is not None and len(sim.light_gains) != k:
            raise ValueError(f"simulation.light_gains has {len(sim.light_gains)} values for {k} lights")
        if sim is not None and sim.directions is not None:
            if self.geometry.model != "distant":
                raise ValueError("simulation.directions needs geometry.model = 'distant'")
            if len(sim.directions) != k:
                raise ValueError(f"simulation.directions has {len(sim.directions)} entries for {k} lights")
        for name in self.recipes:
            try:
                self.verdict_for(name)
            except ValidationError as exc:
                why = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg'].removeprefix('Value error, ')}"
                                if e["loc"] else e["msg"].removeprefix("Value error, ") for e in exc.errors())
                raise ValueError(f"recipes.{name}.verdict (merged with [verdict]): {why}") from None
        return self

    def recipe(self, name: str | None) -> "Recipe | None":
        """The recipe called ``name``; ``None`` for no name (``""`` or ``None``: the profile's own processing).

        Raises
        ------
        KeyError
            No recipe of that name; the message lists the profile's recipes.
        """
        if not name:
            return None
        try:
            return self.recipes[name]
        except KeyError:
            raise KeyError(f"no recipe {name!r}; profile {self.name!r} has "
                           f"{', '.join(sorted(self.recipes)) or 'none'}") from None

    def verdict_for(self, name: str | None) -> VerdictConfig:
        """The verdict limits of recipe ``name``: its ``[recipes.NAME.verdict]`` over ``[verdict]``
        (validated together, so a recipe's ``foil_area_mm2`` is checked like the profile's).

        Raises
        ------
        KeyError
            Unknown recipe.
        pydantic.ValidationError
            The merged limits are invalid.
        """
        r = self.recipe(name)
        if r is None:
            return self.verdict
        return VerdictConfig(**{**self.verdict.model_dump(), **r.verdict.model_dump(exclude_none=True)})

    def true_light_model(self) -> LightModel:
        """The lights a simulated imager really sees: ``[geometry]`` with ``[simulation]``'s
        ``directions`` and ``light_gains`` applied (the nominal model when neither is given)."""
        model = self.geometry.light_model()
        sim = self.simulation
        if sim is None:
            return model
        if sim.directions is not None:
            model = DistantLights(np.asarray(sim.directions, dtype=np.float64), model.intensities)
        if sim.light_gains is not None:
            model = dataclasses.replace(model, intensities=model.intensities * np.asarray(sim.light_gains))
        return model

    @property
    def k(self) -> int:
        """Number of lights (= frames per capture)."""
        return self.geometry.k

    @property
    def channels(self) -> list[int]:
        """Controller channel of each light, in light order."""
        return list(self.lights.channels) if self.lights.channels is not None else list(range(self.k))

    @property
    def is_simulated(self) -> bool:
        """True when the imager is simulated (ground truth available)."""
        return self.imager.kind == "simulated"

    @property
    def source(self) -> Path | None:
        """The file this profile was read from (None when built in code)."""
        return self._source

    @property
    def text(self) -> str | None:
        """The TOML text this profile was read from (for the dataset's profile copy)."""
        return self._text

    def exposures(self) -> list[float]:
        """Exposure of each light in ms."""
        exp = self.sequence.exposure
        if exp is None:
            return [self.imager.exposure] * self.k
        return list(exp) if isinstance(exp, list) else [float(exp)] * self.k
