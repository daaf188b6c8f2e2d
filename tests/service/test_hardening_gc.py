"""Retention (issue 7, "must have" 6): ``volseg gc`` and the workers' periodic collection.

Artifacts no job record references expire ``VOLSEG_ARTIFACT_RETENTION`` after they were made or
last used; a cache entry a live (or retained) job references is never deleted; stray temporary
directories go after ``VOLSEG_TMP_RETENTION``; a live job whose message is in no queue and that
nobody works on is marked ``lost``.  The collection reports what it freed.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import time

import numpy as np
import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.gc import collect
from service.jobs import JobStore, new_job_id, redis_client
from service.settings import Settings
from service.store import ArtifactStore
from worker.celery_app import broker_url, make_celery

DAY = 24 * 3600


@pytest.fixture
def env(service, tmp_path):
    """A store of its own and a key prefix of its own on the session server's Redis."""
    prefix = f"volseg-test-gc-{secrets.token_hex(4)}"
    url = broker_url(Settings(redis_url=service.env.get("VOLSEG_REDIS_URL"),
                              embedded_dir=service.env["VOLSEG_EMBEDDED_DIR"]))
    s = Settings(redis_url=url, store=tmp_path / "store", key_prefix=prefix, artifact_retention=7 * DAY,
                 tmp_retention=3600, stale_job_after=600)
    r = redis_client(url)
    yield s, ArtifactStore(s.store_path), JobStore(r, prefix, s.job_ttl), r
    for k in r.scan_iter(match=prefix + ":*"):
        r.delete(k)


def _artifact(store, kind, n=1000):
    key = secrets.token_hex(32)
    store.put(kind, key, {"a": np.random.default_rng(0).random(n)}, {"n": n})
    return key


def _job(jobs, cloud, keys, status="queued", tasks=None, upload=""):
    jid = new_job_id()
    jobs.create(jid, cloud, "{}", keys, upload=upload)
    jobs.set_tasks(jid, tasks or ["t-" + secrets.token_hex(8) for _ in range(3)])
    if status == "running":
        jobs.start(jid)
    elif status == "succeeded":
        jobs.start(jid)
        jobs.finish(jid)
    return jid


