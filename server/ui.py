"""The status page: server-rendered HTML from ``server/templates`` (``string.Template``).

Pages: ``/`` (station, devices, queue, recent inspections with thumbnails
and verdicts) and ``/inspections/{id}`` (:mod:`server.ui_detail`: every
view, the frames, the report's numbers, timings, downloads).
Each page is assembled from fragments that ``/ui/...`` also serves on their
own; ``static/relief.js`` listens on ``/v1/events`` and swaps fresh fragments
in, so the page stays live without a build step or a client framework.
All values are HTML-escaped here.
"""

from __future__ import annotations

import time
from functools import lru_cache
from html import escape
from pathlib import Path
from string import Template

from server import ui_overlay, ui_style, ui_thumbs
from server.models import InspectionPublic

__all__ = ["page", "station_fragment", "inspections_fragment", "thumb_view", "progress_fragment",
           "progress_text", "last_fragment", "shown_preview", "shown_image", "banner", "jpegs_ahead", "THUMB_PX"]

_TEMPLATES = Path(__file__).parent / "templates"


@lru_cache(maxsize=None)
def _template(name: str) -> Template:
    return Template((_TEMPLATES / name).read_text())


def _e(v) -> str:
    return escape("" if v is None else str(v))


def _ago(t: float | None) -> str:
    if t is None:
        return ""
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _secs(v: float | None) -> str:
    return "" if v is None else f"{v:.2f} s"


def page(title: str, body: str, *, watch: str = "", event_id: int | None = None) -> str:
    """A whole HTML page; ``watch`` is the inspection id a detail page follows, ``event_id`` the last
    event id before ``body`` was rendered (the page's stream resumes after it)."""
    return _template("base.html").substitute(title=_e(title), body=body, watch=_e(watch), style=ui_style.STYLE,
                                             script=ui_style.SCRIPT,
                                             event_id="" if event_id is None else int(event_id))


def _identity(identity: dict | None) -> str:
    """``key: value`` lines of a device identity (lists joined by commas), for operators."""
    if not identity:
        return ""
    parts = []
    for key, value in identity.items():
        shown = ", ".join(str(v) for v in value) if isinstance(value, (list, tuple)) else value
        parts.append(f"<span class=\"k\">{_e(key)}</span> {_e(shown)}")
    return "<br>".join(parts)


def station_fragment(st: dict) -> str:
    """Station panel from a ``StationPublic`` dict."""
    rows = "".join(
        f'<tr class="{"ok" if d.get("healthy") else "bad"}"><td>{_e(d.get("kind"))}</td><td>{_e(d.get("name"))}</td>'
        f'<td class="identity">{_identity(d.get("identity"))}</td><td>{"healthy" if d.get("healthy") else "FAULT"}</td>'
        f'<td>{_e(d.get("error"))}</td></tr>'
        for d in st["devices"]
    ) or '<tr><td colspan="5">no devices reported yet</td></tr>'
    return _template("station.html").substitute(
        state=_e(st["state"]), reason=_e(st["reason"] or ""), profile=_e(st["profile"]),
        queue_depth=st["queue_depth"], queue_size=st["queue_size"], processing=st["processing"],
        workers=st["workers"], pool=_e(st["worker_pool"]), devices=rows,
    )


def progress_text(p: dict) -> str:
    """What the bar of one part in flight says (a ``ProgressEvent`` payload); relief.js words it the same."""
    if p["stage"] == "capture":
        return f"part {p['part_id']}: capturing, frame {p['done']}/{p['total']}"
    if p.get("step"):
        return f"part {p['part_id']}: processing, {p['step']} (stage {p['done'] + 1}/{p['total']})"
    return f"part {p['part_id']}: processing, handed to the workers"


