"""The status page (``/``, ``/inspections/{id}``) and its live fragments (``/ui/...``).

With ``open_reads`` off, a browser authenticates once with
``/login?token=...``, which sets the ``relief_token`` cookie the read
endpoints accept.
"""

from __future__ import annotations

import hashlib
import json
import weakref
from urllib.parse import quote

from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from algorithms.errors import ReliefError
from server import ui, ui_detail, ui_faults, ui_overlay, ui_shift, ui_thumbs
from server.api.common import get_job, public
from server.api.deps import COOKIE, DaemonDep, ReadAuth, token_ok
from server.api.routes.station import station_public
from server.app import Daemon
from server.errors import ApiError
from server.models import InspectionPublic

router = APIRouter(include_in_schema=False)

_RECENT = 20


#: Per store, the last :func:`_recent` answer's inspections by id, each with the summary it was decoded at.
_decoded: "weakref.WeakKeyDictionary[object, dict[str, tuple[tuple, InspectionPublic]]]" = weakref.WeakKeyDictionary()


def _recent(daemon: Daemon) -> list[InspectionPublic]:
    """The :data:`_RECENT` newest inspections, fully decoded (metrics, options, artifacts).

    The store is asked for the light summaries only (no JSON decoded); an inspection whose summary
    (state, verdict, error, finish time, artifact count) is what it was at the previous call is reused
    as decoded then, any other is read again in full. Most calls (a page load, a live refresh of the
    list after one part) then decode one inspection, not twenty. The page shows no field that changes
    without one of those (an artifact's size or ETag, filled in once written, is not shown on ``/``).
    """
    before, out, kept = _decoded.get(daemon.store, {}), [], {}
    for job, n in daemon.store.summaries(limit=_RECENT):
        key = (job.state, job.verdict, job.error, job.finished_at, n)
        hit = before.get(job.id)
        if hit is None or hit[0] != key:
            full = daemon.store.get(job.id)
            if full is None:  # deleted meanwhile
                continue
            hit = (key, public(full))
        kept[job.id] = hit
        out.append(hit[1])
    _decoded[daemon.store] = kept
    return out


#: Per store, the made list thumbnails by inspection id with the summary they were found at (a made one is not
#: looked for on disk again while its inspection is unchanged), and the last list rendered (by ``deferred``) with
#: what it showed: a page load between two parts renders no row.
_thumbs: "weakref.WeakKeyDictionary[object, dict[str, tuple[tuple, bytes]]]" = weakref.WeakKeyDictionary()
_listed: "weakref.WeakKeyDictionary[object, dict[bool, tuple[tuple, str]]]" = weakref.WeakKeyDictionary()


def _inspections(daemon: Daemon, recent: list[InspectionPublic], deferred: bool = False) -> str:
    """The list of last inspections, with the thumbnails already made inline (``server.ui_thumbs``; ``deferred``:
    put in place after the page's ``load`` event, ``server.ui.inspections_fragment``)."""
    summaries = {i: hit[0] for i, hit in _decoded.get(daemon.store, {}).items()}  # as :func:`_recent` read them
    before, thumbs = _thumbs.get(daemon.store, {}), {}
    for j in recent:
        key, hit = summaries.get(j.id), before.get(j.id)
        if key is not None and hit is not None and hit[0] == key:
            thumbs[j.id] = hit
            continue
        name = ui.thumb_view(j)
        data = name and ui_thumbs.stored(daemon.store.job_dir(j.id), daemon.store.out_dir(j.id) / name, ui.THUMB_PX)
        if data and key is not None:
            thumbs[j.id] = (key, data)
    _thumbs[daemon.store] = thumbs
    shown = tuple((j.id, summaries.get(j.id), j.id in thumbs) for j in recent)
    listed = _listed.setdefault(daemon.store, {})
    if deferred in listed and listed[deferred][0] == shown and None not in (k for _, k, _ in shown):
        return listed[deferred][1]
    html = ui.inspections_fragment(recent, {i: data for i, (_, data) in thumbs.items()}, deferred)
    listed[deferred] = (shown, html)
    return html


def _shift(daemon: Daemon) -> str:
    """The shift panel: the counters and the trend of the last parts (kept in memory by ``daemon.shift``)."""
    return ui_shift.shift_fragment(daemon.shift.snapshot(), daemon.shift.recent())


#: The last part's view shown (a switcher key, ``server.ui``); without it (or unknown) the foil overlay.
ViewQuery = Query(None, max_length=64, description="the last part's view to show")