def test_referenced_artifacts_are_never_deleted_and_unreferenced_ones_expire(env):
    s, store, jobs, r = env
    live_keys = {k: _artifact(store, k) for k in ("grid", "eigen", "segmentation")}
    live_cloud = _artifact(store, "clouds")
    done_cloud = _artifact(store, "clouds")
    done_keys = {k: _artifact(store, k) for k in ("grid", "eigen", "segmentation")}
    orphan = {k: _artifact(store, k, 5000) for k in ("clouds", "grid", "eigen")}
    used = _artifact(store, "clouds")
    # uploads: one a live job was submitted on, the current ones of two stored clouds, and one that
    # is neither (its client uploaded the cloud from another file since)
    uploads = {name: _artifact(store, "uploads") for name in ("job", "current", "of_orphan", "replaced")}
    jobs.set_cloud_upload(used, "", uploads["replaced"], time.time())
    jobs.set_cloud_upload(used, "", uploads["current"], time.time())
    jobs.set_cloud_upload(orphan["clouds"], "alice", uploads["of_orphan"], time.time())
    tid = "task-" + secrets.token_hex(8)  # the live job's density message waits in its queue (no worker here)
    make_celery(s).send_task("volseg.density", args=("x",), queue="density", task_id=tid)
    live_job = _job(jobs, live_cloud, live_keys, "running", tasks=[tid, "b", "c"], upload=uploads["job"])
    done_job = _job(jobs, done_cloud, done_keys, "succeeded")
    jobs.heartbeat(live_job)
    jobs.add_cloud_owner(orphan["clouds"], "alice")
    stray = store.root / "tmp" / "grid-0123456789abcdef-deadbeef"
    stray.mkdir()
    (stray / "phi.npy").write_bytes(b"\x93NUMPY" + bytes(10000))
    old = time.time() - 2 * 3600
    os.utime(stray, (old, old))

    # tomorrow: nothing has expired yet (retention 7 days), only the stray temporary directory
    rep = collect(store, jobs, r, s, now=time.time() + DAY)
    assert sum(rep.deleted.values()) == 0 and rep.kept_recent == 5 and rep.kept_referenced == 11, rep
    assert rep.jobs == 2 and rep.jobs_live == 1 and rep.jobs_lost == []
    assert rep.tmp_removed == 1 and not stray.exists()

    # in 8 days, the cloud last used by a job a week from now is still recent; the orphans go
    jobs.r.zadd(f"{s.key_prefix}:artifact-used", {f"clouds:{used}": time.time() + 5 * DAY})
    dry = collect(store, jobs, r, s, now=time.time() + 8 * DAY, dry_run=True)
    expired = [f"{k}/{v}" for k, v in orphan.items()] + [f"uploads/{uploads['replaced']}"]
    assert dry.dry_run and sorted(dry.deleted_keys) == sorted(expired)
    assert all(store.exists(k, v) for k, v in orphan.items()), "a dry run deletes nothing"
    rep = collect(store, jobs, r, s, now=time.time() + 8 * DAY)
    assert rep.deleted == {"clouds": 1, "grid": 1, "eigen": 1, "segmentation": 0, "uploads": 1}, rep.deleted
    assert rep.bytes_freed >= 3 * 5000 * 8 and "freed" in rep.summary()
    assert not any(store.exists(k, v) for k, v in orphan.items())
    assert not r.exists(f"{s.key_prefix}:cloud-owners:{orphan['clouds']}")
    assert not r.exists(f"{s.key_prefix}:cloud-uploads:{orphan['clouds']}")
    assert all(store.exists("uploads", uploads[n]) for n in ("job", "current", "of_orphan"))
    # the deleted cloud's upload is nobody's now: the next collection takes it
    again = collect(store, jobs, r, s, now=time.time() + 8 * DAY)
    assert again.deleted_keys == [f"uploads/{uploads['of_orphan']}"]
    for k, v in {**live_keys, **done_keys, "clouds": live_cloud}.items():
        assert store.exists(k, v), f"a referenced {k} artifact was deleted"
    assert store.exists("clouds", done_cloud) and store.exists("clouds", used)

    # a year later the live job's artifacts are still there; the finished one's go once its record expired
    jobs.delete(done_job)
    rep = collect(store, jobs, r, s, now=time.time() + 365 * DAY)
    assert all(store.exists(k, v) for k, v in {**live_keys, "clouds": live_cloud}.items())
    assert not store.exists("clouds", done_cloud) and not any(store.exists(k, v) for k, v in done_keys.items())
    assert jobs.get(live_job).status == "running"  # stale for a year, but its message is still queued


def test_a_job_whose_message_is_gone_is_marked_lost(env):
    s, store, jobs, r = env
    cloud = _artifact(store, "clouds")
    keys = {"grid": "0" * 64, "eigen": "1" * 64, "segmentation": "2" * 64}
    lost = _job(jobs, cloud, keys)  # a record whose message was never sent (or lost with Redis)
    app = make_celery(s)  # no worker consumes this prefix: the message stays in its queue
    tid = "task-" + secrets.token_hex(8)
    app.send_task("volseg.density", args=("x",), queue="density", task_id=tid)
    waiting = _job(jobs, cloud, keys, tasks=[tid, "b", "c"])
    busy = _job(jobs, cloud, keys, "running")
    fresh = _job(jobs, cloud, keys)
    now = time.time() + 3600  # an hour on: all four are stale by their timestamps...
    jobs.r.hset(jobs.key(busy), "heartbeat", repr(now - 5))  # ...but this one's stage beat 5 s ago
    jobs.r.hset(jobs.key(fresh), "created_at", repr(now - 60))
    rep = collect(store, jobs, r, s, now=now)
    assert rep.jobs_lost == [lost], rep.jobs_lost
    rec = jobs.get(lost)
    assert rec.status == "failed" and rec.error["code"] == "lost" and rec.error["stage"] == "density"
    assert "submit it again" in rec.error["detail"]
    assert jobs.get(waiting).status == "queued"  # its message is in the density queue
    assert jobs.get(busy).status == "running" and jobs.get(fresh).status == "queued"


