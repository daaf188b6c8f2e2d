"""Dockerfile and docker-compose.yml, checked without a Docker engine (none runs here)."""

from __future__ import annotations

import re
import shlex

import yaml

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)

REPO = live.REPO


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = (REPO / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_by_construction():
    ins = dockerfile_instructions()
    stages = [i for i, (w, _) in enumerate(ins) if w == "FROM"]
    assert len(stages) == 2, "build stage and runtime stage"
    runtime = ins[stages[-1] :]
    for word, rest in ins:
        if word == "COPY" and "--from=" not in rest:
            *sources, _dest = shlex.split(rest)
            for src in sources:
                assert (REPO / src).exists(), f"COPY source {src} does not exist"
    users = [rest for w, rest in runtime if w == "USER"]
    assert users and not users[-1].startswith(("root", "0")), "the runtime stage must not run as root"
    assert any(w == "VOLUME" and "/data/store" in rest for w, rest in runtime)
    assert any(w == "ENV" and "VOLSEG_STORE=/data/store" in rest for w, rest in runtime)
    assert any(w == "HEALTHCHECK" and "/healthz" in rest for w, rest in runtime)
    cmd = [rest for w, rest in runtime if w == "CMD"][-1]
    assert '"volseg", "serve"' in cmd
    ignore = (REPO / ".dockerignore").read_text().split()
    assert ".venv" in ignore and ".git" in ignore


def test_compose_by_construction():
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"api", "worker", "redis"} <= set(services)
    for name, svc in services.items():
        assert "healthcheck" in svc, f"{name} has no health check"
    redis_cmd = services["redis"]["command"]
    assert redis_cmd[redis_cmd.index("--maxmemory-policy") + 1] == "noeviction"
    for name in ("api", "worker"):
        svc = services[name]
        assert svc["image"] == "volseg:latest" and svc["build"] == "."
        assert "store:/data/store" in svc["volumes"]
        assert svc["environment"]["VOLSEG_REDIS_URL"].startswith("redis://redis:")
        assert svc["environment"]["VOLSEG_STORE"] == "/data/store"
        assert svc["depends_on"]["redis"]["condition"] == "service_healthy"
        assert svc["read_only"] is True and "/tmp" in svc["tmpfs"]
    assert services["api"]["command"][:3] == ["volseg", "serve", "--no-worker"]
    wcmd = services["worker"]["command"]
    assert wcmd[:2] == ["volseg", "worker"]
    node = wcmd[wcmd.index("--hostname") + 1]
    assert node == "volseg@%h"
    assert "volseg@$${HOSTNAME}" in services["worker"]["healthcheck"]["test"][1]
    assert "store" in compose["volumes"]


def test_cli_commands_in_the_compose_file_exist():
    from volseg.cli import build_parser

    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    parser = build_parser()
    for name in ("api", "worker"):
        args = parser.parse_args(compose["services"][name]["command"][1:])
        assert callable(args.func)
