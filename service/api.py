"""The routes of API v1: thin adapters over the store, the job records and Celery."""

from __future__ import annotations

import base64
import dataclasses
import email.message
import hashlib
import io
import json
import logging
import math
import re
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Annotated, Literal
from urllib.parse import urlencode

import numpy as np
import redis
from numpy.lib.recfunctions import repack_fields
from celery import Celery, chain
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from volseg.errors import DegenerateInput
from volseg.params import Spec, eigen_key, grid_key, segmentation_key

from . import limits
from . import schemas as S
from .auth import Client, client_of
from .jobs import JobRecord, JobStore, new_job_id
from .problems import Problem, ProblemDetail, spec_validation_error
from .settings import STAGES, Settings
from .store import ArtifactNotFound, ArtifactStore, CorruptArtifact

log = logging.getLogger(__name__)

#: Media types of the binary results.
NPY = "application/x-npy"
NRRD = "application/x-nrrd"
PLY = "application/x-ply"
CSV = "text/csv"

#: Raw-body Content-Types that name a format, and the ones that leave it to the filename or content.
_CONTENT_TYPE_FORMATS = {
    "application/ply": "ply",
    "application/x-ply": "ply",
    "model/ply": "ply",
    "model/x-ply": "ply",
    "text/csv": "csv",
    "application/csv": "csv",
    "application/x-npy": "npy",
    "application/npy": "npy",
    "model/off": "off",
    "application/off": "off",
    "application/x-off": "off",
    "text/x-xyz": "xyz",
    "chemical/x-xyz": "xyz",
    "model/obj": "obj",
    "model/stl": "stl",
    "model/x.stl-binary": "stl",
    "model/x.stl-ascii": "stl",
    "application/sla": "stl",
    "application/vnd.ms-pki.stl": "stl",
    "application/vnd.las": "las",
    "application/vnd.laszip": "laz",
}
_NEUTRAL_CONTENT_TYPES = {"application/octet-stream", "text/plain", ""}


@dataclass
class Services:
    """What the routes need, made once by the app factory (see ``service.app``)."""

    settings: Settings
    store: ArtifactStore
    jobs: JobStore
    redis: redis.Redis
    celery: Celery
    broker_label: str = "redis"
    #: Who sent the request (set per request by :func:`services`; None outside a request).
    client: Client | None = None


def services(request: Request) -> Services:
    """The app's services, carrying the request's client (so every route's lookups are scoped to it)."""
    return dataclasses.replace(request.app.state.services, client=client_of(request))


Svc = Annotated[Services, Depends(services)]
JobId = Annotated[
    str, Path(pattern=S.JOB_ID, description="Job id (from `POST /v1/jobs`).", examples=[S.EXAMPLE_JOB_ID])
]
CloudId = Annotated[
    str, Path(pattern=S.HEX64, description="Cloud id (SHA-256 of its points).", examples=[S.EXAMPLE_CLOUD_ID])
]


def _problems(*statuses: int, auth: bool = True) -> dict:
    """Problem responses of an operation; every /v1 operation may also answer 401 (API keys on)."""
    desc = {
        400: "Malformed request or cloud file.",
        401: "An API key is required (`VOLSEG_API_KEYS` is set) and was missing or not valid.",
        404: "No such resource.",
        409: "The result is not available in the job's current state.",
        413: "Body or cloud too large.",
        415: "Unsupported media type or cloud format.",
        422: "Invalid request (a field out of range, a degenerate cloud, a job over a limit with its "
        "`estimate`); the problem names the field or the limit.",
        429: "The client already has `VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT` queued or running jobs; retry after "
        "`Retry-After` seconds.",
        503: "Broker unreachable or no worker answering; retry after `Retry-After` seconds.",
    }
    if auth:
        statuses = tuple(sorted(set(statuses) | {401}))
    out = {}
    for s in statuses:
        entry = {"model": ProblemDetail, "description": desc[s]}
        if s in (429, 503):
            entry["headers"] = {"Retry-After": {"description": "Seconds to wait.", "schema": {"type": "string"}}}
        if s == 401:
            entry["headers"] = {
                "WWW-Authenticate": {"description": '`Bearer realm="volseg"`', "schema": {"type": "string"}}
            }
        out[s] = entry
    return out


router = APIRouter()


def _iso(ts: float | None) -> str | None:
    return None if ts is None else datetime.fromtimestamp(ts, tz=timezone.utc).isoformat().replace("+00:00", "Z")


def _binary(media: str, description: str) -> dict:
    return {"description": description, "content": {media: {"schema": {"type": "string", "format": "binary"}}}}


# --------------------------------------------------------------------------- health


@router.get("/healthz", operation_id="healthz", response_model=S.Health, tags=["health"], summary="The process is up")
def healthz() -> dict:
    return {"status": "ok"}


@router.get(
    "/readyz",
    operation_id="readyz",
    response_model=S.Ready,
    tags=["health"],
    responses=_problems(503, auth=False),
    summary="Broker reachable and at least one worker answering",
)
def readyz(svc: Svc) -> dict:
    try:
        svc.redis.ping()
    except (redis.RedisError, OSError) as exc:
        raise Problem(
            503, f"the broker is unreachable: {exc}", code="broker_unavailable", headers={"Retry-After": "5"}
        ) from None
    if not svc.store.writable():
        raise Problem(503, "the artifact store is not writable", code="store_unavailable", headers={"Retry-After": "5"})
    try:
        replies = svc.celery.control.ping(timeout=svc.settings.readiness_timeout, limit=1) or []
    except Exception as exc:  # kombu errors of every sort: not ready
        raise Problem(
            503, f"could not ping the workers: {exc}", code="broker_unavailable", headers={"Retry-After": "5"}
        ) from None
    workers = sorted(name for reply in replies for name in reply)
    if not workers:
        raise Problem(503, "no worker answered", code="no_worker", headers={"Retry-After": "5"})
    return {"status": "ready", "broker": svc.broker_label, "workers": workers}


# --------------------------------------------------------------------------- clouds


def _filename_from_disposition(value: str | None) -> str | None:
    if not value:
        return None
    msg = email.message.Message()
    msg["content-disposition"] = value
    return msg.get_filename()


def _media_type(value: str | None) -> str:
    return (value or "").split(";", 1)[0].strip().lower()


def _cloud_view(cloud_id: str, meta: dict, upload: dict | None = None) -> dict:
    """A cloud as its client uploaded it: the points' facts from the cloud's ``meta``, the file's
    name, format and properties (and when) from the client's ``upload`` (:func:`_client_upload`;
    None for a cloud stored before uploads were kept, whose meta held its first upload's)."""
    source = meta if upload is None else upload
    return {
        "id": cloud_id,
        "points": int(meta["points"]),
        "bbox": meta["bbox"],
        "format": source.get("format", "unknown"),
        "filename": source.get("filename"),
        "properties": list(source.get("properties", [])),
        "mesh": _mesh_view(meta),
        "created_at": _iso(meta.get("created_at", 0.0) if upload is None else upload["at"]),
        "links": {"self": f"/v1/clouds/{cloud_id}"},
    }


