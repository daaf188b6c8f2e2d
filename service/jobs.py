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
  ``<stage>.progress``, ``<stage>.message``; internal: ``<stage>.attempts`` (starts),
  ``<stage>.worker`` (node and pid of the last start)
* ``upload``: the key of the upload of its cloud the job was submitted on (its file's name and
  per-point properties, for ``labels.ply``; empty for records made before uploads were kept)
* ``owner`` (the API key's client name; empty without keys), ``estimate`` (JSON, the
  up-front estimate), ``heartbeat`` (Unix seconds; a computing or waiting stage writes it
  every few seconds — the garbage collection's evidence that a job is still alive)

Beside the records: ``<prefix>:client:<h>:active`` (a sorted set of the client's queued or
running job ids, for the per-client limit), ``<prefix>:cloud-owners:<cloud>`` (the set of
clients that uploaded a cloud, when keys are on), ``<prefix>:cloud-uploads:<cloud>`` (a hash:
each client's latest upload of the cloud — ``{"upload": key, "at": time}`` under its name, or
under "" without keys), ``<prefix>:artifact-used`` (a sorted
set: when each artifact was last asked for by a job, for the retention) and the indexes the
lists walk (``GET /v1/jobs``, ``GET /v1/clouds``): ``<prefix>:index:<kind>:all`` and, per
client, ``<prefix>:index:<kind>:owner:<h>`` — sorted sets of job or cloud ids scored by the
time they were created (a cloud: its last upload), newest first.  An index may hold ids whose
record has expired or been deleted: the lists skip and drop them (:meth:`JobStore.prune_index`,
also run by the garbage collection).
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
import time
from dataclasses import dataclass, field

import redis

from .settings import STAGES

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = ("succeeded", "failed", "cancelled")
#: What the lists' indexes hold (``GET /v1/jobs``, ``GET /v1/clouds``).
INDEX_KINDS = ("jobs", "clouds")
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

# KEYS[1] the client's active set; ARGV: now, limit, job_id, job key prefix, ttl.
# Drops ids of jobs that are no longer queued or running, then admits the job if the client
# is below the limit.  Returns {1, active} when admitted, {0, active} when not.
_ADMIT = """
local members = redis.call('ZRANGE', KEYS[1], 0, -1)
local live = 0
for _, id in ipairs(members) do
  if id ~= ARGV[3] then
    local st = redis.call('HGET', ARGV[4] .. id, 'status')
    if st == 'queued' or st == 'running' then live = live + 1 else redis.call('ZREM', KEYS[1], id) end
  end
end
local limit = tonumber(ARGV[2])
if limit > 0 and live >= limit then return {0, live} end
redis.call('ZADD', KEYS[1], ARGV[1], ARGV[3])
redis.call('EXPIRE', KEYS[1], tonumber(ARGV[5]))
return {1, live + 1}
"""

# KEYS[1] job; ARGV: now.  A heartbeat only on an existing, live record.
_HEARTBEAT = """
local cur = redis.call('HGET', KEYS[1], 'status')
if cur ~= 'queued' and cur ~= 'running' then return 0 end
redis.call('HSET', KEYS[1], 'heartbeat', ARGV[1])
return 1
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
    owner: str = ""
    estimate: dict | None = None
    heartbeat: float | None = None
    upload: str = ""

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
        self._admit = client.register_script(_ADMIT)
        self._heartbeat = client.register_script(_HEARTBEAT)

    @classmethod
    def from_url(cls, url: str, prefix: str = "volseg", ttl: int = 14 * 24 * 3600) -> "JobStore":
        return cls(redis_client(url), prefix, ttl)

    def key(self, job_id: str) -> str:
        if not is_job_id(job_id):
            raise ValueError("bad job id")
        return f"{self.prefix}:job:{job_id}"

    # ------------------------------------------------------------------ create / read
    def create(
        self,
        job_id: str,
        cloud_id: str,
        spec_json: str,
        keys: dict,
        filename: str | None = None,
        *,
        owner: str = "",
        estimate: dict | None = None,
        upload: str = "",
    ) -> None:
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
            "owner": owner or "",
            "estimate": json.dumps(estimate) if estimate else "",
            "upload": upload or "",
        }
        for s in STAGES:
            fields[f"{s}.status"] = "pending"
            fields[f"{s}.progress"] = "0"
        k = self.key(job_id)
        pipe = self.r.pipeline(transaction=True)
        pipe.hset(k, mapping=fields)
        pipe.expire(k, self.ttl)
        for index in self._index_keys("jobs", owner or ""):
            pipe.zadd(index, {job_id: now})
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
            owner=h.get("owner") or "",
            estimate=json.loads(h["estimate"]) if h.get("estimate") else None,
            heartbeat=_f(h.get("heartbeat")),
            upload=h.get("upload") or "",
        )

    def exist(self, job_ids) -> list[bool]:
        """Whether each job has a record (one pipelined round trip)."""
        pipe = self.r.pipeline(transaction=False)
        for jid in job_ids:  # not self.key(): an id no record could have is simply not there
            pipe.exists(f"{self.prefix}:job:{jid}")
        return [bool(n) for n in pipe.execute()]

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
        owner = self.r.hget(self.key(job_id), "owner") or ""
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(self.key(job_id))
        for index in self._index_keys("jobs", owner):
            pipe.zrem(index, job_id)
        return bool(pipe.execute()[0])

    def heartbeat(self, job_id: str) -> bool:
        """Note that a stage of this (live) job is still being worked on."""
        return bool(self._heartbeat(keys=[self.key(job_id)], args=[repr(time.time())]))

    # ------------------------------------------------------------------ clients
    def _client_key(self, client: str) -> str:
        digest = hashlib.sha256(client.encode("utf-8")).hexdigest()[:32]
        return f"{self.prefix}:client:{digest}:active"

    def admit(self, client: str, job_id: str, limit: int) -> tuple[bool, int]:
        """Count ``job_id`` among the client's live jobs unless it already has ``limit`` (0 = no limit).

        Call it after :meth:`create` (the record must exist, or the next call drops the id).
        Returns (admitted, live jobs of the client including this one if admitted).
        """
        ok, live = self._admit(
            keys=[self._client_key(client)],
            args=[repr(time.time()), str(int(limit)), job_id, f"{self.prefix}:job:", str(self.ttl)],
        )
        return bool(ok), int(live)

    def release(self, client: str, job_id: str) -> None:
        self.r.zrem(self._client_key(client), job_id)

    def add_cloud_owner(self, cloud_id: str, owner: str) -> None:
        self.r.sadd(f"{self.prefix}:cloud-owners:{cloud_id}", owner)

    def owns_cloud(self, cloud_id: str, owner: str) -> bool:
        return bool(self.r.sismember(f"{self.prefix}:cloud-owners:{cloud_id}", owner))

    def forget_cloud(self, cloud_id: str) -> None:
        self.r.delete(f"{self.prefix}:cloud-owners:{cloud_id}", f"{self.prefix}:cloud-uploads:{cloud_id}")

    # ------------------------------------------------------------------ each client's upload of a cloud
    def set_cloud_upload(self, cloud_id: str, owner: str, upload: str, when: float) -> None:
        """Record ``upload`` as the client's latest upload of the cloud (``owner`` "" without keys)."""
        self.r.hset(f"{self.prefix}:cloud-uploads:{cloud_id}", owner, json.dumps({"upload": upload, "at": when}))

    def cloud_upload(self, cloud_id: str, owner: str) -> tuple[str, float] | None:
        """(upload key, time) of the client's latest upload of the cloud, or None (none recorded:
        a cloud stored before uploads were kept)."""
        raw = self.r.hget(f"{self.prefix}:cloud-uploads:{cloud_id}", owner)
        if not raw:
            return None
        value = json.loads(raw)
        return value["upload"], float(value["at"])

    def cloud_upload_keys(self, cloud_id: str) -> set[str]:
        """The keys of every client's latest upload of the cloud (for the garbage collection)."""
        return {json.loads(v)["upload"] for v in self.r.hvals(f"{self.prefix}:cloud-uploads:{cloud_id}")}

    # ------------------------------------------------------------------ artifacts' last use
    def touch_artifacts(self, refs: list[tuple[str, str]]) -> None:
        """Record that a job asked for these (kind, key) artifacts now (retention counts from here)."""
        if refs:
            now = time.time()
            self.r.zadd(f"{self.prefix}:artifact-used", {f"{k}:{v}": now for k, v in refs})

    def artifact_last_used(self, kind: str, key: str) -> float | None:
        v = self.r.zscore(f"{self.prefix}:artifact-used", f"{kind}:{key}")
        return None if v is None else float(v)

    def forget_artifact(self, kind: str, key: str) -> None:
        self.r.zrem(f"{self.prefix}:artifact-used", f"{kind}:{key}")

    # ------------------------------------------------------------------ the lists' indexes
    def index_key(self, kind: str, owner: str | None) -> str:
        """The index of ``kind`` ("jobs" or "clouds") of one client, or of everyone (``owner`` None)."""
        if kind not in INDEX_KINDS:
            raise ValueError(kind)
        if owner is None:
            return f"{self.prefix}:index:{kind}:all"
        digest = hashlib.sha256(owner.encode("utf-8")).hexdigest()[:32]
        return f"{self.prefix}:index:{kind}:owner:{digest}"

    def _index_keys(self, kind: str, owner: str) -> tuple[str, ...]:
        # every id goes into the index of everyone (the lists without API keys) and, under a key,
        # into its client's; without keys the owner is "" and the second index would only repeat it
        return (self.index_key(kind, None), self.index_key(kind, owner)) if owner else (self.index_key(kind, None),)

    def index_cloud(self, cloud_id: str, owner: str, when: float | None = None) -> None:
        """Put an uploaded cloud at the top of the cloud lists (its own client's and everyone's)."""
        when = time.time() if when is None else float(when)
        pipe = self.r.pipeline(transaction=False)
        for index in self._index_keys("clouds", owner):
            pipe.zadd(index, {cloud_id: when})
        pipe.execute()

    def walk_index(self, key: str, after: tuple[float, str] | None = None, *, batch: int = 100):
        """(id, score) of an index, newest first, strictly after the cursor ``after`` = (score, id).

        The order is (score, id), both falling — Redis's own order for ``ZREVRANGEBYSCORE`` — so it
        is total and a cursor falls between two ids, never inside a tie.  Each batch starts from
        the last id it gave, not from an offset, so ids that other requests add or drop meanwhile
        neither repeat nor hide others.
        """
        cursor = after
        while True:
            if cursor is None:
                top, ties = "+inf", 0
            else:
                top = repr(cursor[0])
                ties = int(self.r.zcount(key, top, top))  # ids of the cursor's score, some already given
            rows = self.r.zrevrangebyscore(key, top, "-inf", start=0, num=batch + ties, withscores=True)
            rows = [(m.decode() if isinstance(m, bytes) else m, float(sc)) for m, sc in rows]
            fresh = [(m, sc) for m, sc in rows if cursor is None or sc < cursor[0] or m < cursor[1]]
            if not fresh:
                return
            yield from fresh
            cursor = (fresh[-1][1], fresh[-1][0])

    def prune_index(self, key: str, ids) -> int:
        """Drop ids (whose record is gone) from an index; returns how many were there."""
        ids = list(ids)
        return int(self.r.zrem(key, *ids)) if ids else 0

    def index_keys(self, kind: str):
        """Every index of ``kind`` (SCAN; for the garbage collection)."""
        yield from self.r.scan_iter(match=f"{self.prefix}:index:{kind}:*", count=1000)

    def rebuild_indexes(self, store) -> dict:
        """Index every job record and stored cloud that is not indexed yet (records made before the
        lists existed).  Idempotent (``ZADD NX``); run when the app starts.  Returns the counts seen."""
        jobs = clouds = 0
        ids = list(self.iter_ids())
        for start in range(0, len(ids), 500):
            chunk = ids[start : start + 500]
            pipe = self.r.pipeline(transaction=False)
            for jid in chunk:
                pipe.hmget(self.key(jid), "owner", "created_at")
            rows = pipe.execute()
            pipe = self.r.pipeline(transaction=False)
            for jid, (owner, created) in zip(chunk, rows):
                if created is None:
                    continue
                for index in self._index_keys("jobs", owner or ""):
                    pipe.zadd(index, {jid: float(created)}, nx=True)
                jobs += 1
            pipe.execute()
        # an upload indexes its cloud for everyone and its client at once, so a cloud in the index of
        # everyone is indexed: only the others cost a read of their meta (at every start-up)
        cloud_ids = store.keys("clouds")
        pipe = self.r.pipeline(transaction=False)
        for cid in cloud_ids:
            pipe.zscore(self.index_key("clouds", None), cid)
        for cid, score in zip(cloud_ids, pipe.execute()):
            if score is not None:
                continue
            try:
                created = float(store.meta("clouds", cid).get("created_at") or 0.0)
            except Exception:  # a corrupt or half-deleted artifact: the lists skip it anyway
                continue
            owners = self.r.smembers(f"{self.prefix}:cloud-owners:{cid}") or {""}
            pipe = self.r.pipeline(transaction=False)
            for owner in owners:
                for index in self._index_keys("clouds", owner):
                    pipe.zadd(index, {cid: created}, nx=True)
            pipe.execute()
            clouds += 1
        return {"jobs": jobs, "clouds": clouds}

    def iter_ids(self):
        """Every job id with a record (SCAN; for the garbage collection)."""
        pre = f"{self.prefix}:job:"
        for k in self.r.scan_iter(match=pre + "*", count=1000):
            jid = k[len(pre) :] if isinstance(k, str) else k.decode()[len(pre) :]
            if is_job_id(jid):
                yield jid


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
