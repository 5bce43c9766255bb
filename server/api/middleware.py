"""ASGI middleware: ``HEAD`` for every ``GET`` route, the structured access log, security headers.

:class:`HeadAsGet` answers ``HEAD`` with the headers a ``GET`` would get
(status, ``Content-Type``, ``Content-Length``, ``ETag``) and no body, so
load-balancer and PLC probes can use it on ``/``, ``/healthz`` and artifacts.

:class:`AccessLog` gives every request an id (the client's ``X-Request-ID``
when it is 1-64 characters of ``[A-Za-z0-9._-]``, else a new one), returns it
in the ``X-Request-ID`` response header, and logs one record per request on
``relief.access``: INFO below 400, WARNING for 4xx, ERROR for 5xx, with the
fields ``method``, ``path``, ``status``, ``duration_ms``, ``request_id`` and
``client`` (rendered as JSON by :class:`server.logs.JsonFormatter`).

:class:`SecurityHeaders` adds ``X-Content-Type-Options: nosniff`` and
``Referrer-Policy: no-referrer`` to every answer, and to HTML pages a
Content-Security-Policy with no inline script or style but the page's own
script and style sheet by their hashes (:data:`CSP`, :mod:`server.ui_style`: the
status page loads only its own origin's files and talks only to its origin)
plus ``X-Frame-Options: DENY``. No CORS headers are ever sent: browsers on
other origins cannot read the API.
"""

from __future__ import annotations

import logging
import re
import time
import uuid

from server.ui_style import CSP_SOURCE, SCRIPT_CSP_SOURCE

__all__ = ["HeadAsGet", "AccessLog", "SecurityHeaders", "REQUEST_ID_HEADER", "CSP"]

REQUEST_ID_HEADER = "x-request-id"
_GOOD_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
log = logging.getLogger("relief.access")

#: Content-Security-Policy of every HTML page (inline style and script only the page's own, by their hashes).
CSP = (f"default-src 'none'; script-src 'self' {SCRIPT_CSP_SOURCE}; style-src 'self' {CSP_SOURCE}; "
       "img-src 'self' data:; "
       "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
_ALWAYS = [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer")]
_HTML = [(b"content-security-policy", CSP.encode()), (b"x-frame-options", b"DENY")]


class _HttpMiddleware:
    """ASGI middleware base: non-HTTP scopes pass through; HTTP requests go to :meth:`handle`."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        await self.handle(scope, receive, send)

    async def handle(self, scope, receive, send):
        raise NotImplementedError


class HeadAsGet(_HttpMiddleware):
    """Serve ``HEAD`` as ``GET`` without the body."""

    async def handle(self, scope, receive, send):
        if scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message):
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return
                message = {"type": "http.response.body", "body": b""}
            await send(message)

        await self.app(dict(scope, method="GET"), receive, headers_only)


class AccessLog(_HttpMiddleware):
    """Request ids and one structured log record per request."""

    async def handle(self, scope, receive, send):
        given = dict(scope["headers"]).get(REQUEST_ID_HEADER.encode(), b"").decode("latin-1")
        request_id = given if _GOOD_ID.fullmatch(given) else uuid.uuid4().hex[:16]
        status = 500
        t0 = time.perf_counter()

        def tag(message):
            nonlocal status
            status = message["status"]
            return [*message.get("headers", []), (REQUEST_ID_HEADER.encode(), request_id.encode())]

        try:
            await self.app(scope, receive, _on_start(send, tag))
        finally:
            level = logging.ERROR if status >= 500 else logging.WARNING if status >= 400 else logging.INFO
            client = scope.get("client")
            log.log(level, "%s %s %d", scope["method"], scope["path"], status, extra={
                "method": scope["method"], "path": scope["path"], "status": status, "request_id": request_id,
                "duration_ms": round((time.perf_counter() - t0) * 1000, 2),
                "client": f"{client[0]}:{client[1]}" if client else None})


class SecurityHeaders(_HttpMiddleware):
    """Security headers on every answer; the CSP on HTML pages."""

    async def handle(self, scope, receive, send):

        def add(message):
            headers = list(message.get("headers", []))
            html = dict(headers).get(b"content-type", b"").startswith(b"text/html")
            return headers + _ALWAYS + (_HTML if html else [])

        await self.app(scope, receive, _on_start(send, add))


def _on_start(send, headers_of):
    """``send`` whose ``http.response.start`` message gets the headers ``headers_of(message)`` returns."""

    async def wrapped(message):
        if message["type"] == "http.response.start":
            message = dict(message, headers=headers_of(message))
        await send(message)

    return wrapped