def _upload_owner(svc: Services, owner: str | None) -> str:
    """Whose upload record to read or write: the client's name with API keys on, "" without."""
    return (owner or "") if _keys_on(svc) else ""


def _client_upload(svc: Services, cloud_id: str, owner: str | None) -> dict | None:
    """The client's latest upload of the cloud: its meta (``format``, ``filename``, ``properties``,
    ``key``) and ``at``, the time of the upload; None where none is recorded or stored."""
    found = svc.jobs.cloud_upload(cloud_id, _upload_owner(svc, owner))
    if found is None:
        return None
    key, at = found
    try:
        return {**svc.store.meta("uploads", key), "key": key, "at": at}
    except ArtifactNotFound:
        return None


def upload_key(cloud_id: str, fmt: str, filename: str | None, properties: np.ndarray | None) -> str:
    """The content key of an upload: its cloud, its file's format and name, and its properties' bytes."""
    digest = hashlib.sha256(b"volseg-upload/1\0")
    description = {"cloud": cloud_id, "format": fmt, "filename": filename,
                   "properties": None if properties is None else properties.dtype.descr}
    digest.update(json.dumps(description, sort_keys=True).encode("utf-8"))
    if properties is not None:
        digest.update(np.ascontiguousarray(properties).view(np.uint8))  # (the bytes in place, no copy)
    return digest.hexdigest()


def _mesh_view(meta: dict) -> dict | None:
    # `faces` is the meta flag ingest sets; clouds stored before faces were kept lack it (False)
    mesh = meta.get("mesh")
    return None if mesh is None else {**mesh, "faces_stored": bool(meta.get("faces"))}


def _keys_on(svc: Services) -> bool:
    return bool(svc.settings.api_keys)


def ingest_cloud(svc: Services, data: bytes, fmt: str | None, filename: str | None, owner: str | None = None,
                 mesh: str = "auto") -> dict:
    """Parse, validate and store a cloud; returns its description.  (Runs in a thread.)

    With API keys on, ``owner`` is recorded as one of the clients that uploaded it.  ``mesh``
    is :func:`volseg.io.read_cloud`'s: 'auto' adds points on a mesh's faces where its
    vertices leave gaps, 'vertices' keeps the vertices only.
    """
    from volseg.io import cloud_id, read_cloud

    cloud = read_cloud(data, fmt, filename=filename, max_points=svc.settings.max_points, mesh=mesh,
                       max_surface_samples=svc.settings.max_surface_samples)
    try:
        from volseg.validate import validate_points
    except ImportError:  # pragma: no cover - the core always has it
        validate_points = None
    if validate_points is not None:
        try:
            validate_points(cloud.points)
        except DegenerateInput as exc:
            raise _explain_outliers(cloud.points, exc) from None
    cid = cloud_id(cloud.points, cloud.faces)
    name = _safe_name(filename) if filename else None
    props, names = None, []
    if cloud.properties is not None and cloud.properties.dtype.names:
        names = [n for n in cloud.properties.dtype.names if not cloud.properties.dtype[n].hasobject]
        # packed: a view of some fields keeps the others' bytes as padding (an object field's pointers)
        props = np.ascontiguousarray(repack_fields(cloud.properties[names])) if names else None
    if not svc.store.exists("clouds", cid):
        # the points (and a mesh's triangles) are the cloud, shared by everyone who uploads them;
        # the file's name, format and properties are the upload's, stored apart below
        arrays = {"points": np.ascontiguousarray(cloud.points, dtype=np.float64)}
        if cloud.faces is not None:
            arrays["faces"] = cloud.faces  # for the labelled mesh (labels.ply, face-labels)
        pts = cloud.points
        meta = {
            "points": int(pts.shape[0]),
            "bbox": {"min": [float(v) for v in pts.min(axis=0)], "max": [float(v) for v in pts.max(axis=0)]},
            "created_at": time.time(),
            "faces": cloud.faces is not None,  # its triangles are stored beside the points (older clouds have none)
            "mesh": {
                "triangles": cloud.triangles,
                "surface_samples": cloud.surface_samples,
                "sample_spacing": cloud.sample_spacing,
                "gap_share": cloud.surface_gap_share,
                "faces_unread": cloud.faces_unread,
            } if cloud.triangles or cloud.faces_unread else None,
        }
        _put(svc, "clouds", cid, arrays, meta)
    key = upload_key(cid, cloud.format, name, props)
    upload = {"cloud": cid, "format": cloud.format, "filename": name, "properties": names}
    if not svc.store.exists("uploads", key):
        _put(svc, "uploads", key, {} if props is None else {"properties": props}, upload)
    at = time.time()
    svc.jobs.set_cloud_upload(cid, _upload_owner(svc, owner), key, at)
    if owner is not None and _keys_on(svc):
        svc.jobs.add_cloud_owner(cid, owner)
    return _cloud_view(cid, svc.store.meta("clouds", cid), {**upload, "key": key, "at": at})


def _put(svc: Services, kind: str, key: str, arrays: dict, meta: dict) -> None:
    try:
        svc.store.put(kind, key, arrays, meta)
    except OSError as exc:  # disk full, store unmounted: the infrastructure, not the client
        raise Problem(
            503,
            f"the artifact store cannot be written ({exc.strerror or exc}); try again later",
            code="store_unavailable",
            headers={"Retry-After": "30"},
        ) from None


def list_upload(svc: Services, cloud_id: str, owner: str) -> None:
    """Put an uploaded cloud at the top of ``GET /v1/clouds`` (the client's, with API keys)."""
    try:
        svc.jobs.index_cloud(cloud_id, owner if _keys_on(svc) else "")
    except redis.RedisError as exc:  # the cloud is stored; the app indexes it when it starts again
        log.warning("cloud %s stored but not listed in GET /v1/clouds: %r", cloud_id, exc)


