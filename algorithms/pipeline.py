"""One path from an image stack to every result.

``relief analyze`` and the daemon's workers both call :func:`run`, so what the
CLI tests is what the line gets. ``run`` is a pure function of its inputs
(safe in a worker process); ``Options`` and ``PipelineResult`` pickle.

Artifact names (``<m>`` is a normal method)::

    normal-<m>.png  normal-<m>.npy  sobel-<m>.png  curvature-<m>.png
    depth-<m>.png   depth-<m>.npy   relief-<m>.png
    albedo.png      stack.gif       foil-mask.png  foil-overlay.png
    report.json
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from algorithms import dents, encode, foil, integrate, views
from algorithms.normals import available, get_params, solve
from algorithms.errors import LightsError, SizeMismatchError, StackError
from algorithms.lights import MAX_LIGHT_CONDITION, light_condition
from algorithms.stack import ImageStack
from algorithms.truth import NormalTruth, truth_report

__all__ = ["Options", "Artifact", "PipelineResult", "StackFeed", "run", "write_artifacts", "check_stack", "ARTIFACT_KINDS", "MEDIA_TYPES",
           "MIN_SIDE", "STAGES", "Progress"]

#: artifact kinds a caller can ask for in ``Options.outputs``
ARTIFACT_KINDS = ("normal", "normal-npy", "sobel", "curvature", "albedo", "depth", "depth-npy", "relief", "gif", "foil")

MEDIA_TYPES = {".png": "image/png", ".npy": "application/x-npy", ".gif": "image/gif", ".json": "application/json"}

#: smallest frame side, pixels: the derivative views and the depth solve need two samples per axis
MIN_SIDE = 2

#: ISA-L level of the view PNGs (:func:`algorithms.encode.png_fast`: ``sub`` row filter, ISA-L deflate)
VIEW_PNG_LEVEL = 1
#: threads that compute and encode the views once the verdict's inputs are ready
ENCODE_THREADS = max(1, min(4, os.cpu_count() or 1))
#: threads of :func:`write_artifacts` (a write mostly waits for its fsync)
WRITE_THREADS = 4

#: processing stages, in the order :func:`run` starts them (its ``progress`` hook is called with each)
STAGES = ("dehighlight", "solve", "depth", "foil", "verdict", "views")

#: ``progress(stage)``: called with a :data:`STAGES` name as that stage starts
Progress = Callable[[str], None]


@dataclass(frozen=True)
class Options:
    """Processing options.

    Attributes
    ----------
    methods : tuple of str
        Normal solvers to run (see ``algorithms.normals.available()``); the
        first is the primary one (albedo, foil overlay, verdict metrics).
    params : dict
        Per-method solver parameters, ``{"l2": {"shadow_threshold": 0.05}}``,
        checked against each solver's contract
        (``algorithms.normals.get_params(method)``); kept as given.
    foil : bool
        Extract the foil mask and measure its misalignment.
    foil_method : str
        ``"auto"`` (data-driven, with a confidence and a ``foil_uncertain``
        verdict), ``"stack"`` (mirror-foil glints) or ``"seed"`` (seed report 4.2.2).
    depth : bool
        Integrate normals to depth (``depth-<m>.*``, ``relief-<m>.png``).
    gif : bool
        Encode the stack as an animated GIF.
    dehighlight : bool
        Remove specular highlights from a colour stack before solving.
    outputs : tuple of str, optional
        Artifact kinds to produce (see ``ARTIFACT_KINDS``); ``None`` = all.
    """

    methods: tuple[str, ...] = ("auto",)
    params: dict = field(default_factory=dict)
    foil: bool = False
    foil_method: str = "auto"
    depth: bool = True
    gif: bool = True
    dehighlight: bool = False
    outputs: tuple[str, ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "methods", tuple(self.methods))
        if not self.methods:
            raise ValueError("at least one normal method is required")
        unknown = [m for m in self.methods if m not in available()]
        if unknown:
            raise ValueError(f"unknown normal method(s) {unknown}; available: {', '.join(available())}")
        extra = set(self.params) - set(self.methods)
        if extra:
            raise ValueError(f"parameters given for method(s) not run: {sorted(extra)}")
        for method, params in self.params.items():
            get_params(method).parse(params, job=True)  # ParamError naming the solver, the parameter and its rule
        if self.foil_method not in foil.FOIL_METHODS:
            raise ValueError(f"unknown foil method {self.foil_method!r}; expected one of {', '.join(foil.FOIL_METHODS)}")
        if self.outputs is not None:
            object.__setattr__(self, "outputs", tuple(self.outputs))
            bad = set(self.outputs) - set(ARTIFACT_KINDS)
            if bad:
                raise ValueError(f"unknown output kind(s) {sorted(bad)}; choose from {', '.join(ARTIFACT_KINDS)}")

    def wants(self, kind: str) -> bool:
        return self.outputs is None or kind in self.outputs


class Artifact:
    """One output file: ``name``, ``media_type`` and its bytes, ``data``.

    The views are encoded after :func:`run` has returned (by its background
    threads): their ``data`` is then still a pending encode, and reading it
    waits for that encode (and re-raises its error). ``ready`` tells without
    waiting. Assigning ``data`` replaces the bytes; pickling waits for them.
    """

    __slots__ = ("name", "media_type", "_data")

    def __init__(self, name: str, media_type: str, data: "bytes | Future[bytes]"):
        self.name = name
        self.media_type = media_type
        self._data = data

    @property
    def data(self) -> bytes:
        if isinstance(self._data, Future):
            self._data = self._data.result()
        return self._data

    @data.setter
    def data(self, value: bytes) -> None:
        self._data = value

    @property
    def ready(self) -> bool:
        """True once the bytes exist (reading ``data`` will not wait)."""
        return not isinstance(self._data, Future) or self._data.done()

    @property
    def nbytes(self) -> int:
        return len(self.data)

    def when_ready(self) -> "Future[bytes]":
        """A future of the bytes: the pending encode's own, or a done one when the bytes exist."""
        if isinstance(self._data, Future):
            return self._data
        done: Future[bytes] = Future()
        done.set_result(self._data)
        return done

    def __reduce__(self):
        return Artifact, (self.name, self.media_type, self.data)

    def __repr__(self) -> str:
        return f"Artifact({self.name!r}, {self.media_type!r}, {'ready' if self.ready else 'encoding'})"