def progress_fragment(in_flight: list[dict]) -> str:
    """One labelled bar per part in flight (``ProgressEvent`` payloads); the text carries the numbers."""
    rows = "".join(
        f'<div class="part-progress {_e(p["stage"])}" data-id="{_e(p["id"])}">'
        f'<span class="label">{_e(progress_text(p))}</span>'
        + (f'<progress max="{int(p["total"])}" value="{int(p["done"])}">{int(p["done"])}/{int(p["total"])}</progress>'
           if p["stage"] == "capture" or p.get("step") else '<progress>processing</progress>')
        + '</div>'
        for p in in_flight
    ) or '<p class="idle">no part in flight</p>'
    return f'<section class="progress" aria-live="polite"><h2>In flight</h2>{rows}</section>'


#: The large views of the last part, in switcher order: (artifact name prefix, button label).
_VIEWS = (("foil-overlay", "foil overlay"), ("sobel-", "Sobel"), ("normal-", "normal map"),
          ("curvature-", "curvature"), ("albedo", "albedo"), ("depth-", "depth"), ("stack", "stack GIF"))


def _view_artifacts(artifacts) -> list[tuple[str, object]]:
    """``(button label, artifact)`` of the switcher's views among ``artifacts``, in :data:`_VIEWS` order."""
    out = []
    for prefix, label in _VIEWS:
        for a in artifacts:
            if a.name.startswith(prefix) and a.name.endswith((".png", ".gif")) and "/" not in a.name:
                method = a.name[len(prefix):-4] if prefix.endswith("-") else ""
                out.append((f"{label} ({method})" if method else label, a))
    return out


def _views(job: InspectionPublic) -> list[tuple[str, str, str]]:
    """``(key, label, href)`` of the last part's PNG views, in :data:`_VIEWS` order."""
    return [(a.name[:-4], label, a.href) for label, a in _view_artifacts(job.artifacts)]


def jpegs_ahead(job) -> list[tuple[str, int]]:
    """``(PNG view, px)`` of the JPEGs a finished part's page shows first, worth making as soon as its views are
    written (``server.ui_thumbs.Maker``): its 96 px list thumbnail and the preview of the switcher's first view
    (:data:`server.ui_detail.VIEW_PREVIEW_PX`; none when that view is the stack GIF, shown as itself).
    ``job``: a ``server.job.Job`` or an ``InspectionPublic``."""
    from server.ui_detail import VIEW_PREVIEW_PX

    out = [(name, THUMB_PX)] if (name := thumb_view(job)) else []
    first = next((a.name for _, a in _view_artifacts(job.artifacts)), None)
    return out + ([(first, VIEW_PREVIEW_PX)] if first and first.endswith(".png") else [])


def banner(job: InspectionPublic) -> str:
    """PASS / FAIL / FAILED in words, with the reason; the class only adds the colour."""
    if job.state == "failed":
        word, why, cls = "FAILED", job.error or "the inspection failed", "failed"
    elif job.verdict in ("pass", "fail"):
        reasons = job.metrics.get("reasons") or []
        word, cls = job.verdict.upper(), job.verdict
        why = "; ".join(reasons) if reasons else "every checked rule passed"
    else:
        word, why, cls = "NO VERDICT", "no rule could be checked", "none"
    return (f'<div class="banner {cls}" role="status"><strong class="word">{word}</strong>'
            f' <span class="why">{_e(why)}</span></div>')


def _foil_line(job: InspectionPublic) -> str:
    m = job.metrics
    check = next((c for c in m.get("checks", []) if c.get("rule") == "max_foil_misalignment_mm"), {})
    value, limit = m.get("foil_misalignment_mm"), check.get("limit")
    if value is None:
        return '<p class="foil">foil misalignment: not measured</p>'
    over = "over the limit" if limit is not None and value > limit else "within the limit"
    lim = f" (limit {limit:g} mm, {over})" if limit is not None else " (no limit in the profile)"
    dxdy = ""
    if m.get("foil_dx_mm") is not None and m.get("foil_dy_mm") is not None:
        dxdy = f' <small>dx {m["foil_dx_mm"]:+.3f} mm, dy {m["foil_dy_mm"]:+.3f} mm</small>'
    return f'<p class="foil">foil misalignment <strong>{value:.3f} mm</strong>{_e(lim)}{dxdy}</p>'


