"""The lists: ``GET /v1/jobs`` and ``GET /v1/clouds`` on the session's live server.

Newest first, in pages that a client follows by their ``next`` URL, filtered by a job's cloud
and status; deleted and expired jobs leave the list (the index entry the list meets is dropped);
records made before the lists existed are indexed when the app starts; a bad page parameter is a
422 naming it.  The scoping of the lists to an API key's client is in test_hardening_access.py,
the garbage collection's clean-up of the indexes in test_hardening_gc.py.
"""

from __future__ import annotations

import asyncio
import base64
import json
from urllib.parse import parse_qs, urlsplit

import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.jobs import JobStore, redis_client
from service.settings import Settings
from service.store import ArtifactStore
from worker.celery_app import broker_url

PROBLEM = "application/problem+json"


def _upload(client, seed: int, n: int = 1200) -> str:
    data, _ = live.dumbbell_ply(n, seed=seed)
    r = client.post("/v1/clouds", files={"file": (f"list-{seed}.ply", data, "application/octet-stream")})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _submit(client, cloud_id: str) -> str:
    r = client.post("/v1/jobs", json={"cloud_id": cloud_id, "spec": live.SMALL_SPEC})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _pages(client, url: str) -> list[dict]:
    """Every page of a list, following ``next`` from ``url``."""
    pages = []
    while url is not None:
        r = client.get(url)
        assert r.status_code == 200, r.text
        pages.append(r.json())
        url = pages[-1]["next"]
        assert len(pages) < 1000, "the list does not end"
    return pages


def _broker(service) -> str:
    """The session server's Redis URL (the embedded one's when no VOLSEG_REDIS_URL is set)."""
    return broker_url(Settings(redis_url=service.env.get("VOLSEG_REDIS_URL"),
                               embedded_dir=service.env["VOLSEG_EMBEDDED_DIR"]))


def _redis_and_jobs(service):
    r = redis_client(_broker(service))
    return r, JobStore(r, service.env["VOLSEG_KEY_PREFIX"])


@pytest.fixture(scope="module")
def jobs_on_two_clouds(client):
    """Five finished jobs, the third on another cloud: [(job id, cloud id)] in the order made."""
    a, b = _upload(client, 21), _upload(client, 22)
    made = [(_submit(client, b if i == 2 else a), b if i == 2 else a) for i in range(5)]
    for job_id, _ in made:
        job, _ = live.wait_job(client, job_id)
        assert job["status"] == "succeeded", job
    return made


def test_jobs_come_newest_first_in_pages_of_the_limit(client, jobs_on_two_clouds):
    a = jobs_on_two_clouds[0][1]
    mine = [j for j, c in jobs_on_two_clouds if c == a]
    pages = _pages(client, f"/v1/jobs?cloud_id={a}&limit=3")
    assert [len(p["jobs"]) for p in pages] == [3, 1]
    assert [j["id"] for p in pages for j in p["jobs"]] == mine[::-1]
    nxt = parse_qs(urlsplit(pages[0]["next"]).query)
    assert nxt["cloud_id"] == [a] and nxt["limit"] == ["3"] and "cursor" in nxt
    assert pages[-1]["next"] is None
    # every item is the job's own view, as GET /v1/jobs/{id} gives it
    for item in pages[0]["jobs"]:
        assert item == client.get(f"/v1/jobs/{item['id']}").json()
    # the whole list (default page) starts with the newest job of the server
    first = client.get("/v1/jobs").json()
    assert first["jobs"][0]["id"] == jobs_on_two_clouds[-1][0]
    assert len(first["jobs"]) <= 20


def test_jobs_are_filtered_by_status_and_cloud(client, jobs_on_two_clouds):
    b = jobs_on_two_clouds[2][1]
    only_b = client.get(f"/v1/jobs?cloud_id={b}").json()
    assert [j["id"] for j in only_b["jobs"]] == [jobs_on_two_clouds[2][0]] and only_b["next"] is None
    a = jobs_on_two_clouds[0][1]
    done = [j["id"] for p in _pages(client, f"/v1/jobs?cloud_id={a}&status=succeeded&limit=2") for j in p["jobs"]]
    assert done == [j for j, c in jobs_on_two_clouds if c == a][::-1]
    assert client.get(f"/v1/jobs?cloud_id={a}&status=queued").json() == {"jobs": [], "next": None}
    everything_done = [j for p in _pages(client, "/v1/jobs?status=succeeded&limit=100") for j in p["jobs"]]
    assert {j["status"] for j in everything_done} == {"succeeded"}
    assert {j for j, _ in jobs_on_two_clouds} <= {j["id"] for j in everything_done}


