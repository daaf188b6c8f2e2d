"""Job records in Redis: our own record of every job, independent of Celery's.

Celery calls an unknown task id "PENDING", so it cannot tell a queued job from one
that never existed; this record can (an unknown id is a 404).  A record is one Redis
hash ``<prefix>:job:<id>`` with flat fields:

* ``id``, ``cloud_id``, ``spec`` (canonical JSON), ``keys`` (JSON: the stage keys),
  ``tasks`` (JSON: Celery task ids, for revoking), ``filename``
* ``status``: ``queued`` → ``running`` → ``succeeded`` | ``failed`` | ``cancelled``
  (terminal states never change; enforced by a Lua script, atomically)
* ``progress``: 0–1 over the whole job, only ever increased (Lua ``max``)
* ``created_at``, ``started_at``, ``finished_at``, ``updated_at`` (Unix seconds)
* ``error``: JSON ``{code, detail, stage, where?}`` when failed
* per stage ``<stage>.status`` (``pending``, ``running``, ``waiting``, ``succeeded``,
  ``failed``, ``cancelled``), ``<stage>.cached``, ``<stage>.seconds``,
  ``<stage>.progress``, ``<stage>.message``
"""

from __future__ import annotations

import json
import re
import secrets
import time
from dataclasses import dataclass, field

import redis

from .settings import STAGES

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = ("succeeded", "failed", "cancelled")
STAGE_STATUSES = ("pending", "running", "waiting", "succeeded", "failed", "cancelled")
#: Share of the whole job's progress each stage stands for.
STAGE_WEIGHTS = {"density": 0.1, "eigensolve": 0.6, "segmentation": 0.3}
JOB_ID_RE = re.compile(r"^[A-Za-z0-9_-]{16,64}$")


def new_job_id() -> str:
    """An unguessable id: 144 random bits, URL-safe base64 (24 characters)."""
    return secrets.token_urlsafe(18)


def is_job_id(value: str) -> bool:
    return isinstance(value, str) and bool(JOB_ID_RE.fullmatch(value))


def overall_progress(stage: str, fraction: float) -> float:
    """Progress of the whole job when ``stage`` is ``fraction`` done."""
    before = 0.0
    for s in STAGES:
        if s == stage:
            return min(1.0, before + STAGE_WEIGHTS[s] * min(max(fraction, 0.0), 1.0))
        before += STAGE_WEIGHTS[s]
    raise ValueError(stage)


# KEYS[1] job; ARGV: now, ttl, new_status, n_from, from..., then field, value pairs.
# Returns {1, status} when changed, {0, status} when not (status = current), {-1} if missing.
_TRANSITION = """
if redis.call('EXISTS', KEYS[1]) == 0 then return {-1, ''} end
local cur = redis.call('HGET', KEYS[1], 'status')
local n = tonumber(ARGV[4])
local ok = false
for i = 1, n do if ARGV[4 + i] == cur then ok = true end end
if not ok then return {0, cur} end
redis.call('HSET', KEYS[1], 'status', ARGV[3], 'updated_at', ARGV[1])
for i = 5 + n, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
if ARGV[3] == 'succeeded' then redis.call('HSET', KEYS[1], 'progress', '1') end
redis.call('EXPIRE', KEYS[1], tonumber(ARGV[2]))
return {1, ARGV[3]}
"""

# KEYS[1] job; ARGV: now, stage, stage_fraction, overall, message.
# Progress only ever goes up; nothing is written once the job is terminal.
# Returns the job's status ('' if missing).
_REPORT = """
if redis.call('EXISTS', KEYS[1]) == 0 then return '' end
local cur = redis.call('HGET', KEYS[1], 'status')
if cur ~= 'queued' and cur ~= 'running' then return cur end
local sp = ARGV[2] .. '.progress'
local old = tonumber(redis.call('HGET', KEYS[1], sp) or '0') or 0
if tonumber(ARGV[3]) > old then redis.call('HSET', KEYS[1], sp, ARGV[3]) end
old = tonumber(redis.call('HGET', KEYS[1], 'progress') or '0') or 0
if tonumber(ARGV[4]) > old then redis.call('HSET', KEYS[1], 'progress', ARGV[4]) end
if ARGV[5] ~= '' then redis.call('HSET', KEYS[1], ARGV[2] .. '.message', ARGV[5]) end
redis.call('HSET', KEYS[1], 'updated_at', ARGV[1])
return cur
"""

