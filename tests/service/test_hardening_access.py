"""Access (issue 7, "must have" 5): API keys, per-client visibility, the per-client job limit,
CORS, ids, no pickle, no request-controlled paths, and the container's non-root, read-only root.

The key tests run a ``volseg serve`` of their own with ``VOLSEG_API_KEYS`` set (two clients);
the read-only-root test runs one as uid 10001 in a mount namespace whose root file system is
read-only except the store and a tmpfs ``/tmp`` (what ``docker-compose.yml`` asks for).
"""

from __future__ import annotations

import concurrent.futures
import io
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest
import yaml

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.auth import key_digest, new_key

PROBLEM = "application/problem+json"
REPO = live.REPO


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    alice, alice_entry = new_key("alice")
    bob, bob_entry = new_key("bob")
    svc = live.LiveService(
        tmp_path_factory.mktemp("keys"),
        redis_url=live.external_redis_url(),
        VOLSEG_API_KEYS=f"{alice_entry},{bob_entry}",
        VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT="2",
        VOLSEG_CORS_ORIGINS="http://app.example",
    )
    # /readyz needs no key, so LiveService.start works unchanged
    svc.start()
    yield svc, alice, bob
    assert svc.stop() == 0, svc.log_tail()


def _as(svc, key: str | None, header: str = "bearer") -> httpx.Client:
    headers = {}
    if key and header == "bearer":
        headers["Authorization"] = f"Bearer {key}"
    elif key:
        headers["X-API-Key"] = key
    return svc.client(headers=headers)


def test_without_a_valid_key_every_v1_request_is_401(keyed):
    svc, alice, _ = keyed
    for key in (None, "vsk_" + secrets.token_urlsafe(32), alice[:-1]):
        with _as(svc, key) as c:
            for method, path in (
                ("GET", "/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA"),
                ("GET", "/v1/clouds/" + "0" * 64),
                ("POST", "/v1/jobs"),
                ("GET", "/v1/nothing-here"),
            ):
                r = c.request(method, path)
                assert r.status_code == 401, (key, path, r.text)
                assert r.headers["content-type"] == PROBLEM and r.json()["code"] == "unauthorized"
                assert r.headers["www-authenticate"].startswith("Bearer")
            # a large upload is refused before its body is read (no key: 401, not 413)
            big = c.post("/v1/clouds", content=b"0" * (3 * 1024 * 1024), headers={"Content-Type": "text/plain"})
            assert big.status_code in (401, 413), big.status_code
    with _as(svc, None) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200
        schema = c.get("/openapi.json").json()
        assert {"bearer", "apiKey"} <= set(schema["components"]["securitySchemes"])
        assert schema["paths"]["/v1/jobs"]["post"]["security"]


def test_keys_are_hashed_at_rest(keyed):
    svc, alice, bob = keyed
    env = psutil.Process(svc.proc.pid).environ()
    assert alice not in env["VOLSEG_API_KEYS"] and bob not in env["VOLSEG_API_KEYS"]
    assert key_digest(alice) in env["VOLSEG_API_KEYS"]
    for p in svc.tmp.rglob("*"):  # nothing the service wrote holds a key
        if p.is_file() and p.stat().st_size < 5_000_000:
            data = p.read_bytes()
            assert alice.encode() not in data and bob.encode() not in data, p


