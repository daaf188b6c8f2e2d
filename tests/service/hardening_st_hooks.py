"""Schemathesis hooks for the stateful run of tests/service/test_hardening_fuzz.py.

A schema-valid upload body is any bytes, and nearly all bytes are rightly refused — so without
help the state machine would rarely get past ``POST /v1/clouds`` and never follow the links to
jobs and their results.  ``before_call`` swaps the body of half the *positive* uploads for a
small valid cloud in the request's own media type (PLY, XYZ text, CSV, NPY), and gives half the
positive job submissions a cheap spec (the rest keep their generated spec, which the service
mostly refuses with 422 or sizes up front); ``after_call`` waits for half the accepted jobs to
finish, so that the links to their results are followed to 200s as well as 409s.  Negative
cases are never touched, so the checks that invalid input is rejected stay meaningful.  Loaded
with ``SCHEMATHESIS_HOOKS``; ``VOLSEG_ST_BASE_URL`` is the service's URL.
"""

from __future__ import annotations

import io
import json
import random

import numpy as np
import schemathesis

_rng = random.Random(20250101)


def _cloud(seed: int) -> np.ndarray:
    from volseg.shapes import dumbbell

    return dumbbell(300, seed=seed)


def _xyz(points) -> bytes:
    return "\n".join(" ".join(repr(float(v)) for v in row) for row in points).encode()


def _ply(points) -> bytes:
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
    head += "property double x\nproperty double y\nproperty double z\nend_header\n"
    return head.encode() + np.ascontiguousarray(points, dtype="<f8").tobytes()


def _npy(points) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(points, dtype=np.float64), allow_pickle=False)
    return buf.getvalue()


def _positive(case) -> bool:
    """A case that is positive as a whole and in every component (never touch a negative one)."""
    meta = getattr(case, "meta", None)
    if meta is None:
        return True
    try:
        modes = [meta.generation.mode] + [c.mode for c in (meta.components or {}).values()]
    except AttributeError:
        return False
    return all(str(getattr(m, "value", m)).lower() == "positive" for m in modes)


def _log(*parts) -> None:
    import os

    path = os.environ.get("VOLSEG_ST_HOOK_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(" ".join(str(p) for p in parts) + "\n")


@schemathesis.hook
def before_call(context, case, kwargs):
    op = context.operation
    _log(op.method if op else None, op.path if op else None, case.media_type, _positive(case))
    if op is None or op.method.upper() != "POST" or not _positive(case):
        return
    if op.path == "/v1/clouds" and _rng.random() < 0.5:
        pts = _cloud(_rng.randrange(4))
        media = (case.media_type or "").lower()
        if media.startswith("multipart"):
            case.body = {"file": _ply(pts)}
        elif media in ("application/x-ply",):
            case.body = _ply(pts)
        elif media == "text/csv":
            case.body = b"x,y,z\n" + _xyz(pts).replace(b" ", b",")
        elif media == "application/octet-stream":
            case.body = _npy(pts) if _rng.random() < 0.5 else _xyz(pts)
        else:
            case.body = _xyz(pts).decode()
        case.query = None
    elif op.path == "/v1/jobs" and (case.media_type or "").startswith("multipart") and _rng.random() < 0.5:
        case.body = {"cloud": _ply(_cloud(_rng.randrange(4))), "spec": json.dumps(_small_spec())}
    elif op.path == "/v1/jobs" and isinstance(case.body, dict) and "cloud_id" in case.body and _rng.random() < 0.5:
        case.body = {"cloud_id": case.body["cloud_id"], "spec": _small_spec()}


def _small_spec() -> dict:
    return {
        "grid": {"spacing_factor": _rng.choice([1.5, 2.0, 3.0])},
        "eigen": {"k": _rng.choice([4, 6])},
        "segmentation": {"modes": [1], "mu": _rng.choice([5.0, 10.0, 20.0])},
    }


@schemathesis.hook
def after_call(context, case, response):
    """Half the accepted jobs are waited for (≤ 60 s), so that the links to their results answer 200."""
    import os
    import time

    op = context.operation
    _log("->", op.method if op else None, op.path if op else None, response.status_code)
    base = os.environ.get("VOLSEG_ST_BASE_URL")
    if not base or op is None or op.path != "/v1/jobs" or response.status_code != 202 or _rng.random() < 0.5:
        return
    import httpx

    job_id = response.json()["id"]
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        status = httpx.get(f"{base}/v1/jobs/{job_id}", timeout=30).json().get("status")
        if status in ("succeeded", "failed", "cancelled"):
            _log("waited", job_id, status)
            return
        time.sleep(0.2)
