"""Live processes for the service and worker tests: real Redis, real workers, real HTTP.

* :class:`LiveService` runs ``python -m volseg.cli serve`` (uvicorn + a Celery worker
  child) on a free port with a temporary store, against ``VOLSEG_REDIS_URL`` when it
  is set and against the embedded Redis that ``serve`` starts when it is not; it
  waits for ``/readyz`` and stops the whole process group at the end.
* :class:`LiveWorker` runs ``python -m volseg.cli worker`` alone.

Every run uses its own ``VOLSEG_KEY_PREFIX``, so a shared Redis database (CI's
``redis://127.0.0.1:6379/15``) holds the keys of concurrent or stale runs apart.
"""

from __future__ import annotations

import io
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable

#: Small grid so that a whole job on a 2000-point dumbbell takes seconds.
SMALL_SPEC = {"grid": {"spacing_factor": 1.5}, "eigen": {"k": 6}, "segmentation": {"regions": 2, "modes": [1]}}

#: Limits of the live test server, small enough to test 413 cheaply.
SERVICE_LIMITS = {"VOLSEG_MAX_UPLOAD_BYTES": 2 * 1024 * 1024, "VOLSEG_MAX_POINTS": 100_000}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def external_redis_url() -> str | None:
    url = os.environ.get("VOLSEG_REDIS_URL", "").strip()
    return url or None


def base_env(tmp: Path, redis_url: str | None, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VOLSEG_")}
    env.update(
        VOLSEG_STORE=str(tmp / "store"),
        VOLSEG_EMBEDDED_DIR=str(tmp / "redis"),
        VOLSEG_KEY_PREFIX=f"volseg-test-{secrets.token_hex(4)}",
        VOLSEG_LOG_LEVEL="warning",
        VOLSEG_WORKER_SHUTDOWN_TIMEOUT="3",  # a stage still running at the end of a test is handed back quickly
        PYTHONPATH=os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p),
        PYTHONUNBUFFERED="1",
    )
    if redis_url:
        env["VOLSEG_REDIS_URL"] = redis_url
    if "VOLSEG_SHARED_DATA" in os.environ:
        env["VOLSEG_SHARED_DATA"] = os.environ["VOLSEG_SHARED_DATA"]
    env.update({k: str(v) for k, v in extra.items()})
    return env