def _upload(c: httpx.Client, name: str, data: bytes) -> str:
    r = c.post("/v1/clouds", files={"file": (name, data)})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _submit(c: httpx.Client, cloud_id: str, spec: dict = live.SMALL_SPEC) -> str:
    r = c.post("/v1/jobs", json={"cloud_id": cloud_id, "spec": spec})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_clients_see_only_their_own_clouds_and_jobs_but_share_the_cache(keyed):
    svc, alice, bob = keyed
    data, _ = live.dumbbell_ply(1500, seed=71)
    with _as(svc, alice) as a, _as(svc, bob, header="x-api-key") as b:
        cid = _upload(a, "mine.ply", data)
        assert a.get(f"/v1/clouds/{cid}").status_code == 200
        unknown = b.get("/v1/clouds/" + "1" * 64)
        theirs = b.get(f"/v1/clouds/{cid}")
        assert theirs.status_code == unknown.status_code == 404
        assert theirs.json()["detail"] == unknown.json()["detail"].replace("1" * 64, cid)  # indistinguishable
        r = b.post("/v1/jobs", json={"cloud_id": cid, "spec": live.SMALL_SPEC})
        assert r.status_code == 404 and r.json()["code"] == "not_found", r.text

        r = a.post("/v1/jobs", json={"cloud_id": cid, "spec": live.SMALL_SPEC})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        job, _ = live.wait_job(a, job_id)
        assert job["status"] == "succeeded", job
        paths = ["", "/labels", "/labels.ply", "/eigenvalues", "/eigenfunctions/1", "/eigenfunctions/1/points"]
        for extra in ("/points.bin", "/preview.png"):  # the web page's routes, where they exist
            if a.get(f"/v1/jobs/{job_id}{extra}").status_code != 404:
                paths.append(extra)
        for path in paths:
            mine = b.get(f"/v1/jobs/{job_id}{path}")
            nobody = b.get(f"/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA{path}")
            assert mine.status_code == nobody.status_code == 404, (path, mine.text)
            assert mine.json()["detail"] == nobody.json()["detail"].replace("AAAAAAAAAAAAAAAAAAAAAAAA", job_id)
        assert b.delete(f"/v1/jobs/{job_id}").status_code == 404
        assert a.get(f"/v1/jobs/{job_id}").status_code == 200  # bob's DELETE did nothing

        # bob uploads the same points: the same cloud id, and alice's cached stages
        r = b.post("/v1/clouds", files={"file": ("copy.ply", data)})
        assert r.status_code == 201 and r.json()["id"] == cid
        assert b.get(f"/v1/clouds/{cid}").status_code == 200
        spec = dict(live.SMALL_SPEC, segmentation={"modes": [1], "mu": 12.0})
        r = b.post("/v1/jobs", json={"cloud_id": cid, "spec": spec})
        assert r.status_code == 202, r.text
        job_b, _ = live.wait_job(b, r.json()["id"])
        assert job_b["status"] == "succeeded"
        assert job_b["stages"]["density"]["cached"] is True and job_b["stages"]["eigensolve"]["cached"] is True
        assert a.get(f"/v1/jobs/{job_b['id']}").status_code == 404


def test_the_lists_hold_only_the_clients_own_jobs_and_clouds(keyed):
    svc, alice, bob = keyed
    with _as(svc, alice) as a, _as(svc, bob, header="x-api-key") as b:
        cid = _upload(a, "only-alice.ply", live.dumbbell_ply(1200, seed=72)[0])
        made = [_submit(a, cid) for _ in range(2)]
        bob_cloud = _upload(b, "only-bob.ply", live.dumbbell_ply(1200, seed=73)[0])
        made_by_bob = _submit(b, bob_cloud)
        lists = {}
        for name, c in (("alice", a), ("bob", b)):
            lists[name] = (
                [j["id"] for j in c.get("/v1/jobs?limit=100").json()["jobs"]],
                [x["id"] for x in c.get("/v1/clouds?limit=100").json()["clouds"]],
            )
        assert made[::-1] == lists["alice"][0][:2] and not set(made) & set(lists["bob"][0])
        assert lists["bob"][0][0] == made_by_bob and made_by_bob not in lists["alice"][0]
        assert cid in lists["alice"][1] and cid not in lists["bob"][1]
        assert bob_cloud in lists["bob"][1] and bob_cloud not in lists["alice"][1]
        for mine, theirs, (job_ids, cloud_ids) in ((a, b, lists["alice"]), (b, a, lists["bob"])):
            for jid in job_ids:
                assert mine.get(f"/v1/jobs/{jid}").status_code == 200 and theirs.get(f"/v1/jobs/{jid}").status_code == 404
            for c in cloud_ids:
                assert mine.get(f"/v1/clouds/{c}").status_code == 200
        # alice's cursor in bob's hands walks bob's list, not hers
        nxt = a.get("/v1/jobs?limit=1").json()["next"]
        assert nxt is not None
        assert {j["id"] for j in b.get(nxt).json()["jobs"]} <= set(lists["bob"][0])
        for c, jid in [(a, j) for j in made] + [(b, made_by_bob)]:  # the next test counts live jobs
            assert live.wait_job(c, jid)[0]["status"] == "succeeded"
    with _as(svc, None) as anonymous:
        for path in ("/v1/jobs", "/v1/clouds"):
            assert anonymous.get(path).status_code == 401


