"""The one parameter object of highlight removal: :class:`HighlightParams`.

Every tunable of detection, separation and region filling is declared here,
once, as a field with its default, its bounds and its documentation (the
field's ``metadata``). The public functions of :mod:`algorithms.highlights`
take a ``params`` object and/or keyword overrides of its fields; unknown
keywords and out-of-range values raise ``TypeError`` / ``ValueError`` naming
the field. The class docstring's parameter list is generated from the same
metadata, so the documentation cannot drift from the declaration.

Units: intensities are linear, in [0, 1] of the input's full scale
(uint8 / uint16 inputs are divided by 255 / 65535); distances are pixels.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["HighlightParams", "DEFAULT_LOG_THRESHOLDS", "QUANTISATION_SIGMA_8BIT"]

#: log-differential thresholds, lowered step by step (Tan & Ikeuchi lower epsilon from 0.5)
DEFAULT_LOG_THRESHOLDS = (0.5, 0.25, 0.1, 0.05, 0.02)

#: standard deviation of 8-bit quantisation, one step / sqrt(12), linear units
QUANTISATION_SIGMA_8BIT = 1.0 / (255.0 * 12**0.5)


def _p(default: Any, doc: str, *, kind: str = "float", lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, hi_open: bool = False, optional: bool = False, choices: tuple = ()):
    """A field with its bounds and documentation in ``metadata``.

    ``kind`` is ``float``, ``int``, ``floats`` (non-empty tuple of floats),
    ``ints`` (non-empty tuple of ints) or ``choice`` (one of ``choices``);
    bounds apply to every element; ``optional`` allows ``None``.
    """
    meta = {"doc": doc, "kind": kind, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open,
            "optional": optional, "choices": choices}
    return field(default=default, metadata=meta)


def _bounds_text(m: dict) -> str:
    lo = "-inf" if m["lo"] is None else f"{m['lo']:g}"
    hi = "inf" if m["hi"] is None else f"{m['hi']:g}"
    return f"{'(' if m['lo_open'] or m['lo'] is None else '['}{lo}, {hi}{')' if m['hi_open'] or m['hi'] is None else ']'}"


def _check_scalar(name: str, v: Any, m: dict, integer: bool) -> float | int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
        raise ValueError(f"{name} must be {'an integer' if integer else 'a number'}, got {v!r}")
    v = int(v) if integer else float(v)
    lo, hi = m["lo"], m["hi"]
    bad = (
        math.isnan(v)
        or (lo is not None and (v <= lo if m["lo_open"] else v < lo))
        or (hi is not None and (v >= hi if m["hi_open"] else v > hi))
    )
    if bad:
        raise ValueError(f"{name} must be in {_bounds_text(m)}, got {v!r}")
    return v


@dataclass(frozen=True)
class HighlightParams:
    """Parameters of highlight detection, reflection-component separation and region filling.

    Frozen: derive variants with :meth:`replace`. Every value is checked on
    construction (``ValueError`` naming the field and its bounds).

    Parameters
    ----------
    """

    # --- method
    method: str = _p("field", "``field``: noise-aware specular field with illuminant and noise estimated from the "
                     "image, only confident pixels change (default); ``paper``: Sun et al. 2017 (Tan & Ikeuchi "
                     "separation + Criminisi filling) as published.", kind="choice", choices=("field", "paper"))
    fill: str = _p("inpaint", "Region filling of saturated pixels: ``inpaint`` (Navier-Stokes, OpenCV, fast) or "
                   "``exemplar`` (Criminisi et al. 2004, slow). The ``paper`` method always uses ``exemplar``.",
                   kind="choice", choices=("inpaint", "exemplar"))
    # --- field method (algorithms/highlights/_field.py)
    n_hues: int = _p(36, "Field: hue bins of the specular-free colour that tell inks apart.", kind="int", lo=4, hi=360)
    field_radius: int = _p(2, "Field: radius (pixels) of the opening that removes halftone/ink-paper mixtures "
                           "from the per-pixel specular estimate (smaller than a highlight, larger than a dot).",
                           kind="int", lo=0, hi=50)
    ratio_percentile: float = _p(5.0, "Field: percentile of a hue bin's min/range ratios taken as the ink's diffuse "
                                 "ratio (highlights raise the ratio).", lo=0, hi=50)
    ratio_noise_correction: float = _p(0.5, "Field: share of the noise bias of the low ratio percentile that is "
                                       "added back (1: exact for an ink also seen without specular light, which "
                                       "guards diffuse-only images best; a varnish glow over the whole print "
                                       "already raises the percentile, and a full correction under-removes it).",
                                       lo=0, hi=2)
    min_saturation: float = _p(0.25, "Field: a pixel's own estimate is used only when ``range / min`` of its "
                               "normalised colour exceeds this (nearly neutral pixels, e.g. paper, amplify an "
                               "illuminant error by their ratio and are interpolated from their neighbours).", lo=0)
    confidence_low: float = _p(1.0, "Field: below this many noise deviations the field is not specular (pixel "
                               "kept, confidence 0).", lo=0)
    confidence_high: float = _p(3.0, "Field: from this many noise deviations on the field is removed in full "
                                "(confidence 1); must exceed ``confidence_low``.", lo=0)
    refine_percentile: float = _p(2.0, "Field refinement: percentile of a hue bin's ratios that starts the ink's "
                                  "diffuse ratio (its noise is deconvolved, so it can sit lower than "
                                  "``ratio_percentile``: a varnish glow over every pixel biases it less).",
                                  lo=0, lo_open=True, hi=50)
    ici_gamma: float = _p(1.5, "Field refinement: half-width (noise deviations) of each scale's confidence "
                          "interval; a pixel takes the largest scale whose interval meets those of all smaller "
                          "ones (intersection of confidence intervals).", lo=0, lo_open=True)
    outlier_sd: float = _p(3.0, "Field refinement: a pixel's own estimate further than this many noise deviations "
                           "from the field is an outlier (ink-paper mixture, edge) and not averaged.", lo=0,
                           lo_open=True)
    refine_rounds: int = _p(3, "Field refinement: passes of inlier selection + multi-scale mean (0: the opening "
                            "alone, the method before issue #10: faster, noise-biased on textured print).", kind="int", lo=0, hi=10)
    # --- detection (Sun et al. 2017, section 2.2)
    log_threshold: float = _p(0.1, "Detection: ``|Delta|`` (intensity-logarithmic differential against the "
                              "specular-free image) above which a pixel pair is specular (the paper: Delta != 0).", lo=0)
    chroma_threshold: float = _p(0.1, "Colour-discontinuity threshold on ``|d sigma_r|`` and ``|d sigma_g|`` "
                                 "(the paper's 0.1): a pair differing by more in both is an ink edge.", lo=0)
    noise_threshold: float = _p(0.01, "Pairs whose maximum chromaticities differ by less (plus 3 x the "
                                "chromaticity noise of both pixels) are noise, the paper's 'equal maximum "
                                "chromaticity' test.", lo=0)
    noise_sigma: float | None = _p(None, "Sensor noise per channel, linear units. None: estimated from the image "
                                   "(Immerkaer 1996) by the ``field`` method, one 8-bit step / sqrt(12) for the "
                                   "paper's tests; widens the noise test by the chromaticity noise ``noise_sigma / "
                                   "sum``.", lo=0, optional=True)
    saturation: float = _p(0.98, "A channel at or above this level is clipped: the pixel's colour is lost.",
                           lo=0, lo_open=True, hi=1)
    dark_level: float = _p(10.0 / 255.0, "Pixels whose brightest channel is below this are too dark to judge "
                           "(Tan & Ikeuchi's camDark); must be below ``saturation``.", lo=0)
    achromatic: float = _p(0.02, "Pixels with ``3 sigma_max - 1`` below this have no usable chromaticity.", lo=0)
    min_chromatic_fraction: float = _p(0.001, "Share of the lit pixels that must be chromatic, else the image is "
                                       "grey and refused.", lo=0, hi=1)
    # --- separation (Tan & Ikeuchi 2005, as departed from in docs/highlights.md)
    log_thresholds: tuple = _p(DEFAULT_LOG_THRESHOLDS, "Separation: schedule of the log-differential threshold, "
                               "strong highlights first (Tan & Ikeuchi lower epsilon step by step).", kind="floats",
                               lo=0)
    zone_radius: int = _p(16, "Growth (pixels) of the detected highlight pixels into the zone that the "
                          "separation may change.", kind="int", lo=0)
    consistency: float | None = _p(0.05, "Chromaticity agreement required between a pixel shifted to its source's "
                                   "maximum chromaticity and the source (guards ink edges inside highlights); "
                                   "None: the paper's tests only.", lo=0, optional=True)
    source_precision: float = _p(0.005, "Largest chromaticity noise ``noise_sigma / sum`` of a pixel that may hand "
                                 "its maximum chromaticity over.", lo=0)
    scales: tuple = _p((1, 2, 4, 8, 16), "Pair distances (pixels) compared in each sweep; 1 is the paper's pair, "
                       "longer ones bridge the smooth rim of a well-sampled highlight.", kind="ints", lo=1)
    max_iter: int = _p(2000, "Sweep budget per threshold of the schedule (``stats['converged']`` says if it "
                       "sufficed).", kind="int", lo=1)
    # --- region filling (Criminisi et al. 2004)
    fill_margin: int = _p(1, "Pixels around saturated ones that are filled too (blooming, demosaicing).",
                          kind="int", lo=0)
    patch: int = _p(9, "Odd side (pixels) of the exemplar patches of region filling.", kind="int", lo=3)
    search: int = _p(40, "Search radius (pixels) for the best exemplar around the target patch (doubled when "
                     "it holds no complete source patch).", kind="int", lo=1)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            m = f.metadata
            v = getattr(self, f.name)
            if v is None and m["optional"]:
                continue
            if m["kind"] == "choice":
                if v not in m["choices"]:
                    raise ValueError(f"{f.name} must be one of {', '.join(m['choices'])}, got {v!r}")
                continue
            if m["kind"] in ("floats", "ints"):
                try:
                    items = tuple(v)
                except TypeError:
                    raise ValueError(f"{f.name} must be a sequence of numbers, got {v!r}") from None
                if not items:
                    raise ValueError(f"{f.name} must be non-empty, got {v!r}")
                v = tuple(_check_scalar(f.name, x, m, m["kind"] == "ints") for x in items)
            else:
                v = _check_scalar(f.name, v, m, m["kind"] == "int")
            object.__setattr__(self, f.name, v)
        if self.dark_level >= self.saturation:
            raise ValueError(f"dark_level must be in [0, saturation={self.saturation}), got {self.dark_level}")
        if self.confidence_high <= self.confidence_low:
            raise ValueError(f"confidence_high must exceed confidence_low={self.confidence_low}, "
                             f"got {self.confidence_high}")
        if self.patch % 2 == 0:
            raise ValueError(f"patch must be an odd size >= 3, got {self.patch}")

    @property
    def paper_noise_sigma(self) -> float:
        """``noise_sigma`` for the paper's tests: the given value, else one 8-bit step / sqrt(12)."""
        return QUANTISATION_SIGMA_8BIT if self.noise_sigma is None else self.noise_sigma

    def replace(self, **changes: Any) -> HighlightParams:
        """A copy with ``changes`` applied (checked); unknown names raise ``TypeError``."""
        if not changes:
            return self
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise TypeError(f"unknown highlight parameter(s) {', '.join(unknown)}; known: {', '.join(self.names())}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def names(cls) -> list[str]:
        """Field names, in declaration order."""
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_strings(cls, pairs: list[str] | tuple[str, ...], params: HighlightParams | None = None) -> HighlightParams:
        """Parse ``NAME=VALUE`` strings (the CLI's ``--param``) into a checked object.

        Values: numbers; tuples as comma-separated numbers (``scales=1,2,4``);
        ``none`` for an optional field. Errors name the field.
        """
        meta = {f.name: f.metadata for f in dataclasses.fields(cls)}
        changes: dict[str, Any] = {}
        for pair in pairs:
            name, sep, text = pair.partition("=")
            name, text = name.strip(), text.strip()
            if not sep or name not in meta:
                raise ValueError(f"--param must be NAME=VALUE with NAME one of {', '.join(meta)}; got {pair!r}")
            m = meta[name]
            try:
                if m["optional"] and text.lower() == "none":
                    changes[name] = None
                elif m["kind"] == "choice":
                    changes[name] = text
                elif m["kind"] in ("floats", "ints"):
                    changes[name] = tuple(float(v) for v in text.split(",") if v.strip())
                else:
                    changes[name] = float(text)
            except ValueError:
                raise ValueError(f"{name}: cannot read {text!r} as a {m['kind']} value") from None
        return cls.resolve(params, **changes)

    @classmethod
    def resolve(cls, params: HighlightParams | None = None, **overrides: Any) -> HighlightParams:
        """``params`` (default: the defaults) with keyword ``overrides`` applied."""
        if params is not None and not isinstance(params, cls):
            raise TypeError(f"params must be a HighlightParams, got {type(params).__name__}")
        return (params or cls()).replace(**overrides)


def _document(cls: type) -> None:
    lines = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        kind = {"float": "float", "int": "int", "floats": "tuple of float", "ints": "tuple of int",
                "choice": "str"}[m["kind"]]
        opt = " or None" if m["optional"] else ""
        default = f"{f.default:.4g}" if isinstance(f.default, float) else repr(f.default)
        where = "{" + ", ".join(m["choices"]) + "}" if m["kind"] == "choice" else _bounds_text(m)
        lines.append(f"    {f.name} : {kind}{opt}, default {default}, in {where}")
        lines.append(f"        {m['doc']}")
    cls.__doc__ = (cls.__doc__ or "").rstrip() + "\n" + "\n".join(lines) + "\n"


_document(HighlightParams)
