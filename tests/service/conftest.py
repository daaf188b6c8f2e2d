"""Fixtures of the service tests: one live ``volseg serve`` (uvicorn + a real Celery worker) per session.

The server runs against ``VOLSEG_REDIS_URL`` when it is set (CI: the machine's Redis) and
against the embedded Redis that ``volseg serve`` starts when it is not.
"""

from __future__ import annotations

import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/conftest.py)


@pytest.fixture(scope="session")
def service(tmp_path_factory):
    svc = live.LiveService(
        tmp_path_factory.mktemp("svc"),
        redis_url=live.external_redis_url(),
        **live.SERVICE_LIMITS,
    ).start()
    yield svc
    rc = svc.stop()
    assert rc == 0, f"volseg serve did not stop cleanly (rc={rc}):\n{svc.log_tail()}"


@pytest.fixture(scope="session")
def client(service):
    with service.client() as c:
        yield c


@pytest.fixture(scope="session")
def dumbbell():
    """(PLY bytes, points) of a 2000-point dumbbell no other test uploads (its first job computes every stage)."""
    return live.dumbbell_ply(2000, seed=1)  # seed 0 is the one of the docs example


@pytest.fixture(scope="session")
def dumbbell_cloud(client, dumbbell):
    data, pts = dumbbell
    r = client.post("/v1/clouds", files={"file": ("dumbbell.ply", data, "application/octet-stream")})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="session")
def first_job(client, dumbbell_cloud):
    """The first job on the dumbbell (computes every stage), and the wall time it took."""
    import time

    t0 = time.perf_counter()
    r = client.post("/v1/jobs", json={"cloud_id": dumbbell_cloud["id"], "spec": live.SMALL_SPEC})
    assert r.status_code == 202, r.text
    job, seen = live.wait_job(client, r.json()["id"])
    elapsed = time.perf_counter() - t0
    assert job["status"] == "succeeded", job
    return {"job": job, "seen": seen, "seconds": elapsed, "response": r}