def test_a_client_may_queue_only_so_many_jobs(keyed):
    svc, alice, bob = keyed
    with _as(svc, alice) as a, _as(svc, bob) as b:
        data, _ = live.dumbbell_ply(2000, seed=72)
        cid = a.post("/v1/clouds", files={"file": ("q.ply", data)}).json()["id"]
        b.post("/v1/clouds", files={"file": ("q.ply", data)})
        slow = {"grid": {"spacing_factor": 1.0}, "eigen": {"k": 6}, "segmentation": {"modes": [1]}}
        ids = []
        for i in range(2):
            r = a.post("/v1/jobs", json={"cloud_id": cid, "spec": dict(slow, segmentation={"modes": [1], "mu": 3.0 + i})})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        r = a.post("/v1/jobs", json={"cloud_id": cid, "spec": slow})
        assert r.status_code == 429, r.text
        assert r.headers["content-type"] == PROBLEM and r.json()["code"] == "too_many_jobs"
        assert int(r.headers["retry-after"]) > 0 and "VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT" in r.json()["detail"]
        r = b.post("/v1/jobs", json={"cloud_id": cid, "spec": slow})  # another client is not affected
        assert r.status_code == 202, r.text
        for jid in ids:
            assert live.wait_job(a, jid)[0]["status"] == "succeeded"
        r = a.post("/v1/jobs", json={"cloud_id": cid, "spec": slow})  # finished jobs no longer count
        assert r.status_code == 202, r.text
        live.wait_job(a, r.json()["id"])


def test_the_limit_is_atomic_under_concurrent_submissions(broker_url_for_jobs):
    """50 threads admitting jobs of one client at once: exactly the limit gets in."""
    from service.jobs import JobStore, new_job_id, redis_client

    js = JobStore(redis_client(broker_url_for_jobs), f"volseg-test-{secrets.token_hex(4)}", ttl=600)
    try:
        ids = [new_job_id() for _ in range(50)]
        for jid in ids:
            js.create(jid, "c" * 64, "{}", {"grid": "0" * 64, "eigen": "0" * 64, "segmentation": "0" * 64})
        with concurrent.futures.ThreadPoolExecutor(16) as pool:
            results = list(pool.map(lambda j: js.admit("ip:10.0.0.1", j, 5)[0], ids))
        assert sum(results) == 5
        assert js.admit("ip:10.0.0.2", new_job_id(), 5)[0]  # per client
        admitted = [j for j, ok in zip(ids, results) if ok]
        js.cancel(admitted[0])  # a finished job frees its place
        assert js.admit("ip:10.0.0.1", ids[-1] if not results[-1] else ids[0], 5)[0]
    finally:
        for k in js.r.scan_iter(match=js.prefix + ":*"):
            js.r.delete(k)


@pytest.fixture
def broker_url_for_jobs(service):
    """The session server's Redis (external, or its embedded one)."""
    from service.settings import Settings
    from worker.celery_app import broker_url

    return broker_url(Settings(redis_url=service.env.get("VOLSEG_REDIS_URL"),
                               embedded_dir=service.env["VOLSEG_EMBEDDED_DIR"]))


