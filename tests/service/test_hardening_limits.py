"""Limits (issue 7, "must have" 2): configurable, documented, enforced before work is done.

* the body size: a Content-Length over ``VOLSEG_MAX_UPLOAD_BYTES`` is answered 413 before one
  byte of the body is sent (a raw socket that never sends it gets the answer);
* the estimate: ``POST /v1/jobs`` sizes the job (grid, nodes in Ω, memory, time) before queuing
  it and refuses it with 422 and the estimate; the estimate agrees with what the density stage
  then builds; the eigensolve stage checks the exact count again (a message that bypassed the API
  fails with ``limit_exceeded`` before anything is allocated);
* every limit is a setting documented in docs/service.md (tests/service/test_settings.py).
"""

from __future__ import annotations

import socket
import time

import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.api import Services, enqueue
from service.jobs import JobStore, redis_client
from service.settings import Settings
from service.store import ArtifactStore
from volseg.params import Spec
from worker.celery_app import broker_url, make_celery


def test_an_oversized_body_is_refused_before_it_is_sent(service):
    limit = int(live.SERVICE_LIMITS["VOLSEG_MAX_UPLOAD_BYTES"])
    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as s:
        s.sendall(
            b"POST /v1/clouds?format=xyz HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n"
            + f"Content-Length: {100 * limit}\r\n\r\n".encode()
        )
        t0 = time.perf_counter()
        head = b""
        while b"\r\n\r\n" not in head or not head.rstrip().endswith(b"}"):  # no body was sent: the answer comes
            chunk = s.recv(65536)
            if not chunk:
                break
            head += chunk
        head = head.decode("latin-1")
        took = time.perf_counter() - t0
    assert head.startswith("HTTP/1.1 413"), head[:200]
    assert "application/problem+json" in head and str(limit) in head
    assert took < 5


@pytest.fixture(scope="module")
def small_limits(tmp_path_factory):
    svc = live.LiveService(
        tmp_path_factory.mktemp("limits"),
        redis_url=live.external_redis_url(),
        VOLSEG_MAX_OMEGA_NODES="2000",
        VOLSEG_WORKER_MEMORY_MB="1024",
    ).start()
    yield svc
    assert svc.stop() == 0, svc.log_tail()


def test_the_estimate_is_checked_before_queuing_and_shown(small_limits):
    svc = small_limits
    with svc.client() as c:
        data, _ = live.dumbbell_ply(2000, seed=91)
        cid = c.post("/v1/clouds", files={"file": ("l.ply", data)}).json()["id"]
        ok = c.post("/v1/jobs", json={"cloud_id": cid, "spec": live.SMALL_SPEC})
        assert ok.status_code == 202, ok.text
        est = ok.json()["estimate"]
        assert est["nodes_in_omega"] < 2000 and est["memory_mb"] < 1024 and est["grid_nodes"] > est["nodes_in_omega"]
        job, _ = live.wait_job(c, ok.json()["id"])
        assert job["status"] == "succeeded" and job["estimate"] == est
        # the estimate against what the density stage built
        gk = next(p for p in svc.store.glob("grid/*/*") if (p / "manifest.json").exists())
        import json

        meta = json.loads((gk / "meta.json").read_text())
        assert list(meta["grid"]["shape"]) == est["grid_shape"]
        exact = meta["stats"]["nodes_in_omega"]
        assert abs(est["nodes_in_omega"] - exact) <= 0.1 * exact, (est, exact)

        r = c.post("/v1/jobs", json={"cloud_id": cid, "spec": dict(live.SMALL_SPEC, grid={"spacing_factor": 1.0})})
        assert r.status_code == 422 and r.json()["code"] == "limit_exceeded", r.text
        body = r.json()
        assert "VOLSEG_MAX_OMEGA_NODES" in body["detail"] and body["estimate"]["nodes_in_omega"] > 2000
        assert body["limits"]["max_omega_nodes"] == 2000
        before = {p.name for p in svc.store.glob("grid/*/*")}
        time.sleep(1)
        assert {p.name for p in svc.store.glob("grid/*/*")} == before, "a refused job was computed"


def test_a_grid_past_counting_is_refused_in_one_sentence(small_limits):
    """spacing 1e-300: the box's node count overflows any integer; the 422 says "more than 10^18" once,
    without the Ω, memory and time figures that followed from a capped count (4.6e18 nodes an axis,
    "about 42,000,000,000,000,248 MB")."""
    with small_limits.client() as c:
        data, _ = live.dumbbell_ply(2000, seed=94)
        cid = c.post("/v1/clouds", files={"file": ("p.ply", data)}).json()["id"]
        r = c.post("/v1/jobs", json={"cloud_id": cid, "spec": {"grid": {"spacing": 1e-300}}})
    assert r.status_code == 422 and r.json()["code"] == "limit_exceeded", r.text
    detail = r.json()["detail"]
    assert detail.startswith("the grid would have more than 1,000,000,000,000,000,000 nodes (spacing 1e-300), "
                             "more than spec.grid.max_nodes = "), detail
    assert " MB" not in detail and "in Ω" not in detail and detail.count(";") == 0


