"""The Celery worker for real: a ``volseg worker`` process with two pool processes."""

from __future__ import annotations

import time

import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/worker/conftest.py)
from service.api import enqueue, ingest_cloud
from service.settings import STAGES
from volseg.params import Spec


def _wait(services, job_id: str, timeout: float = 180.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rec = services.jobs.get(job_id)
        if rec is not None and rec.terminal:
            return rec
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} not finished: {services.jobs.get(job_id)}")


def _cloud(services, seed: int, n: int = 1500) -> str:
    data, _ = live.dumbbell_ply(n, seed=seed)
    return ingest_cloud(services, data, None, f"dumbbell-{seed}.ply")["id"]


def test_celery_is_configured_for_long_cpu_bound_json_only_work(services):
    from worker.celery_app import app

    c = app.conf
    assert c.accept_content == ["json"] and c.result_accept_content == ["json"]
    assert c.task_serializer == "json" and c.result_serializer == "json"
    assert c.task_acks_late and c.task_reject_on_worker_lost and c.worker_prefetch_multiplier == 1
    s = services.settings
    longest = max(s.time_limit(st) for st in STAGES)
    for opts in (c.broker_transport_options, c.result_backend_transport_options):
        assert opts["visibility_timeout"] > longest
    assert {q.name for q in c.task_queues} == set(STAGES)
    from worker import tasks

    for stage, task in (
        ("density", tasks.density),
        ("eigensolve", tasks.eigensolve),
        ("segmentation", tasks.segmentation),
    ):
        assert task.soft_time_limit == s.soft_time_limit(stage) < task.time_limit == s.time_limit(stage)
        assert task.acks_late and c.task_routes[task.name]["queue"] == stage


def test_two_jobs_needing_the_same_stages_compute_them_once(worker, services):
    """Submitted together on a new cloud: one computes density and eigensolve, the other waits and reuses."""
    cid = _cloud(services, seed=11)
    spec_a = Spec.model_validate(live.SMALL_SPEC)
    spec_b = Spec.model_validate(dict(live.SMALL_SPEC, segmentation={"regions": 2, "modes": [1, 2]}))
    a = enqueue(services, cid, spec_a)
    b = enqueue(services, cid, spec_b)
    ra, rb = _wait(services, a.id), _wait(services, b.id)
    assert ra.status == rb.status == "succeeded", (ra, rb)
    for stage in ("density", "eigensolve"):
        cached = sorted([ra.stages[stage].cached, rb.stages[stage].cached])
        assert cached == [False, True], (stage, ra.stages[stage], rb.stages[stage])
    assert ra.stages["segmentation"].cached is False and rb.stages["segmentation"].cached is False
    assert ra.keys["eigen"] == rb.keys["eigen"]
    # exactly one artifact per key, and no lock left behind
    assert services.store.exists("eigen", ra.keys["eigen"])
    assert not list(services.redis.scan_iter(match=f"{services.settings.key_prefix}:lock:*"))


def test_bad_input_fails_the_job_with_its_reason(worker, services):
    cid = _cloud(services, seed=12, n=600)
    spec = Spec.model_validate({"grid": {"resolution": 200, "max_nodes": 1000}})
    rec = _wait(services, enqueue(services, cid, spec).id)
    assert rec.status == "failed"
    assert rec.error["stage"] == "density" and rec.error["code"] == "limit_exceeded", rec.error
    assert rec.stages["density"].status == "failed"
    assert rec.stages["eigensolve"].status == "pending"


def test_a_pickled_message_is_refused(worker, services):
    """A task message serialised with pickle is never executed: the job record stays untouched."""
    from service.jobs import new_job_id
    from worker.celery_app import make_celery

    cid = _cloud(services, seed=13, n=600)
    spec = Spec()
    job_id = new_job_id()
    services.jobs.create(
        job_id, cid, spec.canonical_json(), {"grid": "0" * 64, "eigen": "0" * 64, "segmentation": "0" * 64}
    )
    evil = make_celery(services.settings)
    evil.conf.task_serializer = "pickle"
    evil.conf.accept_content = ["pickle", "json"]
    from volseg.params import grid_key

    gk = grid_key(cid, spec.density, spec.grid)
    dump = spec.model_dump(mode="json")
    evil.send_task(
        "volseg.density", args=(job_id, cid, gk, dump["density"], dump["grid"]), queue="density", serializer="pickle"
    )
    time.sleep(3.0)
    rec = services.jobs.get(job_id)
    assert rec.status == "queued" and rec.started_at is None, rec
    assert "pickle" in worker.log_tail(20000).lower()
    assert services.celery.control.ping(timeout=2), "the worker died"
    services.jobs.delete(job_id)


def test_cancelled_job_is_not_computed(worker, services):
    """A stage message for a job cancelled before a worker took it is dropped: nothing is computed."""
    from service.jobs import new_job_id
    from volseg.params import grid_key

    cid = _cloud(services, seed=14, n=600)
    spec = Spec.model_validate(live.SMALL_SPEC)
    gk = grid_key(cid, spec.density, spec.grid)
    job_id = new_job_id()
    services.jobs.create(job_id, cid, spec.canonical_json(), {"grid": gk, "eigen": "0" * 64, "segmentation": "0" * 64})
    assert services.jobs.cancel(job_id)
    d = spec.model_dump(mode="json")
    services.celery.send_task("volseg.density", args=(job_id, cid, gk, d["density"], d["grid"]), queue="density")
    time.sleep(2.0)
    rec = services.jobs.get(job_id)
    assert rec.status == "cancelled" and rec.stages["density"].status == "pending"
    assert not services.store.exists("grid", gk)
    services.jobs.delete(job_id)


@pytest.mark.parametrize("stage", STAGES)
def test_stage_tasks_refuse_keys_that_do_not_match_their_parameters(worker, services, stage):
    """A message whose key does not hash its parameters is refused (no cache poisoning)."""
    from service.jobs import new_job_id

    cid = _cloud(services, seed=15, n=600)
    spec = Spec.model_validate(live.SMALL_SPEC)
    job_id = new_job_id()
    bogus = "f" * 64
    services.jobs.create(job_id, cid, spec.canonical_json(), {"grid": bogus, "eigen": bogus, "segmentation": bogus})
    d = spec.model_dump(mode="json")
    args = {
        "density": (job_id, cid, bogus, d["density"], d["grid"]),
        "eigensolve": (job_id, bogus, bogus, d["eigen"]),
        "segmentation": (job_id, bogus, bogus, bogus, d["segmentation"]),
    }[stage]
    services.celery.send_task(f"volseg.{stage}", args=args, queue=stage)
    rec = _wait(services, job_id, timeout=30)
    assert rec.status == "failed" and rec.error["code"] == "bad_message", rec.error
    assert not services.store.exists(
        {"density": "grid", "eigensolve": "eigen", "segmentation": "segmentation"}[stage], bogus
    )
