"""volseg's web service: a FastAPI adapter over the numerical core.

* :mod:`service.app` — the application factory (``create_app``); :mod:`service.api` — the routes;
  :mod:`service.schemas` — request/response models; :mod:`service.problems` — RFC 9457 errors.
* :mod:`service.store` — the artifact store shared with the workers; :mod:`service.jobs` — job
  records in Redis; :mod:`service.settings` — every setting (``VOLSEG_*``).
* :mod:`service.embedded` — the embedded Redis of ``volseg serve``; :mod:`service.cli` — the
  ``serve`` and ``worker`` sub-commands.

See docs/service.md.
"""
