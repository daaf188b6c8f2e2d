"""Faults injected into real processes (issue 7, "must have" 3).

* a worker's pool process SIGKILLed in the middle of an eigensolve: the message is handed back
  at once, the stage runs again and the job completes;
* the whole worker (main process and pool) SIGKILLed mid-eigensolve: the message is restored
  after the visibility timeout and a second worker completes the job;
* a stage killed every time it runs: the job fails with ``too_many_attempts`` after a bounded
  number of starts;
* a worker warm-shut-down (SIGTERM) mid-task: it stops within its shutdown timeout, the message
  is back on the queue, and another worker completes the job;
* Redis (a redis-server of its own on another port, append-only file) stopped and started
  again while jobs are queued and running: the API answers 503 with Retry-After meanwhile,
  recovers by itself, and every job ends succeeded (or failed with a reason);
* a process killed while writing an artifact: the half-written artifact is never read as valid
  (invisible; the garbage collection removes it), and a torn file in a finished artifact is
  detected by its checksum, set aside, and recomputed by the next job.

Small clouds and coarse grids; time limits, visibility timeout and lock TTL shortened through
the environment so that each fault resolves in seconds.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/worker/conftest.py)
from service.api import Services, enqueue, ingest_cloud
from service.gc import queued_task_ids
from service.jobs import redis_client
from service.settings import Settings
from service.store import ArtifactNotFound, ArtifactStore
from volseg.params import Spec

#: Short limits: a dead worker's message comes back within ~35 s, its lock frees within 3 s.
FAST = {
    "VOLSEG_LOCK_TIMEOUT": "3",
    "VOLSEG_LOCK_POLL_INTERVAL": "0.2",
    "VOLSEG_DENSITY_SOFT_TIME_LIMIT": "15",
    "VOLSEG_DENSITY_TIME_LIMIT": "20",
    "VOLSEG_EIGENSOLVE_SOFT_TIME_LIMIT": "60",
    "VOLSEG_EIGENSOLVE_TIME_LIMIT": "70",
    "VOLSEG_SEGMENTATION_SOFT_TIME_LIMIT": "15",
    "VOLSEG_SEGMENTATION_TIME_LIMIT": "20",
    "VOLSEG_VISIBILITY_TIMEOUT": "75",
    "VOLSEG_GC_INTERVAL": "0",
}
#: An eigensolve of a few seconds on a 2000-point dumbbell (5,500 nodes in Ω).
SLOW_SPEC = {"grid": {"spacing_factor": 0.85}, "eigen": {"k": 6}, "segmentation": {"modes": [1]}}


_services = live.services_for


def _wait(svc: Services, job_id: str, until, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rec = svc.jobs.get(job_id)
        if rec is not None and until(rec):
            return rec
        time.sleep(0.05)
    raise AssertionError(f"job {job_id}: not {what} after {timeout} s: {svc.jobs.get(job_id)}")


def _computing(stage: str):
    return lambda rec: rec.terminal or (
        rec.stages[stage].status == "running" and rec.stages[stage].message not in (None, "starting")
    )


def _stage_pid(svc: Services, job_id: str, stage: str) -> int:
    node = svc.redis.hget(svc.jobs.key(job_id), f"{stage}.worker")
    assert node, "the stage did not record its process"
    return int(node.rsplit(":", 1)[1])


def _attempts(svc: Services, job_id: str, stage: str) -> int:
    return int(svc.redis.hget(svc.jobs.key(job_id), f"{stage}.attempts") or 0)


def _submit(svc: Services, seed: int, spec: dict = SLOW_SPEC, n: int = 2000):
    data, _ = live.dumbbell_ply(n, seed=seed)
    cid = ingest_cloud(svc, data, None, f"fault-{seed}.ply")["id"]
    return enqueue(svc, cid, Spec.model_validate(spec))


def test_pool_process_killed_mid_eigensolve_is_redelivered_and_completes(tmp_path, broker_url):
    w = live.LiveWorker(tmp_path / "w", broker_url, concurrency=1, **FAST).start()
    try:
        svc = _services(w.env)
        rec = _submit(svc, seed=501)
        rec = _wait(svc, rec.id, _computing("eigensolve"), 120, "computing its eigensolve")
        assert not rec.terminal, rec
        pid = _stage_pid(svc, rec.id, "eigensolve")
        main = psutil.Process(w.proc.pid)
        assert pid in {p.pid for p in main.children(recursive=True)}, "the stage runs in a pool process"
        time.sleep(0.5)
        os.kill(pid, signal.SIGKILL)  # the kernel's OOM killer would do the same
        rec = _wait(svc, rec.id, lambda r: r.terminal, 180, "finished")
        assert rec.status == "succeeded", rec
        assert _attempts(svc, rec.id, "eigensolve") == 2  # killed once, redelivered once
        assert rec.stages["eigensolve"].cached is False
        assert _stage_pid(svc, rec.id, "eigensolve") != pid
        assert main.is_running() and svc.celery.control.ping(timeout=2), "the worker itself survived"
        assert not list(svc.redis.scan_iter(match=f"{svc.settings.key_prefix}:lock:*"))
        assert svc.store.exists("eigen", rec.keys["eigen"])
        print(f"pool process {pid} killed mid-eigensolve: redelivered at once, succeeded on the 2nd start")
    finally:
        assert w.stop() == 0, w.log_tail()


#: For the whole-worker kill: a visibility timeout of 30 s (above every hard limit, as required).
QUICK_REDELIVERY = dict(
    FAST,
    VOLSEG_EIGENSOLVE_SOFT_TIME_LIMIT="20",
    VOLSEG_EIGENSOLVE_TIME_LIMIT="25",
    VOLSEG_VISIBILITY_TIMEOUT="30",
)


def test_whole_worker_killed_mid_eigensolve_another_worker_completes(tmp_path, broker_url):
    a = live.LiveWorker(tmp_path / "a", broker_url, concurrency=1, **QUICK_REDELIVERY).start()
    shared = {k: a.env[k] for k in ("VOLSEG_KEY_PREFIX", "VOLSEG_STORE")}
    b = None
    try:
        svc = _services(a.env)
        rec = _submit(svc, seed=502)
        rec = _wait(svc, rec.id, _computing("eigensolve"), 120, "computing its eigensolve")
        eig_task = rec.tasks[1]
        t_kill = time.monotonic()
        os.killpg(a.proc.pid, signal.SIGKILL)  # main process and pool at once: nobody acknowledges
        a.proc.wait(10)
        assert eig_task in queued_task_ids(svc.redis, svc.settings.key_prefix), "the delivery is still unacked"
        b = live.LiveWorker(tmp_path / "b", broker_url, concurrency=1, **QUICK_REDELIVERY, **shared).start()
        rec = _wait(svc, rec.id, lambda r: r.terminal, 240, "finished")
        waited = time.monotonic() - t_kill
        assert rec.status == "succeeded", rec
        assert _attempts(svc, rec.id, "eigensolve") == 2
        assert waited >= 25, f"redelivered after {waited:.0f} s, before the visibility timeout"
        print(f"whole worker killed: redelivered and finished {waited:.0f} s later (visibility timeout 30 s)")
    finally:
        a.stop()
        if b is not None:
            assert b.stop() == 0, b.log_tail()


def test_a_stage_that_keeps_crashing_fails_after_bounded_attempts(tmp_path, broker_url):
    w = live.LiveWorker(tmp_path / "w", broker_url, concurrency=1, VOLSEG_STAGE_RETRIES="1", **FAST).start()
    try:
        svc = _services(w.env)
        # the finer grid keeps each eigensolve attempt running for seconds, so that the kill always
        # lands before the attempt could finish between two polls.  An attempt counts as computing
        # for as long as it runs past "starting": its progress reports ("assembly", "eigensolve",
        # "factorised") replace the message "computing" within milliseconds, and waiting for that one
        # word let a loaded machine miss a whole attempt, which then finished the job
        rec = _submit(svc, seed=503, spec=dict(SLOW_SPEC, grid={"spacing_factor": 0.7}))
        kills = 0
        deadline = time.monotonic() + 240
        computing = _computing("eigensolve")
        while time.monotonic() < deadline:
            rec = svc.jobs.get(rec.id)
            if rec.terminal:
                break
            if computing(rec):
                pid = _stage_pid(svc, rec.id, "eigensolve")
                try:
                    os.kill(pid, signal.SIGKILL)
                    kills += 1
                except ProcessLookupError:
                    pass
                while _stage_pid(svc, rec.id, "eigensolve") == pid and not svc.jobs.get(rec.id).terminal:
                    time.sleep(0.05)
            time.sleep(0.05)
        assert rec.terminal, rec
        assert rec.status == "failed" and rec.error["code"] == "too_many_attempts", rec.error
        assert rec.error["stage"] == "eigensolve" and "3 times" in rec.error["detail"], rec.error
        assert kills == 3, kills  # VOLSEG_STAGE_RETRIES + 2 starts, the last one refused
        assert svc.celery.control.ping(timeout=2), "the worker died"
    finally:
        assert w.stop() == 0, w.log_tail()


def test_warm_shutdown_mid_task_requeues_it(tmp_path, broker_url):
    # the eigensolve must outlast the soft-shutdown window: with spacing factor 0.7 and a 2 s window
    # it once finished 1.998 s after "computing", inside the window, and the task was not requeued;
    # a finer grid (about 1.6× the unknowns) and a 1 s window leave seconds of margin
    env = dict(FAST, VOLSEG_WORKER_SHUTDOWN_TIMEOUT="1")
    a = live.LiveWorker(tmp_path / "a", broker_url, concurrency=1, **env).start()
    shared = {k: a.env[k] for k in ("VOLSEG_KEY_PREFIX", "VOLSEG_STORE")}
    b = None
    try:
        svc = _services(a.env)
        rec = _submit(svc, seed=504, spec=dict(SLOW_SPEC, grid={"spacing_factor": 0.6}))
        rec = _wait(svc, rec.id, _computing("eigensolve"), 120, "computing its eigensolve")
        t0 = time.monotonic()
        a.proc.send_signal(signal.SIGTERM)  # what `docker stop` / Compose sends
        rc = a.proc.wait(30)
        stopped = time.monotonic() - t0
        assert rc == 0, a.log_tail()
        assert stopped < 15, f"the worker took {stopped:.1f} s to stop"
        rec = svc.jobs.get(rec.id)
        assert not rec.terminal and rec.stages["eigensolve"].status != "succeeded", rec
        assert rec.tasks[1] in queued_task_ids(svc.redis, svc.settings.key_prefix), "the message was not requeued"
        assert "Soft Shutdown" in a.log_tail(20000) or "soft shutdown" in a.log_tail(20000).lower()
        b = live.LiveWorker(tmp_path / "b", broker_url, concurrency=1, **env, **shared).start()
        t1 = time.monotonic()
        rec = _wait(svc, rec.id, lambda r: r.terminal, 180, "finished")
        assert rec.status == "succeeded", rec
        assert time.monotonic() - t1 < 60, "picked up at once, not after the visibility timeout"
        assert _attempts(svc, rec.id, "eigensolve") == 2
        print(f"warm shutdown: worker stopped in {stopped:.1f} s; the job finished on another worker")
    finally:
        a.stop()
        if b is not None:
            assert b.stop() == 0, b.log_tail()


# --------------------------------------------------------------------------- Redis restarted


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisServer:
    """A redis-server of our own on a free loopback port, with an append-only file in ``dir``."""

    def __init__(self, directory: Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.proc: subprocess.Popen | None = None
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> "RedisServer":
        exe = shutil.which("redis-server")
        if exe is None:
            from service.embedded import redis_server_binary

            exe = redis_server_binary()
        self.proc = subprocess.Popen(
            [exe, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.dir), "--appendonly", "yes",
             "--appendfsync", "always", "--save", "", "--maxmemory-policy", "noeviction",
             "--logfile", str(self.dir / "redis.log")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            try:
                if redis_client(self.url).ping():
                    return self
            except Exception:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()  # SHUTDOWN: the append-only file is flushed
            self.proc.wait(15)
        self.proc = None


def test_redis_restarted_while_jobs_are_queued_and_running(tmp_path):
    rs = RedisServer(tmp_path / "redis").start()
    env = dict(FAST, VOLSEG_REDIS_OUTAGE_WAIT="90", VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT="0")
    svc_proc = live.LiveService(tmp_path / "svc", redis_url=rs.url, **env)
    try:
        svc_proc.start()
        c = svc_proc.client(timeout=20)
        # the clouds first, then the jobs one after the other: on a loaded machine the uploads took
        # long enough for the first job to finish before the third was queued
        cids = [c.post("/v1/clouds", files={"file": (f"r{seed}.ply", live.dumbbell_ply(2000, seed=seed)[0])}).json()["id"]
                for seed in (601, 602, 603)]
        ids = []
        for cid, spec in zip(cids, (SLOW_SPEC, live.SMALL_SPEC, live.SMALL_SPEC)):
            r = c.post("/v1/jobs", json={"cloud_id": cid, "spec": spec})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the first job in its eigensolve, the others queued
            j = c.get(f"/v1/jobs/{ids[0]}").json()
            if j["stages"]["eigensolve"]["status"] == "running" or j["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.1)
        assert j["stages"]["eigensolve"]["status"] == "running", j
        assert c.get(f"/v1/jobs/{ids[2]}").json()["status"] == "queued"

        rs.stop()  # ------------------------------------------------------------ Redis gone
        t_down = time.monotonic()
        down = c.get(f"/v1/jobs/{ids[1]}")
        answered_in = time.monotonic() - t_down
        assert down.status_code == 503, down.text
        assert down.headers["content-type"] == "application/problem+json"
        assert down.json()["code"] == "broker_unavailable" and int(down.headers["retry-after"]) > 0
        assert answered_in < 10, f"the 503 took {answered_in:.1f} s"
        sub = c.post("/v1/jobs", json={"cloud_id": cids[1], "spec": dict(live.SMALL_SPEC, eigen={"k": 5})})
        assert sub.status_code == 503 and sub.json()["code"] == "broker_unavailable", sub.text
        assert "retry-after" in sub.headers
        assert c.get("/healthz").status_code == 200
        ready = c.get("/readyz")
        assert ready.status_code == 503 and "retry-after" in ready.headers
        time.sleep(max(0.0, 5 - (time.monotonic() - t_down)))
        answered_down = time.monotonic() - t_down

        rs.start()  # ----------------------------------------------------------- Redis back (same port, same AOF)
        t_up = time.monotonic()
        while True:
            r = c.get(f"/v1/jobs/{ids[1]}")
            if r.status_code == 200:
                break
            assert r.status_code == 503, r.text
            assert time.monotonic() - t_up < 30, "the API did not recover by itself"
            time.sleep(0.2)
        recovered = time.monotonic() - t_up

        finals = [live.wait_job(c, jid, timeout=240)[0] for jid in ids]
        for job in finals:
            assert job["status"] in ("succeeded", "failed"), job
            if job["status"] == "failed":
                assert job["error"]["code"] and job["error"]["detail"], job
        assert [j["status"] for j in finals] == ["succeeded"] * 3, [(j["status"], j["error"]) for j in finals]
        deadline = time.monotonic() + 60
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "the worker did not come back"
            time.sleep(0.5)
        r = c.post("/v1/jobs", json={"cloud_id": finals[1]["cloud_id"], "spec": dict(live.SMALL_SPEC, eigen={"k": 7})})
        assert r.status_code == 202, r.text
        assert live.wait_job(c, r.json()["id"], timeout=120)[0]["status"] == "succeeded"
        print(f"Redis down {answered_down:.1f} s (503 + Retry-After throughout, the first in {answered_in:.2f} s); "
              f"API answering 200 again {recovered:.2f} s after Redis came back; 3/3 jobs succeeded")
    finally:
        svc_proc.stop()
        rs.stop()


# --------------------------------------------------------------------------- half-written artifacts


_DYING_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from pathlib import Path
    from service.store import ArtifactStore

    root, key, marker = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    real_save = np.save
    calls = {"n": 0}

    def slow_save(fh, arr, allow_pickle=False):
        calls["n"] += 1
        if calls["n"] == 2:  # the second array: write half of it, then hang until killed
            data = np.ascontiguousarray(arr).tobytes()
            fh.write(b"\\x93NUMPY" + data[: len(data) // 2])
            fh.flush()
            marker.write_text("half")
            time.sleep(120)
        return real_save(fh, arr, allow_pickle=allow_pickle)

    np.save = slow_save
    ArtifactStore(root).put("grid", key, {"a": np.ones(1000), "phi": np.ones((64, 64, 64))}, {"b": 1.0})
    """
)


