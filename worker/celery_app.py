"""The Celery application, configured for long CPU-bound stages.

* JSON only: ``task_serializer``/``result_serializer`` ``json``, ``accept_content``
  and ``result_accept_content`` ``['json']`` — a pickled message is refused.
* ``task_acks_late`` + ``worker_prefetch_multiplier = 1``: a message is acknowledged
  when its stage has finished, and a worker process holds one message at a time, so
  a worker that dies mid-stage has its message redelivered (``task_reject_on_worker_lost``).
* soft and hard time limits per stage (set on the tasks, from the settings);
* ``visibility_timeout`` longer than the longest hard limit, set in
  ``broker_transport_options`` (where kombu's Redis transport reads it for the queue)
  and ``result_backend_transport_options`` (where Celery's Redis backend reads it);
* one queue per stage (``density``, ``eigensolve``, ``segmentation``), so that
  eigensolve workers can run on bigger machines: ``volseg worker --queues eigensolve``.

The API builds its own instance with :func:`make_celery` (it only sends tasks by
name and pings workers; it never imports the numerical core); the workers run the
module-level ``app`` (``celery -A worker.celery_app worker``), which includes
:mod:`worker.tasks`.
"""

from __future__ import annotations

from celery import Celery
from kombu import Exchange, Queue

from service.settings import STAGES, Settings, get_settings

#: Task name of each stage.
TASK_NAMES = {stage: f"volseg.{stage}" for stage in STAGES}


def broker_url(settings: Settings) -> str:
    """VOLSEG_REDIS_URL, or the socket of the embedded Redis under ``embedded_dir``."""
    if settings.redis_url:
        return settings.redis_url
    from service.embedded import EmbeddedRedis

    return EmbeddedRedis(settings.embedded_dir).url


def make_celery(settings: Settings | None = None, *, include_tasks: bool = False) -> Celery:
    s = settings or get_settings()
    url = broker_url(s)
    app = Celery("volseg", include=["worker.tasks"] if include_tasks else [])
    # global_keyprefix namespaces every key Celery writes (queues, unacked set, pub/sub channels,
    # results) under "<key_prefix>:", beside our own job records and locks.
    transport_options = {"visibility_timeout": s.visibility_timeout, "global_keyprefix": f"{s.key_prefix}:"}
    app.conf.update(
        broker_url=url,
        result_backend=url,
        broker_transport_options=dict(transport_options),
        result_backend_transport_options=dict(transport_options),
        broker_connection_retry_on_startup=True,
        # serialisation: JSON only, never pickle
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        result_accept_content=["json"],
        event_serializer="json",
        # long CPU-bound work
        task_acks_late=True,
        task_acks_on_failure_or_timeout=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_concurrency=s.worker_concurrency,
        task_time_limit=max(s.time_limit(st) for st in STAGES),
        task_soft_time_limit=max(s.soft_time_limit(st) for st in STAGES),
        # our job records are the source of truth; results are not needed
        task_ignore_result=True,
        result_expires=3600,
        task_track_started=False,
        worker_send_task_events=False,
        # queues: one per stage, no default traffic elsewhere
        task_queues=[Queue(st, Exchange(st, type="direct"), routing_key=st) for st in STAGES],
        task_default_queue=STAGES[0],
        task_routes={TASK_NAMES[st]: {"queue": st, "routing_key": st} for st in STAGES},
        task_create_missing_queues=False,
        broker_pool_limit=10,
    )
    return app


app = make_celery(include_tasks=True)