def _figure(job: InspectionPublic, key: str, label: str, href: str, geometry: dict | None,
            preview: bytes | None = None) -> str:
    """One large view: the display-size preview (the stack GIF itself; inline as a ``data:`` URI when ``preview``,
    its made JPEG, is given), linked to the full image (``data-full``: what a zoom loads), with the SVG layer of
    :mod:`server.ui_overlay` over it."""
    src = ui_thumbs.data_uri(preview) if preview else _e(_view_src(job, key, href))
    limit = next((c.get("limit") for c in job.metrics.get("checks", [])
                  if c.get("rule") == "max_foil_misalignment_mm"), None)
    layer = ui_overlay.overlay_svg(geometry, job.metrics, limit, arrow=key == "foil-overlay") if geometry else ""
    return (f'<figure data-view="{_e(key)}"><div class="frame"><div class="canvas"><a href="{_e(href)}">'
            f'<img alt="{_e(label)} of part {_e(job.part_id)}" src="{src}" data-full="{_e(href)}"></a>{layer}'
            f'</div></div><figcaption>{_e(label)}</figcaption></figure>')


def _view_src(job: InspectionPublic, key: str, href: str) -> str:
    """What a large view's ``<img>`` loads: the display-size preview (the stack GIF itself)."""
    return href if key == "stack" else f"/ui/inspections/{job.id}/view/{key}.png"


def _shown(views: list[tuple[str, str, str]], view: str | None) -> str | None:
    """The switcher key shown: ``view`` when the part has it, else the first (the foil overlay)."""
    keys = [k for k, _, _ in views]
    return view if view in keys else (keys[0] if keys else None)


def shown_preview(job: InspectionPublic | None, view: str | None = None) -> str | None:
    """The PNG view whose display-size JPEG preview :func:`last_fragment` shows for ``job`` and ``view``
    (``None``: no view, or the stack GIF, shown as itself): the one worth inlining."""
    shown = _shown(_views(job), view) if job is not None else None
    return None if shown is None or shown == "stack" else shown + ".png"


def shown_image(job: InspectionPublic | None, view: str | None = None) -> str | None:
    """The URL of the one image :func:`last_fragment` puts in the page for ``job`` and ``view`` (``None``:
    no image), for a ``Link: rel=preload`` header that lets the browser ask for it before it parses the page."""
    views = _views(job) if job is not None else []
    shown = _shown(views, view)
    return next((_view_src(job, k, h) for k, _, h in views if k == shown), None)


def last_fragment(job: InspectionPublic | None, geometry: dict | None = None, view: str | None = None,
                  preview: bytes | None = None) -> str:
    """The last finished part, large: verdict banner, foil misalignment vs limit, a view switcher.

    ``geometry`` (:func:`server.ui_overlay.geometry`: frame size, pixel
    size, foil centroid) adds an SVG layer over each view: the scale bar,
    and on the foil overlay the misalignment arrow with its value and the
    limit. Only the view ``view`` (a key of the switcher; the first, the foil
    overlay, when absent or unknown) is in the page; the others are inert
    ``<template>`` elements, fetched by nobody until chosen, so the first load is
    one display-size preview with or without JavaScript: ``preview``, its made
    JPEG (:func:`shown_preview`, ``server.ui_thumbs.stored``), inline as a
    ``data:`` URI (no request), else ``/ui/inspections/{id}/view/NAME``. The switcher is a GET form: without JavaScript a
    button reloads ``/?view=KEY``; ``relief.js`` instead shows the chosen
    view in place (from its template), keeps the choice across refreshes
    and zooms a view where it is clicked (loading the full image).
    """
    if job is None:
        return '<section class="last"><h2>Last part</h2><p>no finished inspection yet</p></section>'
    views = _views(job)
    shown = _shown(views, view)
    buttons = "".join(
        f'<button type="submit" name="view" value="{_e(k)}" data-view="{_e(k)}"'
        f' aria-pressed="{"true" if k == shown else "false"}">{_e(lab)}</button>' for k, lab, _ in views)
    figures = "".join(
        _figure(job, k, lab, h, geometry, preview) if k == shown else
        f'<template data-view="{_e(k)}">{_figure(job, k, lab, h, geometry)}</template>' for k, lab, h in views
    ) or "<p>no views</p>"
    switcher = f'<form class="switcher" method="get" action="/#last">{buttons}</form>' if views else ""
    return (f'<section class="last"><h2>Last part <a href="/inspections/{_e(job.id)}">{_e(job.part_id)}</a>'
            f' <small>{_e(_ago(job.created_at))}</small></h2>{banner(job)}{_foil_line(job)}{switcher}'
            f'<p class="zoom-hint" hidden>click a view to zoom in (3x) where you click; click again to zoom out</p>'
            f'<div class="large-views">{figures}</div></section>')


