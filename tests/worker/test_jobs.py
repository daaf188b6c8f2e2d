"""Job records on a real Redis: our own record, atomic transitions, monotone progress."""

from __future__ import annotations

import math
import secrets

import pytest

from service.jobs import JobStore, is_job_id, new_job_id, overall_progress, redis_client


@pytest.fixture
def jobs(broker_url):
    js = JobStore(redis_client(broker_url), f"volseg-test-{secrets.token_hex(4)}", ttl=600)
    yield js
    for k in js.r.scan_iter(match=js.prefix + ":*"):
        js.r.delete(k)


KEYS = {"grid": "0" * 64, "eigen": "1" * 64, "segmentation": "2" * 64}


def test_ids_are_unguessable():
    ids = {new_job_id() for _ in range(1000)}
    assert len(ids) == 1000 and all(is_job_id(i) and len(i) == 24 for i in ids)
    assert not is_job_id("../../etc/passwd") and not is_job_id("short")


def test_unknown_is_none(jobs):
    assert jobs.get(new_job_id()) is None
    assert jobs.get("not a job id") is None
    assert jobs.report(new_job_id(), "density", 0.5, "x") == ""


def test_lifecycle_and_monotone_progress(jobs):
    jid = new_job_id()
    jobs.create(jid, "c" * 64, "{}", KEYS, "a.ply")
    rec = jobs.get(jid)
    assert rec.status == "queued" and rec.progress == 0 and rec.stages["density"].status == "pending"
    assert 0 < jobs.r.ttl(jobs.key(jid)) <= 600
    assert jobs.start(jid) == "running"
    assert jobs.start(jid) == "running"  # idempotent
    jobs.report(jid, "density", 0.5, "radii")
    p1 = jobs.get(jid).progress
    assert math.isclose(p1, overall_progress("density", 0.5))
    jobs.report(jid, "density", 0.2, "late message")  # out of order: progress stays
    assert jobs.get(jid).progress == p1 and jobs.get(jid).stages["density"].progress == 0.5
    jobs.stage_done(jid, "density", cached=True, seconds=0.01)
    rec = jobs.get(jid)
    assert rec.stages["density"].cached is True and rec.stages["density"].status == "succeeded"
    assert math.isclose(rec.progress, overall_progress("density", 1.0))
    assert jobs.finish(jid)
    rec = jobs.get(jid)
    assert rec.status == "succeeded" and rec.progress == 1.0 and rec.finished_at >= rec.started_at


def test_terminal_states_do_not_change(jobs):
    jid = new_job_id()
    jobs.create(jid, "c" * 64, "{}", KEYS)
    assert jobs.cancel(jid)
    assert not jobs.start(jid) == "running"
    assert not jobs.finish(jid)
    assert not jobs.fail(jid, {"code": "x", "detail": "y"})
    assert jobs.report(jid, "eigensolve", 0.9, "x") == "cancelled"
    rec = jobs.get(jid)
    assert rec.status == "cancelled" and rec.progress == 0 and rec.error is None


def test_failure_keeps_the_reason(jobs):
    jid = new_job_id()
    jobs.create(jid, "c" * 64, "{}", KEYS)
    jobs.start(jid)
    assert jobs.fail(jid, {"code": "degenerate_input", "detail": "coplanar", "stage": "density"}, "density")
    rec = jobs.get(jid)
    assert rec.status == "failed" and rec.error["code"] == "degenerate_input"
    assert rec.stages["density"].status == "failed"