def test_a_process_killed_during_a_write_leaves_nothing_readable(tmp_path):
    from service.gc import collect

    store = ArtifactStore(tmp_path / "store")
    key = "c" * 64
    marker = tmp_path / "marker"
    proc = subprocess.Popen(
        [sys.executable, "-c", _DYING_WRITER, str(store.root), key, str(marker)],
        cwd=live.REPO,
        env=dict(os.environ, PYTHONPATH=str(live.REPO)),
    )
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the writer did not get half-way"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not store.exists("grid", key)
    with pytest.raises(ArtifactNotFound):
        store.get("grid", key)
    assert store.keys("grid") == []
    stray = list((store.root / "tmp").iterdir())
    assert len(stray) == 1 and (stray[0] / "phi.npy").exists(), stray  # the half file is only in tmp/
    s = Settings(store=store.root, tmp_retention=60)

    class NoJobs:  # the collection with an empty Redis: only the store matters here
        def iter_ids(self):
            return iter(())

        def artifact_last_used(self, kind, key):
            return None

        def index_keys(self, kind):
            return iter(())

        def exist(self, job_ids):
            return [False for _ in job_ids]

    report = collect(store, NoJobs(), None, s, now=time.time() + 3600)
    assert report.tmp_removed == 1 and report.bytes_freed > 0
    assert list((store.root / "tmp").iterdir()) == []


