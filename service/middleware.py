"""Pure-ASGI middleware: request id, access log and request metrics; HEAD as GET; one trailing
slash ignored; the connection closed after an answer sent before the request's body ended.

Pure ASGI (not ``BaseHTTPMiddleware``) so streamed request and response bodies pass through
untouched.
"""

from __future__ import annotations

import logging
import re
import secrets
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from scanclean.service.logs import job_id_var, request_id_var
from scanclean.service.metrics import Metrics, method_label, status_label

log = logging.getLogger("scanclean.access")
_ID_RE = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


class RequestContextMiddleware:
    """Give each request an id (``X-Request-ID``, taken from the client when sane), log one
    JSON line per request and count it in the metrics."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _ID_RE.match(given) else secrets.token_hex(8)
        token = request_id_var.set(request_id)
        job_token = job_id_var.set(None)
        status = 500
        start = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = list(message.get("headers", []))
                headers.append((b"x-request-id", request_id.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - start
            route = scope.get("route")
            template = getattr(route, "path", None) or "(unmatched)"
            method = str(scope.get("method", ""))
            self.metrics.requests.labels(method_label(method), template, status_label(status)).inc()
            self.metrics.request_seconds.labels(template).observe(elapsed)
            log.info(
                "request",
                extra={
                    "method": method[:16],
                    "path": scope.get("path"),
                    "status": status,
                    "duration_ms": round(elapsed * 1000, 2),
                },
            )
            job_id_var.reset(job_token)
            request_id_var.reset(token)


class HeadAsGet:
    """Answer ``HEAD`` wherever ``GET`` is served (RFC 9110 §9.3.2): the GET's status and
    headers, no body. FastAPI routes declare GET only, so ``curl -I`` and monitors that probe
    with HEAD got 405."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def send_headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return  # the body is dropped; its Content-Length header stays
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        as_get = {**scope, "method": "GET"}
        try:
            await self.app(as_get, receive, send_headers_only)
        finally:  # the route the router matched, for the access log and metrics outside
            if "route" in as_get:
                scope["route"] = as_get["route"]


class IgnoreTrailingSlash:
    """Serve ``/v1/jobs/`` as ``/v1/jobs``: every route answers with or without one trailing
    slash.

    Starlette answered a trailing slash with a 307 to the path without it, and
    ``curl -fsS -F scan=@scan.ply -o clean.ply http://host/v1/denoise/`` took that bodiless
    redirect as a success (curl follows redirects only with ``-L``): exit 0 and an empty
    ``clean.ply``, the upload sent for nothing.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] == "http" and len(path) > 1 and path.endswith("/"):
            raw = scope.get("raw_path")
            scope = {
                **scope,
                "path": path[:-1],
                "raw_path": raw[:-1] if raw and raw.endswith(b"/") else raw,
            }
        await self.app(scope, receive, send)


class CloseBeforeUnreadBody:
    """Close the connection after a response sent before the request's body was read to its
    end: ``Connection: close`` in the response, which makes uvicorn (h11) close it once the
    response is sent.

    The service answers some uploads before their end: 413 ``upload-too-large`` (declared or
    received), 408 ``request-timeout`` (silent or too slow), a body refused on its head
    (``overloaded``, ``unauthorized``) or found malformed half-way. On a kept-alive
    connection the rest of that body was then read, for nothing, as the refused request's:
    the client had no reason to stop sending it, and a next request on the connection was
    taken for more of that body, unanswered until the whole declared body had come or the
    keep-alive timeout closed the connection (after a 413 for a 5 GB upload: 5 GB later).
    Closing the connection is the one way to stop a body the server will not read.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _has_body(scope):
            await self.app(scope, receive, send)
            return
        ended = False

        async def receive_watched() -> Message:
            nonlocal ended
            message = await receive()
            if message["type"] != "http.request" or not message.get("more_body", False):
                ended = True  # the last chunk, or the client is gone: nothing left unread
            return message

        async def send_closing(message: Message) -> None:
            if message["type"] == "http.response.start" and not ended:
                headers = [
                    (name, value)
                    for name, value in message.get("headers", [])
                    if name.lower() != b"connection"
                ]
                headers.append((b"connection", b"close"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive_watched, send_closing)


def _has_body(scope: Scope) -> bool:
    """Whether the request has a body (a ``Transfer-Encoding`` or a non-zero
    ``Content-Length``: RFC 9112 section 6.3)."""
    for name, value in scope.get("headers") or []:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() != b"0"):
            return True
    return False
