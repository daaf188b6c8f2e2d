"""``volseg serve`` and ``volseg worker`` (registered into :mod:`volseg.cli`).

* ``volseg serve`` — the HTTP API (uvicorn) and, unless ``--no-worker``, a real
  Celery worker in a child process.  Without ``VOLSEG_REDIS_URL`` it first starts
  the embedded Redis (:mod:`service.embedded`) and hands its socket URL to the
  worker, so nothing needs installing.
* ``volseg worker`` — a Celery worker alone (``--queues`` to serve only some stages).
  Without ``VOLSEG_REDIS_URL`` it attaches to the embedded Redis under
  ``VOLSEG_EMBEDDED_DIR`` (starting it if nobody has).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

from volseg.cli_core import at_least_one

log = logging.getLogger("volseg.serve")

_ROOT = Path(__file__).resolve().parents[1]  # the directory holding service/, worker/, volseg/


def _settings(args: argparse.Namespace, **extra):
    from pydantic import ValidationError

    from .settings import Settings

    overrides = {}
    for name in ("host", "port", "store", "redis_url"):
        v = getattr(args, name, None)
        if v is not None:
            overrides[name] = v
    overrides.update(extra)
    try:
        return Settings(**overrides)
    except ValidationError as exc:  # an option or a VOLSEG_* variable out of range: a message, no traceback
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors())
        sys.stderr.write(f"volseg: error: invalid settings (options or VOLSEG_* variables): {problems}\n")
        raise SystemExit(2) from None


def _without_password(url: str) -> str:
    """``url`` with the password of its user part hidden, for messages."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url)
    if parts.password is None:
        return url
    user = f"{parts.username}:***" if parts.username else ":***"
    host = parts.hostname or ""
    netloc = f"{user}@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def _child_env(settings, url: str) -> dict:
    env = dict(os.environ)
    env["VOLSEG_REDIS_URL"] = url
    env["VOLSEG_STORE"] = str(settings.store_path)
    env["VOLSEG_EMBEDDED_DIR"] = str(settings.embedded_path)
    path = env.get("PYTHONPATH", "")
    if str(_ROOT) not in path.split(os.pathsep):
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), path) if p)
    return env


def _stop(proc: subprocess.Popen, name: str, grace: float) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)  # Celery: warm shutdown (finish the current stage)
    try:
        proc.wait(grace)
        return
    except subprocess.TimeoutExpired:
        log.warning("%s did not stop within %.0f s; killing it (its stage will be redelivered)", name, grace)
    proc.kill()
    proc.wait(10)


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app
    from .embedded import EmbeddedRedis, _pdeathsig

    settings = _settings(args)
    embedded = None
    url = settings.redis_url
    if not url:
        embedded = EmbeddedRedis(settings.embedded_path).start()
        url = embedded.url
        log.warning("embedded Redis on %s (set VOLSEG_REDIS_URL to use a Redis server)", embedded.socket)
    settings = _settings(args, redis_url=url)
    worker = None
    try:
        if not args.no_worker:
            cmd = [sys.executable, "-m", "volseg.cli", "worker", "--concurrency", str(args.workers)]
            worker = subprocess.Popen(
                cmd,
                env=_child_env(settings, url),
                cwd=os.getcwd(),
                preexec_fn=_pdeathsig if sys.platform.startswith("linux") else None,
            )
            log.warning(
                "worker started (pid %d, %d process%s)", worker.pid, args.workers, "" if args.workers == 1 else "es"
            )
        app = create_app(settings, broker_label="embedded" if embedded else None)
        config = uvicorn.Config(
            app,
            host=settings.host,
            port=settings.port,
            log_level=settings.log_level.lower(),
            proxy_headers=True,
            timeout_keep_alive=settings.keep_alive_seconds,
            timeout_graceful_shutdown=10,
        )
        server = uvicorn.Server(config)
        # uvicorn re-raises SIGTERM/SIGINT after its shutdown, which would kill this process before
        # the worker and the embedded Redis are stopped: handle the signals here instead.
        server.capture_signals = contextlib.nullcontext

        def _exit(signum, frame):
            if server.should_exit:
                server.force_exit = True
            server.should_exit = True

        signal.signal(signal.SIGTERM, _exit)
        signal.signal(signal.SIGINT, _exit)
        server.run()
        if not server.started:
            return 1
    finally:
        if worker is not None:
            grace = args.shutdown_grace
            if grace is None:  # the worker's own soft shutdown, plus time to hand its message back
                grace = settings.worker_shutdown_timeout + 10.0
            _stop(worker, "the worker", grace)
        if embedded is not None:
            embedded.stop()
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from .embedded import EmbeddedRedis

    extra = {}
    if args.queues:
        extra["queues"] = args.queues
    if args.concurrency:
        extra["worker_concurrency"] = args.concurrency
    settings = _settings(args, **extra)
    embedded = None
    if not settings.redis_url:
        embedded = EmbeddedRedis(settings.embedded_path).start()
        os.environ["VOLSEG_REDIS_URL"] = embedded.url
    else:
        os.environ["VOLSEG_REDIS_URL"] = settings.redis_url
    os.environ["VOLSEG_STORE"] = str(settings.store_path)
    os.environ["VOLSEG_WORKER_CONCURRENCY"] = str(settings.worker_concurrency)
    # SIGTERM = cold shutdown with a soft phase (see worker/celery_app.py): the running stage gets
    # VOLSEG_WORKER_SHUTDOWN_TIMEOUT seconds, then goes back to the queue.  Read by billiard at import.
    os.environ.setdefault("REMAP_SIGTERM", "SIGQUIT")
    if "billiard.common" in sys.modules and os.environ["REMAP_SIGTERM"] == "SIGQUIT":  # pragma: no cover
        log.warning("billiard was imported before the worker started: SIGTERM is a plain warm shutdown")
    from .settings import get_settings

    get_settings.cache_clear()
    from worker.celery_app import app

    argv = [
        "worker",
        "--queues",
        ",".join(settings.queues),
        "--concurrency",
        str(settings.worker_concurrency),
        "--loglevel",
        settings.log_level.upper(),
        "--hostname",
        args.hostname or f"volseg-{os.getpid()}@%h",
        "--without-gossip",
        "--prefetch-multiplier",
        "1",
    ]
    try:
        app.worker_main(argv)
    finally:
        if embedded is not None and embedded.owner:
            embedded.stop()
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    import json
    import time

    from worker.celery_app import broker_url

    from .gc import collect
    from .jobs import JobStore, redis_client
    from .store import ArtifactStore

    settings = _settings(args)
    if not settings.redis_url:
        from .embedded import EmbeddedRedis

        emb = EmbeddedRedis(settings.embedded_path)
        if not emb.ping():
            sys.stderr.write(
                f"volseg gc: no Redis (VOLSEG_REDIS_URL is unset and no embedded Redis answers on {emb.socket})\n"
            )
            return 1
    import redis

    url = broker_url(settings)
    r = redis_client(url)
    try:
        report = collect(
            ArtifactStore(settings.store_path),
            JobStore(r, settings.key_prefix, settings.job_ttl),
            r,
            settings,
            dry_run=args.dry_run,
            now=time.time() + args.ahead if args.ahead else None,
        )
    except (redis.ConnectionError, redis.TimeoutError) as exc:
        where = _without_password(settings.redis_url) if settings.redis_url else "the embedded Redis"
        sys.stderr.write(f"volseg gc: error: cannot reach Redis at {where}: {exc}\n")
        return 1
    if args.json:
        sys.stdout.write(json.dumps(report.as_dict(), indent=2) + "\n")
    else:
        sys.stdout.write(("dry run: " if args.dry_run else "") + report.summary() + "\n")
    return 0