def _explain_outliers(points: np.ndarray, exc: Exception) -> Exception:
    """A cloud "collinear" only because a few points lie absurdly far away: say so."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 12:
        return exc
    with np.errstate(all="ignore"):
        dist = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
        scale = float(np.median(dist))
        far = dist > 1e6 * scale if scale > 0 else np.zeros(len(pts), bool)
    if not far.any() or far.sum() > 0.01 * len(pts):
        return exc
    from volseg.validate import validate_points

    try:
        validate_points(pts[~far])
    except DegenerateInput:
        return exc
    i = int(np.argmax(dist))
    return DegenerateInput(
        f"{int(far.sum())} point(s) lie absurdly far from the rest: point {i} at "
        f"{tuple(float(v) for v in pts[i])} is {dist[i] / scale:.3g} times the cloud's median distance from its "
        f"centre, so the cloud looks {str(exc).split(' (')[0].replace('all points are ', '')} and no grid could "
        "resolve it; remove the outliers",
        where=f"point {i}",
    )


def _refuse_encoded(request: Request) -> None:
    """Compressed request bodies are not accepted: a decompression bomb is never inflated."""
    enc = (request.headers.get("content-encoding") or "").strip().lower()
    if enc and enc != "identity":
        raise Problem(
            415,
            f"compressed request bodies are not accepted (Content-Encoding: {enc[:40]}); send the file uncompressed",
            code="unsupported_encoding",
        )


def _safe_name(name: str) -> str:
    base = re.split(r"[\\/]", name)[-1]
    return re.sub(r"[^A-Za-z0-9._-]", "_", base)[:100] or "cloud"


async def _read_limited(request: Request, limit: int) -> bytes:
    """The raw body; the body-limit middleware already refuses anything over max_upload_bytes."""
    body = await request.body()
    if len(body) > limit:
        raise Problem(413, f"the body has {len(body)} bytes, more than the limit of {limit}", code="too_large")
    return body


async def _upload_from_request(
    request: Request, format: str | None, filename: str | None, field: str
) -> tuple[bytes, str | None, str | None]:
    """(data, format hint, filename) from a raw (not multipart) body."""
    media = _media_type(request.headers.get("content-type"))
    name = filename or _filename_from_disposition(request.headers.get("content-disposition"))
    fmt = format
    if fmt is None and media not in _NEUTRAL_CONTENT_TYPES:
        if media not in _CONTENT_TYPE_FORMATS:
            raise Problem(
                415,
                f"unsupported media type {media!r} for a cloud; send the file as multipart field "
                f"'{field}', or as the raw body with a filename or ?format=",
                code="unsupported_media_type",
            )
        if not name or "." not in name:
            fmt = _CONTENT_TYPE_FORMATS[media]
    data = await _read_limited(request, request.app.state.services.settings.max_upload_bytes)
    return data, fmt, name


async def _form(request: Request):
    try:
        return await request.form(
            max_files=4, max_fields=16, max_part_size=request.app.state.services.settings.max_spec_bytes
        )
    except Problem:
        raise
    except Exception as exc:  # python-multipart / starlette parse errors
        if getattr(exc, "status_code", None) == 413:
            raise
        raise Problem(400, f"malformed multipart body: {exc}", code="bad_multipart") from None


async def _form_file(form, field: str) -> tuple[bytes, str | None]:
    part = form.get(field)
    if part is None:
        raise Problem(
            422,
            f"{field}: the multipart field '{field}' (the cloud file) is missing",
            code="validation_error",
            errors=[{"field": field, "location": "form", "message": "field required", "type": "missing"}],
        )
    if isinstance(part, UploadFile):
        return await part.read(), part.filename
    return part.encode("utf-8"), None


_UPLOAD_BODY = {
    "description": "The cloud: multipart field `file`, or the raw file as the body (its Content-Type, and a "
    "filename via `?filename=`/`Content-Disposition` or a `?format=` hint). Formats: PLY (ASCII or binary), "
    "XYZ/TXT/CSV columns, OFF, NPY (N×3), OBJ and STL (their vertices, and points on their faces where the "
    "vertices leave most of the surface unsampled: see `mesh`), PCD (ASCII, binary, binary_compressed), "
    "LAS, LAZ and E57 (every scan in the file's frame), Leica PTS and PTX. A raw body's Content-Type may name "
    "the format too (model/obj, model/stl, application/vnd.las, "
    "application/vnd.laszip, model/off, ...; see docs/service.md, 'Input formats').",
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["file"],
                "properties": {"file": {"type": "string", "format": "binary"}},
            },
        },
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        "application/x-ply": {"schema": {"type": "string", "format": "binary"}},
        "text/plain": {
            "schema": {"type": "string"},
            "example": "0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 1 0\n1 0 1\n0 1 1\n1 1 1\n0.5 0.5 0\n0.5 0 0.5\n"
            "0 0.5 0.5\n0.5 0.5 1\n",
        },
        "text/csv": {"schema": {"type": "string"}},
    },
}

FormatHint = Annotated[
    str | None,
    Query(
        pattern=r"^[A-Za-z0-9]{1,10}$",
        description="Format of the cloud: ply, xyz, txt, csv, off, npy, obj, stl, pcd, las, laz, e57, pts or ptx "
        "(default: from the filename, else the Content-Type, else the content). Another value is a 415.",
    ),
]
MeshMode = Annotated[
    Literal["auto", "vertices"],
    Query(
        description="Of a mesh (PLY with faces, OFF, OBJ, STL): `auto` adds points on its faces where its vertices "
        "leave the surface unsampled — a CAD export's flat faces and long slivers — after the vertices, so the "
        "first labels are the file's vertices' (`mesh.surface_samples` in the response counts the rest, and "
        "`labels.ply` marks them `sampled` = 1); an evenly meshed surface gets none.  `vertices`: the vertices "
        "only.  On `POST /v1/jobs` it applies to a multipart `cloud` file.",
    ),
]
FilenameHint = Annotated[
    str | None,
    Query(
        max_length=255,
        description="Filename of a raw-body upload (its suffix names the format; kept for the labelled PLY's name).",
    ),
]


@router.post(
    "/v1/clouds",
    status_code=201,
    operation_id="upload_cloud",
    response_model=S.Cloud,
    tags=["clouds"],
    summary="Upload a point cloud",
    responses={
        201: {"headers": {"Location": {"description": "URL of the cloud.", "schema": {"type": "string"}}}},
        **_problems(400, 413, 415, 422, 503),
    },
    openapi_extra={"requestBody": _UPLOAD_BODY},
)
async def upload_cloud(request: Request, svc: Svc, format: FormatHint = None, filename: FilenameHint = None,
                       mesh: MeshMode = "auto"):
    _refuse_encoded(request)
    if _media_type(request.headers.get("content-type")) == "multipart/form-data":
        form = await _form(request)
        try:
            data, name = await _form_file(form, "file")
        finally:
            await form.close()
        name = filename or name
        fmt = format
    else:
        data, fmt, name = await _upload_from_request(request, format, filename, "file")
    view = await run_in_threadpool(ingest_cloud, svc, data, fmt, name, client_of(request).owner, mesh)
    await run_in_threadpool(list_upload, svc, view["id"], client_of(request).owner)
    return JSONResponse(view, status_code=201, headers={"Location": view["links"]["self"]})


@router.get(
    "/v1/clouds/{cloud_id}",
    operation_id="get_cloud",
    response_model=S.Cloud,
    tags=["clouds"],
    summary="Describe a cloud",
    responses=_problems(404, 422),
)
def get_cloud(cloud_id: CloudId, svc: Svc, request: Request) -> dict:
    if _keys_on(svc) and not svc.jobs.owns_cloud(cloud_id, client_of(request).owner):
        raise Problem(404, f"no cloud {cloud_id}", code="not_found")
    try:
        meta = svc.store.meta("clouds", cloud_id)
    except ArtifactNotFound:
        raise Problem(404, f"no cloud {cloud_id}", code="not_found") from None
    return _cloud_view(cloud_id, meta, _client_upload(svc, cloud_id, client_of(request).owner))


# --------------------------------------------------------------------------- lists

#: Size of a page of ``GET /v1/jobs`` and ``GET /v1/clouds``: the default and the most.
PAGE_DEFAULT = 20
PAGE_MAX = 100

Limit = Annotated[int, Query(ge=1, le=PAGE_MAX, description=f"Items per page (1–{PAGE_MAX}).")]
Cursor = Annotated[
    str | None,
    Query(
        max_length=200,
        pattern=r"^[A-Za-z0-9_-]+$",
        description="Where the page starts: the `cursor` of the previous page's `next` URL (opaque).",
    ),
]


def encode_cursor(score: float, item_id: str) -> str:
    """The opaque cursor after the item (score, id) of an index: URL-safe base64 of ``score|id``."""
    return base64.urlsafe_b64encode(f"{score!r}|{item_id}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str | None, id_pattern: str) -> tuple[float, str] | None:
    """(score, id) of a cursor from :func:`encode_cursor`, or a 422 naming ``cursor``."""
    if cursor is None:
        return None
    try:
        score_text, _, item_id = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode().partition("|")
        score = float(score_text)
        if not (math.isfinite(score) and re.fullmatch(id_pattern, item_id)):
            raise ValueError(cursor)
    except ValueError:  # binascii.Error and UnicodeDecodeError among them
        raise Problem(
            422,
            "cursor: not a cursor of this list; take it from the `next` URL of the previous page",
            code="validation_error",
            errors=[{"field": "cursor", "location": "query", "message": "not a cursor of this list", "type": "value_error"}],
        ) from None
    return score, item_id


#: What a list's ``view`` returns for an id whose job or cloud no longer exists (dropped from the index).
GONE = object()


def _page(svc: Services, kind: str, after, limit: int, view, query: dict) -> tuple[list[dict], str | None]:
    """One page of an index from the cursor ``after``: ``view(id)`` is the item's view, None to
    leave it out (a filter), or :data:`GONE`; returns the views and the next page's URL."""
    owner = svc.client.owner if _keys_on(svc) and svc.client is not None else None
    key = svc.jobs.index_key(kind, owner)
    items: list[dict] = []
    gone: list[str] = []
    last = None
    more = False
    for item_id, score in svc.jobs.walk_index(key, after, batch=limit + 1):
        got = view(item_id)
        if got is GONE:
            gone.append(item_id)
            continue
        if got is None:
            continue
        if len(items) == limit:
            more = True
            break
        items.append(got)
        last = (score, item_id)
    svc.jobs.prune_index(key, gone)
    nxt = None
    if more and last is not None:
        params = {k: v for k, v in query.items() if v is not None}
        params.update(limit=limit, cursor=encode_cursor(*last))
        nxt = f"/v1/{kind}?" + urlencode(params)
    return items, nxt