@dataclass
class PipelineResult:
    """Encoded artifacts (``report.json`` included) and the report as a dict."""

    artifacts: dict[str, Artifact]
    report: dict


def _media_type(name: str) -> str:
    return MEDIA_TYPES[name[name.rfind("."):]]


class _Collector:
    """Artifacts and stage timings of one run.

    ``later(name, make)`` queues a view, ``make() -> bytes``; nothing runs
    until ``start()``, which :func:`run` calls once the verdict's inputs and
    the report exist: a small thread pool (:data:`ENCODE_THREADS`) then
    computes and encodes the queued views, in queue order, while the caller
    already has the report (OpenCV's PNG encoder and numpy's array loops
    release the GIL). The pool's threads exit when the queue is empty.
    """

    def __init__(self):
        self.artifacts: dict[str, Artifact | None] = {}
        self.timings: dict[str, float] = {}
        self._queued: list[tuple[str, Callable[[], bytes]]] = []

    def add(self, name: str, data: bytes) -> None:
        self.artifacts[name] = Artifact(name, _media_type(name), data)

    def later(self, name: str, make: Callable[[], bytes]) -> None:
        self.artifacts[name] = None  # keeps its place in the listing
        self._queued.append((name, make))

    def start(self) -> None:
        """Hand the queued views to the encode threads (their ``Artifact.data`` waits for them).

        The artifacts' futures are made here and the pool is started by a thread of its own: starting
        a thread waits until it runs, and once the first view runs that can take the GIL for a
        while (a copy of a 12 MP array holds it), so submitting to the pool here delayed ``run``'s
        return, and with it the verdict, by up to a second at 12 MP.
        """
        if not self._queued:
            return
        jobs = [(make, Future()) for _, make in self._queued]
        for (name, _), (_, fut) in zip(self._queued, jobs):
            self.artifacts[name] = Artifact(name, _media_type(name), fut)
        self._queued.clear()
        threading.Thread(target=_encode_all, args=(jobs,), name="relief-encode-start").start()

    def on_thread(self, key: str, fn: Callable[[], object]) -> Future:
        """Run ``fn()`` on a thread of its own, its time added to ``timings[key]``; its future."""
        def timed_fn():
            with self.timed(key):
                return fn()

        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"relief-{key}")
        try:
            return pool.submit(timed_fn)
        finally:
            pool.shutdown(wait=False)

    @contextmanager
    def timed(self, key: str):
        """Add the time spent in the ``with`` block to ``timings[key]`` (s)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - t0


def _encode_all(jobs: list[tuple[Callable[[], bytes], Future]]) -> None:
    """Run each ``make`` of ``jobs`` on :data:`ENCODE_THREADS` threads, in order; its future gets the bytes
    (or the error). The threads exit when the queue is empty."""
    def one(make: Callable[[], bytes], fut: Future) -> None:
        try:
            fut.set_result(make())
        except BaseException as exc:  # noqa: BLE001 - handed to whoever reads the artifact
            fut.set_exception(exc)

    pool = ThreadPoolExecutor(max_workers=ENCODE_THREADS, thread_name_prefix="relief-encode")
    for make, fut in jobs:
        pool.submit(one, make, fut)
    pool.shutdown(wait=False)


class StackFeed:
    """The part of :func:`run`'s work that can be done on a stack's frames while they still arrive.

    A station capture's frames land one by one over seconds (:meth:`drivers.rig.Rig.capture`'s
    ``landed``). Whatever is a sum over the frames is accumulated as each lands (:meth:`add`), so
    :func:`run` given the feed only does what needs every frame: the unweighted near-field ``l2``
    solve (:class:`algorithms.normals.l2.NearStream`: the normal equations' right-hand side and the
    sum of squares per pixel; the kept inverse and the outputs follow the last frame) and the
    ``stack`` foil method's frame statistics (:class:`algorithms.foil.FrameStats`: maximum, second
    largest and sum per pixel; the glints, their refit and the mask follow). The result is
    :func:`run`'s without a feed (the l2 sums: float32 rounding apart; the foil's: bit-identical). A feed that does not match the
    stack :func:`run` gets (another size, light model or frame count: a calibration applied after
    the capture) is not used: that stack is processed from its frames, as without one.

    Parameters
    ----------
    options : Options
        The run's options (the methods that can stream are found from them).
    lights : LightModel
        The light model the stack will carry.
    shape : (h, w)
        Frame size.

    Attributes
    ----------
    streams : dict
        ``method -> stream`` of the methods accumulated frame by frame (may be empty: then
        :func:`run` solves from the frames).
    foil_stats : algorithms.foil.FrameStats or None
        The foil's frame statistics, when the options ask for the ``stack`` foil method.
    added : int
        Frames added so far.
    used : bool
        A run has used the feed (another run of the same stack solves from the frames).
    finite : bool
        Every frame added was finite (while the capture goes on: the stack built from the same frames
        may skip its own check, ``ImageStack(finite=True)``). With the l2 stream, its per-pixel sum of
        squares says so at no extra pass over the frames (NaN or inf in any frame make it so; a finite
        overflow only makes it False, and the stack checks itself); else each frame's min and max.
    seconds : float
        Time spent in :meth:`add` (s).
    """

    def __init__(self, options: Options, lights, shape: tuple[int, int]):
        from algorithms.normals.l2 import stream_l2

        self.lights, self.shape, self.k = lights, tuple(shape), lights.k
        self.streams = {}
        if not options.dehighlight and "l2" in options.methods:  # dehighlighting changes the frames first
            stream = stream_l2(lights, self.shape, **options.params.get("l2", {}))
            if stream is not None:
                self.streams["l2"] = stream
        stats = options.foil and options.wants("foil") and options.foil_method == "stack"
        self.foil_stats = foil.FrameStats(self.k, self.shape) if stats and not options.dehighlight else None
        self.added, self.seconds, self.used, self._finite = 0, 0.0, False, True

    def add(self, frame: np.ndarray) -> None:
        """Add the next grey ``(h, w)`` frame, in light order.

        Raises
        ------
        ValueError
            More than ``k`` frames, or a frame of another size.
        """
        t0 = time.perf_counter()
        if "l2" not in self.streams:
            self._finite = self._finite and bool(np.isfinite(frame.min()) and np.isfinite(frame.max()))
        for stream in self.streams.values():
            stream.add(frame)
        if self.foil_stats is not None:
            self.foil_stats.add(frame)
        self.added += 1
        self.seconds += time.perf_counter() - t0

    @property
    def finite(self) -> bool:
        if "l2" in self.streams:
            return bool(np.isfinite(self.streams["l2"].wii.max()))  # max propagates NaN
        return self._finite

    def matches(self, stack: ImageStack) -> bool:
        """Whether every frame of ``stack`` was added, it is the stack the feed was made for, and no run used
        the feed yet (a feed is used once: its sums become that run's outputs)."""
        return (not self.used and self.added == self.k == stack.k and stack.shape == self.shape and not stack.is_colour
                and stack.lights is not None and stack.lights.to_dict() == self.lights.to_dict())


def _angles_summary(normals: np.ndarray, mask: np.ndarray) -> dict:
    """Slope statistics (deg from +z) over the valid pixels: what an inspector reads first."""
    nz = normals[..., 2][mask]
    if nz.size == 0:
        return {"valid_pixels": 0}
    slope = np.clip(nz, -1, 1, out=nz)
    np.arccos(slope, out=slope)
    np.degrees(slope, out=slope)
    return {
        "valid_pixels": int(nz.size),
        "slope_deg_mean": float(slope.mean()),
        "slope_deg_p95": _percentile(slope, 95.0),
    }


def _percentile(a: np.ndarray, q: float) -> float:
    """``numpy.percentile(a, q)`` (its default linear interpolation) of a 1-d array, by one partition of
    ``a`` in place (numpy's own makes copies and costs 5x as much at 5 MP)."""
    pos = q / 100.0 * (a.size - 1)
    lo = int(np.floor(pos))
    a.partition(lo)  # one kth: a list of two costs several times as much
    low = float(a[lo])
    if lo + 1 >= a.size or pos == lo:
        return low
    return low + (pos - lo) * (float(a[lo + 1:].min()) - low)  # the next order statistic: the least above


def _inputs_report(stack: ImageStack) -> dict:
    """``report["inputs"]``: what was processed, and where the light model came from (loader warnings too)."""
    return {
        "frames": stack.k,
        "height": stack.shape[0],
        "width": stack.shape[1],
        "colour": stack.is_colour,
        "light_model": stack.lights.kind if stack.lights is not None else None,
        "pixel_size_mm": stack.pixel_size_mm,
        "mask_pixels": int(stack.solve_mask().sum()),
        "source": stack.meta.get("source"),
        "layout": stack.meta.get("layout"),
        "light_source": stack.meta.get("light_source"),
        "warnings": list(stack.meta.get("warnings", [])),
    }


def check_stack(stack: ImageStack, options: Options | None = None) -> None:
    """Refuse a stack :func:`run` cannot process (with ``options``, if given), before any work is done.

    Raises
    ------
    StackError
        No light model, fewer than 3 frames, a frame side below
        :data:`MIN_SIDE` pixels, or light directions of rank < 3 or a
        condition number over :data:`algorithms.lights.MAX_LIGHT_CONDITION`
        (``LightsError``).
    ParamError
        A solver parameter of ``options`` exceeds the stack's frames (e.g.
        ``min_observations``).
    """
    if stack.lights is None:
        raise StackError("the stack has no light model (add lights.txt, a profile, or calibrate)")
    if stack.k < 3:
        raise StackError(f"photometric stereo needs >= 3 images, got {stack.k}")
    h, w = stack.shape
    if min(h, w) < MIN_SIDE:
        raise StackError(f"frames are {w}x{h} pixels; normal views and depth need at least {MIN_SIDE} per side")
    cond = light_condition(stack.lights, stack.shape)
    if not cond <= MAX_LIGHT_CONDITION:
        what = "span fewer than 3 dimensions (rank < 3)" if math.isinf(cond) else f"have condition number {cond:.0f}"
        raise LightsError(f"the light directions {what}; photometric stereo needs lights from at least three "
                          f"independent directions (condition number <= {MAX_LIGHT_CONDITION:g})")
    for method in options.methods if options is not None else ():
        get_params(method).parse(options.params.get(method, {}), job=True).check_frames(stack.k)


def _png(img: np.ndarray) -> bytes:
    """A view's PNG bytes (:func:`algorithms.encode.png_fast` at :data:`VIEW_PNG_LEVEL`)."""
    return encode.png_fast(img, level=VIEW_PNG_LEVEL)


def _add_views(col: _Collector, options: Options, method: str, makers: dict[str, Callable[[], bytes]]) -> None:
    """Queue the wanted views of ``makers`` (kind -> encoder) as ``<kind>-<method>.png`` (``-npy`` kinds: ``.npy``)."""
    for kind, make in makers.items():
        if options.wants(kind):
            stem, npy = kind.removesuffix("-npy"), kind.endswith("-npy")
            col.later(f"{stem}-{method}.{'npy' if npy else 'png'}", make)


def _normal_views(col: _Collector, options: Options, method: str, normals: np.ndarray, valid: np.ndarray,
                  pixel_size: float | None) -> None:
    """Add one method's normal-map views (normal PNG / NPY, Sobel, curvature)."""
    _add_views(col, options, method, {
        "normal": lambda: _png(views.normal_rgb(normals, mask=valid)),
        "normal-npy": lambda: encode.npy(normals.astype(np.float32, copy=False)),
        "sobel": lambda: _png(views.sobel_view(normals, mask=valid)),
        "curvature": lambda: _png(views.curvature_view(normals, mask=valid, pixel_size_mm=pixel_size)),
    })


def _wants_depth(options: Options) -> bool:
    return options.depth and (options.wants("depth") or options.wants("depth-npy") or options.wants("relief"))


def _depth_views(col: _Collector, options: Options, method: str, normals: np.ndarray, valid: np.ndarray,
                 pixel_size: float | None) -> tuple[dict, np.ndarray]:
    """Integrate one method's normals to depth and add its views; return the depth stats for the report
    and the depth."""
    with col.timed("depth"):
        depth = integrate.depth_from_normals(normals, mask=valid, pixel_size_mm=pixel_size)
    _add_views(col, options, method, {
        "depth": lambda: _png(views.depth_view(depth, mask=valid)),
        "depth-npy": lambda: encode.npy(depth.astype(np.float32, copy=False)),
        "relief": lambda: _png(views.shaded_relief(depth, mask=valid, pixel_size_mm=pixel_size)),
    })
    # depth is NaN outside ``valid``: fmax / fmin skip it, with no copy of the valid pixels
    span = float(np.fmax.reduce(depth, axis=None) - np.fmin.reduce(depth, axis=None)) if valid.any() else 0.0
    return {"depth_range": span, "depth_unit": "mm" if pixel_size else "px"}, depth


def foil_relief(stack: ImageStack) -> np.ndarray:
    """The normal map (h, w, 3) the foil's misalignment is measured against: the L2 normals of ``stack``.

    Not the primary method's: a method that models the gloss (``auto``, ``gloss``) fits the foil's own lobes, and
    the emboss relief integrated from them moves with the foil. Over the 195 cells of the foil matrix (IoU >= 0.85,
    ``bench accuracy --section foil``, session 9) the L2 relief gives 172 right and trusted / 7 confidently wrong /
    16 uncertain, the default ``auto``'s (with its depth) 169 / 10 / 16; on the 4-light rigs the two are the same.
    """
    return solve(stack, "l2").normals


def _solves_plain_l2(options: Options) -> bool:
    """Whether the run's own solves include ``l2`` with its default parameters (then it is the foil's relief)."""
    return "l2" in options.methods and not options.params.get("l2")


def _start_foil(col: _Collector, stack: ImageStack, options: Options,
                frame_stats: tuple | None = None) -> "Future[tuple[foil.FoilResult, np.ndarray | None]]":
    """Start the foil extraction and its relief (:func:`foil_relief`; None when the run solves plain ``l2``
    itself, :func:`_solves_plain_l2`) on a thread of their own, to run while the normals are solved.

    None of the foil methods reads a normal map with the parameters the pipeline calls them with
    (``stack``'s default light-geometry check refits each glint's normal from its own frames;
    ``auto`` and ``seed`` take none), so the extraction does not wait for the solve. Its time is
    ``timings["foil_extract"]``. ``frame_stats``: the ``stack`` method's frame statistics, summed
    as the frames landed (:class:`StackFeed`).
    """
    params = {} if frame_stats is None else {"frame_stats": frame_stats}
    own = _solves_plain_l2(options)
    return col.on_thread("foil_extract", lambda: (foil.extract_foil(stack, method=options.foil_method, **params),
                                                  None if own else foil_relief(stack)))


def _foil_stage(col: _Collector, pending: "Future[tuple[foil.FoilResult, np.ndarray | None]]", options: Options,
                primary, valid: np.ndarray, pixel_size: float | None, depth: np.ndarray | None,
                l2: np.ndarray | None) -> tuple[dict, dict | None]:
    """Wait for the foil extraction and its relief (:func:`_start_foil`; ``l2``: the run's own plain L2 normals
    when it solved them), measure its misalignment against that relief (:func:`foil_relief`) and, with the primary
    ``depth`` and a pixel size, the deepest dent of the
    embossing under the foil (on a thread beside the misalignment: both only read), add the mask and overlay
    views; return ``report["foil"]`` and ``report["dent"]`` (None without depth or pixel size)."""
    with col.timed("foil"):
        fres, relief = pending.result()
        relief = l2 if relief is None else relief
        dent = _start_dent(col, depth, fres.mask & valid, pixel_size) if depth is not None and pixel_size else None
        outline = fres.mask if fres.coverage is None else fres.coverage  # sub-pixel where the method gives it
        mis = foil.foil_misalignment(outline, relief, pixel_size_mm=pixel_size,
                                     support=fres.support)  # the outline pixels no edge locates are left out
    col.later("foil-mask.png", lambda: _png(fres.mask))  # bool -> 0/255
    col.later("foil-overlay.png",
              lambda: _png(foil.foil_overlay(views.normal_rgb(primary.normals, mask=valid), fres.mask)))
    return {
        "method": options.foil_method,
        "area_px": int(fres.area_px),
        "area_mm2": fres.area_mm2,
        "misalignment": mis.to_dict(),
        "confidence": None if fres.confidence is None else round(float(fres.confidence), 3),
        "verdict": fres.verdict,
        "uncertain": fres.uncertain,
        "reason": fres.reason,
        "stats": fres.stats,
    }, None if dent is None else dent.result()


def _start_dent(col: _Collector, depth: np.ndarray, region: np.ndarray, pixel_size: float) -> "Future[dict]":
    """:func:`algorithms.dents.emboss_dent` of ``depth`` (mm) over ``region`` on a thread of its own (numpy's
    array loops release the GIL); the future's result is its ``to_dict()``, its time ``timings["dent"]``."""
    return col.on_thread("dent", lambda: dents.emboss_dent(depth, region, pixel_size).to_dict())


def run(
    stack: ImageStack,
    options: Options = Options(),
    *,
    progress: Progress | None = None,
    timings: dict[str, float] | None = None,
    truth: NormalTruth | None = None,
    feed: StackFeed | None = None,
) -> PipelineResult:
    """Solve normals with every method, measure what the verdict needs, then encode every view.

    The stages run in :data:`STAGES` order: the normal solves, depth, the
    foil and the report (the verdict's inputs: ``server.verdict.evaluate``
    reads it) come first (the foil extraction itself, which needs no
    normals, runs on a thread beside the solve; its misalignment follows
    the solve); the views (normal maps, Sobel, curvature, albedo,
    depth images, foil mask and overlay, GIF) are queued meanwhile and are
    computed and PNG-encoded (:func:`algorithms.encode.png_fast`) by
    :data:`ENCODE_THREADS` background threads once ``run`` returns. The
    artifact list is complete at return; a view's ``Artifact.data`` waits for
    its encode when read (``relief analyze`` and the daemon's workers read
    them all to write the files).

    Parameters
    ----------
    stack : ImageStack
        Frames with a light model. Colour stacks are solved on grey unless
        ``options.dehighlight`` asks for highlight removal first. Not to be
        modified while the views are being encoded (the GIF reads it).
    options : Options
    progress : callable, optional
        Called as ``progress(stage)`` when each processing stage starts, with
        ``stage`` one of :data:`STAGES`, in that order, each at most once;
        stages ``options`` does not ask for are not announced (no
        ``dehighlight`` without ``options.dehighlight``, no ``depth`` without
        depth outputs, no ``foil`` without ``options.foil``, no ``views``
        when no view is wanted); ``solve`` and ``verdict`` always are. With
        several methods, ``solve`` covers every method's solve, ``depth``
        every method's depth. ``verdict``: the report the verdict is computed
        from is assembled; ``views``: the last call, just before ``run``
        returns, as the encode threads start. The callback runs in the
        caller's thread; an exception it raises aborts the run (no view is
        encoded then).
    timings : dict, optional
        Earlier stage times (e.g. ``{"load": 0.4}`` or ``{"capture": 2.1}``, s)
        recorded in the report alongside the pipeline's own.
    truth : NormalTruth, optional
        Ground-truth normals: ``report["truth"]`` then holds every method's
        mean / median / 90th-percentile angular error over the mask
        (:func:`algorithms.truth.truth_report`).
    feed : StackFeed, optional
        The sums accumulated from ``stack``'s frames as they arrived: the methods it streamed are
        finished from them (``report["stats"][m]["streamed"]`` True, ``timings.solve`` the
        finish only, ``timings.feed`` the time its frames took to add). Ignored when it does not
        match ``stack`` (:meth:`StackFeed.matches`).

    Returns
    -------
    PipelineResult
        ``report["timings"]`` has ``solve`` (normal solves only, s), the
        ``depth`` and ``foil`` stage times (``foil``: the wait for the
        extraction plus the misalignment; ``foil_extract``: the extraction's
        and its L2 relief's own time, on their thread) and ``pipeline`` (the run up to the
        verdict's inputs, s); the views' encode time comes after and is not in
        the report (``bench resolution`` measures it). With depth, foil and a
        pixel size, ``report["dent"]`` is the deepest dent of the primary
        method's depth on the foil found (:func:`algorithms.dents.emboss_dent`,
        its time ``timings["dent"]``).

    Raises
    ------
    StackError, ParamError
        The stack cannot be processed with ``options`` (:func:`check_stack`); a
        ``SizeMismatchError`` when ``truth`` is not the frames' size.
    """
    check_stack(stack, options)
    if truth is not None and truth.shape != stack.shape:
        raise SizeMismatchError(f"truth normals are {truth.shape}, frames are {stack.shape}", truth.source)
    feed = feed if feed is not None and feed.matches(stack) else None
    col = _Collector()
    if feed is not None:
        feed.used = True
        col.timings["feed"] = feed.seconds
    return _run(stack, options, col, progress or (lambda stage: None), timings, truth, time.perf_counter(), feed)


def _solve(grey: ImageStack, method: str, options: Options, feed: StackFeed | None):
    """``method``'s normals of ``grey``: from its stream when :func:`run` has one, else solved from the frames."""
    stream = None if feed is None else feed.streams.get(method)
    if stream is None:
        return solve(grey, method, **options.params.get(method, {}))
    t0 = time.perf_counter()
    res = stream.finish(grey)
    res.stats["timings"] = {"solve": time.perf_counter() - t0}
    return res


def _run(stack: ImageStack, options: Options, col: _Collector, say: Progress, timings: dict | None,
         truth: NormalTruth | None, t_start: float, feed: StackFeed | None) -> PipelineResult:
    """:func:`run` once the inputs are checked: the stages in :data:`STAGES` order."""
    col.timings.update(timings or {})
    report: dict = {
        "method": options.methods[0],
        "methods": list(options.methods),
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(options).items()},
        "inputs": _inputs_report(stack),
        "stats": {},
    }
    if options.dehighlight:
        from algorithms.highlights import dehighlight_stack

        say("dehighlight")
        with col.timed("dehighlight"):
            stack = dehighlight_stack(stack)
    wants_foil = options.foil and options.wants("foil")
    foil_stats = None if feed is None or feed.foil_stats is None else feed.foil_stats.result()
    foil_job = _start_foil(col, stack, options, foil_stats) if wants_foil else None  # runs beside the solve
    grey = stack.as_grey()
    mask = grey.solve_mask()
    pixel_size = grey.pixel_size_mm
    say("solve")
    results = {}
    for method in options.methods:
        res = _solve(grey, method, options, feed)
        col.timings["solve"] = col.timings.get("solve", 0.0) + res.stats["timings"]["solve"]
        col.timings[f"solve_{method}"] = res.stats["timings"]["solve"]
        valid = mask & (res.albedo > 0)
        results[method] = (res, valid)
        report["stats"][method] = {**res.stats, **_angles_summary(res.normals, valid)}
    primary, primary_valid = results[options.methods[0]]
    for method, (res, valid) in results.items():
        _normal_views(col, options, method, res.normals, valid, pixel_size)
    if options.wants("albedo"):
        col.later("albedo.png", lambda: _png(views.albedo_view(primary.albedo, mask=primary_valid)))
    if options.gif and options.wants("gif"):
        col.later("stack.gif", lambda: views.stack_gif(stack.frames))
    depths = {}
    if _wants_depth(options):
        say("depth")
        for method, (res, valid) in results.items():
            stats, depths[method] = _depth_views(col, options, method, res.normals, valid, pixel_size)
            report["stats"][method].update(stats)
    if wants_foil:
        say("foil")
        report["foil"], dent = _foil_stage(col, foil_job, options, primary, primary_valid, pixel_size,
                                           depths.get(options.methods[0]),
                                           results["l2"][0].normals if _solves_plain_l2(options) else None)
        if dent is not None:  # a dent in the embossing the foil sits on (mm)
            report["dent"] = dent
    say("verdict")
    if truth is not None:
        report["truth"] = truth_report(truth, mask, {m: r.normals for m, (r, _) in results.items()})
    col.timings["pipeline"] = time.perf_counter() - t_start
    report["timings"] = col.timings
    col.add("report.json", json.dumps(report, indent=2, default=_json_default).encode())
    result = PipelineResult(col.artifacts, json.loads(col.artifacts["report.json"].data))
    if any(a is None for a in col.artifacts.values()):
        say("views")
    col.start()
    return result


def write_artifacts(artifacts: dict[str, Artifact], folder: str | os.PathLike) -> None:
    """Write every artifact into ``folder`` (created if missing), each as soon as its bytes exist.

    The views are still being encoded when :func:`run` returns; each is written
    (:func:`algorithms.encode.write_atomic`: temporary file, fsync, rename) on one of
    :data:`WRITE_THREADS` threads as its encode completes, so the writes and their fsyncs overlap the
    encodes still running and each other. ``relief analyze`` and ``bench resolution`` write this way.

    Raises
    ------
    OSError
        A file could not be written (the first such error; the other writes are finished first).
    Exception
        A view's encode failed (its error, as reading ``Artifact.data`` raises it).
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    by_future = {art.when_ready(): art for art in artifacts.values()}
    with ThreadPoolExecutor(max_workers=WRITE_THREADS, thread_name_prefix="relief-write") as pool:
        writes = [pool.submit(encode.write_atomic, out / by_future[f].name, f.result()) for f in as_completed(by_future)]
    for w in writes:
        w.result()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
