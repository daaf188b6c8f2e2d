"""One Celery task per stage; a job is the chain density → eigensolve → segmentation.

Tasks take keys and small JSON parameter dicts, never arrays: their inputs and
outputs live in the artifact store (:mod:`service.store`) under content keys

* grid key = H(cloud id, density params, grid params)  → density artifact
* eigen key = H(grid key, eigen params)                → eigen artifact
* segmentation key = H(eigen key, segmentation params) → segmentation artifact

A stage whose artifact exists is skipped and reported ``cached``.  Otherwise the task
takes a Redis lock named after the artifact (with a time-out, renewed while it
computes), so two jobs needing the same missing stage compute it once: the other
waits, sees the artifact appear, and reports it ``cached``.  Progress from inside the
stage (the pipeline's ``progress`` callback) goes into the job record, which is also
how a running job notices that it was cancelled.

Failures: bad input or a limit (:class:`volseg.errors.VolsegError`) fails the job
with that reason and is never retried; a soft time limit fails it with the limit; a
transient Redis or filesystem error is retried (the stages are deterministic and
their outputs content-addressed, so running one twice is harmless); a hard time
limit or any other error fails the job (``on_failure`` runs in the worker's main
process even when the child was killed).

Crashes and restarts (docs/hardening.md):

* a pool process killed mid-stage (SIGKILL, OOM) has its message put back at once
  (``task_reject_on_worker_lost``); a whole worker killed, after the visibility timeout; the
  redelivered stage waits for the dead one's lock to expire and computes again.  A stage
  started more than ``VOLSEG_STAGE_RETRIES + 1`` times fails the job (``too_many_attempts``);
* a redelivered stage whose job record already says it succeeded does not compute again:
  it only lets the chain go on (a duplicate after a lost acknowledgement is harmless);
* while Redis is unreachable a running stage keeps computing: progress reports are
  skipped, and the record writes at its boundaries are retried for up to
  ``VOLSEG_REDIS_OUTAGE_WAIT`` seconds;
* a computing or waiting stage writes a heartbeat into its job record every few seconds,
  which is how the garbage collection (:mod:`service.gc`) tells a live job from a lost one.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass

import redis
from celery import Task
from celery.exceptions import Ignore, SoftTimeLimitExceeded, TimeLimitExceeded
from celery.signals import worker_process_init, worker_ready, worker_shutdown

from service.jobs import JobStore, redis_client
from service.settings import get_settings
from service.store import ArtifactStore, CorruptArtifact
from volseg import params as P
from volseg.errors import LimitExceeded, VolsegError

from .celery_app import TASK_NAMES, app

log = logging.getLogger(__name__)
S = get_settings()

#: Artifact kind each stage writes.
STAGE_KIND = {"density": "grid", "eigensolve": "eigen", "segmentation": "segmentation"}
#: Errors worth another attempt: the infrastructure, not the input.
TRANSIENT = (redis.ConnectionError, redis.TimeoutError, OSError)
#: Redis being unreachable (what a record write waits out).
REDIS_DOWN = (redis.ConnectionError, redis.TimeoutError)
#: Seconds between heartbeats of a computing or waiting stage.
HEARTBEAT_EVERY = 5.0


class JobCancelled(Exception):
    """The job was cancelled (or deleted) while this stage ran."""


class StageInputMissing(Exception):
    """An artifact a stage needs is not in the store (deleted, or a stray message)."""


class StageWaitTimeout(Exception):
    """Waited too long for another job's computation of the same stage."""


# --------------------------------------------------------------------------- per-process resources


@dataclass
class _Resources:
    pid: int
    redis: redis.Redis
    jobs: JobStore
    store: ArtifactStore


_res: _Resources | None = None


def resources() -> _Resources:
    """Redis clients and the store of this process (re-made after a fork)."""
    global _res
    if _res is None or _res.pid != os.getpid():
        url = app.conf.broker_url
        r = redis_client(url)
        _res = _Resources(os.getpid(), r, JobStore(r, S.key_prefix, S.job_ttl), ArtifactStore(S.store_path))
    return _res


@worker_process_init.connect
def _fresh_connections(**_):
    global _res
    _res = None
    if S.worker_nice:
        try:  # keep an API on the same machine responsive while stages compute
            os.nice(S.worker_nice)
        except OSError:  # pragma: no cover
            pass


def durable(fn, what: str = "a job-record write"):
    """Call ``fn``; while Redis is unreachable, retry for up to ``VOLSEG_REDIS_OUTAGE_WAIT`` seconds."""
    deadline = time.monotonic() + S.redis_outage_wait
    delay = 0.2
    while True:
        try:
            return fn()
        except REDIS_DOWN as exc:
            if time.monotonic() + delay > deadline:
                raise
            log.warning("Redis unreachable during %s (%s); retrying in %.1f s", what, exc, delay)
            time.sleep(delay)
            delay = min(delay * 2, 5.0)