@router.get(
    "/v1/clouds",
    operation_id="list_clouds",
    response_model=S.CloudList,
    tags=["clouds"],
    summary="List the clouds uploaded, the latest upload first",
    description="With API keys on, the clouds this client uploaded; without, every stored cloud. "
    "Paged: follow `next` until it is null.",
    responses=_problems(422, 503),
)
def list_clouds(svc: Svc, limit: Limit = PAGE_DEFAULT, cursor: Cursor = None) -> JSONResponse:
    after = decode_cursor(cursor, S.HEX64)
    keys_on = _keys_on(svc)

    def view(cloud_id: str):
        if keys_on and not svc.jobs.owns_cloud(cloud_id, svc.client.owner):
            return GONE  # the garbage collection removed it (and its owners)
        try:
            meta = svc.store.meta("clouds", cloud_id)
        except ArtifactNotFound:
            return GONE
        except CorruptArtifact:
            return None  # quarantined on the next read of its arrays; not the list's to drop
        return _cloud_view(cloud_id, meta, _client_upload(svc, cloud_id, svc.client.owner))

    clouds, nxt = _page(svc, "clouds", after, limit, view, {})
    return JSONResponse({"clouds": clouds, "next": nxt})


# --------------------------------------------------------------------------- jobs


def _job_view(rec: JobRecord) -> dict:
    stages = {}
    for s in STAGES:
        st = rec.stages[s]
        stages[s] = {
            "status": st.status,
            "cached": st.cached,
            "seconds": st.seconds,
            "progress": round(min(max(st.progress, 0.0), 1.0), 6),
            "message": st.message,
        }
    base = f"/v1/jobs/{rec.id}"
    links = {"self": base, "cloud": f"/v1/clouds/{rec.cloud_id}"}
    if rec.stages["eigensolve"].status == "succeeded":
        links["eigenvalues"] = f"{base}/eigenvalues"
        links["eigenfunctions"] = f"{base}/eigenfunctions/{{mode}}"
    if rec.status == "succeeded":
        links["labels"] = f"{base}/labels"
        links["labels_ply"] = f"{base}/labels.ply"
        links["segmentation"] = f"{base}/segmentation"
    return {
        "id": rec.id,
        "status": rec.status,
        "estimate": rec.estimate,
        "progress": round(rec.progress, 6) if rec.status != "succeeded" else 1.0,
        "cloud_id": rec.cloud_id,
        "spec": rec.spec,
        "created_at": _iso(rec.created_at),
        "started_at": _iso(rec.started_at),
        "finished_at": _iso(rec.finished_at),
        "stages": stages,
        "error": rec.error,
        "links": links,
    }


def _job_or_404(svc: Services, job_id: str, client: Client | None = None) -> JobRecord:
    """The job, or 404 — also when it belongs to another client (ids cannot be probed)."""
    rec = svc.jobs.get(job_id)
    if rec is None or not _visible(svc, rec, client or svc.client):
        raise Problem(404, f"no job {job_id}", code="not_found")
    return rec


def _visible(svc: Services, rec: JobRecord, client: Client | None) -> bool:
    """Whether the client may see the job: with API keys, only its own."""
    return client is None or not _keys_on(svc) or rec.owner == client.owner


def _no_cloud(cloud_id: str) -> Problem:
    return Problem(404, f"cloud_id: no cloud {cloud_id}; upload it first (POST /v1/clouds)", code="not_found")


