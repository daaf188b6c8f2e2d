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


def test_every_package_the_code_imports_is_installed_by_a_plain_install():
    """What ``pip install .`` (the README's quickstart, the Dockerfile) installs must cover every
    third-party module that volseg, service or worker import, lazily too: the surface baseline's
    ``robust_laplacian`` was once in the ``test`` extra only, so ``--method surface`` failed with
    ModuleNotFoundError on every install but the developers'."""
    import ast
    import importlib.metadata as md
    import sys
    import tomllib

    from packaging.requirements import Requirement

    project = tomllib.loads((live.REPO / "pyproject.toml").read_text())["project"]
    core = {Requirement(r).name.lower().replace("_", "-") for r in project["dependencies"]}
    provided = md.packages_distributions()  # top-level module -> distributions
    needed: dict[str, set[str]] = {}
    for package in ("volseg", "service", "worker"):
        for path in (live.REPO / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                         else [])
                for name in names:
                    top = name.split(".")[0]
                    if top in sys.stdlib_module_names or top in ("volseg", "service", "worker"):
                        continue
                    needed.setdefault(top, set()).add(str(path.relative_to(live.REPO)))
    # the modules of the core requirements and of what they require in turn (celery brings kombu)
    closure, todo = set(), list(core)
    while todo:
        dist = todo.pop()
        if dist in closure:
            continue
        closure.add(dist)
        try:
            requires = md.requires(dist) or []
        except md.PackageNotFoundError:
            continue
        for req in map(Requirement, requires):
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name.lower().replace("_", "-"))
    missing = {top: sorted(where) for top, where in needed.items()
               if not {d.lower().replace("_", "-") for d in provided.get(top, [])} & closure}
    assert not missing, f"imported but not installed by `pip install .`: {missing}"
