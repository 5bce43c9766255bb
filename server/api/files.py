"""File responses whose ``Range`` errors have the API's JSON shape.

Starlette's ``FileResponse`` answers a bad ``Range`` itself, in plain text,
from inside the response (past the exception handlers). :func:`check_range`
runs Starlette's own range parser first, under the same ``If-Range`` rule,
so every decision is the same (single ranges -> 206, several ->
``multipart/byteranges``) and only the refusals change form: malformed ->
``400 bad_range``, starting past the end -> ``416 range_not_satisfiable``
with ``Content-Range: bytes */N`` (RFC 9110, 14.4 and 15.5.17).
:class:`JsonRangeStaticFiles` applies it to the status page's static files.
"""

from __future__ import annotations

from fastapi.staticfiles import StaticFiles
from starlette.datastructures import Headers
from starlette.responses import FileResponse, MalformedRangeHeader, RangeNotSatisfiable

from server.errors import ApiError

__all__ = ["JsonRangeStaticFiles", "check_range"]


def check_range(headers: Headers, response: FileResponse, size: int) -> None:
    """Raise :class:`ApiError` 400/416 for a ``Range`` that ``response`` would refuse.

    Parameters
    ----------
    headers : Headers
        The request headers.
    response : FileResponse
        The response about to be sent (its ``ETag`` / ``Last-Modified`` decide ``If-Range``).
    size : int
        The file's size in bytes.
    """
    rng = headers.get("range")
    if_range = headers.get("if-range")
    if rng is None or response.status_code != 200 \
            or (if_range is not None and not response._should_use_range(if_range)):
        return
    try:
        FileResponse._parse_range_header(rng, size)
    except MalformedRangeHeader as exc:
        raise ApiError(400, "bad_range", f"bad Range header {rng!r}: {exc.content}") from None
    except RangeNotSatisfiable:
        raise ApiError(416, "range_not_satisfiable",
                       f"Range {rng!r} starts past the end of the file ({size} bytes)",
                       {"Content-Range": f"bytes */{size}"}) from None


class JsonRangeStaticFiles(StaticFiles):
    """``StaticFiles`` whose ``Range`` refusals are JSON errors (:func:`check_range`)."""

    def file_response(self, full_path, stat_result, scope, status_code: int = 200):
        response = super().file_response(full_path, stat_result, scope, status_code)
        if isinstance(response, FileResponse):
            check_range(Headers(scope=scope), response, stat_result.st_size)
        return response