def check_estimate(svc: Services, cloud_id: str, spec: Spec) -> dict:
    """The job's estimated size, memory and time; 422 with the estimate when one exceeds a limit.

    (Runs in a thread, before anything is queued; see :mod:`service.limits`.)
    """
    gk = grid_key(cloud_id, spec.density, spec.grid)

    def load_points():
        try:
            return svc.store.get("clouds", cloud_id, ["points"]).arrays["points"]
        except ArtifactNotFound:
            raise _no_cloud(cloud_id) from None
        except CorruptArtifact as exc:
            svc.store.quarantine("clouds", cloud_id)
            raise Problem(
                409, f"the stored copy of cloud {cloud_id} is damaged ({exc}); upload it again", code="result_gone"
            ) from None

    try:
        g = limits.single_flight(
            gk,
            lambda: limits.grid_estimate_cached(
                svc.redis, svc.settings.key_prefix, gk, load_points, spec.density, spec.grid
            ),
        )
    except ValueError as exc:  # a cloud the estimate cannot size (validated clouds never are)
        raise Problem(422, f"cloud {cloud_id} cannot be sized: {exc}", code="degenerate_input") from None
    except ArithmeticError as exc:  # parameters so extreme that the sizes overflow: no worker could run it
        raise Problem(
            422,
            f"the spec's parameters make the job impossible to size ({exc}); check spec.density and spec.grid",
            code="limit_exceeded",
        ) from None
    if spec.eigen.method == "surface":  # the worker would fail the job at once (422 degenerate_input)
        from volseg.surface import check_surface_neighbours  # here, not at start-up: it loads the eigen stack

        check_surface_neighbours(g.distinct_points, spec.eigen.surface_neighbors)
    est = limits.costs(g, spec.eigen, svc.settings)
    view = est.as_dict()
    # with its density and eigen stages in the cache the job runs a segmentation only: the limits,
    # which are the eigensolve's, do not apply (another spec on a cloud computed before, or by
    # a worker with a larger budget)
    cached = svc.store.exists("grid", gk) and svc.store.exists("eigen", eigen_key(gk, spec.eigen))
    view["stages_cached"] = cached
    problems = [] if cached else limits.violations(est, spec, svc.settings)
    if problems:
        raise Problem(
            422,
            "; ".join(problems) + " — use a coarser grid (spec.grid.spacing_factor, spacing or resolution)",
            code="limit_exceeded",
            estimate=view,
            limits={
                "grid_max_nodes": spec.grid.max_nodes,
                "max_omega_nodes": svc.settings.max_omega_nodes,
                "worker_memory_mb": svc.settings.worker_memory_mb,
                "eigensolve_soft_time_limit": svc.settings.eigensolve_soft_time_limit,
            },
        )
    return view


def enqueue(
    svc: Services,
    cloud_id: str,
    spec: Spec,
    filename: str | None = None,
    *,
    client: Client | None = None,
    estimate: dict | None = None,
) -> JobRecord:
    """Create the job record and send its chain of stage tasks.  (Runs in a thread.)

    With ``client``, the job counts against its limit of live jobs (429 when over) and,
    with API keys on, belongs to it.  The record exists before the chain is sent (a worker
    may start at once), and is removed again if sending fails (the client gets a 503).
    """
    if not svc.store.exists("clouds", cloud_id):
        raise _no_cloud(cloud_id)
    gk = grid_key(cloud_id, spec.density, spec.grid)
    ek = eigen_key(gk, spec.eigen)
    sk = segmentation_key(ek, spec.segmentation)
    job_id = new_job_id()
    owner = client.owner if (client is not None and _keys_on(svc)) else ""
    # the upload the client last made of the cloud: its file's name and properties are the job's
    upload = svc.jobs.cloud_upload(cloud_id, owner)
    upload_id = upload[0] if upload is not None else ""
    svc.jobs.touch_artifacts([("clouds", cloud_id), ("grid", gk), ("eigen", ek), ("segmentation", sk)]
                             + ([("uploads", upload_id)] if upload_id else []))
    svc.jobs.create(
        job_id,
        cloud_id,
        spec.canonical_json(),
        {"grid": gk, "eigen": ek, "segmentation": sk},
        filename,
        owner=owner,
        estimate=estimate,
        upload=upload_id,
    )
    limit = svc.settings.max_active_jobs_per_client
    if client is not None:
        try:
            admitted, live = svc.jobs.admit(client.quota, job_id, limit)
        except Exception:
            svc.jobs.delete(job_id)
            raise
        if not admitted:
            svc.jobs.delete(job_id)
            raise Problem(
                429,
                f"this client already has {live} queued or running jobs, the limit "
                "(VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT); wait for one to finish",
                code="too_many_jobs",
                headers={"Retry-After": "10"},
            )
    from celery.utils import uuid

    task_ids = [uuid() for _ in STAGES]
    dump = spec.model_dump(mode="json")
    sigs = [
        svc.celery.signature(
            "volseg.density",
            args=(job_id, cloud_id, gk, dump["density"], dump["grid"]),
            immutable=True,
            queue="density",
            task_id=task_ids[0],
        ),
        svc.celery.signature(
            "volseg.eigensolve",
            args=(job_id, gk, ek, dump["eigen"]),
            immutable=True,
            queue="eigensolve",
            task_id=task_ids[1],
        ),
        svc.celery.signature(
            "volseg.segmentation",
            args=(job_id, gk, ek, sk, dump["segmentation"]),
            immutable=True,
            queue="segmentation",
            task_id=task_ids[2],
        ),
    ]
    try:
        svc.jobs.set_tasks(job_id, task_ids)  # known before any worker can start, for revoking and the GC
        result = chain(*sigs).apply_async()
    except Exception:
        try:  # the client gets a 503 and no job id: leave no record behind to wait for a message never sent
            svc.jobs.delete(job_id)
            if client is not None:
                svc.jobs.release(client.quota, job_id)
        except Exception:  # Redis is gone too: the GC marks the record lost later
            pass
        raise
    ids = []
    node = result
    while node is not None:
        ids.append(node.id)
        node = node.parent
    if list(reversed(ids)) != task_ids:  # pragma: no cover - Celery honours preset ids
        svc.jobs.set_tasks(job_id, list(reversed(ids)))
    rec = svc.jobs.get(job_id)
    assert rec is not None
    return rec


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON (RFC 8259 has no NaN or Infinity)")


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"the number {text[:30]} is out of range for a float")
    return v


def strict_json(text: str | bytes):
    """``json.loads`` without Python's extensions: NaN, Infinity and overflowing numbers are refused."""
    return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)


def _parse_spec_text(text: str | bytes | None, limit: int) -> Spec:
    if text is None or (isinstance(text, (str, bytes)) and not text.strip()):
        return Spec()
    if len(text) > limit:
        raise Problem(413, f"spec: more than {limit} bytes", code="too_large")
    try:
        payload = strict_json(text)
    except ValueError as exc:
        raise Problem(
            422,
            f"spec: not valid JSON ({exc})",
            code="validation_error",
            errors=[{"field": "spec", "location": "form", "message": f"invalid JSON: {exc}", "type": "json_invalid"}],
        ) from None
    try:
        return Spec.model_validate(payload)
    except ValidationError as exc:
        raise spec_validation_error(exc, ("spec",), "form") from None


