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
  eigensolve workers can run on bigger machines: ``volseg worker --queues eigensolve``;
* shutdown: ``volseg worker`` maps SIGTERM to Celery's cold shutdown with a *soft* phase
  (``REMAP_SIGTERM=SIGQUIT``, ``worker_soft_shutdown_timeout`` = ``VOLSEG_WORKER_SHUTDOWN_TIMEOUT``):
  the worker stops taking messages, gives the running stage that long to finish, then stops
  it and hands its (unacknowledged) message back to the queue for another worker;
* Redis outages: the worker reconnects for ever (``broker_connection_max_retries=None``), and
  its publishes (the next stage of a chain, retries) wait up to two minutes for Redis to come
  back instead of failing at once.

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
    transport_options = {
        "visibility_timeout": s.visibility_timeout,
        "global_keyprefix": f"{s.key_prefix}:",
        # look for messages of dead workers (unacknowledged for longer than the visibility timeout)
        # every 10 s, not every 10 × 10 s (kombu's default throttle)
        "unacked_restore_interval": 10,
        "unacked_restore_throttle": 1,
    }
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
        # shutdown: a bounded warm phase, then the running stage goes back to the queue
        worker_soft_shutdown_timeout=s.worker_shutdown_timeout,
        worker_enable_soft_shutdown_on_idle=False,
        worker_cancel_long_running_tasks_on_connection_loss=False,
    )
    return app


app = make_celery(include_tasks=True)
# The workers' own settings: ride out a Redis restart rather than give up.
app.conf.update(
    broker_connection_max_retries=None,
    task_publish_retry=True,
    task_publish_retry_policy={"max_retries": 120, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1.0},
)
