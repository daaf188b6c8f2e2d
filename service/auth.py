"""Optional API keys, and who a request comes from.

With ``VOLSEG_API_KEYS`` empty the API is open and a client is its IP address (for the
per-client job limit only: everyone sees everything).  With keys, every request under
``/v1/`` must carry one — ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` — or is
answered 401 before anything else happens (the body is not read).  The setting holds only
the SHA-256 of each key (``name:<hex>``), so neither the environment, the Compose file nor
a leaked config reveals a key; a key is 256 random bits (``volseg apikey NAME`` makes one),
so a plain hash is as good as a slow one here.

A client with a key sees only its own clouds and jobs: another client's ids are answered
404 exactly like ids that do not exist, so ids cannot be probed.  Artifacts stay shared —
two clients uploading the same points get the same cloud id and reuse each other's cached
stages — only the *records* (which client uploaded which cloud, whose job is whose) are
per client.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from starlette.requests import Request

from .problems import problem_response

#: Requests under this prefix need a key when keys are configured.
PROTECTED_PREFIX = "/v1/"
HEADER = "x-api-key"


@dataclass(frozen=True)
class Client:
    """Who sent a request: ``quota`` counts its jobs, ``owner`` scopes what it may see."""

    quota: str
    owner: str = ""
    name: str | None = None


def key_digest(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def new_key(name: str) -> tuple[str, str]:
    """A fresh key and its ``VOLSEG_API_KEYS`` entry (``name:sha256``)."""
    key = "vsk_" + secrets.token_urlsafe(32)
    return key, f"{name}:{key_digest(key)}"


def _presented_key(scope) -> str | None:
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
        elif name == HEADER.encode():
            token = value.decode("latin-1").strip()
            if token:
                return token
    return None


class ApiKeyMiddleware:
    """Answer 401 to ``/v1/`` requests without a known key; record the client in the scope."""

    def __init__(self, app, table: dict[str, str]):
        self.app = app
        self.table = dict(table)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or not scope.get("path", "").startswith(PROTECTED_PREFIX):
            return await self.app(scope, receive, send)
        key = _presented_key(scope)
        name = self.table.get(key_digest(key)) if key else None
        if name is None:
            req = Request(scope)
            detail = "an API key is required" if key is None else "the API key is not valid"
            resp = problem_response(
                req,
                401,
                f"{detail}: send it as 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
                code="unauthorized",
                headers={"WWW-Authenticate": 'Bearer realm="volseg"'},
            )
            return await resp(scope, receive, send)
        scope.setdefault("state", {})["volseg_client"] = Client(quota=f"key:{name}", owner=name, name=name)
        return await self.app(scope, receive, send)


def client_of(request: Request) -> Client:
    """The client of a request: its key's name when keys are on, else its address."""
    c = request.scope.get("state", {}).get("volseg_client")
    if c is not None:
        return c
    host = request.client.host if request.client else "unknown"
    return Client(quota=f"ip:{host}")


def install(app, settings) -> None:
    """Add the key check to ``app`` when ``settings.api_keys`` is set (call before CORS is added)."""
    table = settings.api_key_table()
    if table:
        app.add_middleware(ApiKeyMiddleware, table=table)


def add_security_schemes(schema: dict, settings) -> None:
    """Declare the two ways to send a key in the OpenAPI schema (when keys are on)."""
    if not settings.api_keys:
        return
    comps = schema.setdefault("components", {})
    comps.setdefault("securitySchemes", {}).update(
        {
            "bearer": {"type": "http", "scheme": "bearer", "description": "`Authorization: Bearer <key>`"},
            "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
        }
    )
    for path, ops in schema.get("paths", {}).items():
        if not path.startswith(PROTECTED_PREFIX):
            continue
        for op in ops.values():
            if isinstance(op, dict):
                op["security"] = [{"bearer": []}, {"apiKey": []}]