_JOB_BODY = {
    "description": "JSON `{cloud_id, spec}`; or multipart with a `cloud` file and a `spec` field (JSON text) "
    "to upload and submit in one request.",
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/JobSubmit"}},
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["cloud"],
                "properties": {
                    "cloud": {"type": "string", "format": "binary", "description": "The cloud file."},
                    "spec": {
                        "type": "string",
                        "description": "The spec as JSON text (default: all defaults).",
                        "example": '{"grid": {"spacing_factor": 1.5}, "segmentation": {"regions": 2}}',
                    },
                },
            }
        },
    },
}


@router.post(
    "/v1/jobs",
    status_code=202,
    operation_id="submit_job",
    response_model=S.Job,
    tags=["jobs"],
    summary="Submit a segmentation job",
    responses={
        202: {"headers": {"Location": {"description": "URL of the job.", "schema": {"type": "string"}}}},
        **_problems(400, 404, 409, 413, 415, 422, 429, 503),
    },
    openapi_extra={"requestBody": _JOB_BODY},
)
async def submit_job(request: Request, svc: Svc, mesh: MeshMode = "auto"):
    _refuse_encoded(request)
    client = client_of(request)
    media = _media_type(request.headers.get("content-type"))
    filename = None
    if media == "multipart/form-data":
        form = await _form(request)
        try:
            data, filename = await _form_file(form, "cloud")
            spec_field = form.get("spec")
            if isinstance(spec_field, UploadFile):
                spec_field = await spec_field.read()
        finally:
            await form.close()
        spec = _parse_spec_text(spec_field, svc.settings.max_spec_bytes)
        cloud = await run_in_threadpool(ingest_cloud, svc, data, None, filename, client.owner, mesh)
        cloud_id = cloud["id"]
        await run_in_threadpool(list_upload, svc, cloud_id, client.owner)
    elif media == "application/json" or media.endswith("+json") or media == "":
        declared = request.headers.get("content-length", "")
        if declared.isdigit() and int(declared) > svc.settings.max_spec_bytes:  # refuse before reading
            raise Problem(
                413,
                f"the body has {declared} bytes, more than the limit of "
                f"{svc.settings.max_spec_bytes} for a job (VOLSEG_MAX_SPEC_BYTES)",
                code="too_large",
            )
        body = await _read_limited(request, svc.settings.max_spec_bytes)
        try:
            payload = strict_json(body)
        except ValueError as exc:
            raise Problem(
                422,
                f"(body): not valid JSON ({exc})",
                code="validation_error",
                errors=[
                    {"field": "(body)", "location": "body", "message": f"invalid JSON: {exc}", "type": "json_invalid"}
                ],
            ) from None
        try:
            sub = S.JobSubmit.model_validate(payload)
        except ValidationError as exc:
            raise spec_validation_error(exc, (), "body") from None
        spec, cloud_id = sub.spec, sub.cloud_id
        if _keys_on(svc) and not svc.jobs.owns_cloud(cloud_id, client.owner):
            raise _no_cloud(cloud_id)
    else:
        raise Problem(
            415,
            f"unsupported media type {media!r}: send application/json or multipart/form-data",
            code="unsupported_media_type",
        )
    if not svc.store.exists("clouds", cloud_id):
        raise _no_cloud(cloud_id)
    estimate = await run_in_threadpool(check_estimate, svc, cloud_id, spec)
    rec = await run_in_threadpool(enqueue, svc, cloud_id, spec, filename, client=client, estimate=estimate)
    view = _job_view(rec)
    return JSONResponse(view, status_code=202, headers={"Location": view["links"]["self"]})


@router.get(
    "/v1/jobs/{job_id}",
    operation_id="get_job",
    response_model=S.Job,
    tags=["jobs"],
    summary="Status, progress and stages of a job",
    responses=_problems(404, 422, 503),
)
def get_job(job_id: JobId, svc: Svc, request: Request) -> JSONResponse:
    # The hot path of every client's polling: the view is built to the schema (the contract tests
    # check it), so it is sent as it is, without FastAPI validating it again against the model.
    return JSONResponse(_job_view(_job_or_404(svc, job_id, client_of(request))))


@router.get(
    "/v1/jobs",
    operation_id="list_jobs",
    response_model=S.JobList,
    tags=["jobs"],
    summary="List the jobs, newest first",
    description="With API keys on, this client's jobs; without, every job. A job stays listed until its "
    "record expires (`VOLSEG_JOB_TTL`) or it is deleted. Paged: follow `next` until it is null.",
    responses=_problems(422, 503),
)
def list_jobs(
    svc: Svc,
    status: Annotated[S.JobStatus | None, Query(description="Only jobs in this state.")] = None,
    cloud_id: Annotated[str | None, Query(pattern=S.HEX64, description="Only jobs on this cloud.")] = None,
    limit: Limit = PAGE_DEFAULT,
    cursor: Cursor = None,
) -> JSONResponse:
    after = decode_cursor(cursor, S.JOB_ID)

    def view(job_id: str):
        rec = svc.jobs.get(job_id)
        if rec is None:
            return GONE  # expired or deleted
        if not _visible(svc, rec, svc.client):
            return None
        if (status is not None and rec.status != status) or (cloud_id is not None and rec.cloud_id != cloud_id):
            return None
        return _job_view(rec)

    jobs, nxt = _page(svc, "jobs", after, limit, view, {"status": status, "cloud_id": cloud_id})
    return JSONResponse({"jobs": jobs, "next": nxt})


@router.delete(
    "/v1/jobs/{job_id}",
    tags=["jobs"],
    operation_id="delete_job",
    summary="Cancel a queued or running job, or remove a finished one",
    responses={
        200: {"model": S.Job, "description": "The job was queued or running and is now cancelled."},
        204: {"description": "The finished job was removed (its cached artifacts stay)."},
        **_problems(404, 422, 503),
    },
    status_code=200,
)
def delete_job(job_id: JobId, svc: Svc, request: Request):
    client = client_of(request)
    rec = _job_or_404(svc, job_id, client)
    if rec.status in ("queued", "running"):
        if svc.jobs.cancel(job_id):
            for s in STAGES:
                if rec.stages[s].status in ("pending", "running", "waiting"):
                    svc.jobs.stage(job_id, s, status="cancelled", message="cancelled")
            if rec.tasks:
                try:
                    svc.celery.control.revoke(rec.tasks)
                except Exception:  # the workers also check the record before every stage
                    pass
            rec = _job_or_404(svc, job_id, client)
            return JSONResponse(_job_view(rec), status_code=200)
        rec = _job_or_404(svc, job_id, client)  # finished meanwhile: fall through and remove it
    svc.jobs.delete(job_id)
    return Response(status_code=204)


# --------------------------------------------------------------------------- results


