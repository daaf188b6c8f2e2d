"""Fixtures of the worker tests: a real Redis (VOLSEG_REDIS_URL, else the embedded one) and a
real ``volseg worker`` process with two pool processes; jobs are submitted through the same
code the API uses (``service.api.enqueue``), without HTTP."""

from __future__ import annotations

import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/conftest.py)


@pytest.fixture(scope="session")
def broker_url(tmp_path_factory):
    url = live.external_redis_url()
    if url:
        yield url
        return
    from service.embedded import EmbeddedRedis

    emb = EmbeddedRedis(tmp_path_factory.mktemp("redis")).start()
    yield emb.url
    emb.stop()


@pytest.fixture(scope="session")
def worker(tmp_path_factory, broker_url):
    w = live.LiveWorker(tmp_path_factory.mktemp("worker"), broker_url, concurrency=2).start()
    yield w
    rc = w.stop()
    assert rc == 0, f"volseg worker did not stop cleanly (rc={rc}):\n{w.log_tail()}"


@pytest.fixture(scope="session")
def services(worker):
    """The API's Services (store, job records, Celery client) for the worker's Redis and store."""
    return live.services_for(worker.env)
