"""The page of one inspection (``/inspections/{id}``), server-rendered.

Everything about one part on one page: the verdict banner, the rule checks,
the timings (the job's queue / capture / process / total and the pipeline's
own per-stage times from ``report.json``), the report's numbers as a
readable table (inputs, per-method statistics, foil), every image view, the
captured frames as a strip labelled with their light index (frame ``NN`` is
light ``NN`` in capture order), and download links for every artifact. All
values are HTML-escaped; nothing needs JavaScript.
"""

from __future__ import annotations

from functools import lru_cache
from html import escape
from pathlib import Path

import numpy as np

from server.models import InspectionPublic

__all__ = ["detail_fragment", "report_rows", "fmt_value", "frame_preview", "frame_index", "thumbnail",
           "FRAME_PREVIEW_PX", "VIEW_PREVIEW_PX"]

#: Longest side (px) of a frame's preview in the strip.
FRAME_PREVIEW_PX = 160

#: Units by key word (the report's naming convention: ``area_mm2``, ``slope_deg_p95``, ``dx_px``, ``load_s``).
_UNITS = {"mm2": "mm²", "mm": "mm", "deg": "deg", "px": "px", "s": "s"}

#: Per-stage pipeline times (``report["timings"]`` keys) in the order they run, with their labels.
_STAGES = (("load", "load frames"), ("dehighlight", "highlight removal"), ("solve", "normal solve (all methods)"),
           ("views", "views (encode)"), ("depth", "depth (integration)"), ("foil", "foil"),
           ("gif", "stack GIF"), ("pipeline", "pipeline, whole"))


def _e(v) -> str:
    return escape("" if v is None else str(v))


def fmt_value(key: str, v) -> str:
    """A report value in words: numbers to 4 significant digits with the unit a word of the key names.

    Booleans are ``yes``/``no``, ``None`` is an en dash, lists are joined by commas.
    """
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt_value("", x) for x in v)
    if key.endswith("_fraction") and isinstance(v, (int, float)):
        return f"{100 * v:.1f} %"
    text = f"{v:.4g}" if isinstance(v, float) else str(v)
    unit = next((_UNITS[w] for w in reversed(key.split("_")[1:]) if w in _UNITS), "")
    return f"{text} {unit}" if unit and isinstance(v, (int, float)) else text


def report_rows(report: dict) -> list[tuple[str, str, str]]:
    """``(section, quantity, value)`` rows of a pipeline report: inputs, per-method stats, foil.

    Nested dicts become dotted quantity names (``misalignment.dx_mm``);
    timings are left to the timings table, and per-solver internals
    (``timings`` inside a method's stats) are dropped.
    """
    rows: list[tuple[str, str, str]] = []

    def flat(section: str, d: dict, prefix: str = "") -> None:
        for k, v in d.items():
            if k in ("timings", "warnings") and not prefix:
                continue
            if isinstance(v, dict):
                flat(section, v, f"{prefix}{k}.")
            else:
                rows.append((section, f"{prefix}{k}", fmt_value(k, v)))

    flat("inputs", report.get("inputs") or {})
    for method, stats in (report.get("stats") or {}).items():
        flat(f"method {method}", stats or {})
    if report.get("foil"):
        flat("foil", report["foil"])
    for w in (report.get("inputs") or {}).get("warnings") or []:
        rows.append(("inputs", "warning", str(w)))
    return rows


def _table(head: tuple[str, ...], rows, cls: str) -> str:
    ths = "".join(f"<th>{_e(h)}</th>" for h in head)
    trs = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<div class="scroll"><table class="{cls}"><thead><tr>{ths}</tr></thead><tbody>{trs}</tbody></table></div>'


def _timings(job: InspectionPublic) -> str:
    """The job's own timings, then the pipeline's per-stage times (``metrics.timings``)."""
    t = job.timings
    rows = [("station", label, fmt_value("_s", v)) for label, v in
            (("queue", t.queue_s), ("capture", t.capture_s), ("process (capture end to done)", t.process_s),
             ("total", t.total_s)) if v is not None]
    stages = (job.metrics or {}).get("timings") or {}
    rows += [("pipeline", label, fmt_value("_s", stages[key])) for key, label in _STAGES if key in stages]
    rows += [("pipeline", f"solve {k[6:]}", fmt_value("_s", v)) for k, v in stages.items() if k.startswith("solve_")]
    if not rows:
        return '<p>no timings yet</p>'
    return _table(("where", "stage", "time"), rows, "timings")


def _checks(job: InspectionPublic) -> str:
    rows = []
    for c in (job.metrics or {}).get("checks", []):
        result = "skipped" if c.get("skipped") else ("ok" if c.get("ok") else "FAIL")
        rows.append((c["rule"], fmt_value(c["rule"], c.get("value")), fmt_value(c["rule"], c.get("limit")), result))
    return _table(("rule", "value", "limit", "result"), rows, "checks") if rows else "<p>no rule checked</p>"


@lru_cache(maxsize=128)
def _preview(path: str, mtime_ns: int, max_side: int) -> bytes:
    from algorithms.encode import png
    from algorithms.stack import read_image

    import cv2

    img = np.load(path, mmap_mode="r").astype(np.float32) if path.endswith(".npy") else read_image(path)
    if img.ndim == 3:
        img = img.mean(axis=-1)
    h, w = img.shape
    scale = min(1.0, max_side / max(h, w))
    if scale < 1.0:
        img = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    top = float(np.percentile(img, 99.5)) or 1.0
    shown = np.clip(img / top, 0.0, 1.0) ** (1 / 2.2)  # display gamma
    return png((shown * 255 + 0.5).astype(np.uint8))