def test_cors_with_keys(keyed):
    svc, alice, _ = keyed
    with _as(svc, None) as c:
        pre = {"Origin": "http://app.example", "Access-Control-Request-Method": "POST",
               "Access-Control-Request-Headers": "authorization,content-type"}
        r = c.options("/v1/jobs", headers=pre)  # a preflight carries no key and needs none
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "http://app.example"
        assert "authorization" in r.headers["access-control-allow-headers"].lower()
        r = c.options("/v1/jobs", headers=dict(pre, Origin="http://evil.example"))
        assert r.headers.get("access-control-allow-origin") != "http://evil.example"
        r = c.get("/healthz", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in r.headers


def test_job_ids_are_unguessable():
    from service.jobs import new_job_id

    ids = [new_job_id() for _ in range(20000)]
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{24}", i) for i in ids)  # 24 × 6 = 144 random bits
    # no shared prefix or counter: every position takes (nearly) every one of the 64 symbols
    for pos in range(24):
        assert len({i[pos] for i in ids}) == 64, pos


def test_no_pickle_anywhere():
    """Nothing in the service, the workers or the core can deserialise a pickle."""
    from worker.celery_app import app, make_celery

    for a in (app, make_celery()):
        assert a.conf.accept_content == ["json"] and a.conf.result_accept_content == ["json"]
        assert a.conf.task_serializer == a.conf.result_serializer == a.conf.event_serializer == "json"
    for path in list((REPO / "service").rglob("*.py")) + list((REPO / "worker").rglob("*.py")) + list(
        (REPO / "volseg").rglob("*.py")
    ):
        text = path.read_text()
        assert not re.search(r"^\s*(import pickle|from pickle|import cPickle|import dill|import joblib)", text, re.M), path
        assert "allow_pickle=True" not in text.replace(" ", ""), path
        assert "pickle.load" not in text, path
    # the worker-side refusal of a pickled message is tests/worker/test_worker.py::test_a_pickled_message_is_refused


def test_no_path_from_a_request_reaches_the_filesystem(client, service, tmp_path):
    """Hostile names, ids and formats: nothing is created outside the store's fixed layout."""
    before = {p for p in service.tmp.rglob("*")}
    data, _ = live.dumbbell_ply(300, seed=73)
    evil = ["../../../../tmp/volseg-evil.ply", "/etc/passwd.ply", "..\\..\\evil.ply", "a/../../b.ply",
            "evil\x00.ply", "%2e%2e%2fevil.ply", "~root/.ssh/x.ply", "CON.ply", "x" * 300 + ".ply"]
    for name in evil:
        r = client.post("/v1/clouds", files={"file": (name, data)})
        assert r.status_code in (201, 400, 415, 422), (name, r.text)
        if "\x00" not in name:  # a NUL cannot even be sent in a header
            r = client.post("/v1/clouds", content=data, headers={
                "Content-Type": "application/octet-stream", "Content-Disposition": f'attachment; filename="{name}"'})
            assert r.status_code in (201, 400, 415, 422), (name, r.text)
        r = client.post("/v1/clouds", params={"filename": name[:255]}, content=data,
                        headers={"Content-Type": "application/octet-stream"})
        assert r.status_code in (201, 400, 415, 422), (name, r.text)
        if r.status_code == 201:
            assert "/" not in (r.json()["filename"] or "") and ".." not in (r.json()["filename"] or "")
    for path in ("/v1/jobs/..%2F..%2F..%2Fetc%2Fpasswd", "/v1/clouds/..%2F..%2Fclouds", "/v1/jobs/%00" * 3,
                 "/v1/jobs/" + "a" * 20 + "%2F..", "/v1/clouds/" + "a" * 63 + "/"):
        assert client.get(path).status_code in (307, 404, 405, 422), path  # 307: the slash-less URL
    for fmt in ("../ply", "ply/../../x", "%00"):
        r = client.post("/v1/clouds", params={"format": fmt}, content=data,
                        headers={"Content-Type": "application/octet-stream"})
        assert r.status_code in (415, 422), (fmt, r.text)
    assert not list(Path("/tmp").glob("volseg-evil*")) and not Path("/evil.ply").exists()
    layout = re.compile(
        r"^(tmp|corrupt)(/.*)?$|^(clouds|grid|eigen|segmentation|uploads)(/[0-9a-f]{2}(/[0-9a-f]{64}"
        r"(/([A-Za-z0-9_]{1,64}\.npy|meta\.json|manifest\.json))?)?)?$"
    )
    for p in service.store.rglob("*"):
        rel = p.relative_to(service.store).as_posix()
        assert layout.match(rel), rel
    new = {p for p in service.tmp.rglob("*")} - before
    outside = [p for p in new if service.store not in p.parents and p != service.store
               and p.suffix not in (".log",) and "redis" not in p.parts]
    assert not outside, outside


def test_compose_and_dockerfile_harden_the_containers():
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    for name in ("api", "worker"):
        svc = compose["services"][name]
        assert svc["read_only"] is True and "/tmp" in svc["tmpfs"]
        assert [v for v in svc["volumes"] if not v.endswith(":ro")] == ["store:/data/store"]  # the only writable
        assert "ALL" in svc.get("cap_drop", [])
        assert "no-new-privileges:true" in svc.get("security_opt", [])
    text = (REPO / "Dockerfile").read_text()
    runtime = text[text.rindex("FROM ") :]
    user = re.findall(r"^USER\s+(\S+)", runtime, re.M)[-1]
    assert not user.startswith(("root", "0")) and user.split(":")[0] in ("volseg", "10001")
    assert "PYTHONDONTWRITEBYTECODE=1" in runtime  # nothing written next to the code


def _can_unshare() -> bool:
    if sys.platform != "linux" or os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("setpriv"):
        return False
    r = subprocess.run(["unshare", "-m", "--propagation", "private", "true"], capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _can_unshare(), reason="needs root, unshare(1) and setpriv(1) to build the read-only root")
def test_the_service_runs_as_non_root_on_a_read_only_root(tmp_path):
    """volseg serve (API + worker + embedded Redis) as uid 10001, / read-only, only the store and /tmp writable."""
    store = tmp_path / "store"
    store.mkdir()
    os.chown(store, 10001, 10001)
    port = live.free_port()
    log_path = tmp_path / "serve.log"
    # this machine's interpreter lives under /root (mode 700): show uid 10001 that directory alone
    real = os.path.realpath(sys.executable)
    expose = ""
    if real.startswith("/root/"):
        top = "/root/" + real.split("/")[2]
        expose = f"mount --bind {top} /srv && mount -t tmpfs -o mode=755 tmpfs /root && mkdir {top} && " \
                 f"mount --bind /srv {top} && "
    # a checkout (and its venv) under /tmp, as in a clone made with `mktemp -d`, would vanish
    # under the fresh tmpfs: hold its top directory on /media and bind the checkout's entries
    # back into the new /tmp one by one — into directories of mode 755, since mktemp's own
    # directory is 700 and uid 10001 could not enter it
    keep_tmp, restore_tmp = "", ""
    repo_real = os.path.realpath(REPO)
    if repo_real.startswith("/tmp/"):
        top_tmp = "/tmp/" + repo_real.split("/")[2]
        held = "/media/" + os.path.relpath(repo_real, top_tmp)
        keep_tmp = f"mount --bind {top_tmp} /media && "
        restore_tmp = (
            f"mkdir -p -m 755 {repo_real} && for e in {held}/* {held}/.[!.]*; do [ -e \"$e\" ] || continue; "
            f"t={repo_real}/$(basename \"$e\"); if [ -d \"$e\" ]; then mkdir \"$t\"; else touch \"$t\"; fi; "
            "mount --bind \"$e\" \"$t\" || exit 1; done && "
        )
    inner = expose + keep_tmp + " ".join([
        "mount --bind", str(store), "/mnt", "&&",
        "mount -t tmpfs -o size=256m tmpfs /tmp", "&&", restore_tmp,
        "mount -o remount,bind,ro /", "&&",
        "exec setpriv --reuid=10001 --regid=10001 --clear-groups",
        sys.executable, "-m", "volseg.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
    ])
    env = {k: v for k, v in os.environ.items() if not k.startswith("VOLSEG_")}
    env.update(VOLSEG_STORE="/mnt", VOLSEG_EMBEDDED_DIR="/tmp/redis", VOLSEG_LOG_LEVEL="warning",
               PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(REPO), HOME="/tmp", MPLCONFIGDIR="/tmp/mpl")
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(["unshare", "-m", "--propagation", "private", "sh", "-c", inner], env=env,
                                cwd="/tmp", stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, log_path.read_text()[-3000:]
            try:
                if httpx.get(url + "/readyz", timeout=3).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, log_path.read_text()[-3000:]
            time.sleep(0.3)
        for p in psutil.Process(proc.pid).children(recursive=True):
            if "python" in p.name() or "redis" in p.name():
                assert p.uids().effective == 10001, (p.name(), p.uids())
        with httpx.Client(base_url=url, timeout=60) as c:
            data, _ = live.dumbbell_ply(1500, seed=74)
            r = c.post("/v1/clouds", files={"file": ("ro.ply", data)})
            assert r.status_code == 201, r.text
            r = c.post("/v1/jobs", json={"cloud_id": r.json()["id"], "spec": live.SMALL_SPEC})
            assert r.status_code == 202, r.text
            job, _ = live.wait_job(c, r.json()["id"])
            assert job["status"] == "succeeded", job
        assert any(store.glob("eigen/*/*/manifest.json")), "the results are in the store"
        assert "Read-only file system" not in log_path.read_text()
    finally:
        try:
            os.killpg(proc.pid, 15)
            proc.wait(20)
        except Exception:
            pass
        try:
            os.killpg(proc.pid, 9)
        except ProcessLookupError:
            pass


def test_what_a_client_uploaded_besides_the_points_stays_its_own(keyed):
    """The same points are one cloud and share its stages, but the file's name, format and per-point
    properties are the uploader's: bob, uploading alice's points as XYZ, sees neither her file's name
    nor her `secret` column — not in the cloud's view, the list, his labels.ply or its file name."""
    import plyfile

    from volseg.shapes import dumbbell

    svc, alice, bob = keyed
    pts = dumbbell(1300, seed=74)
    secret = np.random.default_rng(74).integers(0, 1_000_000, len(pts)).astype(np.int32)
    xyz = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()).encode()
    with _as(svc, alice) as a, _as(svc, bob, header="x-api-key") as b:
        cid = _upload(a, "alice-private.ply", live.ply_bytes(pts, secret=secret))
        r = b.post("/v1/clouds", files={"file": ("copy.xyz", xyz)})
        assert r.status_code == 201 and r.json()["id"] == cid
        seen = {"bob": r.json(), "alice": a.get(f"/v1/clouds/{cid}").json()}
        assert (seen["bob"]["filename"], seen["bob"]["format"], seen["bob"]["properties"]) == ("copy.xyz", "xyz", [])
        assert (seen["alice"]["filename"], seen["alice"]["format"]) == ("alice-private.ply", "ply")
        assert seen["alice"]["properties"] == ["x", "y", "z", "secret"]
        assert b.get(f"/v1/clouds/{cid}").json() == seen["bob"]
        listed = {x["id"]: x for x in b.get("/v1/clouds?limit=100").json()["clouds"]}
        assert listed[cid] == seen["bob"]
        assert "alice-private" not in b.get("/v1/clouds?limit=100").text

        job_b, job_a = _submit(b, cid), _submit(a, cid)
        for c, jid in ((b, job_b), (a, job_a)):
            assert live.wait_job(c, jid)[0]["status"] == "succeeded"
        r = b.get(f"/v1/jobs/{job_b}/labels.ply")
        assert r.headers["content-disposition"] == 'attachment; filename="copy-2-regions.ply"'
        vertex = plyfile.PlyData.read(io.BytesIO(r.content))["vertex"].data
        assert "secret" not in vertex.dtype.names and len(vertex) == len(pts)
        r = a.get(f"/v1/jobs/{job_a}/labels.ply")
        assert r.headers["content-disposition"] == 'attachment; filename="alice-private-2-regions.ply"'
        np.testing.assert_array_equal(plyfile.PlyData.read(io.BytesIO(r.content))["vertex"].data["secret"], secret)