# KEYS[1] job; ARGV: now, field, value pairs.  Only on an existing record.
_UPDATE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
for i = 2, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('HSET', KEYS[1], 'updated_at', ARGV[1])
return 1
"""


@dataclass
class StageRecord:
    status: str = "pending"
    cached: bool | None = None
    seconds: float | None = None
    progress: float = 0.0
    message: str | None = None


@dataclass
class JobRecord:
    id: str
    status: str
    progress: float
    cloud_id: str
    spec: dict
    keys: dict
    tasks: list[str]
    created_at: float
    updated_at: float
    started_at: float | None
    finished_at: float | None
    error: dict | None
    filename: str | None
    stages: dict[str, StageRecord] = field(default_factory=dict)

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL


def _f(v: str | None) -> float | None:
    return None if v in (None, "") else float(v)


class JobStore:
    """Create, read and update job records (thread- and process-safe: every update is one Lua call)."""

    def __init__(self, client: redis.Redis, prefix: str = "volseg", ttl: int = 14 * 24 * 3600):
        self.r = client
        self.prefix = prefix
        self.ttl = int(ttl)
        self._transition = client.register_script(_TRANSITION)
        self._report = client.register_script(_REPORT)
        self._update = client.register_script(_UPDATE)

    @classmethod
    def from_url(cls, url: str, prefix: str = "volseg", ttl: int = 14 * 24 * 3600) -> "JobStore":
        return cls(redis_client(url), prefix, ttl)

    def key(self, job_id: str) -> str:
        if not is_job_id(job_id):
            raise ValueError("bad job id")
        return f"{self.prefix}:job:{job_id}"

    # ------------------------------------------------------------------ create / read
    def create(self, job_id: str, cloud_id: str, spec_json: str, keys: dict, filename: str | None = None) -> None:
        now = time.time()
        fields = {
            "id": job_id,
            "cloud_id": cloud_id,
            "spec": spec_json,
            "keys": json.dumps(keys),
            "tasks": "[]",
            "status": "queued",
            "progress": "0",
            "created_at": repr(now),
            "updated_at": repr(now),
            "filename": filename or "",
        }
        for s in STAGES:
            fields[f"{s}.status"] = "pending"
            fields[f"{s}.progress"] = "0"
        k = self.key(job_id)
        pipe = self.r.pipeline(transaction=True)
        pipe.hset(k, mapping=fields)
        pipe.expire(k, self.ttl)
        pipe.execute()

    def get(self, job_id: str) -> JobRecord | None:
        if not is_job_id(job_id):
            return None
        h = self.r.hgetall(self.key(job_id))
        if not h or "status" not in h:
            return None
        stages = {}
        for s in STAGES:
            cached = h.get(f"{s}.cached")
            stages[s] = StageRecord(
                status=h.get(f"{s}.status") or "pending",
                cached=None if cached in (None, "") else cached == "1",
                seconds=_f(h.get(f"{s}.seconds")),
                progress=float(h.get(f"{s}.progress") or 0.0),
                message=h.get(f"{s}.message") or None,
            )
        return JobRecord(
            id=h["id"],
            status=h["status"],
            progress=min(1.0, max(0.0, float(h.get("progress") or 0.0))),
            cloud_id=h.get("cloud_id", ""),
            spec=json.loads(h.get("spec") or "{}"),
            keys=json.loads(h.get("keys") or "{}"),
            tasks=json.loads(h.get("tasks") or "[]"),
            created_at=float(h.get("created_at") or 0.0),
            updated_at=float(h.get("updated_at") or 0.0),
            started_at=_f(h.get("started_at")),
            finished_at=_f(h.get("finished_at")),
            error=json.loads(h["error"]) if h.get("error") else None,
            filename=h.get("filename") or None,
            stages=stages,
        )

    def status(self, job_id: str) -> str | None:
        return self.r.hget(self.key(job_id), "status")

    # ------------------------------------------------------------------ updates
    def _set(self, job_id: str, fields: dict) -> bool:
        args = [repr(time.time())]
        for k, v in fields.items():
            args += [k, _enc(v)]
        return bool(self._update(keys=[self.key(job_id)], args=args))

    def set_tasks(self, job_id: str, task_ids: list[str]) -> bool:
        return self._set(job_id, {"tasks": json.dumps(task_ids)})

    def transition(self, job_id: str, new: str, allowed_from: tuple[str, ...], **fields) -> tuple[bool, str | None]:
        """Atomically move to ``new`` if the status is one of ``allowed_from``; (changed, status now)."""
        args = [repr(time.time()), str(self.ttl), new, str(len(allowed_from)), *allowed_from]
        for k, v in fields.items():
            args += [k, _enc(v)]
        changed, status = self._transition(keys=[self.key(job_id)], args=args)
        if changed == -1:
            return False, None
        return changed == 1, status.decode() if isinstance(status, bytes) else status

    def start(self, job_id: str) -> str | None:
        """queued → running (first stage picked up); returns the status now."""
        _, status = self.transition(job_id, "running", ("queued",), started_at=time.time())
        return status

    def finish(self, job_id: str) -> bool:
        return self.transition(job_id, "succeeded", ("running", "queued"), finished_at=time.time())[0]

    def fail(self, job_id: str, error: dict, stage: str | None = None) -> bool:
        fields: dict = {"finished_at": time.time(), "error": json.dumps(error)}
        if stage:
            fields[f"{stage}.status"] = "failed"
        return self.transition(job_id, "failed", ("running", "queued"), **fields)[0]

    def cancel(self, job_id: str) -> bool:
        return self.transition(job_id, "cancelled", ("running", "queued"), finished_at=time.time())[0]

    def stage(self, job_id: str, stage: str, **fields) -> bool:
        """Set fields of one stage (status, cached, seconds, message, progress)."""
        return self._set(job_id, {f"{stage}.{k}": v for k, v in fields.items()})

    def stage_done(self, job_id: str, stage: str, *, cached: bool, seconds: float, message: str | None = None) -> str:
        self.stage(
            job_id,
            stage,
            status="succeeded",
            cached=cached,
            seconds=round(seconds, 6),
            message=message or ("reused from the cache" if cached else "done"),
        )
        return self.report(job_id, stage, 1.0, "")

    def report(self, job_id: str, stage: str, fraction: float, message: str) -> str:
        """Record progress inside a stage; returns the job's status ('' if the record is gone)."""
        fraction = min(max(float(fraction), 0.0), 1.0)
        args = [repr(time.time()), stage, repr(fraction), repr(overall_progress(stage, fraction)), message[:200]]
        res = self._report(keys=[self.key(job_id)], args=args)
        return res.decode() if isinstance(res, bytes) else (res or "")

    def delete(self, job_id: str) -> bool:
        return bool(self.r.delete(self.key(job_id)))


def _enc(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def redis_client(url: str, **kwargs) -> redis.Redis:
    """A decoding Redis client for ``redis://``, ``rediss://``, ``unix://`` and ``redis+socket://`` URLs."""
    kwargs.setdefault("decode_responses", True)
    kwargs.setdefault("socket_timeout", 10)
    kwargs.setdefault("socket_connect_timeout", 5)
    kwargs.setdefault("health_check_interval", 30)
    if url.startswith("redis+socket://"):
        url = "unix://" + url[len("redis+socket://") :]
    if url.startswith("unix://"):
        kwargs.pop("socket_connect_timeout", None)
    return redis.Redis.from_url(url, **kwargs)