#: Longest side (px) of a large view's preview on ``/`` (its box is at most 70 % of a 768 px panel's height).
VIEW_PREVIEW_PX = 640

#: JPEG quality of thumbnails and previews (the stored PNG is the full image: a zoom or a download).
JPEG_QUALITY = 88


@lru_cache(maxsize=256)
def _thumb(path: str, mtime_ns: int, max_side: int) -> bytes:
    from algorithms.errors import CorruptImageError
    from algorithms.stack import read_image

    import cv2

    img = read_image(path, colour=True)
    h, w = img.shape[:2]
    scale = min(1.0, max_side / max(h, w))
    if scale < 1.0:
        img = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    rgb = (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1] if rgb.ndim == 3 else rgb,
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise CorruptImageError(f"{path}: cannot be encoded as JPEG", path)
    return buf.tobytes()


def thumbnail(path: Path, max_side: int = 96) -> bytes:
    """A JPEG of a view (normal map, overlay, albedo), scaled down (area average) to ``max_side`` px on its
    long side (never up), for the list of last inspections (96 px) and the large views of ``/``
    (:data:`VIEW_PREVIEW_PX`); cached per file and modification time.

    Raises
    ------
    algorithms.errors.MissingFileError, algorithms.errors.CorruptImageError
        The view is gone or cannot be decoded.
    """
    return _thumb(str(path), path.stat().st_mtime_ns if path.exists() else 0, int(max_side))


def frame_preview(path: Path, max_side: int = FRAME_PREVIEW_PX) -> bytes:
    """An 8-bit PNG preview of one stored frame (16-bit PNG, float TIFF or ``.npy``), for the strip.

    Scaled down (area average) to ``max_side`` pixels on the long side,
    each frame stretched to its own 99.5th percentile and shown with a 2.2
    display gamma, so a dim light's frame is still readable; the stored
    frame itself is untouched and is the download. Cached per file and
    modification time.

    Raises
    ------
    algorithms.errors.MissingFileError, algorithms.errors.CorruptImageError
        The frame is gone or cannot be decoded.
    """
    return _preview(str(path), path.stat().st_mtime_ns if path.exists() else 0, int(max_side))


def frame_index(name: str) -> int | None:
    """The light index of a stored frame artifact (``frames/07.tif`` -> 7), ``None`` for other names."""
    stem = Path(name).stem
    return int(stem) if name.startswith("frames/") and stem.isdigit() else None


def _frames(job: InspectionPublic) -> str:
    """The captured frames as a strip of previews, each labelled ``light N`` (its index in capture order),
    linking to the stored frame."""
    frames = [(frame_index(a.name), a) for a in job.artifacts if frame_index(a.name) is not None]
    if not frames:
        return "<p>no frames stored</p>"
    items = "".join(
        f'<li><a href="{_e(a.href)}"><img loading="lazy" width="{FRAME_PREVIEW_PX}" height="{FRAME_PREVIEW_PX}"'
        f' alt="frame {_e(a.name[7:])}, light {i}" src="/ui/inspections/{_e(job.id)}/frames/{i}.png"></a>'
        f'<span>light {i}</span></li>' for i, a in frames)
    return f'<ol class="frames">{items}</ol>'


def _numbers(rows: list[tuple[str, str, str]]) -> str:
    """The report's measurements, with the parameters the run used folded away below them."""
    params = [r for r in rows if "params." in r[1]]
    shown = _table(("section", "quantity", "value"), [r for r in rows if "params." not in r[1]], "report")
    if not params:
        return shown
    return (shown + f'<details><summary>parameters used ({len(params)})</summary>'
            + _table(("section", "parameter", "value"), params, "params") + "</details>")


def detail_fragment(job: InspectionPublic, report: dict | None, banner: str) -> str:
    """Everything about one inspection; ``report`` is its ``report.json`` (or ``None``), ``banner`` its verdict."""
    views = "".join(
        f'<figure><a href="{_e(a.href)}"><img loading="lazy" alt="{_e(a.name)}" src="{_e(a.href)}"></a>'
        f'<figcaption>{_e(a.name)}</figcaption></figure>'
        for a in job.artifacts if a.media_type in ("image/png", "image/gif") and not a.name.startswith("frames/")
    ) or "<p>no views yet</p>"
    files = "".join(
        f'<li><a href="{_e(a.href)}" download="{_e(a.name.replace("/", "-"))}">{_e(a.name)}</a>'
        f' <small>{_e(a.media_type)}, {"encoding" if a.bytes is None else f"{a.bytes:,} bytes"}</small></li>'
        for a in job.artifacts)
    numbers = _numbers(report_rows(report)) if report else "<p>no report yet</p>"
    return (f'<section class="detail"><h2>Part {_e(job.part_id)} <small>{_e(job.kind)} {_e(job.id)}</small></h2>'
            f'<p>state <span class="state {_e(job.state)}">{_e(job.state)}</span>'
            f' · profile {_e(job.profile or "–")}</p>{banner}'
            f'<h3>Checks</h3>{_checks(job)}<h3>Timings</h3>{_timings(job)}'
            f'<h3>Images</h3><div class="views">{views}</div>'
            f'<h3>Frames <small>(one per light, in capture order)</small></h3>{_frames(job)}'
            f'<h3>Report</h3>{numbers}'
            f'<h3>Downloads</h3><ul class="files">{files or "<li>no files yet</li>"}</ul></section>')