def test_a_page_boundary_on_a_tie_of_creation_times_loses_and_repeats_nothing(client, service):
    # five ids in one index under one score, as clocks of a coarse resolution could give
    r, jobs = _redis_and_jobs(service)
    key = f"{service.env['VOLSEG_KEY_PREFIX']}:index:jobs:test-tie"
    ids = [f"tie{i:02d}" + "A" * 16 for i in range(5)] + ["late" + "B" * 16]
    r.zadd(key, {i: 1000.0 for i in ids[:5]})
    r.zadd(key, {ids[5]: 2000.0})
    try:
        walked, after = [], None
        for _ in range(10):  # pages of two, as the list makes them, each from the last one's cursor
            page = []
            for item in jobs.walk_index(key, after, batch=2):
                page.append(item)
                if len(page) == 2:
                    break
            if not page:
                break
            walked += page
            after = (page[-1][1], page[-1][0])
        assert [i for i, _ in walked] == [ids[5]] + sorted(ids[:5], reverse=True)
    finally:
        r.delete(key)


def test_deleted_and_expired_jobs_leave_the_list(client, service):
    cloud = _upload(client, 23)
    made = [_submit(client, cloud) for _ in range(3)]
    for job_id in made:
        assert live.wait_job(client, job_id)[0]["status"] == "succeeded"
    assert client.delete(f"/v1/jobs/{made[0]}").status_code == 204
    r, jobs = _redis_and_jobs(service)
    r.delete(jobs.key(made[1]))  # what the record's TTL does
    everyone = jobs.index_key("jobs", None)
    assert r.zscore(everyone, made[0]) is None  # DELETE took it out of the index itself
    assert r.zscore(everyone, made[1]) is not None  # an expiry cannot
    listed = client.get(f"/v1/jobs?cloud_id={cloud}").json()
    assert [j["id"] for j in listed["jobs"]] == [made[2]]
    assert r.zscore(everyone, made[1]) is None  # the list dropped the entry it met


def test_clouds_come_latest_upload_first_and_an_upload_again_moves_one_up(client):
    first, second = _upload(client, 24), _upload(client, 25)
    order = [c["id"] for p in _pages(client, "/v1/clouds?limit=2") for c in p["clouds"]]
    assert order[:2] == [second, first] and len(order) == len(set(order))
    again = _upload(client, 24)
    assert again == first
    page = client.get("/v1/clouds?limit=1").json()
    assert [c["id"] for c in page["clouds"]] == [first] and page["next"] is not None
    assert page["clouds"][0] == client.get(f"/v1/clouds/{first}").json()
    # a cloud uploaded with its job (multipart POST /v1/jobs) is listed too
    data, _ = live.dumbbell_ply(1200, seed=26)
    r = client.post("/v1/jobs", files={"cloud": ("with-job.ply", data)}, data={"spec": json.dumps(live.SMALL_SPEC)})
    assert r.status_code == 202, r.text
    assert client.get("/v1/clouds?limit=1").json()["clouds"][0]["id"] == r.json()["cloud_id"]
    assert live.wait_job(client, r.json()["id"])[0]["status"] == "succeeded"


def test_records_made_before_the_lists_existed_are_indexed_when_the_app_starts(client, service, jobs_on_two_clouds):
    from service.app import create_app

    r, jobs = _redis_and_jobs(service)
    for kind in ("jobs", "clouds"):
        r.delete(*jobs.index_keys(kind))
    assert client.get("/v1/jobs").json() == {"jobs": [], "next": None}
    assert client.get("/v1/clouds").json() == {"clouds": [], "next": None}
    settings = Settings(redis_url=_broker(service), store=service.store, key_prefix=service.env["VOLSEG_KEY_PREFIX"])
    app = create_app(settings)

    async def start_and_stop():  # the app's start-up indexes what it finds
        async with app.router.lifespan_context(app):
            pass

    asyncio.run(start_and_stop())
    listed = [j["id"] for p in _pages(client, "/v1/jobs?limit=100") for j in p["jobs"]]
    records = {jid: jobs.get(jid) for jid in jobs.iter_ids()}
    assert set(listed) == set(records) and {j for j, _ in jobs_on_two_clouds} <= set(listed)
    assert listed == sorted(records, key=lambda jid: (records[jid].created_at, jid), reverse=True)
    clouds = [c["id"] for p in _pages(client, "/v1/clouds?limit=100") for c in p["clouds"]]
    assert sorted(clouds) == sorted(ArtifactStore(service.store).keys("clouds"))


def _cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


@pytest.mark.parametrize(
    "path, query, field",
    [
        ("/v1/jobs", "limit=0", "limit"),
        ("/v1/jobs", "limit=101", "limit"),
        ("/v1/clouds", "limit=two", "limit"),
        ("/v1/jobs", "cursor=not%20base64", "cursor"),
        ("/v1/jobs", "cursor=" + _cursor("nan|AAAAAAAAAAAAAAAAAAAAAAAA"), "cursor"),
        ("/v1/clouds", "cursor=" + _cursor("1.5|../../etc"), "cursor"),
        ("/v1/clouds", "cursor=" + _cursor("1.5|AAAAAAAAAAAAAAAAAAAAAAAA"), "cursor"),  # a job's cursor
        ("/v1/jobs", "status=done", "status"),
        ("/v1/jobs", "cloud_id=abc", "cloud_id"),
    ],
)
def test_a_bad_page_parameter_is_a_422_naming_it(client, path, query, field):
    r = client.get(f"{path}?{query}")
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == PROBLEM
    assert [e["field"] for e in r.json()["errors"]] == [field]
