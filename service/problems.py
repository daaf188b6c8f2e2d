"""RFC 9457 problem details: every error the API returns is ``application/problem+json``.

A problem has ``type`` (a URN naming the kind of problem), ``title`` (the HTTP
reason), ``status``, ``detail`` (what went wrong, for a person), ``instance`` (the
request path) and, as extension members, ``code`` (machine-readable) and, for
validation errors, ``errors``: one entry per offending field with its dotted name
(``spec.segmentation.modes``), where it was (``body``, ``query``, ``path``) and why.

Statuses: 400 malformed request or cloud file, 404 unknown resource, 405 method,
409 result not available in the job's state, 413 too large, 415 format or media
type not supported, 422 well-formed but invalid (a spec out of range, a degenerate
cloud), 503 broker unreachable or no worker (with ``Retry-After``).  A client's
mistake is never a 500; an unexpected server error is a 500 problem without
internals.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from kombu.exceptions import OperationalError
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from volseg.errors import DegenerateInput, InputError, LimitExceeded, ParseError, UnsupportedFormat, VolsegError

log = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
RETRY_AFTER_SECONDS = 5


class FieldError(BaseModel):
    field: str = Field(description="Dotted name of the offending field, e.g. `spec.segmentation.modes`.")
    location: str = Field(description="Where the field is: `body`, `query`, `path`, `header` or `form`.")
    message: str
    type: str = Field(description="Machine-readable kind of error (pydantic's error type).")


class ProblemDetail(BaseModel):
    """An RFC 9457 problem."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "examples": [
                {
                    "type": "urn:volseg:problem:validation_error",
                    "title": "Unprocessable Content",
                    "status": 422,
                    "detail": "spec.segmentation.regions: Input should be 2 or 4",
                    "instance": "/v1/jobs",
                    "code": "validation_error",
                    "errors": [
                        {
                            "field": "spec.segmentation.regions",
                            "location": "body",
                            "message": "Input should be 2 or 4",
                            "type": "literal_error",
                        }
                    ],
                }
            ]
        },
    )

    type: str = Field("about:blank", description="URI naming the kind of problem (`urn:volseg:problem:<code>`).")
    title: str = Field(description="Short summary: the HTTP reason phrase.")
    status: int = Field(ge=400, le=599)
    detail: str | None = Field(None, description="Explanation for a person.")
    instance: str | None = Field(None, description="The request path.")
    code: str | None = Field(None, description="Machine-readable code (e.g. `parse_error`, `not_found`).")
    where: str | None = Field(None, description="Where in the input the problem is (e.g. `header line 4`).")
    errors: list[FieldError] | None = Field(None, description="Validation errors, one per field.")