def test_a_torn_artifact_is_detected_set_aside_and_recomputed(worker, services):
    """A file of a finished artifact damaged behind the store's back (a crash without fsync, a bad disk)."""
    rec = _submit(services, seed=505, spec=live.SMALL_SPEC, n=1500)
    rec = _wait(services, rec.id, lambda r: r.terminal, 180, "finished")
    assert rec.status == "succeeded", rec
    path = services.store.path("eigen", rec.keys["eigen"]) / "node_values.npy"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # torn: half the file
    from service.store import CorruptArtifact

    with pytest.raises(CorruptArtifact):
        services.store.get("eigen", rec.keys["eigen"])
    # a job that needs it: the segmentation reads the eigen artifact, finds it corrupt, sets it aside
    spec = dict(live.SMALL_SPEC, segmentation={"modes": [1], "mu": 11.0})
    again = enqueue(services, rec.cloud_id, Spec.model_validate(spec))
    again = _wait(services, again.id, lambda r: r.terminal, 180, "finished")
    assert again.status == "failed" and again.error["code"] == "corrupt_artifact", again.error
    assert "submit the job again" in again.error["detail"]
    assert not services.store.exists("eigen", rec.keys["eigen"])
    assert list((services.store.root / "corrupt").iterdir())
    third = enqueue(services, rec.cloud_id, Spec.model_validate(spec))
    third = _wait(services, third.id, lambda r: r.terminal, 180, "finished")
    assert third.status == "succeeded" and third.stages["eigensolve"].cached is False, third
    assert np.asarray(services.store.get("eigen", rec.keys["eigen"]).arrays["node_values"]).size > 0


def test_the_api_never_serves_a_torn_result(tmp_path, broker_url):
    """Over HTTP: a result whose file is torn is a 409 ("submit again"), never wrong bytes."""
    svc = live.LiveService(tmp_path, redis_url=live.external_redis_url()).start()
    try:
        with svc.client() as c:
            data, _ = live.dumbbell_ply(1500, seed=506)
            cid = c.post("/v1/clouds", files={"file": ("t.ply", data)}).json()["id"]
            job, _ = live.wait_job(c, c.post("/v1/jobs", json={"cloud_id": cid, "spec": live.SMALL_SPEC}).json()["id"])
            assert job["status"] == "succeeded"
            labels = next(svc.store.glob("segmentation/*/*/labels.npy"))
            labels.write_bytes(labels.read_bytes()[:-8])
            r = c.get(f"/v1/jobs/{job['id']}/labels")
            assert r.status_code == 409 and r.json()["code"] == "result_gone", r.text
            assert "submit the job again" in r.json()["detail"]
            assert any((svc.store / "corrupt").iterdir())
            assert httpx.get(f"{svc.url}/healthz").status_code == 200
    finally:
        svc.stop()
