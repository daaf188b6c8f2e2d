"""Retention: ``volseg gc`` and the workers' periodic collection.

What expires, and when (settings in docs/service.md, the policy in docs/hardening.md):

* **Job records** expire by themselves: Redis drops ``<prefix>:job:<id>`` ``VOLSEG_JOB_TTL``
  seconds after its last status change (so a finished job lives that long after it finished).
* **Artifacts** (uploaded clouds, the three stages' outputs, and uploads — what one upload of a
  cloud brought besides its points) are deleted when no job record references them — a queued,
  running *or* retained finished job protects its cloud, all three of its stage keys and its
  upload; a stored cloud protects every client's latest upload of it — and neither their
  creation nor their last use by a job (``<prefix>:artifact-used``, written by
  ``POST /v1/jobs``) is more recent than ``VOLSEG_ARTIFACT_RETENTION`` seconds.  A cache entry
  still referenced by a live job is never deleted.  Just before deleting, the last use is read again, so a job submitted while
  the collection runs keeps what it asked for.
* **Stray temporary directories** of the store (a writer killed mid-write) older than
  ``VOLSEG_TMP_RETENTION``, and quarantined corrupt artifacts older than the retention.
* **Lost jobs**: a queued or running job whose current stage's message is in no queue and
  not being worked on (no unacknowledged delivery), with no heartbeat or change for
  ``VOLSEG_STALE_JOB_AFTER`` seconds, is marked failed with code ``lost`` — an accepted job
  ends finished or failed with a reason, never pending for ever (e.g. after a Redis restart
  without persistence lost its message, or an API crash between record and message).
* **The lists' index entries** (``GET /v1/jobs``, ``GET /v1/clouds``) of job records that have
  expired and of clouds no longer stored (the lists also drop those they meet).

:func:`collect` returns a :class:`Report` of what it found and freed; ``volseg gc``
(:mod:`service.cli`) prints it (``--json`` for the machine-readable form, ``--dry-run`` to
only report).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .jobs import TERMINAL, JobStore
from .settings import STAGES, Settings
from .store import KINDS, ArtifactStore, StoreError

log = logging.getLogger(__name__)


@dataclass
class Report:
    dry_run: bool = False
    started_at: float = 0.0
    seconds: float = 0.0
    jobs: int = 0
    jobs_live: int = 0
    jobs_lost: list[str] = field(default_factory=list)
    artifacts: dict[str, int] = field(default_factory=dict)
    kept_referenced: int = 0
    kept_recent: int = 0
    deleted: dict[str, int] = field(default_factory=dict)
    deleted_keys: list[str] = field(default_factory=list)
    bytes_freed: int = 0
    tmp_removed: int = 0
    corrupt_removed: int = 0
    index_entries_dropped: int = 0

    def summary(self) -> str:
        verb = "would free" if self.dry_run else "freed"
        n = sum(self.deleted.values())
        return (
            f"{self.jobs} job records ({self.jobs_live} live, {len(self.jobs_lost)} marked lost); "
            f"{sum(self.artifacts.values())} artifacts: {self.kept_referenced} referenced, {self.kept_recent} recent, "
            f"{n} expired ({', '.join(f'{k} {v}' for k, v in self.deleted.items() if v) or 'none'}); "
            f"{self.tmp_removed} stray temporary and {self.corrupt_removed} quarantined directories; "
            f"{self.index_entries_dropped} stale list entries; "
            f"{verb} {self.bytes_freed / 2**20:.1f} MiB in {self.seconds:.2f} s"
        )

    def as_dict(self) -> dict:
        return asdict(self)


def _size(path: Path) -> int:
    total = 0
    for p in path.rglob("*"):
        try:
            if p.is_file():
                total += p.stat().st_size
        except OSError:
            pass
    return total


def _created(store: ArtifactStore, kind: str, key: str) -> float:
    try:
        return float(store.manifest(kind, key).get("created") or 0.0)
    except StoreError:
        try:
            return store.path(kind, key).stat().st_mtime
        except OSError:
            return 0.0


# --------------------------------------------------------------------------- lost jobs


def queued_task_ids(r, prefix: str) -> set[str]:
    """Ids of the stage messages waiting in a queue or delivered but not acknowledged (kombu's keys)."""
    ids: set[str] = set()

    def add(raw) -> None:
        try:
            msg = json.loads(raw)
            if isinstance(msg, list):  # unacked entries: [message, exchange, routing_key]
                msg = msg[0]
            tid = (msg.get("headers") or {}).get("id")
            if tid:
                ids.add(tid)
        except (ValueError, TypeError, AttributeError, IndexError):
            pass

    for q in STAGES:
        for key in r.scan_iter(match=f"{prefix}:{q}*", count=100):  # the queue and its priority lists
            if r.type(key) == "list":
                for raw in r.lrange(key, 0, -1):
                    add(raw)
    for raw in r.hvals(f"{prefix}:unacked"):
        add(raw)
    return ids


def _current_stage(rec) -> int:
    for i, s in enumerate(STAGES):
        if rec.stages[s].status != "succeeded":
            return i
    return len(STAGES) - 1


def find_lost(jobs: JobStore, r, settings: Settings, candidates, now: float) -> list:
    """Of the live ``candidates`` (records), those stale and without a message anywhere."""
    stale = []
    for rec in candidates:
        last = max(rec.updated_at or 0.0, rec.heartbeat or 0.0, rec.created_at or 0.0)
        if now - last > settings.stale_job_after:
            stale.append(rec)
    if not stale:
        return []
    alive = queued_task_ids(r, settings.key_prefix)
    lost = []
    for rec in stale:
        i = _current_stage(rec)
        tid = rec.tasks[i] if i < len(rec.tasks) else None
        if tid is None or tid not in alive:
            lost.append((rec, STAGES[i]))
    if lost:  # a message moving from a queue to the unacked set is in neither for an instant: look again
        time.sleep(0.5)
        alive |= queued_task_ids(r, settings.key_prefix)
        confirmed = []
        for rec, stage in lost:
            fresh = jobs.get(rec.id)
            if fresh is None or fresh.terminal:
                continue
            last = max(fresh.updated_at or 0.0, fresh.heartbeat or 0.0, fresh.created_at or 0.0)
            i = _current_stage(fresh)
            tid = fresh.tasks[i] if i < len(fresh.tasks) else None
            if now - last > settings.stale_job_after and (tid is None or tid not in alive):
                confirmed.append((fresh, STAGES[i]))
        lost = confirmed
    return lost


# --------------------------------------------------------------------------- the collection


def collect(
    store: ArtifactStore,
    jobs: JobStore,
    r,
    settings: Settings,
    *,
    now: float | None = None,
    dry_run: bool = False,
) -> Report:
    """One garbage collection (module doc); ``now`` may be moved forward to see what will expire."""
    t0 = time.perf_counter()
    now = time.time() if now is None else float(now)
    rep = Report(dry_run=dry_run, started_at=now)

    # 1. what the job records reference; which live jobs are lost
    referenced: dict[str, set[str]] = {k: set() for k in KINDS}
    live = []
    for jid in jobs.iter_ids():
        rec = jobs.get(jid)
        if rec is None:
            continue
        rep.jobs += 1
        referenced["clouds"].add(rec.cloud_id)
        if rec.upload:
            referenced["uploads"].add(rec.upload)
        for kind in ("grid", "eigen", "segmentation"):
            if rec.keys.get(kind):
                referenced[kind].add(rec.keys[kind])
        if rec.status not in TERMINAL:
            live.append(rec)
    # a stored cloud keeps every client's latest upload of it (its name, format and properties)
    for cloud in store.keys("clouds"):
        referenced["uploads"] |= jobs.cloud_upload_keys(cloud)
    rep.jobs_live = len(live)
    for rec, stage in find_lost(jobs, r, settings, live, now):
        rep.jobs_lost.append(rec.id)
        if not dry_run:
            idle = now - max(rec.updated_at or 0.0, rec.heartbeat or 0.0, rec.created_at or 0.0)
            jobs.fail(
                rec.id,
                {
                    "code": "lost",
                    "stage": stage,
                    "detail": f"no worker has worked on this job for {idle:.0f} s and its {stage} message is in no "
                    "queue (lost with a Redis restarted without persistence, or never sent); submit it again",
                },
                stage,
            )

    # 2. artifacts nobody references and nobody used within the retention
    horizon = now - settings.artifact_retention
    for kind in KINDS:
        keys = store.keys(kind)
        rep.artifacts[kind] = len(keys)
        rep.deleted[kind] = 0
        for key in keys:
            if key in referenced[kind]:
                rep.kept_referenced += 1
                continue
            last = max(_created(store, kind, key), jobs.artifact_last_used(kind, key) or 0.0)
            if last > horizon:
                rep.kept_recent += 1
                continue
            # a job submitted since step 1 touched it first: read the last use again
            again = jobs.artifact_last_used(kind, key) or 0.0
            if again > horizon:
                rep.kept_recent += 1
                continue
            size = _size(store.path(kind, key))
            if not dry_run:
                try:
                    if not store.delete(kind, key):
                        continue
                except OSError as exc:
                    log.warning("could not delete %s/%s: %s", kind, key, exc)
                    continue
                jobs.forget_artifact(kind, key)
                if kind == "clouds":
                    jobs.forget_cloud(key)
            rep.deleted[kind] += 1
            rep.deleted_keys.append(f"{kind}/{key}")
            rep.bytes_freed += size

    # 3. list entries of expired job records and of clouds no longer stored
    still_there = {
        "jobs": jobs.exist,
        "clouds": lambda ids: [store.exists("clouds", c) for c in ids],
    }
    for kind, alive in still_there.items():
        for key in list(jobs.index_keys(kind)):
            ids = jobs.r.zrange(key, 0, -1)
            for start in range(0, len(ids), 500):
                chunk = ids[start : start + 500]
                stale = [i for i, ok in zip(chunk, alive(chunk)) if not ok]
                rep.index_entries_dropped += len(stale)
                if not dry_run:
                    jobs.prune_index(key, stale)

    # 4. stray temporary directories and old quarantined artifacts
    for sub, retention, counter in (
        ("tmp", settings.tmp_retention, "tmp_removed"),
        ("corrupt", settings.artifact_retention, "corrupt_removed"),
    ):
        base = store.root / sub
        if not base.is_dir():
            continue
        for p in base.iterdir():
            try:
                age = now - p.stat().st_mtime
            except OSError:
                continue
            if age <= retention:
                continue
            size = _size(p) if p.is_dir() else p.stat().st_size
            if not dry_run:
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
            setattr(rep, counter, getattr(rep, counter) + 1)
            rep.bytes_freed += size
    rep.seconds = round(time.perf_counter() - t0, 4)
    return rep