def _load(svc: Services, kind: str, key: str, names: list[str] | None = None):
    try:
        return svc.store.get(kind, key, names)
    except (ArtifactNotFound, CorruptArtifact) as exc:
        if isinstance(exc, CorruptArtifact):
            svc.store.quarantine(kind, key)
        raise Problem(
            409, f"the {kind} result is no longer available ({exc}); submit the job again", code="result_gone"
        ) from None


def _require(rec: JobRecord, what: str, stage: str | None = None) -> None:
    """409 unless the job (or, with ``stage``, that stage) has succeeded."""
    done = rec.status == "succeeded" if stage is None else rec.stages[stage].status == "succeeded"
    if done:
        return
    if rec.status in ("failed", "cancelled"):
        reason = f": {rec.error['detail']}" if rec.error else ""
        raise Problem(409, f"job {rec.id} {rec.status}{reason}; it has no {what}", code=f"job_{rec.status}")
    raise Problem(
        409,
        f"job {rec.id} is {rec.status}; its {what} are not ready yet",
        code="not_ready",
        headers={"Retry-After": "2"},
    )


def _result(svc: Services, request: Request, job_id: str, what: str, names: list[str] | None,
            eigen: bool = False) -> tuple[JobRecord, object]:
    """The job's segmentation artifact (or, with ``eigen``, its eigen artifact) with ``names``.

    404 for an unknown job, 409 until the job (the eigensolve stage, for ``eigen``) has
    succeeded and when the artifact has gone (see :func:`_require`, :func:`_load`).
    """
    rec = _job_or_404(svc, job_id, client_of(request))
    if eigen:
        _require(rec, what, "eigensolve")
        return rec, _load(svc, "eigen", rec.keys["eigen"], names)
    _require(rec, what)
    return rec, _load(svc, "segmentation", rec.keys["segmentation"], names)


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def _labels_responses(description: str) -> dict:
    """The responses of a list of labels: JSON, NPY or CSV."""
    return {
        200: {
            "content": {NPY: {"schema": {"type": "string", "format": "binary"}}, CSV: {"schema": {"type": "string"}}},
            "description": description + ' `{"labels": [...]}` (JSON); `?format=npy` an int32 NPY array; '
            "`?format=csv` rows `index,label`.",
        },
        **_problems(404, 409, 422, 503),
    }


def _labels_response(labels: np.ndarray, format: str, filename: str) -> Response:
    """``labels`` as JSON, or as an NPY or CSV attachment ``<filename>.<format>``."""
    from volseg.output import labels_bytes

    if format == "json":
        return Response(labels_bytes(labels, "json"), media_type="application/json")
    return Response(
        labels_bytes(labels, format),
        media_type=NPY if format == "npy" else CSV,
        headers={"Content-Disposition": f'attachment; filename="{filename}.{format}"'},
    )


@router.get(
    "/v1/jobs/{job_id}/labels",
    operation_id="get_labels",
    tags=["results"],
    summary="Region of every point",
    response_model=S.Labels,
    responses=_labels_responses("The region of every point, in input order."),
)
def get_labels(job_id: JobId, svc: Svc, request: Request, format: Literal["json", "npy", "csv"] = "json"):
    _, art = _result(svc, request, job_id, "labels", ["labels"])
    return _labels_response(art.arrays["labels"], format, f"labels-{job_id}")


@router.get(
    "/v1/jobs/{job_id}/face-labels",
    operation_id="get_face_labels",
    tags=["results"],
    summary="Region of every face of a mesh",
    response_model=S.Labels,
    responses=_labels_responses(
        "Of a cloud uploaded as a mesh with its faces (`mesh.triangles` > 0): one label per triangle, in the "
        "file's face order (polygons fanned into triangles in order), the label two or three of its corners "
        "share, else its first corner's — the rule the benchmark harness uses; 404 `no_faces` for a point cloud."
    ),
)
def get_face_labels(job_id: JobId, svc: Svc, request: Request, format: Literal["json", "npy", "csv"] = "json"):
    from volseg.output import face_labels

    rec, art = _result(svc, request, job_id, "labels", ["labels"])
    if not _load(svc, "clouds", rec.cloud_id, []).meta.get("faces"):
        raise Problem(404, f"cloud {rec.cloud_id} has no faces: it was not uploaded as a mesh with its faces "
                      "(a point cloud, ?mesh=vertices, or faces that could not be read); GET "
                      f"/v1/jobs/{job_id}/labels has the labels of its points", code="no_faces")
    faces = _load(svc, "clouds", rec.cloud_id, ["faces"]).arrays["faces"]
    return _labels_response(face_labels(faces, art.arrays["labels"]), format, f"face-labels-{job_id}")


@router.get(
    "/v1/jobs/{job_id}/segmentation",
    operation_id="get_segmentation",
    response_model=S.Segmentation,
    tags=["results"],
    summary="Regions, modes and what the clean-up, the crease refinement, the thickness channel and the part merge did",
    responses=_problems(404, 409, 422, 503),
)
def get_segmentation(job_id: JobId, svc: Svc, request: Request) -> dict:
    _, art = _result(svc, request, job_id, "regions", [])
    meta = art.meta
    stats = meta["stats"]
    return {
        "regions": [{k: r[k] for k in ("label", "points", "nodes", "parts")} for r in meta["regions"]],
        "regions_requested": stats.get("regions_requested"),
        "regions_short": stats.get("regions_short"),
        "modes": meta["modes"],
        "algorithm": stats["algorithm"],
        "iterations": meta["iterations"],
        "stop_reason": meta["stop_reason"],
        "parts": stats["parts"],
        "cleanup": stats["cleanup"],
        "small_regions": stats.get("small_regions"),
        "refine": stats.get("refine", {"enabled": False, "applied": False}),
        "thickness": stats.get("thickness", {"enabled": False, "applied": False}),
        "part_merge": stats.get("part_merge", {"enabled": False, "applied": False, "merged": 0}),
        "sub_parts": stats.get("sub_parts", {"enabled": False, "applied": False, "added": 0}),
        "fixed_k": stats.get("fixed_k"),
        "omega_pieces": stats.get("omega_pieces"),
        "seconds": stats["seconds"],
    }


def _download_stem(svc: Services, rec: JobRecord) -> str:
    """The stem of a job's downloads: the name of the file the job was submitted with, else of the
    upload of the cloud it was submitted on, else (records made before uploads were kept) the
    cloud's first upload's, else "cloud"."""
    name = rec.filename
    if not name:
        try:
            name = (svc.store.meta("uploads", rec.upload) if rec.upload else
                    svc.store.meta("clouds", rec.cloud_id)).get("filename")
        except Exception:
            name = None
    stem = _safe_name(name).rsplit(".", 1)[0] if name else "cloud"
    return stem or "cloud"