def test_the_lists_lose_the_entries_of_expired_jobs_and_deleted_clouds(env):
    s, store, jobs, r = env
    kept_cloud, gone_cloud = _artifact(store, "clouds"), _artifact(store, "clouds")
    for c in (kept_cloud, gone_cloud):
        jobs.index_cloud(c, "alice")
    keys = {"grid": "0" * 64, "eigen": "1" * 64, "segmentation": "2" * 64}
    kept, expired = _job(jobs, kept_cloud, keys, "succeeded"), _job(jobs, kept_cloud, keys, "succeeded")
    r.delete(jobs.key(expired))  # what its TTL does; the index cannot know
    store.delete("clouds", gone_cloud)
    dry = collect(store, jobs, r, s, dry_run=True)
    assert dry.index_entries_dropped == 3, dry  # the expired job in one index, the cloud in two
    assert r.zscore(jobs.index_key("jobs", None), expired) is not None, "a dry run drops nothing"
    rep = collect(store, jobs, r, s)
    assert rep.index_entries_dropped == 3 and "3 stale list entries" in rep.summary()
    assert [i for i, _ in jobs.walk_index(jobs.index_key("jobs", None))] == [kept]
    for owner in (None, "alice"):
        assert [i for i, _ in jobs.walk_index(jobs.index_key("clouds", owner))] == [kept_cloud]
    assert collect(store, jobs, r, s).index_entries_dropped == 0


def test_volseg_gc_reports_what_it_would_free(service, first_job):
    """The command against the session server: referenced artifacts are never among the expired."""
    env = {k: v for k, v in service.env.items()}
    cmd = [sys.executable, "-m", "volseg.cli", "gc", "--json", "--dry-run", "--ahead", str(30 * DAY)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120, cwd=service.tmp)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["dry_run"] and rep["jobs"] >= 1 and rep["kept_referenced"] >= 4
    keys = first_job["job"]
    referenced = {f"clouds/{keys['cloud_id']}"}
    assert not referenced & set(rep["deleted_keys"])
    cmd = [sys.executable, "-m", "volseg.cli", "gc"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120, cwd=service.tmp)
    assert out.returncode == 0 and "freed" in out.stdout and "job records" in out.stdout, out


def test_the_workers_collect_periodically(tmp_path):
    svc = live.LiveService(tmp_path, redis_url=live.external_redis_url(), VOLSEG_GC_INTERVAL="1",
                           VOLSEG_ARTIFACT_RETENTION="4").start()
    try:
        with svc.client() as c:
            data, _ = live.dumbbell_ply(400, seed=81)
            orphan = c.post("/v1/clouds", files={"file": ("orphan.ply", data)}).json()["id"]
            data, _ = live.dumbbell_ply(1500, seed=82)
            r = c.post("/v1/jobs", files={"cloud": ("kept.ply", data)}, data={"spec": json.dumps(live.SMALL_SPEC)})
            assert r.status_code == 202, r.text
            job = live.wait_job(c, r.json()["id"])[0]
            assert job["status"] == "succeeded"
            deadline = time.monotonic() + 30
            while c.get(f"/v1/clouds/{orphan}").status_code == 200:
                assert time.monotonic() < deadline, "the unreferenced cloud was not collected"
                time.sleep(0.5)
            time.sleep(6)  # several more collections, the retention long past
            assert c.get(f"/v1/clouds/{job['cloud_id']}").status_code == 200, "a referenced cloud was deleted"
            assert c.get(f"/v1/jobs/{job['id']}/labels").status_code == 200
            assert "garbage collection:" in svc.log_tail(200000)
            assert c.delete(f"/v1/jobs/{job['id']}").status_code == 204  # no record references it any more
            deadline = time.monotonic() + 30
            while c.get(f"/v1/clouds/{job['cloud_id']}").status_code == 200:
                assert time.monotonic() < deadline, "the cloud of a deleted job was not collected"
                time.sleep(0.5)
    finally:
        svc.stop()
