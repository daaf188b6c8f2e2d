"""Client mistakes get application/problem+json with a fitting 4xx status, never a 500."""

from __future__ import annotations

import numpy as np
import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)

MAX_UPLOAD_BYTES, MAX_POINTS = live.SERVICE_LIMITS["VOLSEG_MAX_UPLOAD_BYTES"], live.SERVICE_LIMITS["VOLSEG_MAX_POINTS"]

PROBLEM = "application/problem+json"


def problem(r, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == PROBLEM, r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"].startswith("urn:volseg:problem:")
    assert body["instance"].startswith("/")
    if code:
        assert body["code"] == code, body
    return body


def test_unknown_job_is_404(client):
    body = problem(client.get("/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA"), 404, "not_found")
    assert "AAAAAAAAAAAAAAAAAAAAAAAA" in body["detail"]
    problem(client.delete("/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA"), 404)
    problem(client.get("/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA/labels"), 404)


def test_malformed_job_id_is_422_naming_it(client):
    problem(client.get("/v1/jobs/../../etc/passwd"), 404)  # normalised by the URL: no such route
    body = problem(client.get("/v1/jobs/short"), 422)
    assert body["errors"][0]["field"] == "job_id" and body["errors"][0]["location"] == "path"


def test_unknown_cloud_is_404(client):
    problem(client.get("/v1/clouds/" + "0" * 64), 404, "not_found")
    problem(client.get("/v1/clouds/not-a-hash"), 422)
    body = problem(client.post("/v1/jobs", json={"cloud_id": "0" * 64}), 404)
    assert "cloud_id" in body["detail"]


def test_unknown_route_and_method(client):
    problem(client.get("/v2/nothing"), 404)
    r = client.put("/v1/jobs")
    problem(r, 405)
    assert "POST" in r.headers.get("allow", "")


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"segmentation": {"regions": 1}}, "spec.segmentation.regions"),
        ({"segmentation": {"mu": -1}}, "spec.segmentation.mu"),
        ({"grid": {"resolution": 2}}, "spec.grid.resolution"),
        ({"grid": {"colour": "red"}}, "spec.grid.colour"),
        ({"eigen": {"k": "many"}}, "spec.eigen.k"),
        ({"segmentation": {"modes": [1, 1]}}, "spec.segmentation.modes"),
        ({"eigen": {"k": 4}, "segmentation": {"modes": [5]}}, "spec"),
    ],
)
def test_bad_spec_is_422_naming_the_field(client, dumbbell_cloud, spec, field):
    body = problem(
        client.post("/v1/jobs", json={"cloud_id": dumbbell_cloud["id"], "spec": spec}), 422, "validation_error"
    )
    fields = [e["field"] for e in body["errors"]]
    assert any(f == field or f.startswith(field + ".") for f in fields), fields
    assert body["detail"].startswith(fields[0])