def _job_properties(svc: Services, rec: JobRecord, cloud) -> np.ndarray | None:
    """The per-point properties of the upload the job was submitted on (the cloud's own for a
    record made before uploads were kept, when the cloud held its first upload's)."""
    if not rec.upload:
        return cloud.arrays.get("properties")
    return _load(svc, "uploads", rec.upload).arrays.get("properties")  # (the job's record keeps it stored)


@router.get(
    "/v1/jobs/{job_id}/labels.ply",
    operation_id="get_labels_ply",
    tags=["results"],
    summary="The labelled PLY, for download",
    response_class=Response,
    responses={
        200: {
            **_binary(
                PLY, "Binary little-endian PLY: the input's vertex properties plus `label` and `red green blue`; "
                "of a mesh uploaded with its faces also a `face` element (`vertex_indices`, and `label` and "
                "`red green blue` of the label two or three corners share, else the first corner's)."
            ),
            "headers": {
                "Content-Disposition": {"description": '`attachment; filename="….ply"`', "schema": {"type": "string"}}
            },
        },
        **_problems(404, 409, 422, 503),
    },
)
def get_labels_ply(job_id: JobId, svc: Svc, request: Request, encoding: Literal["binary", "ascii"] = "binary"):
    from volseg.output import labelled_ply_bytes

    rec, art = _result(svc, request, job_id, "labels", ["labels"])
    labels = art.arrays["labels"]
    cloud = _load(svc, "clouds", rec.cloud_id)
    data = labelled_ply_bytes(
        cloud.arrays["points"], labels, _job_properties(svc, rec, cloud), binary=encoding == "binary",
        faces=cloud.arrays.get("faces"),
    )
    filename = f"{_download_stem(svc, rec)}-{rec.spec['segmentation']['regions']}-regions.ply"
    return Response(data, media_type=PLY, headers={"Content-Disposition": f'attachment; filename="{filename}"'})


def _finite_or_none(values) -> list[float | None]:
    return [None if not math.isfinite(float(v)) else float(v) for v in values]


@router.get(
    "/v1/jobs/{job_id}/eigenvalues",
    operation_id="get_eigenvalues",
    response_model=S.Eigenvalues,
    tags=["results"],
    summary="Eigenvalues of the volumetric Laplace–Beltrami operator",
    responses=_problems(404, 409, 422, 503),
)
def get_eigenvalues(job_id: JobId, svc: Svc, request: Request) -> dict:
    _, art = _result(svc, request, job_id, "eigenvalues", ["eigenvalues", "tangential_fraction"], eigen=True)
    return {
        "eigenvalues": _finite_or_none(art.arrays["eigenvalues"]),
        "tangential_fraction": _finite_or_none(art.arrays["tangential_fraction"]),
        "grid": art.meta["grid"],
    }


Mode = Annotated[
    int,
    Path(
        ge=0,
        le=63,
        description="Eigenfunction index: 0 is the constant mode, 1 the first "
        "non-constant one (= `spec.segmentation.modes` numbering).",
    ),
]


def _mode_or_404(art, mode: int) -> None:
    k = int(art.arrays["eigenvalues"].shape[0])
    if mode >= k:
        raise Problem(404, f"mode {mode} does not exist: eigen.k = {k} gives modes 0..{k - 1}", code="not_found")


def _grid_headers(grid: dict, mode: int, eigenvalue: float) -> dict:
    return {
        "X-Grid-Origin": ",".join(repr(float(v)) for v in grid["origin"]),
        "X-Grid-Spacing": repr(float(grid["spacing"])),
        "X-Grid-Shape": ",".join(str(int(v)) for v in grid["shape"]),
        "X-Eigenvalue": repr(float(eigenvalue)),
    }


_GRID_HEADERS = {
    "X-Grid-Origin": {"description": "Grid origin `x,y,z` (node (0,0,0)).", "schema": {"type": "string"}},
    "X-Grid-Spacing": {
        "description": "Grid spacing h: node (i,j,k) is at origin + h·(i,j,k).",
        "schema": {"type": "string"},
    },
    "X-Grid-Shape": {"description": "Grid shape `nx,ny,nz` (= the array's shape).", "schema": {"type": "string"}},
}


@router.get(
    "/v1/jobs/{job_id}/eigenfunctions/{mode}",
    operation_id="get_eigenfunction",
    tags=["results"],
    summary="An eigenfunction on the grid (a volume)",
    response_class=Response,
    responses={
        200: {
            "description": "float64 volume indexed [i, j, k], NaN outside Ω: NPY (default) or NRRD "
            "(`?format=nrrd`, origin and spacing in its header).",
            "content": {
                NPY: {"schema": {"type": "string", "format": "binary"}},
                NRRD: {"schema": {"type": "string", "format": "binary"}},
            },
            "headers": _GRID_HEADERS,
        },
        **_problems(404, 409, 422, 503),
    },
)
def get_eigenfunction(job_id: JobId, mode: Mode, svc: Svc, request: Request, format: Literal["npy", "nrrd"] = "npy"):
    from volseg.output import volume_nrrd_bytes

    _, art = _result(svc, request, job_id, "eigenfunctions", ["eigenvalues", "omega_index", "node_values"],
                     eigen=True)
    _mode_or_404(art, mode)
    grid = art.meta["grid"]
    shape = tuple(int(v) for v in grid["shape"])
    vol = np.full(int(np.prod(shape)), np.nan, dtype=np.float64)
    vol[art.arrays["omega_index"]] = art.arrays["node_values"][:, mode]
    vol = vol.reshape(shape)
    headers = _grid_headers(grid, mode, art.arrays["eigenvalues"][mode])
    if format == "nrrd":
        data, media = volume_nrrd_bytes(vol, grid["origin"], grid["spacing"]), NRRD
    else:
        data, media = _npy_bytes(vol), NPY
    headers["Content-Disposition"] = f'attachment; filename="eigenfunction-{mode}.{format}"'
    return Response(data, media_type=media, headers=headers)


@router.get(
    "/v1/jobs/{job_id}/eigenfunctions/{mode}/points",
    operation_id="get_eigenfunction_points",
    response_model=S.PointValues,
    tags=["results"],
    summary="An eigenfunction at the input points",
    responses={
        200: {
            "content": {NPY: {"schema": {"type": "string", "format": "binary"}}},
            "description": "JSON, or a float64 NPY array with `?format=npy`.",
        },
        **_problems(404, 409, 422, 503),
    },
)
def get_eigenfunction_points(
    job_id: JobId, mode: Mode, svc: Svc, request: Request, format: Literal["json", "npy"] = "json"
):
    _, art = _result(svc, request, job_id, "eigenfunctions", ["eigenvalues", "point_values"], eigen=True)
    _mode_or_404(art, mode)
    values = art.arrays["point_values"][:, mode]
    if format == "npy":
        return Response(_npy_bytes(values), media_type=NPY)
    body = {"mode": mode, "eigenvalue": float(art.arrays["eigenvalues"][mode]), "values": _finite_or_none(values)}
    return JSONResponse(body)