def cmd_apikey(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .auth import new_key
    from .settings import Settings

    if not args.name:  # the entry would be a key without a client name
        sys.stderr.write("volseg apikey: the client name is empty (letters, digits, _ . @ -)\n")
        return 2
    key, entry = new_key(args.name)
    try:
        Settings(api_keys=[entry])
    except ValidationError as exc:
        sys.stderr.write(f"volseg apikey: {exc.errors()[0]['msg']}\n")
        return 2
    sys.stdout.write(
        f"key (give it to the client; it is not stored anywhere):\n  {key}\n"
        f"entry for VOLSEG_API_KEYS (comma-separate several):\n  {entry}\n"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the HTTP API and a worker (embedded Redis unless VOLSEG_REDIS_URL is set)",
        description="Run the web service: the HTTP API and a Celery worker. Settings come from VOLSEG_* "
        "environment variables (see docs/service.md); the options override them.",
    )
    p.add_argument("--host", help="bind address (VOLSEG_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (VOLSEG_PORT, default 8000)")
    p.add_argument("--store", help="artifact store directory (VOLSEG_STORE, default ./var/store)")
    p.add_argument("--redis-url", dest="redis_url", help="Redis URL (VOLSEG_REDIS_URL; default: embedded)")
    p.add_argument("--no-worker", action="store_true", help="run the API alone")
    p.add_argument("--workers", type=at_least_one, default=1, metavar="N",
                   help="worker processes (stages run in parallel)")
    p.add_argument(
        "--shutdown-grace",
        type=float,
        default=None,
        metavar="S",
        help="seconds the worker may take to stop (default: VOLSEG_WORKER_SHUTDOWN_TIMEOUT + 10)",
    )
    p.set_defaults(func=cmd_serve)

    w = subparsers.add_parser(
        "worker",
        help="run a Celery worker alone",
        description="Run a Celery worker for the stage queues (density, eigensolve, segmentation).",
    )
    w.add_argument("--queues", help="comma-separated queues to consume (VOLSEG_QUEUES, default all three)")
    w.add_argument("--concurrency", type=at_least_one, metavar="N",
                   help="processes (VOLSEG_WORKER_CONCURRENCY, default 1)")
    w.add_argument("--hostname", help="Celery node name (default volseg-<pid>@%%h; %%h = host name)")
    w.add_argument("--store", help="artifact store directory (VOLSEG_STORE)")
    w.add_argument("--redis-url", dest="redis_url", help="Redis URL (VOLSEG_REDIS_URL; default: embedded)")
    w.set_defaults(func=cmd_worker)

    g = subparsers.add_parser(
        "gc",
        help="delete expired artifacts, mark lost jobs failed, report what was freed",
        description="Garbage collection of the service's store and job records (the policy is in "
        "docs/hardening.md). Uses the deployment's VOLSEG_* settings (store, Redis, retention).",
    )
    g.add_argument("--dry-run", action="store_true", help="only report what would be freed")
    g.add_argument("--json", action="store_true", help="print the report as JSON")
    g.add_argument("--store", help="artifact store directory (VOLSEG_STORE)")
    g.add_argument("--redis-url", dest="redis_url", help="Redis URL (VOLSEG_REDIS_URL; default: embedded)")
    g.add_argument("--ahead", type=float, default=0.0, metavar="S", help="pretend it is S seconds later")
    g.set_defaults(func=cmd_gc)

    k = subparsers.add_parser(
        "apikey",
        help="make an API key and its hashed VOLSEG_API_KEYS entry",
        description="Print a new random API key and the `name:sha256` entry to add to VOLSEG_API_KEYS "
        "(the service stores only the hash).",
    )
    k.add_argument("name", help="client name (letters, digits, _ . @ -)")
    k.set_defaults(func=cmd_apikey)
