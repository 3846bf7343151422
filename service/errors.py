"""Every error the service answers, mapped to ``application/problem+json`` in one place.

* :class:`ServiceError` — raised by routes and helpers with a problem slug from
  :data:`service.problems.PROBLEM_TYPES`;
* :class:`core.errors.ScancleanError` — a library error (one family → one problem type);
* FastAPI's ``RequestValidationError`` → ``invalid-request`` listing each field;
* Starlette's ``HTTPException`` from routing → ``not-found`` / ``method-not-allowed``;
* anything else → ``internal-error`` (logged with its traceback, never shown).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match, Mount
from starlette.types import Scope

from scanclean.core.errors import ScancleanError
from scanclean.service.problems import (
    PROBLEM_TYPES,
    clip,
    clip_members,
    problem,
    problem_from_core,
)

log = logging.getLogger("scanclean.service")

PROBLEM_MEDIA_TYPE = "application/problem+json"


class ServiceError(Exception):
    """An error with a problem type, raised anywhere in the HTTP layer.

    Parameters
    ----------
    slug : str
        Key of :data:`service.problems.PROBLEM_TYPES`.
    detail : str
        What went wrong, for a person.
    job_id : str, optional
        The job concerned.
    headers : mapping, optional
        Extra response headers (``Retry-After``, ``WWW-Authenticate``).
    **extra
        Further members of the problem document (``errors=[...]``).
    """

    def __init__(
        self,
        slug: str,
        detail: str,
        *,
        job_id: str | None = None,
        headers: Mapping[str, str] | None = None,
        **extra: Any,
    ) -> None:
        if slug not in PROBLEM_TYPES:
            raise KeyError(slug)
        super().__init__(detail)
        self.slug = slug
        self.detail = detail
        self.job_id = job_id
        self.headers = dict(headers or {})
        self.extra = extra

    def document(self, instance: str | None = None) -> dict[str, Any]:
        """The problem document."""
        return problem(self.slug, self.detail, job_id=self.job_id, instance=instance, **self.extra)


def storage_unavailable(cause: OSError, what: str, *, job_id: str | None = None) -> ServiceError:
    """The ``storage-unavailable`` problem: ``what`` happened because the data folder cannot be
    written (``cause``: a read-only mount, lost permissions)."""
    return ServiceError(
        "storage-unavailable",
        f"{what}: the data folder cannot be written ({cause.strerror or cause}); nothing was "
        "changed",
        job_id=job_id,
        headers={"Retry-After": "60"},
    )


def problem_response(
    doc: Mapping[str, Any], headers: Mapping[str, str] | None = None
) -> JSONResponse:
    """A response carrying the problem document ``doc`` with its status, every string in it
    cut to :data:`~service.problems.MAX_DETAIL_CHARS` (members set after :func:`problem`, such
    as the ``instance`` of routing errors, included)."""
    return JSONResponse(
        clip_members(dict(doc)),
        status_code=int(doc["status"]),
        headers=headers,
        media_type=PROBLEM_MEDIA_TYPE,
    )


def field_errors(errors: Sequence[Any], *, drop_prefix: int = 0) -> list[dict[str, str]]:
    """pydantic/FastAPI error dicts → ``[{"field", "message", "type"}]``."""
    out = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ())][drop_prefix:]
        out.append(
            {
                "field": clip(".".join(loc) or "(root)"),
                "message": clip(str(err.get("msg", ""))),
                "type": str(err.get("type", "")),
            }
        )
    return out


def describe(errors: Sequence[Mapping[str, str]]) -> str:
    """``field: message`` of each entry of :func:`field_errors`, for a problem's ``detail``
    (the field alone did not say what to change: ``small_scale.k`` rather than
    ``small_scale.k: Input should be greater than or equal to 3``)."""
    return "; ".join(f"{e['field']}: {e['message']}" for e in errors)


async def _service_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceError)
    return problem_response(exc.document(request.url.path), exc.headers)


async def _core_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ScancleanError)
    doc = problem_from_core(exc)
    doc["instance"] = request.url.path
    return problem_response(doc)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = field_errors(exc.errors())
    doc = problem(
        "invalid-request",
        f"invalid request: {describe(errors)}" if errors else "invalid request",
        instance=request.url.path,
        errors=errors,
    )
    return problem_response(doc)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    headers = dict(exc.headers or {})
    if exc.status_code == 404:
        doc = problem("not-found", f"no resource at {request.url.path}")
    elif exc.status_code == 405:
        allow = _allowed_methods(request)
        headers = {k: v for k, v in headers.items() if k.lower() != "allow"} | {"Allow": allow}
        doc = problem(
            "method-not-allowed", f"{request.method} is not allowed here; allowed: {allow}"
        )
    else:  # not raised by our routes; keep the status, shape it as a problem
        doc = problem("invalid-request", str(exc.detail))
        doc["status"] = exc.status_code
        doc["title"] = "HTTP error"
    doc["instance"] = request.url.path
    return problem_response(doc, headers)


#: The methods :func:`_allowed_methods` asks the routes about (``HEAD`` follows ``GET``).
_PROBED_METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _allowed_methods(request: Request) -> str:
    """Every method served at this path, asked of the app's routes themselves.

    Starlette reports only the first matching route's methods, and the OpenAPI schema leaves
    out the console's ``/`` and ``/static/``, so each route is asked whether it would take the
    path with each method (through ``matches``, which also covers the routers FastAPI includes
    lazily). ``HEAD`` is listed wherever ``GET`` is: :class:`HeadAsGet` serves it there.
    """
    # The path as routed from the app's root: a Mount on the way in moved its prefix into
    # root_path and kept the app's own in app_root_path.
    root_path = request.scope.get("app_root_path", request.scope.get("root_path", ""))
    methods = _methods_at(request.app.router.routes, request.scope["path"], root_path)
    if "GET" in methods:
        methods.add("HEAD")
    return ", ".join(sorted(methods))


def _methods_at(routes: Sequence[BaseRoute], path: str, root_path: str) -> set[str]:
    """The methods of :data:`_PROBED_METHODS` that some route of ``routes`` serves at
    ``path``."""
    methods: set[str] = set()
    for route in routes:
        if isinstance(route, Mount):  # a Mount matches its prefix whatever the method
            match, child = route.matches({"type": "http", "path": path, "root_path": root_path})
            if match is Match.NONE:
                continue
            if isinstance(route.app, StaticFiles):
                methods |= {"GET", "HEAD"}  # all StaticFiles serves
            else:
                methods |= _methods_at(route.routes, path, str(child.get("root_path", "")))
            continue
        for method in _PROBED_METHODS:
            scope: Scope = {"type": "http", "path": path, "root_path": root_path, "method": method}
            if route.matches(scope)[0] is Match.FULL:
                methods.add(method)
    return methods


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.error("unhandled %s", type(exc).__name__, exc_info=exc)
    # Starlette answers this outside every middleware (ServerErrorMiddleware), so the one
    # that closes a connection whose request body is unread never sees it; and after an
    # error no one foresaw, the connection's state is unknown either way.
    return problem_response(
        problem(
            "internal-error",
            "an unexpected error occurred; it has been logged",
            instance=request.url.path,
        ),
        headers={"Connection": "close"},
    )


def install_error_handlers(app: FastAPI) -> None:
    """Register every mapping above on ``app``."""
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(ScancleanError, _core_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)


def problem_responses(*slugs: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the problem types an operation can answer."""
    by_status: dict[int, list[str]] = {}
    for slug in slugs:
        by_status.setdefault(PROBLEM_TYPES[slug].status, []).append(slug)
    return {
        status: {
            "description": "Problem: " + ", ".join(f"`{s}`" for s in group),
            "content": {
                PROBLEM_MEDIA_TYPE: {
                    "schema": {"$ref": "#/components/schemas/Problem"},
                    "examples": {slug: {"value": _example(slug)} for slug in group},
                }
            },
            **({"headers": _RETRY_AFTER} if status in _RETRYABLE else {}),
        }
        for status, group in sorted(by_status.items())
    }


#: Statuses whose problems carry ``Retry-After`` (queue full, draining; result not ready).
_RETRYABLE = (409, 503)
_RETRY_AFTER = {
    "Retry-After": {
        "description": "Seconds to wait before trying again (from the backlog and the "
        "measured job time); a client retries with the same Idempotency-Key.",
        "schema": {"type": "integer", "minimum": 0},
    }
}


def _example(slug: str) -> dict[str, Any]:
    kind = PROBLEM_TYPES[slug]
    return {
        "type": f"/problems/{slug}",
        "title": kind.title,
        "status": kind.status,
        "detail": kind.description,
    }