class _Proc:
    proc: subprocess.Popen | None = None
    log_path: Path
    env: dict

    def _forget_keys(self) -> None:
        """Delete this run's keys from an external Redis (the embedded one goes away by itself)."""
        url = self.env.get("VOLSEG_REDIS_URL")
        if not url:
            return
        import redis

        from service.jobs import redis_client

        try:
            r = redis_client(url, decode_responses=False)
            keys = list(r.scan_iter(match=self.env["VOLSEG_KEY_PREFIX"] + ":*", count=1000))
            for i in range(0, len(keys), 500):
                r.delete(*keys[i : i + 500])
        except redis.RedisError:
            pass

    def _spawn(self, cmd: list[str], env: dict, cwd: Path) -> None:
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            cmd,
            env=env,
            cwd=cwd,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )

    def log_tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM (graceful: the process stops its children), then SIGKILL the whole group."""
        if self.proc is None:
            return None
        rc = self.proc.poll()
        if rc is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                rc = self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                rc = None
        self._forget_keys()
        try:  # anything left in the session (the worker, its pool, the embedded redis)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if rc is None:
            self.proc.wait(10)
        self._log.close()
        return rc


class LiveService(_Proc):
    """``volseg serve`` in a subprocess."""

    def __init__(self, tmp: Path, redis_url: str | None = None, workers: int = 1, **env: str):
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.redis_url = redis_url
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = base_env(self.tmp, redis_url, **env)
        self.workers = workers
        self.log_path = self.tmp / "serve.log"

    @property
    def store(self) -> Path:
        return Path(self.env["VOLSEG_STORE"])

    def start(self, timeout: float = 90.0) -> "LiveService":
        cmd = [
            PYTHON,
            "-m",
            "volseg.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            str(self.workers),
        ]
        self._spawn(cmd, self.env, self.tmp)
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"volseg serve exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                r = httpx.get(self.url + "/readyz", timeout=5)
                if r.status_code == 200:
                    self.ready = r.json()
                    return self
                last = r.text
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"volseg serve not ready within {timeout} s (last: {last}):\n{self.log_tail()}")

    def client(self, **kw) -> httpx.Client:
        kw.setdefault("timeout", 60)
        return httpx.Client(base_url=self.url, **kw)


class LiveWorker(_Proc):
    """``volseg worker`` alone, on the given Redis URL and store."""

    def __init__(self, tmp: Path, redis_url: str, concurrency: int = 2, queues: str | None = None, **env: str):
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.env = base_env(self.tmp, redis_url, **env)
        self.concurrency = concurrency
        self.queues = queues
        self.log_path = self.tmp / f"worker-{secrets.token_hex(3)}.log"

    def start(self, timeout: float = 60.0) -> "LiveWorker":
        cmd = [PYTHON, "-m", "volseg.cli", "worker", "--concurrency", str(self.concurrency)]
        if self.queues:
            cmd += ["--queues", self.queues]
        self._spawn(cmd, self.env, self.tmp)
        from worker.celery_app import make_celery
        from service.settings import Settings

        app = make_celery(
            Settings(
                redis_url=self.env["VOLSEG_REDIS_URL"],
                key_prefix=self.env["VOLSEG_KEY_PREFIX"],
                store=self.env["VOLSEG_STORE"],
            )
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"volseg worker exited with {self.proc.returncode}:\n{self.log_tail()}")
            if app.control.ping(timeout=0.5):
                return self
        self.stop()
        raise RuntimeError(f"volseg worker did not answer within {timeout} s:\n{self.log_tail()}")


# --------------------------------------------------------------------------- helpers


def ply_bytes(points: np.ndarray, binary: bool = True, **properties: np.ndarray) -> bytes:
    """An ``x y z`` (double) PLY of the points, with any per-point ``properties`` after them."""
    import plyfile

    table = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
                     + [(name, np.asarray(v).dtype.newbyteorder("<")) for name, v in properties.items()])
    for i, c in enumerate("xyz"):
        table[c] = points[:, i]
    for name, values in properties.items():
        table[name] = values
    out = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(table, "vertex")], text=not binary).write(out)
    return out.getvalue()


def e57_bytes(scans: list[dict], poses: list[tuple | None] | None = None) -> bytes:
    """An E57 written by pye57 (libE57Format): one scan per dict of its fields (``cartesianX`` ...),
    each with a pose ``(rotation quaternion w x y z, translation)`` or None; no scans for no points."""
    import tempfile

    import pye57

    with tempfile.TemporaryDirectory() as folder:  # libE57Format writes only to a path
        path = Path(folder) / "scans.e57"
        writer = pye57.E57(str(path), mode="w")
        for scan, pose in zip(scans, poses or [None] * len(scans)):
            rotation, translation = pose or (None, None)
            writer.write_scan_raw(scan, rotation=rotation, translation=translation)
        writer.close()
        return path.read_bytes()


def e57_of_points(points: np.ndarray) -> bytes:
    """One scan of x, y, z (pye57 cannot write an empty scan: no points, no scan)."""
    points = np.atleast_2d(points)
    scans = [{"cartesianX": points[:, 0], "cartesianY": points[:, 1], "cartesianZ": points[:, 2]}]
    return e57_bytes(scans if len(points) else [])


def dumbbell_ply(n: int = 2000, seed: int = 0, binary: bool = True) -> tuple[bytes, np.ndarray]:
    """A dumbbell (two balls on the x axis) as PLY bytes, and its points."""
    from volseg.shapes import dumbbell

    pts = dumbbell(n, seed=seed)
    return ply_bytes(pts, binary), pts


def cad_dumbbell_stl() -> tuple[bytes, int]:
    """A dumbbell as a CAD package exports it: two unit cubes on the x axis (centres ±1.5) joined by a
    bar, 24 vertices and 36 triangles, as binary STL bytes; and its number of distinct vertices."""
    import trimesh

    blocks = [trimesh.creation.box(extents=(1.0, 1.0, 1.0)), trimesh.creation.box(extents=(1.0, 1.0, 1.0)),
              trimesh.creation.box(extents=(2.2, 0.3, 0.3))]
    blocks[0].apply_translation((-1.5, 0.0, 0.0))
    blocks[1].apply_translation((1.5, 0.0, 0.0))
    mesh = trimesh.util.concatenate(blocks)
    return mesh.export(file_type="stl"), 24


def store_as_before_faces(store_root: Path, cloud_id_with_faces: str) -> str:
    """Store a mesh cloud again the way a volseg that kept no faces stored it: its points and
    properties under the id of its points alone, its meta with ``mesh`` but without ``faces``.
    Returns that id (an upgraded service must read such clouds as they are)."""
    from service.store import ArtifactStore
    from volseg.io import cloud_id

    store = ArtifactStore(store_root)
    art = store.get("clouds", cloud_id_with_faces)
    arrays = {k: v for k, v in art.arrays.items() if k != "faces"}
    meta = {k: v for k, v in art.meta.items() if k != "faces"}
    old_id = cloud_id(arrays["points"])
    if not store.exists("clouds", old_id):
        store.put("clouds", old_id, arrays, meta)
    return old_id


def store_as_before_uploads(store_root: Path, points: np.ndarray, properties: np.ndarray, filename: str) -> str:
    """Store a PLY's cloud the way a volseg that kept no uploads stored it: its properties among the
    cloud's arrays, its file's name, format and property names in the cloud's meta, no upload record.
    Returns its id (an upgraded service must describe and label such clouds as before)."""
    from service.store import ArtifactStore
    from volseg.io import cloud_id

    pts = np.ascontiguousarray(points, dtype=np.float64)
    meta = {"points": len(pts), "bbox": {"min": pts.min(axis=0).tolist(), "max": pts.max(axis=0).tolist()},
            "format": "ply", "filename": filename, "properties": list(properties.dtype.names),
            "created_at": time.time(), "faces": False, "mesh": None}
    cid = cloud_id(pts)
    ArtifactStore(store_root).put("clouds", cid, {"points": pts, "properties": properties}, meta)
    return cid


def wait_job(client: httpx.Client, job_id: str, timeout: float = 180.0, poll: float = 0.1) -> tuple[dict, list[dict]]:
    """Poll a job until it is terminal; returns the last view and every view seen."""
    seen = []
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        seen.append(job)
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job, seen
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} not finished after {timeout} s: {json.dumps(job)}")
        time.sleep(poll)


def matched_agreement(labels: np.ndarray, truth: np.ndarray) -> float:
    """Share of points whose label agrees with ``truth`` under the best one-to-one matching of labels."""
    from itertools import permutations

    a = np.unique(labels)
    b = np.unique(truth)
    best = 0
    for perm in permutations(b, min(len(a), len(b))):
        hits = sum(int(np.sum((labels == x) & (truth == y))) for x, y in zip(a, perm, strict=False))
        best = max(best, hits)
    return best / len(labels)


def services_for(env: dict):
    """The API's Services (store, job records, Celery client) for a live worker's environment."""
    from service.api import Services
    from service.jobs import JobStore, redis_client
    from service.settings import Settings
    from service.store import ArtifactStore
    from worker.celery_app import make_celery

    s = Settings(redis_url=env["VOLSEG_REDIS_URL"], store=env["VOLSEG_STORE"], key_prefix=env["VOLSEG_KEY_PREFIX"])
    r = redis_client(s.redis_url)
    return Services(
        settings=s,
        store=ArtifactStore(s.store_path),
        jobs=JobStore(r, s.key_prefix, s.job_ttl),
        redis=r,
        celery=make_celery(s),
    )