def test_surface_neighbours_beyond_the_clouds_points_are_refused_before_queuing(client):
    """The surface baseline triangulates each point's `surface_neighbors` nearest points: a spec asking for
    more than the cloud has is refused with the numbers (it used to queue a job that failed internal_error)."""
    rng = np.random.default_rng(11)
    pts = rng.standard_normal((60, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    text = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts)
    r = client.post("/v1/clouds", files={"file": ("sphere60.xyz", text.encode(), "text/plain")})
    assert r.status_code == 201, r.text
    cloud = r.json()["id"]
    body = problem(client.post("/v1/jobs", json={"cloud_id": cloud, "spec": {"eigen": {
        "method": "surface", "surface_neighbors": 80}}}), 422, "degenerate_input")
    assert "take 80 neighbours of every point, but the cloud has only 60 distinct points" in body["detail"]
    assert "surface_neighbors below 60" in body["detail"]
    r = client.post("/v1/jobs", json={"cloud_id": cloud, "spec": {"eigen": {"method": "surface", "surface_neighbors": 30}}})
    assert r.status_code == 202, r.text  # below the points: queued as usual
    assert client.delete(f"/v1/jobs/{r.json()['id']}").status_code in (200, 204)


def test_bad_spec_in_the_multipart_form_is_422(client, dumbbell):
    data, _ = dumbbell
    r = client.post("/v1/jobs", files={"cloud": ("d.ply", data)}, data={"spec": '{"segmentation": {"regions": 65}}'})
    body = problem(r, 422, "validation_error")
    assert body["errors"][0]["field"] == "spec.segmentation.regions"
    body = problem(client.post("/v1/jobs", files={"cloud": ("d.ply", data)}, data={"spec": "{not json"}), 422)
    assert body["errors"][0]["field"] == "spec"
    body = problem(client.post("/v1/jobs", files={"other": ("d.ply", data)}), 422)
    assert body["errors"][0]["field"] == "cloud"


def test_bad_job_body(client):
    problem(client.post("/v1/jobs", content=b"{oops", headers={"Content-Type": "application/json"}), 422)
    body = problem(client.post("/v1/jobs", json={"spec": {}}), 422)
    assert body["errors"][0]["field"] == "cloud_id"
    body = problem(client.post("/v1/jobs", json={"cloud_id": "0" * 64, "extra": 1}), 422)
    assert body["errors"][0]["field"] == "extra"
    problem(client.post("/v1/jobs", content=b"cloud_id=1", headers={"Content-Type": "text/plain"}), 415)


def test_unsupported_format_is_415(client, dumbbell):
    data, _ = dumbbell
    problem(
        client.post("/v1/clouds?format=vtk", content=data, headers={"Content-Type": "application/octet-stream"}),
        415,
        "unsupported_format",
    )
    problem(client.post("/v1/clouds", files={"file": ("scan.vtk", data)}), 415, "unsupported_format")
    problem(
        client.post("/v1/clouds", content=b"\x89PNG\r\n\x1a\n" + bytes(100), headers={"Content-Type": "image/png"}), 415
    )
    problem(
        client.post("/v1/clouds", content=bytes(range(256)) * 4, headers={"Content-Type": "application/octet-stream"}),
        415,
    )


def test_too_large_is_413(client, service):
    big = b"0 0 0\n" * (MAX_UPLOAD_BYTES // 6 + 10)
    body = problem(client.post("/v1/clouds?format=xyz", content=big, headers={"Content-Type": "text/plain"}), 413)
    assert str(MAX_UPLOAD_BYTES) in body["detail"]

    def chunks():  # no Content-Length: refused once past the limit
        for _ in range(MAX_UPLOAD_BYTES // 65536 + 2):
            yield b"1 2 3\n" * 10923

    problem(client.post("/v1/clouds?format=xyz", content=chunks(), headers={"Content-Type": "text/plain"}), 413)
    # a header announcing more points than VOLSEG_MAX_POINTS
    header = (
        f"ply\nformat ascii 1.0\nelement vertex {MAX_POINTS + 1}\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n"
    )
    problem(client.post("/v1/clouds", files={"file": ("big.ply", header.encode())}), 413, "limit_exceeded")


def test_malformed_cloud_is_400_or_422(client, dumbbell):
    data, _ = dumbbell
    truncated = data[: len(data) // 2]
    body = problem(client.post("/v1/clouds", files={"file": ("cut.ply", truncated)}), 400, "parse_error")
    assert body["detail"]
    problem(client.post("/v1/clouds", files={"file": ("empty.ply", b"")}), 400)
    problem(client.post("/v1/clouds?format=xyz", content=b"1 2 3\n4 5\n", headers={"Content-Type": "text/plain"}), 400)
    nan = b"0 0 0\n1 1 1\nnan 0 0\n"
    problem(client.post("/v1/clouds?format=xyz", content=nan, headers={"Content-Type": "text/plain"}), 422)
    rng = np.random.default_rng(0)
    flat = np.c_[rng.random((50, 2)), np.zeros(50)]
    text = "\n".join(" ".join(map(str, row)) for row in flat).encode()
    problem(
        client.post("/v1/clouds?format=xyz", content=text, headers={"Content-Type": "text/plain"}),
        422,
        "degenerate_input",
    )
    r = client.post(
        "/v1/clouds", headers={"Content-Type": "multipart/form-data; boundary=xyz"}, content=b"--xyz\r\nbroken"
    )
    problem(r, r.status_code)
    assert r.status_code in (400, 422)


def test_results_of_an_unfinished_job_are_409(client, service):
    """A job whose record says queued (no worker will see it: it was never sent)."""
    from service.jobs import JobStore, new_job_id, redis_client
    from worker.celery_app import broker_url
    from service.settings import Settings

    s = Settings(
        redis_url=service.env.get("VOLSEG_REDIS_URL"),
        embedded_dir=service.env["VOLSEG_EMBEDDED_DIR"],
        key_prefix=service.env["VOLSEG_KEY_PREFIX"],
    )
    jobs = JobStore(redis_client(broker_url(s)), s.key_prefix)
    jid = new_job_id()
    jobs.create(
        jid,
        "0" * 64,
        '{"segmentation": {"regions": 2}}',
        {"grid": "0" * 64, "eigen": "0" * 64, "segmentation": "0" * 64},
    )
    try:
        for path in ("labels", "labels.ply", "eigenvalues", "eigenfunctions/1", "eigenfunctions/1/points"):
            problem(client.get(f"/v1/jobs/{jid}/{path}"), 409, "not_ready")
    finally:
        jobs.delete(jid)


def test_job_body_over_the_spec_limit_is_413(client):
    body = b'{"cloud_id": "' + b"0" * 64 + b'", "pad": "' + b"x" * 70_000 + b'"}'
    problem(client.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"}), 413, "too_large")


def test_cors_is_closed_unless_configured(client, tmp_path):
    pre = {"Origin": "http://elsewhere.example", "Access-Control-Request-Method": "POST"}
    r = client.options("/v1/jobs", headers=pre)
    assert "access-control-allow-origin" not in r.headers
    assert "access-control-allow-origin" not in client.get("/healthz", headers={"Origin": pre["Origin"]}).headers

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient
    from service.app import create_app
    from service.settings import Settings

    app = create_app(
        Settings(redis_url="redis://127.0.0.1:1/0", store=tmp_path / "store", cors_origins=["http://ok.example"])
    )
    with TestClient(app) as tc:
        r = tc.options("/v1/jobs", headers={"Origin": "http://ok.example", "Access-Control-Request-Method": "POST"})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "http://ok.example"
        r = tc.options("/v1/jobs", headers=pre)
        assert r.headers.get("access-control-allow-origin") != pre["Origin"]
