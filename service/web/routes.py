"""Routes of the browser page: ``GET /``, its assets under ``/ui/``, and ``points.bin``.

The page and its assets are not part of the API (they are left out of the OpenAPI
schema); ``GET /v1/jobs/{id}/points.bin`` is — it is how the page's 3-D view gets the
cloud, and any other client may use it too.  The assets are files of this package
(``service/web/static``), served from a fixed list: no path from a request is ever
opened.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response

from ..api import JobId, Svc, _binary, _job_or_404, _load, _mode_or_404, _problems, _require
from ..problems import Problem
from . import binary
from .colours import palette_json

router = APIRouter()

#: The page's assets: name under /ui/ -> media type.
ASSETS = {
    "app.js": "text/javascript; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
    "favicon.svg": "image/svg+xml",
}

#: The page talks to its own origin only; no inline script, no third party.
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}


@lru_cache(maxsize=None)
def _asset(name: str) -> bytes:
    return resources.files(__package__).joinpath("static", name).read_bytes()


@router.get("/", include_in_schema=False)
def page() -> Response:
    """The page: upload a cloud, watch the stages, look at the parts in 3-D, download."""
    return Response(_asset("index.html"), media_type="text/html; charset=utf-8", headers=PAGE_HEADERS)


@router.get("/ui/palette.json", include_in_schema=False)
def palette() -> JSONResponse:
    """The label palette (the PLY's) and the diverging map of eigenfunctions."""
    return JSONResponse(palette_json(), headers={"Cache-Control": "no-cache"})


@router.get("/ui/{name}", include_in_schema=False)
def asset(name: str) -> Response:
    media = ASSETS.get(name)
    if media is None:
        raise Problem(404, f"no such resource: /ui/{name}", code="not_found")
    return Response(_asset(name), media_type=media, headers=PAGE_HEADERS)


POINTS_BIN_DESCRIPTION = """\
The cloud for a viewer, compact: float32 positions and one label (uint8, or uint16 above 254
labels) or, with `?mode=k`, one float32 eigenfunction value per point, in input order.
Little-endian; a 64-byte header:

| offset | type | field |
| --- | --- | --- |
| 0 | char[8] | magic `VSPOINTS` |
| 8 | uint32 | version (1) |
| 12 | uint32 | n, number of points |
| 16 | uint8 | kind: 1 = labels, 2 = eigenfunction values |
| 17 | uint8 | bytes per value: 1 (uint8 labels), 2 (uint16 labels), 4 (float32 values) |
| 18 | uint8 | flags: bit 0 = the positions block is present |
| 19 | uint8 | reserved (0) |
| 20 | int32 | mode (-1 for labels) |
| 24 | float64[3] | origin = centre of the bounding box |
| 48 | float32 | lo: 0 for labels; least finite value |
| 52 | float32 | hi: largest label; greatest finite value |
| 56 | float32 | eigenvalue of the mode (NaN for labels) |
| 60 | uint32 | labels: number of regions; values: number of NaN values |
| 64 | float32[n][3] | position − origin, x y z per point (if flags bit 0) |
| … | uint8[n] / uint16[n] / float32[n] | labels (unlabelled: 255 / 65535) or values (NaN = undefined) |

Size: 64 + 12·n (positions) + n·(bytes per value).  Labels are those of `GET /v1/jobs/{id}/labels`;
values those of `GET /v1/jobs/{id}/eigenfunctions/{mode}/points` (as float32).  Labels need the job
to have succeeded, eigenfunction values only its eigensolve stage."""


@router.get(
    "/v1/jobs/{job_id}/points.bin",
    operation_id="get_points_bin",
    tags=["results"],
    summary="Positions with labels or an eigenfunction, compact binary (for viewers)",
    description=POINTS_BIN_DESCRIPTION,
    response_class=Response,
    responses={
        200: _binary(binary.MEDIA_TYPE, "`points.bin` version 1 (see the table above)."),
        **_problems(404, 409, 422, 503),
    },
)
def get_points_bin(
    job_id: JobId,
    svc: Svc,
    mode: Annotated[
        int | None,
        Query(
            ge=0,
            le=63,
            description="Send this eigenfunction's values (kind 2) instead of the labels (kind 1); "
            "0 is the constant mode, 1 the first non-constant one.",
        ),
    ] = None,
    positions: Annotated[
        bool,
        Query(description="Include the positions block; `false` sends the header and values only (recolouring)."),
    ] = True,
) -> Response:
    rec = _job_or_404(svc, job_id)
    if mode is None:
        _require(rec, "labels")
        labels = _load(svc, "segmentation", rec.keys["segmentation"], ["labels"]).arrays["labels"]
        points = _load(svc, "clouds", rec.cloud_id, ["points"]).arrays["points"]
        data = binary.encode_labels(points, labels, positions=positions)
        name = f"points-{job_id}.bin"
    else:
        _require(rec, "eigenfunctions", "eigensolve")
        art = _load(svc, "eigen", rec.keys["eigen"], ["eigenvalues", "point_values"])
        _mode_or_404(art, mode)
        points = _load(svc, "clouds", rec.cloud_id, ["points"]).arrays["points"]
        values = art.arrays["point_values"][:, mode]
        data = binary.encode_values(points, values, mode, float(art.arrays["eigenvalues"][mode]), positions=positions)
        name = f"points-{job_id}-mode-{mode}.bin"
    return Response(
        data, media_type=binary.MEDIA_TYPE, headers={"Content-Disposition": f'inline; filename="{name}"'}
    )