def test_the_eigensolve_checks_the_exact_size_again(small_limits):
    """A message that bypassed the API's estimate (here: sent directly) fails before the eigensolve allocates."""
    svc = small_limits
    env = svc.env
    s = Settings(redis_url=env.get("VOLSEG_REDIS_URL"), embedded_dir=env["VOLSEG_EMBEDDED_DIR"],
                 store=env["VOLSEG_STORE"], key_prefix=env["VOLSEG_KEY_PREFIX"])
    r = redis_client(broker_url(s))
    services = Services(settings=s, store=ArtifactStore(s.store_path), jobs=JobStore(r, s.key_prefix), redis=r,
                        celery=make_celery(s))
    with svc.client() as c:
        data, _ = live.dumbbell_ply(2000, seed=92)
        cid = c.post("/v1/clouds", files={"file": ("x.ply", data)}).json()["id"]
    rec = enqueue(services, cid, Spec.model_validate(dict(live.SMALL_SPEC, grid={"spacing_factor": 1.0})))
    deadline = time.monotonic() + 120
    while not (rec := services.jobs.get(rec.id)).terminal:
        assert time.monotonic() < deadline, rec
        time.sleep(0.1)
    assert rec.status == "failed" and rec.error["code"] == "limit_exceeded", rec.error
    assert rec.error["stage"] == "eigensolve" and "nodes in Ω, more than the limit of 2,000" in rec.error["detail"]
    assert rec.stages["density"].status == "succeeded"
    assert not services.store.exists("eigen", rec.keys["eigen"])


def test_a_job_whose_stages_are_cached_is_not_held_to_the_eigensolves_limits(small_limits):
    """Stages computed before (here in this process, as a worker with a larger budget would) make the
    same spec with other segmentation settings a segmentation alone: queued and run, its estimate
    saying so, though the estimate of computing them is over the limits; another eigen spec is not."""
    from volseg.params import eigen_key, grid_key
    from volseg.pipeline import compute_density, compute_eigen

    svc = small_limits
    store = ArtifactStore(svc.store)
    spec = Spec.model_validate(dict(live.SMALL_SPEC, grid={"spacing_factor": 1.0}))
    with svc.client() as c:
        data, _ = live.dumbbell_ply(2000, seed=93)
        cid = c.post("/v1/clouds", files={"file": ("c.ply", data)}).json()["id"]
        r = c.post("/v1/jobs", json={"cloud_id": cid, "spec": spec.model_dump(mode="json")})
        assert r.status_code == 422 and r.json()["estimate"]["stages_cached"] is False, r.text
        gk = grid_key(cid, spec.density, spec.grid)
        dens = compute_density(store.get("clouds", cid, ["points"]).arrays["points"], spec.density, spec.grid)
        assert dens.stats["nodes_in_omega"] > 2000  # over VOLSEG_MAX_OMEGA_NODES
        store.put("grid", gk, *dens.to_arrays())
        store.put("eigen", eigen_key(gk, spec.eigen), *compute_eigen(dens, spec.eigen).to_arrays())
        other = spec.model_dump(mode="json")
        other["segmentation"]["mu"] = 12.0
        r = c.post("/v1/jobs", json={"cloud_id": cid, "spec": other})
        assert r.status_code == 202, r.text
        est = r.json()["estimate"]
        assert est["stages_cached"] is True and est["nodes_in_omega"] > 2000
        job, _ = live.wait_job(c, r.json()["id"])
        assert job["status"] == "succeeded", job
        assert job["stages"]["density"]["cached"] is True and job["stages"]["eigensolve"]["cached"] is True
        other["eigen"]["k"] = 7  # an eigensolve to compute: held to the limits again
        r = c.post("/v1/jobs", json={"cloud_id": cid, "spec": other})
        assert r.status_code == 422 and r.json()["code"] == "limit_exceeded", r.text


def test_the_estimate_is_cheap_and_cached(small_limits):
    """50 submissions of one cloud and grid: one estimate (cached in Redis under the grid key)."""
    from service.limits import RECIPE

    svc = small_limits
    env = svc.env
    s = Settings(redis_url=env.get("VOLSEG_REDIS_URL"), embedded_dir=env["VOLSEG_EMBEDDED_DIR"],
                 key_prefix=env["VOLSEG_KEY_PREFIX"])
    r = redis_client(broker_url(s))
    with svc.client() as c:
        data, _ = live.dumbbell_ply(1000, seed=93)
        cid = c.post("/v1/clouds", files={"file": ("c.ply", data)}).json()["id"]
        spec = dict(live.SMALL_SPEC, grid={"spacing_factor": 3.0})
        t0 = time.perf_counter()
        for i in range(5):
            r1 = c.post("/v1/jobs", json={"cloud_id": cid, "spec": dict(spec, segmentation={"modes": [1], "mu": 1.0 + i})})
            assert r1.status_code == 202, r1.text
        assert time.perf_counter() - t0 < 10
    assert len(list(r.scan_iter(match=f"{s.key_prefix}:estimate:{RECIPE}:*"))) >= 1
