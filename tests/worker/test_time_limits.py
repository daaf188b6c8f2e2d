"""A stage over its soft time limit fails the job with that reason (a worker of its own, tiny limits)."""

from __future__ import annotations

import time

import volseg_test_live as live  # noqa: E402  (loaded by tests/worker/conftest.py)
from service.api import Services, enqueue, ingest_cloud
from service.jobs import JobStore, redis_client
from service.settings import Settings
from service.store import ArtifactStore
from volseg.params import Spec
from worker.celery_app import make_celery


def test_soft_time_limit_fails_the_job_with_the_limit(tmp_path, broker_url):
    w = live.LiveWorker(
        tmp_path, broker_url, concurrency=1, VOLSEG_EIGENSOLVE_SOFT_TIME_LIMIT="0.2", VOLSEG_EIGENSOLVE_TIME_LIMIT="30"
    ).start()
    try:
        env = w.env
        s = Settings(redis_url=env["VOLSEG_REDIS_URL"], store=env["VOLSEG_STORE"], key_prefix=env["VOLSEG_KEY_PREFIX"])
        r = redis_client(s.redis_url)
        svc = Services(
            settings=s,
            store=ArtifactStore(s.store_path),
            jobs=JobStore(r, s.key_prefix, s.job_ttl),
            redis=r,
            celery=make_celery(s),
        )
        data, _ = live.dumbbell_ply(2000, seed=31)
        cid = ingest_cloud(svc, data, None, "slow.ply")["id"]
        rec = enqueue(svc, cid, Spec.model_validate({"grid": {"spacing_factor": 1.0}}))
        deadline = time.monotonic() + 120
        while not (rec := svc.jobs.get(rec.id)).terminal:
            assert time.monotonic() < deadline, rec
            time.sleep(0.1)
        assert rec.status == "failed", rec
        assert rec.error["stage"] == "eigensolve" and rec.error["code"] == "time_limit", rec.error
        assert "0.2" in rec.error["detail"]
        assert rec.stages["density"].status == "succeeded" and rec.stages["eigensolve"].status == "failed"
        assert not svc.store.exists("eigen", rec.keys["eigen"])
        assert svc.celery.control.ping(timeout=2), "the worker died"
    finally:
        assert w.stop() == 0, w.log_tail()