#: Side (px) of a thumbnail in the list of last inspections.
THUMB_PX = 96


def thumb_view(job: InspectionPublic) -> str | None:
    """The PNG view a list row shows: the foil overlay (its outline says the most), else the first method's
    normal map, else the albedo; ``None`` when the inspection has none of them."""
    names = {a.name for a in job.artifacts}
    if job.options.get("methods"):
        method = job.options["methods"][0]
    else:  # (the pipeline's default; imported here: the daemon's main process needs no solver code to boot)
        from algorithms.pipeline import Options

        method = Options().methods[0]
    return next((n for n in ("foil-overlay.png", f"normal-{method}.png", "albedo.png") if n in names), None)


def _thumb(job: InspectionPublic, data: bytes | None, deferred: bool = False) -> str:
    """A row's 96 px thumbnail: inline (``data:`` URI, no request) when ``data`` (the made JPEG) is given,
    else a lazy link to ``/ui/inspections/{id}/thumb/NAME`` (which makes it). ``deferred``: the inline one
    inside ``<noscript>`` (:func:`inspections_fragment`)."""
    name = thumb_view(job)
    if name is None:
        return '<span class="nothumb"></span>'
    if data:
        img = (f'<img class="thumb" width="96" height="96" alt="{_e(name)}"'
               f' src="{ui_thumbs.data_uri(data)}">')
        return f'<noscript class="thumb">{img}</noscript>' if deferred else img
    return (f'<img class="thumb" loading="lazy" width="96" height="96" alt="{_e(name)}"'
            f' src="/ui/inspections/{_e(job.id)}/thumb/{_e(name)}">')


def inspections_fragment(jobs: list[InspectionPublic], thumbs: dict[str, bytes] | None = None,
                         deferred: bool = False) -> str:
    """Table of recent inspections; ``thumbs``: the made thumbnail JPEGs by inspection id (shown inline).

    ``deferred`` (the list in a whole page, ``/``, where it is below the fold): each inline thumbnail is put
    inside a ``<noscript>`` element. Without JavaScript that is the plain ``<img>``; with it the parser keeps
    it as text, so the page's first load decodes none of the 20 ``data:`` URIs, and ``relief.js`` puts them
    in place just after the ``load`` event (what ``loading="lazy"`` does for a linked image, which the list
    cannot use: browsers load every image eagerly when scripting is off).
    """
    rows = "".join(
        f'<tr class="job {_e(j.state)}" data-id="{_e(j.id)}">'
        f'<td><a href="/inspections/{_e(j.id)}">{_thumb(j, (thumbs or {}).get(j.id), deferred)}</a></td>'
        f'<td><a href="/inspections/{_e(j.id)}">{_e(j.part_id)}</a><br><small>{_e(j.kind)}</small></td>'
        f'<td class="state">{_e(j.state)}</td>'
        f'<td class="verdict {_e(j.verdict or "none")}">{_e(j.verdict or "–")}</td>'
        f'<td>{_e(_ago(j.created_at))}</td><td>{_secs(j.timings.total_s)}</td>'
        f'<td class="error">{_e(j.error or "; ".join(j.metrics.get("reasons", [])))}</td></tr>'
        for j in jobs
    ) or '<tr><td colspan="7">no inspections yet</td></tr>'
    return _template("inspections.html").substitute(rows=rows)