def _node() -> str:
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


# --------------------------------------------------------------------------- the lock


class StageLock:
    """A Redis lock on one artifact, renewed by a thread while held."""

    def __init__(self, r: redis.Redis, kind: str, key: str, beat=None):
        self.lock = r.lock(f"{S.key_prefix}:lock:{kind}:{key}", timeout=S.lock_timeout, thread_local=False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._beat = beat

    def acquire(self, wait: float) -> bool:
        ok = self.lock.acquire(blocking=True, blocking_timeout=wait)
        if ok:
            self._thread = threading.Thread(target=self._renew, name="volseg-lock-renew", daemon=True)
            self._thread.start()
        return ok

    def _renew(self) -> None:
        """Renew the lock every third of its TTL, and beat the job's heartbeat meanwhile."""
        period = min(S.lock_timeout / 3, HEARTBEAT_EVERY)
        last_renew = time.monotonic()
        held = True
        while not self._stop.wait(period):
            if self._beat is not None:
                try:
                    self._beat()
                except Exception:  # Redis down: the next beat will do
                    pass
            if held and time.monotonic() - last_renew >= S.lock_timeout / 3 - 1e-3:
                try:
                    self.lock.reacquire()
                    last_renew = time.monotonic()
                except Exception as exc:  # lost the lock (expired): the other side will compute too
                    log.warning("could not renew %s: %s", self.lock.name, exc)
                    held = False

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        try:
            self.lock.release()
        except Exception:  # expired or never held
            pass


# --------------------------------------------------------------------------- the stage runner


class StageTask(Task):
    """Base of the three stage tasks: marks the job failed when Celery gives up on it."""

    acks_late = True
    reject_on_worker_lost = True
    stage = ""

    def on_failure(self, exc, task_id, args, kwargs, einfo):  # runs in the main process on hard timeouts
        job_id = args[0] if args else kwargs.get("job_id")
        if not job_id:
            return
        if isinstance(exc, TimeLimitExceeded):
            error = {
                "code": "time_limit",
                "detail": f"the {self.stage} stage exceeded its hard time limit of {S.time_limit(self.stage):g} s",
            }
        else:
            error = {"code": "internal_error", "detail": f"{type(exc).__name__}: {exc}"}
        error["stage"] = self.stage
        try:
            resources().jobs.fail(job_id, error, self.stage)
        except Exception:  # pragma: no cover - Redis gone: nothing more we can do
            log.exception("could not record the failure of job %s", job_id)


def _progress_reporter(jobs: JobStore, job_id: str, stage: str):
    """The pipeline's progress callback: writes to the job record, at most ~10 times a second.

    While Redis is unreachable the reports are skipped (the computation goes on).
    """
    last = [0.0]

    def progress(fraction: float, message: str = "") -> None:
        now = time.monotonic()
        if fraction < 1.0 and now - last[0] < 0.1:
            return
        last[0] = now
        try:
            status = jobs.report(job_id, stage, float(fraction), str(message))
        except REDIS_DOWN as exc:
            log.warning("job %s %s: progress not recorded, Redis unreachable (%s)", job_id, stage, exc)
            return
        if status not in ("queued", "running"):
            raise JobCancelled(job_id)

    return progress


def run_stage(task: StageTask, job_id: str, key: str, compute) -> None:
    """Skip, wait for, or compute one stage of a job, keeping the job record up to date."""
    stage, kind = task.stage, STAGE_KIND[task.stage]
    res = resources()
    jobs, store = res.jobs, res.store
    status = durable(lambda: jobs.start(job_id))
    if status != "running":  # deleted, cancelled or already failed: drop the rest of the chain
        log.info("job %s is %s; %s skipped", job_id, status or "gone", stage)
        raise Ignore()
    if durable(lambda: res.redis.hget(jobs.key(job_id), f"{stage}.status")) == "succeeded" and store.exists(kind, key):
        # a redelivered duplicate (its first run's acknowledgement was lost): let the chain go on
        log.info("job %s: %s already succeeded; passing on", job_id, stage)
        return
    attempts = durable(lambda: res.redis.hincrby(jobs.key(job_id), f"{stage}.attempts", 1))
    if attempts > S.stage_retries + 2:
        durable(
            lambda: jobs.fail(
                job_id,
                {
                    "code": "too_many_attempts",
                    "stage": stage,
                    "detail": f"the {stage} stage was started {attempts - 1} times without finishing "
                    "(did a worker crash or run out of memory?)",
                },
                stage,
            )
        )
        raise Ignore()
    t0 = time.perf_counter()
    if store.exists(kind, key):
        durable(lambda: jobs.stage_done(job_id, stage, cached=True, seconds=time.perf_counter() - t0))
        return
    durable(lambda: jobs.stage(job_id, stage, status="running", cached=False, message="starting", worker=_node()))
    lock = StageLock(res.redis, kind, key, beat=lambda: jobs.heartbeat(job_id))

    def _done_by_another():
        durable(lambda: jobs.stage_done(job_id, stage, cached=True, seconds=time.perf_counter() - t0,
                                        message="computed by another job at the same time"))

    waiting = False
    deadline = time.monotonic() + S.time_limit(stage) + S.lock_timeout
    last_beat = 0.0
    try:
        while not lock.acquire(wait=S.lock_poll_interval):
            if store.exists(kind, key):
                _done_by_another()
                return
            if not waiting:
                waiting = True
                jobs.stage(job_id, stage, status="waiting", message="another job is computing this stage")
            if time.monotonic() - last_beat > HEARTBEAT_EVERY:
                jobs.heartbeat(job_id)
                last_beat = time.monotonic()
            if jobs.status(job_id) not in ("queued", "running"):
                raise JobCancelled(job_id)
            if time.monotonic() > deadline:
                raise StageWaitTimeout(f"waited longer than {S.time_limit(stage):g} s for another job's {stage}")
        if store.exists(kind, key):  # finished between our check and the lock
            _done_by_another()
            return
        jobs.stage(job_id, stage, status="running", message="computing")
        jobs.heartbeat(job_id)
        arrays, meta = compute(_progress_reporter(jobs, job_id, stage))
        store.put(kind, key, arrays, meta)
    finally:
        lock.release()
    durable(lambda: jobs.stage_done(job_id, stage, cached=False, seconds=time.perf_counter() - t0))


def _fail(res: _Resources, job_id: str, error: dict, stage: str) -> None:
    """Mark the job failed with ``error`` (waiting out a Redis outage)."""
    durable(lambda: res.jobs.fail(job_id, error, stage), "recording a failure")


def stage_body(task: StageTask, job_id: str, key: str, compute, last: bool = False) -> None:
    """run_stage with the failure policy of the module docstring."""
    stage = task.stage
    res = resources()
    try:
        run_stage(task, job_id, key, compute)
    except Ignore:
        raise
    except JobCancelled:
        durable(lambda: res.jobs.stage(job_id, stage, status="cancelled", message="cancelled"))
        raise Ignore()
    except VolsegError as exc:
        err = exc.to_dict()
        err["stage"] = stage
        _fail(res, job_id, err, stage)
        raise Ignore()
    except SoftTimeLimitExceeded:
        _fail(
            res,
            job_id,
            {
                "code": "time_limit",
                "stage": stage,
                "detail": f"the {stage} stage exceeded its time limit of {S.soft_time_limit(stage):g} s",
            },
            stage,
        )
        raise Ignore()
    except CorruptArtifact as exc:
        _fail(
            res,
            job_id,
            {
                "code": "corrupt_artifact",
                "stage": stage,
                "detail": f"{exc}; it was set aside, submit the job again to recompute it",
            },
            stage,
        )
        raise Ignore()
    except StageWaitTimeout as exc:
        _fail(res, job_id, {"code": "wait_timeout", "stage": stage, "detail": str(exc)}, stage)
        raise Ignore()
    except StageInputMissing as exc:
        _fail(res, job_id, {"code": "missing_input", "stage": stage, "detail": str(exc)}, stage)
        raise Ignore()
    except MemoryError:
        _fail(
            res,
            job_id,
            {
                "code": "out_of_memory",
                "stage": stage,
                "detail": f"the {stage} stage ran out of memory; try a coarser grid",
            },
            stage,
        )
        raise Ignore()
    except TRANSIENT as exc:
        if task.request.retries < S.stage_retries:
            log.warning("job %s %s: transient error %r, retrying", job_id, stage, exc)
            durable(lambda: res.redis.hincrby(res.jobs.key(job_id), f"{stage}.attempts", -1))
            raise task.retry(exc=exc, countdown=min(2**task.request.retries, 30))
        _fail(
            res,
            job_id,
            {
                "code": "transient_error",
                "stage": stage,
                "detail": f"{type(exc).__name__}: {exc} (after {S.stage_retries} retries)",
            },
            stage,
        )
        raise Ignore()
    except Exception as exc:
        _fail(res, job_id, {"code": "internal_error", "stage": stage, "detail": f"{type(exc).__name__}: {exc}"}, stage)
        raise
    if last:
        durable(lambda: res.jobs.finish(job_id))


def _load(kind: str, key: str, names: list[str] | None = None):
    store = resources().store
    try:
        return store.get(kind, key, names)
    except CorruptArtifact:
        store.quarantine(kind, key)
        raise
    except KeyError as exc:
        raise StageInputMissing(f"the {kind} artifact {key[:12]}… is missing from the store") from exc


def _check_exact_limits(dens, ep: P.EigenParams) -> None:
    """The up-front estimate's limits again, with the exact nodes in Ω, before anything is allocated."""
    from service.limits import exact_violations

    problems = exact_violations(dens.nodes_in_omega, ep, S)
    if problems:
        raise LimitExceeded("; ".join(problems) + " — use a coarser grid", where="grid")


def _check_key(expected: str, actual: str, what: str) -> None:
    if expected != actual:  # a message whose key does not match its parameters: refuse it
        raise VolsegError(f"{what} key does not match the parameters", code="bad_message")


# --------------------------------------------------------------------------- the tasks


def _limits(stage: str) -> dict:
    return {"soft_time_limit": S.soft_time_limit(stage), "time_limit": S.time_limit(stage)}


@app.task(name=TASK_NAMES["density"], bind=True, base=StageTask, stage="density", **_limits("density"))
def density(self, job_id: str, cloud_id: str, grid_key: str, density: dict, grid: dict) -> None:
    from volseg.pipeline import compute_density

    dp, gp = P.DensityParams.model_validate(density), P.GridParams.model_validate(grid)

    def compute(progress):
        _check_key(P.grid_key(cloud_id, dp, gp), grid_key, "grid")
        cloud = _load("clouds", cloud_id, ["points"])
        return compute_density(cloud.arrays["points"], dp, gp, progress).to_arrays()

    stage_body(self, job_id, grid_key, compute)


@app.task(name=TASK_NAMES["eigensolve"], bind=True, base=StageTask, stage="eigensolve", **_limits("eigensolve"))
def eigensolve(self, job_id: str, grid_key: str, eigen_key: str, eigen: dict) -> None:
    from volseg.pipeline import DensityResult, compute_eigen

    ep = P.EigenParams.model_validate(eigen)

    def compute(progress):
        _check_key(P.eigen_key(grid_key, ep), eigen_key, "eigen")
        d = _load("grid", grid_key)
        dens = DensityResult.from_arrays(d.arrays, d.meta)
        _check_exact_limits(dens, ep)
        return compute_eigen(dens, ep, progress).to_arrays()

    stage_body(self, job_id, eigen_key, compute)


@app.task(name=TASK_NAMES["segmentation"], bind=True, base=StageTask, stage="segmentation", **_limits("segmentation"))
def segmentation(self, job_id: str, grid_key: str, eigen_key: str, segmentation_key: str, segmentation: dict) -> None:
    from volseg.pipeline import DensityResult, EigenResult, compute_segmentation

    sp = P.SegmentationParams.model_validate(segmentation)

    def compute(progress):
        _check_key(P.segmentation_key(eigen_key, sp), segmentation_key, "segmentation")
        d = _load("grid", grid_key)
        e = _load("eigen", eigen_key)
        dens = DensityResult.from_arrays(d.arrays, d.meta)
        eig = EigenResult.from_arrays(e.arrays, e.meta)
        return compute_segmentation(dens, eig, sp, progress).to_arrays()

    stage_body(self, job_id, segmentation_key, compute, last=True)


# --------------------------------------------------------------------------- periodic garbage collection


_gc_stop = threading.Event()


def _gc_loop(interval: float) -> None:
    """Every ``interval`` seconds, under a Redis lock (one worker of the deployment at a time)."""
    from service.gc import collect

    first = True
    while not _gc_stop.wait(min(60.0, interval) if first else interval):
        first = False
        try:
            r = redis_client(app.conf.broker_url)
            lock = r.lock(f"{S.key_prefix}:lock:gc", timeout=max(60.0, interval), blocking=False)
            if not lock.acquire(blocking=False):
                continue
            try:
                report = collect(ArtifactStore(S.store_path), JobStore(r, S.key_prefix, S.job_ttl), r, S)
                log.warning("garbage collection: %s", report.summary())
            finally:
                try:
                    lock.release()
                except Exception:
                    pass
        except Exception as exc:  # Redis down, store unmounted: try again next time
            log.warning("garbage collection failed: %r", exc)


@worker_ready.connect
def _start_gc(**_):
    if S.gc_interval > 0:
        threading.Thread(target=_gc_loop, args=(float(S.gc_interval),), name="volseg-gc", daemon=True).start()


@worker_shutdown.connect
def _stop_gc(**_):
    _gc_stop.set()
