"""volseg's Celery worker: one task per stage (:mod:`worker.tasks`), configured in :mod:`worker.celery_app`."""
