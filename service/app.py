"""The FastAPI application factory.

``create_app(settings)`` builds the app with its dependencies — the artifact store,
the job records (Redis), a Celery client that only sends tasks by name — made once
and handed to the routes through ``app.state.services``; the routes (``service.api``)
stay thin.  ``uvicorn --factory service.app:create_app`` works too (settings from the
environment).
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

import redis
from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi_offline import FastAPIOffline

import volseg

from . import api, auth
from .jobs import JobStore, redis_client
from .problems import PROBLEM_MEDIA_TYPE, install_handlers, problem_response
from .schemas import JobSubmit
from .settings import Settings, get_settings
from .store import ArtifactStore

log = logging.getLogger(__name__)

DESCRIPTION = """\
Segment a 3D point cloud into parts with volumetric Laplace–Beltrami eigenfunctions and a
vectorial piecewise-constant Mumford–Shah model (Li et al., CAGD 2019).

1. `POST /v1/clouds` uploads a cloud (PLY, XYZ/TXT/CSV, OFF, NPY) → its id (SHA-256 of the points).
2. `POST /v1/jobs` with `{cloud_id, spec}` (or multipart `cloud` + `spec`) → `202` and the job.
3. `GET /v1/jobs/{id}` until `status` is `succeeded`: progress, and the three stages with `cached`/`seconds`.
4. `GET /v1/jobs/{id}/labels`, `/labels.ply`, `/eigenvalues`, `/eigenfunctions/{mode}`.

The density and eigensolve stages are cached by content hash: another `spec.segmentation` on the same
cloud and grid costs only a segmentation. Every error is `application/problem+json` (RFC 9457).
"""


class BodyLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` with a 413 problem.

    A declared Content-Length over the limit is answered before any of the body is
    read; a chunked body is cut off as soon as it passes the limit.
    """

    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = None
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = -1
        if length is not None and (length < 0 or length > self.max_bytes):
            from starlette.requests import Request

            req = Request(scope)
            if length < 0:
                resp = problem_response(req, 400, "invalid Content-Length header", code="bad_request")
            else:
                resp = problem_response(
                    req,
                    413,
                    f"the body has {length} bytes, more than the limit of {self.max_bytes} (VOLSEG_MAX_UPLOAD_BYTES)",
                    code="too_large",
                    headers={"Connection": "close"},
                )
            return await resp(scope, receive, send)
        seen = 0
        limit = self.max_bytes

        async def limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    from starlette.exceptions import HTTPException

                    raise HTTPException(
                        413, f"the body is larger than the limit of {limit} bytes (VOLSEG_MAX_UPLOAD_BYTES)"
                    )
            return message

        return await self.app(scope, limited, send)


_JOB_LINKS = {
    "GetJob": "get_job",
    "GetLabels": "get_labels",
    "GetFaceLabels": "get_face_labels",
    "GetSegmentation": "get_segmentation",
    "GetLabelledPly": "get_labels_ply",
    "GetEigenvalues": "get_eigenvalues",
    "GetEigenfunction": "get_eigenfunction",
    "GetEigenfunctionAtPoints": "get_eigenfunction_points",
    "DeleteJob": "delete_job",
    "GetPointsBin": "get_points_bin",
    "GetPreviewPng": "get_preview_png",
}


def _add_links(schema: dict) -> None:
    """OpenAPI links: from an upload to the cloud and a job on it; from a job to its results."""
    paths = schema.get("paths", {})
    upload = paths.get("/v1/clouds", {}).get("post", {}).get("responses", {}).get("201")
    if upload is not None:
        upload["links"] = {
            "GetCloud": {"operationId": "get_cloud", "parameters": {"cloud_id": "$response.body#/id"}},
            "SubmitJob": {"operationId": "submit_job", "requestBody": {"cloud_id": "$response.body#/id"}},
        }
    submit = paths.get("/v1/jobs", {}).get("post", {}).get("responses", {}).get("202")
    if submit is not None:
        links = {}
        for name, op in _JOB_LINKS.items():
            links[name] = {"operationId": op, "parameters": {"job_id": "$response.body#/id"}}
            if op.startswith("get_eigenfunction"):
                links[name]["parameters"]["mode"] = 1
        submit["links"] = links


def create_app(settings: Settings | None = None, *, broker_label: str | None = None) -> FastAPI:
    s = settings or get_settings()
    from worker.celery_app import broker_url, make_celery

    url = broker_url(s)
    r = redis_client(url)
    services = api.Services(
        settings=s,
        store=ArtifactStore(s.store_path),
        jobs=JobStore(r, s.key_prefix, s.job_ttl),
        redis=r,
        celery=make_celery(s),
        broker_label=broker_label or ("redis" if s.redis_url else "embedded"),
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # jobs and clouds made before the lists existed (or while Redis was away at an upload)
        try:
            seen = await run_in_threadpool(services.jobs.rebuild_indexes, services.store)
            log.debug("list indexes checked: %s", seen)
        except (redis.RedisError, OSError) as exc:
            log.warning("could not check the indexes of GET /v1/jobs and /v1/clouds at start-up: %r", exc)
        yield
        try:
            r.close()
        except Exception:  # pragma: no cover
            pass

    # Swagger UI from the package's own copy (fastapi-offline), not a CDN: the docs work offline too
    app = FastAPIOffline(
        title="volseg",
        version=volseg.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_url="/openapi.json" if s.public_docs else None,
        docs_url="/docs" if s.public_docs else None,
        redoc_url=None,
        static_url="/docs-assets",
    )
    app.state.services = services
    app.state.settings = s
    install_handlers(app)
    app.include_router(api.router)
    from . import preview
    from .web import routes as web

    app.include_router(web.router)  # GET / (the page), /ui/* and points.bin
    app.include_router(preview.router)  # preview.png
    auth.install(app, s)  # API keys on /v1/: inside CORS (preflights need no key), outside the routes
    if s.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=s.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Content-Type", "Content-Disposition", "Authorization", "X-API-Key"],
            expose_headers=[
                "Location",
                "Content-Disposition",
                "Retry-After",
                "X-Grid-Origin",
                "X-Grid-Spacing",
                "X-Grid-Shape",
                "X-Eigenvalue",
            ],
        )
    app.add_middleware(BodyLimitMiddleware, max_bytes=s.max_upload_bytes)

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        sub = JobSubmit.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, d in sub.pop("$defs", {}).items():
            comps.setdefault(name, d)
        comps["JobSubmit"] = sub
        for path in schema.get("paths", {}).values():
            for op in path.values():
                for status, resp in op.get("responses", {}).items():
                    content = resp.get("content")
                    if not content:
                        continue
                    if status[0] in "45" and "application/json" in content:
                        content[PROBLEM_MEDIA_TYPE] = content.pop("application/json")
                    if status == "200" and "application/json" in content:
                        sch = content["application/json"].get("schema", {})
                        if sch == {} or sch == {"type": "string"}:  # a Response class: no JSON body
                            content.pop("application/json")
        _add_links(schema)
        auth.add_security_schemes(schema, s)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
    return app
