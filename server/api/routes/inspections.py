"""``/v1/inspections``: create (idempotent), list, get, cancel/delete, artifacts."""

from __future__ import annotations


from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import FileResponse

from server.api.common import accepted, body_digest, build_options, get_job, public, summary
from server.api.deps import DaemonDep, ReadAuth, WriteAuth
from server.api.files import check_range
from server.errors import ApiError
from server.models import ArtifactPublic, ErrorBody, InspectionAccepted, InspectionCreate, InspectionPublic, InspectionsPublic, State
from server.store import IdempotencyConflict, QueueFull, Refused, StoreError

router = APIRouter(prefix="/inspections", tags=["inspections"])

_ERRORS = {401: {"model": ErrorBody}, 403: {"model": ErrorBody}, 422: {"model": ErrorBody}}


@router.post("", status_code=202, response_model=InspectionAccepted, dependencies=[WriteAuth],
             responses={**_ERRORS, 409: {"model": ErrorBody}, 429: {"model": ErrorBody}, 503: {"model": ErrorBody}})
def create_inspection(body: InspectionCreate, daemon: DaemonDep, response: Response,
                      idempotency_key: str | None = Header(None, max_length=200)):
    """Queue the capture and processing of one part.

    The same ``Idempotency-Key`` with the same body returns the same
    inspection (no second capture); with a different body it is a 409.
    """
    profile_name, options = build_options(daemon, body, station_only=True, frames=daemon.profile.k)
    digest = body_digest(body)
    try:
        job, created = daemon.jobs.submit_inspection(
            part_id=body.part_id, options=options, profile=profile_name, idem_key=idempotency_key,
            idem_hash=digest if idempotency_key else None, max_queued=daemon.queue_size,
        )
    except Refused as exc:
        raise ApiError(503, "station_fault", str(exc)) from None
    except IdempotencyConflict as exc:
        raise ApiError(409, "idempotency_conflict", str(exc)) from None
    except QueueFull as exc:
        raise ApiError(429, "queue_full", f"the station queue is full ({exc}); retry later",
                       {"Retry-After": str(exc.retry_after)}) from None
    except StoreError as exc:
        raise ApiError(503, "store_unavailable", str(exc)) from None
    response.headers["Location"] = f"/v1/inspections/{job.id}"
    return accepted(job)


@router.get("", response_model=InspectionsPublic, dependencies=[ReadAuth])
def list_inspections(daemon: DaemonDep, state: State | None = None,
                     part_id: str | None = Query(None, max_length=128),
                     limit: int = Query(50, ge=1, le=500), cursor: str | None = Query(None, pattern=r"^[0-9]{1,18}$")):
    """Newest first, as summaries (the full record and artifact list are at each item's
    ``links``); follow ``next_cursor`` for older pages."""
    rows = daemon.store.summaries(state=state, part_id=part_id, limit=limit + 1,
                                  before_seq=int(cursor) if cursor else None)
    more = len(rows) > limit
    rows = rows[:limit]
    return InspectionsPublic(items=[summary(j, n) for j, n in rows], count=len(rows),
                             next_cursor=str(rows[-1][0].seq) if more else None)


@router.get("/{job_id}", response_model=InspectionPublic, dependencies=[ReadAuth],
            responses={404: {"model": ErrorBody}})
def get_inspection(job_id: str, daemon: DaemonDep):
    return public(get_job(daemon, job_id))


@router.delete("/{job_id}", dependencies=[WriteAuth], status_code=202, response_model=InspectionPublic,
               responses={204: {"description": "deleted"}, 404: {"model": ErrorBody}})
def delete_inspection(job_id: str, daemon: DaemonDep):
    """Cancel an unfinished inspection (202 + its new state) or delete a finished one (204)."""
    job = get_job(daemon, job_id)
    if job.active:
        cancelled = daemon.jobs.cancel(job_id)
        if cancelled is not None:
            return public(cancelled)
    if daemon.jobs.delete(job_id):
        return Response(status_code=204)
    raise ApiError(404, "not_found", f"no inspection {job_id!r}")


@router.get("/{job_id}/artifacts", dependencies=[ReadAuth], response_model=list[ArtifactPublic],
            responses={404: {"model": ErrorBody}})
def list_artifacts(job_id: str, daemon: DaemonDep):
    """The artifact list of :func:`get_inspection` (empty until ``done``)."""
    return public(get_job(daemon, job_id)).artifacts


@router.get("/{job_id}/artifacts/{name:path}", dependencies=[ReadAuth], response_class=FileResponse,
            responses={200: {"content": {"image/png": {}, "image/gif": {}, "application/x-npy": {},
                                         "application/json": {}}}, 404: {"model": ErrorBody}})
def get_artifact(job_id: str, name: str, daemon: DaemonDep, request: Request):
    """One artifact file, with ``ETag``, ``Content-Length`` and range support.

    Only names listed on the inspection exist; anything else (including
    path tricks) is a 404.
    """
    job = get_job(daemon, job_id)
    art = job.artifact(name)
    if art is not None and art.pending:  # a station capture is done at its verdict; its views follow
        daemon.jobs.written(job_id)
        job = get_job(daemon, job_id)
        art = job.artifact(name)
    if art is None or art.pending:
        why = "" if job.state == "done" else f" (inspection is {job.state})"
        raise ApiError(404, "not_found", f"inspection {job_id} has no artifact {name!r}{why}")
    base = daemon.store.frames_dir(job_id).parent if name.startswith("frames/") else daemon.store.out_dir(job_id)
    path = base / name
    if name.startswith("frames/") and not path.is_file():  # a capture's archive is written after the verdict
        daemon.jobs.archived(job_id)
    if not path.is_file():
        raise ApiError(404, "not_found", f"artifact {name!r} is gone from disk")
    etag = f'"{art.etag}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=86400"}
    if etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=304, headers=headers)
    stat = path.stat()
    response = FileResponse(path, media_type=art.media_type, headers=headers, stat_result=stat,
                            filename=None if art.media_type.startswith("image/") else name.rsplit("/", 1)[-1],
                            content_disposition_type="inline")
    check_range(request.headers, response, stat.st_size)
    return response