@router.get("/", response_class=HTMLResponse, dependencies=[ReadAuth])
def index(daemon: DaemonDep, view: str | None = ViewQuery):
    event_id = daemon.broker.last_id
    recent = _recent(daemon)
    last = _last(recent)
    preview = _preview(daemon, last, view)
    body = (f'<div id="fault">{_fault(daemon)}</div>'
            f'<div id="progress">{_progress(daemon)}</div>'
            f'<div id="last">{_last_html(daemon, last, view, preview)}</div>'
            f'<div id="shift">{_shift(daemon)}</div>'
            f'<div id="station">{ui.station_fragment(station_public(daemon).model_dump())}</div>'
            f'<div id="inspections">{_inspections(daemon, recent, deferred=True)}</div>')
    image = None if preview else ui.shown_image(last, view)
    headers = {"Link": f"<{quote(image, safe='/:.-_~')}>; rel=preload; as=image"} if image else None
    return HTMLResponse(ui.page("Station", body, event_id=event_id), headers=headers)


def _preview(daemon: Daemon, job: InspectionPublic | None, view: str | None) -> bytes | None:
    """The made JPEG preview of the view the last part's panel shows (``None``: not made yet, or a GIF): inline
    in the page, so a first load asks for nothing but the page (its script and style sheet are inline too). Not
    made yet, the page links it and ``/`` answers with ``Link: rel=preload`` for it (a browser acts on it as the
    headers arrive, before it has made the page's parser)."""
    name = ui.shown_preview(job, view)
    if name is None:
        return None
    return ui_thumbs.stored(daemon.store.job_dir(job.id), daemon.store.out_dir(job.id) / name,
                            ui_detail.VIEW_PREVIEW_PX)


def _report(daemon: Daemon, job: InspectionPublic) -> dict | None:
    """The ``report.json`` of a finished inspection, or ``None`` (not done, or gone meanwhile)."""
    path = daemon.store.out_dir(job.id) / "report.json"
    if job.state != "done" or not daemon.jobs.written(job.id, timeout=0):  # views still being written
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # deleted or half-read meanwhile: the page says "no report yet"
        return None


def _detail(daemon: Daemon, job_id: str) -> tuple[InspectionPublic, str]:
    """The inspection and its page fragment (with the numbers of its ``report.json``, once written)."""
    job = public(get_job(daemon, job_id))
    return job, ui_detail.detail_fragment(job, _report(daemon, job), ui.banner(job))


@router.get("/inspections/{job_id}", response_class=HTMLResponse, dependencies=[ReadAuth])
def detail(job_id: str, daemon: DaemonDep):
    event_id = daemon.broker.last_id
    job, html = _detail(daemon, job_id)
    return ui.page(f"Part {job.part_id}", f'<div id="detail">{html}</div>', watch=job_id, event_id=event_id)


def _fault(daemon: Daemon) -> str:
    """The fault banners: a device fault, then failed inspections nobody has acknowledged yet."""
    acked = daemon.shift.acked_seq
    failed = [j for j in daemon.store.list(state="failed", limit=5) if j.kind == "inspection" and j.seq > acked]
    return ui_faults.faults_fragment(station_public(daemon).model_dump(), daemon.rig.reopen_s, failed,
                                     daemon.shift.acked_fault)


@router.get("/ui/fault", response_class=HTMLResponse, dependencies=[ReadAuth])
def fault_fragment(daemon: DaemonDep):
    return _fault(daemon)


def _last(recent: list[InspectionPublic]) -> InspectionPublic | None:
    """The newest finished (``done`` or ``failed``) inspection."""
    return next((j for j in recent if j.state in ("done", "failed")), None)


def _last_html(daemon: Daemon, job: InspectionPublic | None, view: str | None = None,
               preview: bytes | None = None) -> str:
    """The last part's panel showing ``view`` (its made preview inline: :func:`_preview`), with the scale bar and
    the misalignment arrow over its views."""
    geo = None if job is None else ui_overlay.geometry(daemon.store.out_dir(job.id), _report(daemon, job))
    return ui.last_fragment(job, geo, view, preview)


@router.get("/ui/last", response_class=HTMLResponse, dependencies=[ReadAuth])
def last_fragment(daemon: DaemonDep, view: str | None = ViewQuery):
    last = _last(_recent(daemon))
    return _last_html(daemon, last, view, _preview(daemon, last, view))


def _progress(daemon: Daemon) -> str:
    return ui.progress_fragment([p.payload() for p in daemon.jobs.in_flight])


@router.get("/ui/progress", response_class=HTMLResponse, dependencies=[ReadAuth])
def progress_fragment(daemon: DaemonDep):
    return _progress(daemon)


@router.get("/ui/shift", response_class=HTMLResponse, dependencies=[ReadAuth])
def shift_fragment(daemon: DaemonDep):
    return _shift(daemon)


@router.post("/ui/shift/reset", dependencies=[ReadAuth])
def shift_reset_form(daemon: DaemonDep, token: str = Form(min_length=1, max_length=512)):
    """The page's reset form: the API token comes in the form (never from the cookie), then back to ``/``."""
    if not token_ok(daemon, token):
        raise ApiError(403, "forbidden", "the API token is not valid: the shift was not reset")
    daemon.shift.reset()
    return RedirectResponse("/", status_code=303)


