"""``volseg serve`` on its embedded Redis, also when the rest of the suite uses VOLSEG_REDIS_URL."""

from __future__ import annotations

import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)


@pytest.fixture(scope="module")
def embedded_service(tmp_path_factory, service):
    if service.redis_url is None:  # the session's service already is the embedded one
        yield service
        return
    svc = live.LiveService(tmp_path_factory.mktemp("embedded"), redis_url=None).start()
    yield svc
    assert svc.stop() == 0, svc.log_tail()


def test_embedded_serve_runs_a_job(embedded_service):
    svc = embedded_service
    with svc.client() as c:
        ready = c.get("/readyz").json()
        assert ready["broker"] == "embedded" and ready["workers"]
        data, pts = live.dumbbell_ply(1200, seed=21)
        r = c.post(
            "/v1/jobs",
            files={"cloud": ("small.ply", data)},
            data={"spec": '{"grid": {"spacing_factor": 1.5}, "eigen": {"k": 4}}'},
        )
        assert r.status_code == 202, r.text
        job, _ = live.wait_job(c, r.json()["id"])
        assert job["status"] == "succeeded", job
        labels = c.get(f"/v1/jobs/{job['id']}/labels").json()["labels"]
        assert len(labels) == len(pts)
    sock = svc.tmp / "redis" / "redis.sock"
    if svc.redis_url is None and svc is not embedded_service:  # pragma: no cover
        assert sock.exists()
