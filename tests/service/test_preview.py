"""``GET /v1/jobs/{id}/preview.png`` against the live service: size, validity, label vs mode view, errors."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from PIL import Image

from service.preview import render_preview
from volseg.output import LABEL_PALETTE

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, which a valid PNG has first."""
    assert data[:8] == PNG_SIGNATURE, data[:8]
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    return struct.unpack(">II", data[16:24])


def pixels(data: bytes) -> np.ndarray:
    img = Image.open(io.BytesIO(data))
    img.load()  # decodes every chunk (CRCs checked): a truncated or corrupt PNG raises here
    return np.asarray(img.convert("RGB")).astype(np.int16)


def colour_count(img: np.ndarray, rgb, tol: int = 6) -> int:
    return int(np.all(np.abs(img - np.asarray(rgb, dtype=np.int16)) <= tol, axis=-1).sum())


@pytest.fixture(scope="module")
def job_id(first_job) -> str:
    return first_job["job"]["id"]


@pytest.mark.parametrize(
    "width, height, view",
    [(320, 240, "all"), (800, 600, "all"), (123, 77, "iso"), (64, 2048, "front"), (1000, 333, "side"), (401, 401, "top")],
)
def test_preview_is_a_png_of_the_requested_size(client, job_id, width, height, view):
    r = client.get(f"/v1/jobs/{job_id}/preview.png", params={"width": width, "height": height, "view": view})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert png_size(r.content) == (width, height)
    assert pixels(r.content).shape == (height, width, 3)


def test_default_size_is_800_by_600(client, job_id):
    r = client.get(f"/v1/jobs/{job_id}/preview.png")
    assert r.status_code == 200 and png_size(r.content) == (800, 600)
    assert r.headers["content-disposition"].startswith("inline; filename=")


def test_label_view_shows_the_palette_and_differs_from_a_mode_view(client, job_id):
    size = {"width": 480, "height": 360}
    labels = pixels(client.get(f"/v1/jobs/{job_id}/preview.png", params=size).content)
    r = client.get(f"/v1/jobs/{job_id}/preview.png", params={**size, "mode": 1})
    assert r.status_code == 200 and png_size(r.content) == (480, 360)
    mode = pixels(r.content)
    # the two regions of the dumbbell, in the labelled PLY's colours (nearest points are unshaded)
    assert colour_count(labels, LABEL_PALETTE[0]) > 50 and colour_count(labels, LABEL_PALETTE[1]) > 50
    # the eigenfunction is drawn with the diverging map instead: those colours are (nearly) gone
    assert colour_count(mode, LABEL_PALETTE[0]) < colour_count(labels, LABEL_PALETTE[0]) / 10
    differ = np.any(np.abs(labels - mode) > 24, axis=-1).mean()
    assert differ > 0.05, f"only {differ:.1%} of the pixels differ between the label and the mode view"
    blue = (mode[..., 2] - mode[..., 0] > 60).sum()
    red = (mode[..., 0] - mode[..., 2] > 60).sum()
    assert blue > 50 and red > 50, (blue, red)  # both signs of the first mode show


def test_preview_errors_are_problems(client, job_id):
    def problem(r, status):
        assert r.status_code == status, r.text
        assert r.headers["content-type"] == "application/problem+json"
        return r.json()

    problem(client.get(f"/v1/jobs/{job_id}/preview.png", params={"width": 10}), 422)
    problem(client.get(f"/v1/jobs/{job_id}/preview.png", params={"height": 5000}), 422)
    problem(client.get(f"/v1/jobs/{job_id}/preview.png", params={"view": "bottom"}), 422)
    body = problem(client.get(f"/v1/jobs/{job_id}/preview.png", params={"mode": 63}), 404)
    assert "mode 63" in body["detail"]
    problem(client.get("/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA/preview.png"), 404)


def test_preview_is_in_the_openapi_schema(client):
    op = client.get("/openapi.json").json()["paths"]["/v1/jobs/{job_id}/preview.png"]["get"]
    assert "image/png" in op["responses"]["200"]["content"]
    names = {p["name"] for p in op["parameters"]}
    assert {"job_id", "width", "height", "mode", "view"} <= names


def test_render_preview_refuses_bad_arguments():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ValueError):
        render_preview(pts)  # neither labels nor values
    with pytest.raises(ValueError):
        render_preview(pts, labels=np.zeros(50, int), values=np.zeros(50))
    with pytest.raises(ValueError):
        render_preview(pts, labels=np.zeros(49, int))
    with pytest.raises(ValueError):
        render_preview(pts, labels=np.zeros(50, int), view="bottom")
    # NaN values (points outside Ω) and unlabelled points draw in grey, not an error
    vals = np.linspace(-1, 1, 50)
    vals[:5] = np.nan
    assert png_size(render_preview(pts, values=vals, width=200, height=100)) == (200, 100)
    assert png_size(render_preview(pts, labels=np.r_[-np.ones(5, int), np.zeros(45, int)], width=99, height=99)) == (
        99,
        99,
    )