class Problem(Exception):
    """Raise to answer with a problem."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        code: str | None = None,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ):
        super().__init__(detail)
        self.status = int(status)
        self.detail = detail
        self.code = code or _default_code(self.status)
        self.title = title
        self.headers = headers or {}
        self.extra = extra


def _default_code(status: int) -> str:
    try:
        return _phrase(status).lower().replace(" ", "_").replace("-", "_")
    except ValueError:  # pragma: no cover
        return "error"


def problem_response(
    request: Request | None,
    status: int,
    detail: str | None,
    *,
    code: str | None = None,
    title: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    code = code or _default_code(status)
    body: dict[str, Any] = {
        "type": f"urn:volseg:problem:{code}",
        "title": title or _phrase(status),
        "status": status,
        "detail": detail,
    }
    if request is not None:
        body["instance"] = request.url.path
    body["code"] = code
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_MEDIA_TYPE)


#: RFC 9110's names where Python's http.HTTPStatus still has the older ones.
_RFC9110_PHRASES = {413: "Content Too Large", 422: "Unprocessable Content"}


def _phrase(status: int) -> str:
    if status in _RFC9110_PHRASES:
        return _RFC9110_PHRASES[status]
    try:
        return HTTPStatus(status).phrase
    except ValueError:  # pragma: no cover
        return "Error"


# --------------------------------------------------------------------------- mapping


def status_of(exc: VolsegError) -> int:
    """HTTP status for an error of the numerical core."""
    if isinstance(exc, UnsupportedFormat):
        return 415
    if isinstance(exc, ParseError):
        return 400
    if isinstance(exc, LimitExceeded):
        return 413
    if isinstance(exc, (DegenerateInput, InputError)):
        return 422
    return 422


def field_errors(errors: list[dict], prefix: tuple = (), location: str | None = None) -> list[dict]:
    """pydantic / FastAPI error dicts → our ``errors`` entries."""
    out = []
    for e in errors:
        loc = tuple(prefix) + tuple(e.get("loc", ()))
        where = location
        if loc and loc[0] in ("body", "query", "path", "header", "cookie", "form"):
            where = where or str(loc[0])
            loc = loc[1:]
        name = ".".join(str(p) for p in loc) or "(body)"
        msg = str(e.get("msg", "invalid"))
        ctx = e.get("ctx") or {}
        if e.get("type") == "json_invalid" and ctx.get("error"):
            msg = f"JSON decode error: {ctx['error']}"
            name = "(body)"
        out.append(
            {"field": name, "location": where or "body", "message": msg, "type": str(e.get("type", "value_error"))}
        )
    return out


def validation_problem(request: Request | None, errors: list[dict]) -> JSONResponse:
    first = errors[0] if errors else {"field": "(body)", "message": "invalid request"}
    detail = f"{first['field']}: {first['message']}"
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more)"
    return problem_response(request, 422, detail, code="validation_error", title="Unprocessable Content", errors=errors)


def spec_validation_error(exc: ValidationError, prefix: tuple = ("spec",), location: str = "body") -> Problem:
    errs = field_errors(exc.errors(include_url=False, include_input=False), prefix, location)
    first = errs[0] if errs else {"field": ".".join(prefix), "message": "invalid"}
    detail = f"{first['field']}: {first['message']}" + (f" (and {len(errs) - 1} more)" if len(errs) > 1 else "")
    return Problem(422, detail, code="validation_error", title="Unprocessable Content", errors=errs)


# --------------------------------------------------------------------------- handlers


def _allowed_methods(request: Request) -> str:
    """Every method some route accepts on this path (Starlette names only the first route's)."""
    from starlette.routing import Match

    methods: set[str] = set()

    def visit(routes) -> None:
        for route in routes:
            inner = getattr(route, "original_router", None) or getattr(route, "router", None)
            if inner is not None and hasattr(inner, "routes"):  # an included router
                visit(inner.routes)
                continue
            route_methods = getattr(route, "methods", None)
            if not route_methods:
                continue
            match, _ = route.matches(request.scope)
            if match in (Match.FULL, Match.PARTIAL):
                methods.update(route_methods)

    visit(request.app.routes)
    return ", ".join(sorted(methods))


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(
            request, exc.status, exc.detail, code=exc.code, title=exc.title, headers=exc.headers, **exc.extra
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        status = exc.status_code
        detail = exc.detail if isinstance(exc.detail, str) else _phrase(status)
        if status == 404 and detail == "Not Found":
            detail = f"no such resource: {request.url.path}"
        headers = dict(getattr(exc, "headers", None) or {})
        if status == 405:
            detail = f"method {request.method} is not allowed on {request.url.path}"
            headers["Allow"] = _allowed_methods(request) or headers.get("Allow", "")
        code = "too_large" if status == 413 else None  # the same code as the Content-Length refusal
        return problem_response(request, status, detail, code=code, headers=headers or None)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return validation_problem(request, field_errors(list(exc.errors())))

    @app.exception_handler(VolsegError)
    async def _volseg(request: Request, exc: VolsegError):
        return problem_response(request, status_of(exc), exc.message, code=exc.code, where=exc.where)

    async def _unavailable(request: Request, exc: Exception):
        log.warning("broker unavailable: %r", exc)
        return problem_response(
            request,
            503,
            "the job broker (Redis) is unreachable; try again shortly",
            code="broker_unavailable",
            headers={"Retry-After": str(RETRY_AFTER_SECONDS)},
        )

    for cls in (redis.ConnectionError, redis.TimeoutError, OperationalError):
        app.add_exception_handler(cls, _unavailable)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):  # pragma: no cover - a bug of ours
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, 500, "internal server error", code="internal_error")
