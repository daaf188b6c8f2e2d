"""Settings: one class, every field documented in docs/service.md, limits consistent."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.settings import Settings, settings_table


def test_every_setting_is_documented():
    doc = (live.REPO / "docs" / "service.md").read_text()
    for name in Settings.model_fields:
        assert f"`VOLSEG_{name.upper()}`" in doc, f"VOLSEG_{name.upper()} missing from docs/service.md"
    for line in settings_table().splitlines()[2:]:
        assert line in doc, f"docs/service.md settings table is stale: {line[:60]}…"


def test_env_and_validation(monkeypatch):
    monkeypatch.setenv("VOLSEG_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("VOLSEG_QUEUES", "eigensolve")
    monkeypatch.setenv("VOLSEG_REDIS_URL", "")
    s = Settings()
    assert s.cors_origins == ["http://a.example", "http://b.example"]
    assert s.queues == ["eigensolve"] and s.redis_url is None
    with pytest.raises(ValidationError):
        Settings(queues="render")
    with pytest.raises(ValidationError):
        Settings(visibility_timeout=100)  # shorter than the eigensolve hard limit
    with pytest.raises(ValidationError):
        Settings(density_soft_time_limit=700)  # above the hard limit


def _volseg(*args: str, **env: str):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "volseg.cli", *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env}, cwd=live.REPO)


def test_bad_options_and_variables_of_the_service_commands_are_a_message_not_a_traceback():
    """An out-of-range --port or VOLSEG_* variable used to end in pydantic's traceback, --workers 0 to be taken
    as the default, and `volseg gc` against a Redis that does not answer in redis-py's traceback (with the
    URL's password in it).  Each is now one line naming the problem, before anything starts."""
    for args, env, expected in (
        (("serve", "--port", "99999"), {}, "port: Input should be less than or equal to 65535"),
        (("serve",), {"VOLSEG_PORT": "eighty"}, "port: Input should be a valid integer"),
        (("worker",), {"VOLSEG_VISIBILITY_TIMEOUT": "100"}, "visibility"),
        (("serve", "--workers", "0"), {}, "argument --workers: must be at least 1, got 0"),
        (("worker", "--concurrency", "-1"), {}, "argument --concurrency: must be at least 1, got -1"),
    ):
        r = _volseg(*args, **env)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert expected in r.stderr, r.stderr
    r = _volseg("apikey", "")  # printed an entry ':<hash>' with no client name
    assert r.returncode == 2 and "the client name is empty" in r.stderr and "entry" not in r.stdout
    r = _volseg("gc", "--redis-url", "redis://:hunter2@127.0.0.1:1/0")
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "volseg gc: error: cannot reach Redis at redis://:***@127.0.0.1:1/0" in r.stderr
    assert "hunter2" not in r.stderr


def _get_healthz(sock) -> bytes:
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk:  # the server closed the connection
            return data
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = int(next(v for k, v in (line.split(b":", 1) for line in head.split(b"\r\n")[1:])
                      if k.strip().lower() == b"content-length"))
    while len(body) < length:
        body += sock.recv(4096)
    return head


def test_idle_keep_alive_connection_outlives_a_five_second_poll(service):
    """A client polling every 6 s reuses its connection: the server keeps it open (VOLSEG_KEEP_ALIVE_SECONDS,
    75 s), not uvicorn's 5 s, which closed it under clients polling at about that rate."""
    import socket
    import time

    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as sock:
        assert _get_healthz(sock).startswith(b"HTTP/1.1 200")
        time.sleep(6)
        assert _get_healthz(sock).startswith(b"HTTP/1.1 200")