@router.post("/ui/faults/ack", dependencies=[ReadAuth])
def faults_ack_form(daemon: DaemonDep, token: str = Form(min_length=1, max_length=512),
                    seq: int | None = Form(None, ge=0), fault: str | None = Form(None, max_length=2000)):
    """The banners' acknowledge forms (token in the form, never the cookie), then back to ``/``."""
    if not token_ok(daemon, token):
        raise ApiError(403, "forbidden", "the API token is not valid: nothing was acknowledged")
    daemon.shift.acknowledge(seq=seq, fault=fault)
    return RedirectResponse("/", status_code=303)


@router.get("/ui/station", response_class=HTMLResponse, dependencies=[ReadAuth])
def station_fragment(daemon: DaemonDep):
    return ui.station_fragment(station_public(daemon).model_dump())


@router.get("/ui/inspections", response_class=HTMLResponse, dependencies=[ReadAuth])
def inspections_fragment(daemon: DaemonDep):
    return _inspections(daemon, _recent(daemon))


@router.get("/ui/inspections/{job_id}", response_class=HTMLResponse, dependencies=[ReadAuth])
def detail_fragment(job_id: str, daemon: DaemonDep):
    return _detail(daemon, job_id)[1]


def _image(request: Request, data: bytes, media_type: str) -> Response:
    """An image the page shows: cacheable for an hour, with a strong ``ETag`` (a hash of the bytes) and
    ``304 Not Modified`` when the browser already holds it (``If-None-Match``)."""
    etag = '"' + hashlib.blake2b(data, digest_size=12).hexdigest() + '"'
    headers = {"Cache-Control": "max-age=3600", "ETag": etag}
    if etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=304, headers=headers)
    return Response(data, media_type=media_type, headers=headers)


@router.get("/ui/inspections/{job_id}/frames/{index}.png", dependencies=[ReadAuth])
def frame_preview(job_id: str, index: int, daemon: DaemonDep, request: Request):
    """A small 8-bit PNG of frame ``index`` (light ``index`` in capture order) for the page's strip."""
    job = get_job(daemon, job_id)
    name = next((a.name for a in job.artifacts if ui_detail.frame_index(a.name) == index), None)
    if name is None:
        raise ApiError(404, "not_found", f"inspection {job_id!r} has no frame {index}")
    daemon.jobs.archived(job_id)  # a capture's frames are archived after the verdict (server.archive)
    try:
        data = ui_detail.frame_preview(daemon.store.job_dir(job_id) / name)
    except ReliefError as exc:
        raise ApiError(404, "not_found", f"frame {index} of inspection {job_id!r} cannot be read: {exc}") from exc
    return _image(request, data, "image/png")


def _view_jpeg(daemon: Daemon, job_id: str, name: str, max_side: int) -> bytes:
    """One of the inspection's PNG views as a JPEG of at most ``max_side`` px, made once and stored
    (``server.ui_thumbs``; 404 naming what is missing)."""
    job = get_job(daemon, job_id)
    if job.artifact(name) is None or not name.endswith(".png") or "/" in name:
        raise ApiError(404, "not_found", f"inspection {job_id!r} has no view {name!r}")
    daemon.jobs.written(job_id)  # a station capture is done at its verdict, its views follow
    try:
        return ui_thumbs.jpeg(daemon.store.job_dir(job_id), daemon.store.out_dir(job_id) / name, max_side)
    except ReliefError as exc:
        raise ApiError(404, "not_found", f"view {name!r} of inspection {job_id!r} cannot be read: {exc}") from exc


@router.get("/ui/inspections/{job_id}/thumb/{name}", dependencies=[ReadAuth])
def thumbnail(job_id: str, name: str, daemon: DaemonDep, request: Request):
    """A 96 px JPEG of the PNG view ``name``, for the list of last inspections."""
    return _image(request, _view_jpeg(daemon, job_id, name, ui.THUMB_PX), "image/jpeg")


@router.get("/ui/inspections/{job_id}/view/{name}", dependencies=[ReadAuth])
def view_preview(job_id: str, name: str, daemon: DaemonDep, request: Request):
    """The PNG view ``name`` as a JPEG of at most ``ui_detail.VIEW_PREVIEW_PX`` px: the last part's large view
    on ``/`` (a zoom and the link load the stored PNG)."""
    return _image(request, _view_jpeg(daemon, job_id, name, ui_detail.VIEW_PREVIEW_PX), "image/jpeg")


@router.get("/login")
def login(daemon: DaemonDep, token: str = Query(min_length=1, max_length=512)):
    """Check ``token`` and keep it in an HttpOnly cookie for the status page."""
    if not token_ok(daemon, token):
        raise ApiError(403, "forbidden", "the API token is not valid")
    resp = RedirectResponse("/", status_code=303)
    resp.set_cookie(COOKIE, token, httponly=True, samesite="strict")
    return resp
