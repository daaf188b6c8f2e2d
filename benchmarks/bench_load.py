"""Load benchmark of the web service (issue 7), and the calibration of the job-size estimate.

    python benchmarks/bench_load.py                 # the three load scenarios (a few minutes)
    python benchmarks/bench_load.py --calibrate     # memory/time per node in Ω (for VOLSEG_ESTIMATE_*)
    python benchmarks/bench_load.py --estimate      # the job-size estimate against the density stage

Scenarios, against a live ``volseg serve`` (API + a worker with ``--workers`` processes) on a
free loopback port with a temporary store — the embedded Redis, or ``VOLSEG_REDIS_URL`` with a
key prefix of its own (deleted at the end):

1. ``same``: ``--same`` (50) jobs submitted at once on one new cloud, each with its own
   segmentation (μ differs), so the density and eigensolve stages are shared: reports how many
   jobs computed the eigensolve (must be 1), how many finished, and the wall time.
2. ``different``: ``--different`` (20) jobs at once, each on its own cloud (20 eigensolves).
3. ``polls``: while scenario 2's jobs keep the workers busy, ``--pollers`` (200) concurrent
   clients poll ``GET /v1/jobs/{id}``, each once every ``--poll-interval`` (1 s, the docs' polling
   loop) for ``--poll-seconds`` (20 s): p50/p90/p99/max latency (target: p99 ≤ 50 ms).  Then the
   same clients without pause (``--saturate``, each ``--polls-each`` requests back to back): the
   throughput ceiling, and the latency when 200 requests are always in flight.

Every loop is bounded (a count or a deadline) and everything stays on 127.0.0.1.  The result is
printed as JSON (``--json FILE`` also writes it).  This is a benchmark, not a test: nothing is
asserted, figures are reported (docs/hardening.md).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import live  # noqa: E402  (tests/live.py: LiveService, dumbbell_ply, wait_job)

SPEC = {"grid": {"spacing_factor": 1.5}, "eigen": {"k": 6}, "segmentation": {"regions": 2, "modes": [1]}}


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    i = min(len(s) - 1, max(0, int(round(q / 100.0 * (len(s) - 1)))))
    return s[i]


def _upload(client, n: int, seed: int) -> str:
    data, _ = live.dumbbell_ply(n, seed=seed)
    r = client.post("/v1/clouds", files={"file": (f"bench-{seed}.ply", data, "application/octet-stream")})
    r.raise_for_status()
    return r.json()["id"]


def _submit_all(client, cloud_ids: list[str], specs: list[dict]) -> tuple[list[str], float]:
    """Submit the jobs from as many threads at once; returns their ids and the submit wall time."""
    ids: list[str | None] = [None] * len(specs)
    errors: list[str] = []
    barrier = threading.Barrier(len(specs))

    def one(i: int) -> None:
        import httpx

        with httpx.Client(base_url=client.base_url, timeout=120) as c:
            barrier.wait()
            r = c.post("/v1/jobs", json={"cloud_id": cloud_ids[i], "spec": specs[i]})
            if r.status_code != 202:
                errors.append(f"{r.status_code} {r.text[:200]}")
                return
            ids[i] = r.json()["id"]

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(specs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError(f"{len(errors)} submissions failed: {errors[:3]}")
    return [i for i in ids if i], time.perf_counter() - t0


def _wait_all(client, ids: list[str], timeout: float) -> tuple[dict[str, dict], float]:
    t0 = time.perf_counter()
    done: dict[str, dict] = {}
    deadline = time.monotonic() + timeout
    while len(done) < len(ids) and time.monotonic() < deadline:
        for jid in ids:
            if jid in done:
                continue
            job = client.get(f"/v1/jobs/{jid}").json()
            if job["status"] in ("succeeded", "failed", "cancelled"):
                done[jid] = job
        time.sleep(0.5)
    return done, time.perf_counter() - t0


def scenario_same(client, n_jobs: int, points: int, timeout: float) -> dict:
    cid = _upload(client, points, seed=7001)
    specs = [dict(SPEC, segmentation={"regions": 2, "modes": [1], "mu": 5.0 + i}) for i in range(n_jobs)]
    t0 = time.perf_counter()
    ids, submit_s = _submit_all(client, [cid] * n_jobs, specs)
    done, _ = _wait_all(client, ids, timeout)
    wall = time.perf_counter() - t0
    eig_computed = sum(1 for j in done.values() if j["stages"]["eigensolve"]["cached"] is False)
    dens_computed = sum(1 for j in done.values() if j["stages"]["density"]["cached"] is False)
    return {
        "jobs": n_jobs,
        "points": points,
        "submitted_in_s": round(submit_s, 2),
        "finished": len(done),
        "succeeded": sum(1 for j in done.values() if j["status"] == "succeeded"),
        "density_computed": dens_computed,
        "eigensolve_computed": eig_computed,
        "wall_s": round(wall, 1),
    }


def scenario_different(client, n_jobs: int, points: int, timeout: float, during=None) -> dict:
    cids = [_upload(client, points, seed=8000 + i) for i in range(n_jobs)]
    t0 = time.perf_counter()
    ids, submit_s = _submit_all(client, cids, [SPEC] * n_jobs)
    during_result = during(ids) if during else None
    done, _ = _wait_all(client, ids, timeout)
    wall = time.perf_counter() - t0
    out = {
        "jobs": n_jobs,
        "points": points,
        "submitted_in_s": round(submit_s, 2),
        "finished": len(done),
        "succeeded": sum(1 for j in done.values() if j["status"] == "succeeded"),
        "eigensolve_computed": sum(1 for j in done.values() if j["stages"]["eigensolve"]["cached"] is False),
        "wall_s": round(wall, 1),
    }
    if during_result is not None:
        out["polls"] = during_result
    return out


def poll_storm(
    base_url: str, ids: list[str], pollers: int, *, interval: float = 0.0, seconds: float = 0.0, each: int = 0
) -> dict:
    """``pollers`` concurrent clients on loopback, bounded by ``seconds`` (paced) or ``each`` requests.

    Paced (``interval`` > 0): each client sends one GET every ``interval`` seconds (start times
    spread over the first interval), as a polling client does.  Unpaced: ``each`` GETs back to back.
    """
    import random
    from urllib.parse import urlsplit

    latencies: list[float] = []
    statuses: dict[int, int] = {}
    late: list[float] = []
    host = urlsplit(base_url)

    class RawClient:
        """One keep-alive HTTP/1.1 connection with a minimal reader: httpx's async pool costs the load
        generator more CPU per request than the server spends (it shares the machine's two cores)."""

        def __init__(self):
            self.reader = self.writer = None

        async def get(self, path: str):
            if self.writer is None:
                self.reader, self.writer = await asyncio.open_connection(host.hostname, host.port)
            self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {host.netloc}\r\n\r\n".encode())
            head = await self.reader.readuntil(b"\r\n\r\n")
            status = int(head[9:12])
            length = 0
            for line in head.split(b"\r\n"):
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            body = await self.reader.readexactly(length)
            return types.SimpleNamespace(status_code=status, content=body)

        async def close(self):
            if self.writer is not None:
                self.writer.close()

    async def client_loop(i: int, client: "RawClient") -> None:
        jid = ids[i % len(ids)]
        if interval > 0:
            rnd = random.Random(i)
            t_next = time.perf_counter() + rnd.random() * interval
            end = time.perf_counter() + seconds
            while t_next < end:
                await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
                t = time.perf_counter()
                late.append(max(0.0, t - t_next) * 1000.0)
                r = await client.get(f"/v1/jobs/{jid}")
                latencies.append((time.perf_counter() - t) * 1000.0)
                statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                t_next += interval
        else:
            for _ in range(each):
                t = time.perf_counter()
                r = await client.get(f"/v1/jobs/{jid}")
                latencies.append((time.perf_counter() - t) * 1000.0)
                statuses[r.status_code] = statuses.get(r.status_code, 0) + 1

    async def main() -> float:
        clients = [RawClient() for _ in range(pollers)]
        # open the connections first, so that requests are measured rather than TCP handshakes
        await asyncio.gather(*(c.get("/healthz") for c in clients))
        t0 = time.perf_counter()
        await asyncio.gather(*(client_loop(i, c) for i, c in enumerate(clients)))
        wall = time.perf_counter() - t0
        await asyncio.gather(*(c.close() for c in clients))
        return wall

    wall = asyncio.run(main())
    out = {
        "pollers": pollers,
        "mode": f"each every {interval:g} s for {seconds:g} s" if interval > 0 else f"{each} back to back each",
        "requests": len(latencies),
        "statuses": statuses,
        "wall_s": round(wall, 2),
        "requests_per_s": round(len(latencies) / wall, 1),
        "p50_ms": round(_percentile(latencies, 50), 2),
        "p90_ms": round(_percentile(latencies, 90), 2),
        "p99_ms": round(_percentile(latencies, 99), 2),
        "max_ms": round(max(latencies), 2) if latencies else None,
        "mean_ms": round(statistics.fmean(latencies), 2) if latencies else None,
    }
    if late:  # the load generator's own lateness (it shares the CPUs): large values would void the figures
        out["client_lateness_p99_ms"] = round(_percentile(late, 99), 2)
    return out


def _busy_stages(client, ids: list[str]) -> int:
    n = 0
    for jid in ids:
        job = client.get(f"/v1/jobs/{jid}").json()
        n += sum(1 for s in job["stages"].values() if s["status"] in ("running", "waiting"))
    return n


def run_load(args) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="volseg-bench-load-"))
    env = dict(live.SERVICE_LIMITS)
    env["VOLSEG_MAX_ACTIVE_JOBS_PER_CLIENT"] = str(max(args.same, args.different) + 10)
    env["VOLSEG_LOG_LEVEL"] = "warning"
    svc = live.LiveService(tmp, redis_url=live.external_redis_url(), workers=args.workers, **env).start()
    result: dict = {"workers": args.workers, "broker": svc.ready.get("broker"), "cpus": os.cpu_count()}
    try:
        with svc.client(timeout=120) as client:
            # warm up: one job end to end (imports, first factorisation)
            cid = _upload(client, 600, seed=6999)
            job, _ = live.wait_job(client, client.post("/v1/jobs", json={"cloud_id": cid, "spec": SPEC}).json()["id"])
            result["warmup"] = job["status"]
            if "same" in args.scenarios:
                result["same_cloud"] = scenario_same(client, args.same, args.points, args.timeout)
            if "different" in args.scenarios or "polls" in args.scenarios:

                def during(ids):
                    if "polls" not in args.scenarios:
                        return None
                    deadline = time.monotonic() + 60
                    while _busy_stages(client, ids) < min(2, args.workers) and time.monotonic() < deadline:
                        time.sleep(0.2)
                    out = {}
                    busy_before = _busy_stages(client, ids)
                    paced = poll_storm(
                        svc.url, ids, args.pollers, interval=args.poll_interval, seconds=args.poll_seconds
                    )
                    paced["stages_running_before"] = busy_before
                    paced["stages_running_after"] = _busy_stages(client, ids)
                    out["paced"] = paced
                    if args.saturate:
                        busy_before = _busy_stages(client, ids)
                        sat = poll_storm(svc.url, ids, args.pollers, each=args.polls_each)
                        sat["stages_running_before"] = busy_before
                        sat["stages_running_after"] = _busy_stages(client, ids)
                        out["saturated"] = sat
                    return out

                result["different_clouds"] = scenario_different(
                    client, args.different, args.points, args.timeout, during
                )
    finally:
        svc.stop()
    return result


# --------------------------------------------------------------------------- calibration


_CAL_CHILD = r"""
import json, resource, sys, time
import numpy as np
from volseg.shapes import dumbbell, sphere, balls_in_a_row
from volseg.params import DensityParams, GridParams, EigenParams
from volseg.pipeline import compute_density, compute_eigen
shape, n, sf = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
pts = {"dumbbell": dumbbell, "sphere": sphere, "balls": balls_in_a_row}[shape](n)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t0 = time.perf_counter()
d = compute_density(pts, DensityParams(), GridParams(spacing_factor=sf))
t1 = time.perf_counter()
after_density = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
e = compute_eigen(d, EigenParams())
t2 = time.perf_counter()
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"shape": shape, "points": n, "spacing_factor": sf, "grid_nodes": int(d.grid.n_nodes),
                  "nodes_in_omega": int(d.stats["nodes_in_omega"]), "density_s": t1 - t0, "eigen_s": t2 - t1,
                  "rss_start_mb": base, "rss_after_density_mb": after_density, "peak_mb": peak,
                  "solver": e.stats.get("solver")}))
"""

CAL_LADDER = [
    ("dumbbell", 2000, 1.5),
    ("dumbbell", 2000, 1.0),
    ("dumbbell", 2000, 0.85),
    ("sphere", 6000, 0.85),
    ("balls", 6000, 0.7),
    ("dumbbell", 20000, 1.0),
    ("dumbbell", 20000, 0.85),
]


def run_calibration(args) -> dict:
    rows = []
    for shape, n, sf in CAL_LADDER[: args.rungs]:
        out = subprocess.run(
            [sys.executable, "-c", _CAL_CHILD, shape, str(n), str(sf)],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=1800,
        )
        if out.returncode != 0:
            rows.append({"shape": shape, "points": n, "spacing_factor": sf, "error": out.stderr[-500:]})
            continue
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    ok = [r for r in rows if "error" not in r]
    fit = {}
    if len(ok) >= 2:
        import numpy as np

        x = np.array([r["nodes_in_omega"] for r in ok], dtype=float)
        mem = np.array([r["peak_mb"] for r in ok])
        sec = np.array([r["eigen_s"] for r in ok])
        a, b0 = np.polyfit(x, mem, 1)
        fit = {
            "mb_per_node": float(a),
            "base_mb": float(b0),
            "seconds_per_node_mean": float(np.mean(sec / x)),
            "seconds_per_node_max": float(np.max(sec / x)),
        }
    return {"rungs": rows, "fit": fit}


def run_estimate_accuracy(args) -> dict:
    """service.limits.estimate_grid against what compute_density builds, on a grid of clouds and specs."""
    from service.limits import estimate_grid
    from volseg.params import DensityParams, GridParams
    from volseg.pipeline import compute_density
    from volseg.shapes import balls_in_a_row, dumbbell, sphere

    rows = []
    clouds = [("dumbbell", dumbbell(2000, seed=1)), ("sphere", sphere(6000)), ("balls", balls_in_a_row(6000)),
              ("dumbbell", dumbbell(20000, seed=2))]
    for name, pts in clouds:
        for sf in (1.5, 1.0, 0.85):
            for b0 in (0.3875, 0.1):
                dp, gp = DensityParams(b0=b0), GridParams(spacing_factor=sf)
                d = compute_density(pts, dp, gp)
                e = estimate_grid(pts, dp, gp)
                rows.append({"cloud": f"{name} {len(pts)}", "spacing_factor": sf, "b0": b0,
                             "shape_equal": list(d.grid.shape) == list(e.shape),
                             "nodes_in_omega": int(d.stats["nodes_in_omega"]), "estimate": int(e.omega_nodes),
                             "ratio": round(e.omega_nodes / d.stats["nodes_in_omega"], 4), "estimate_s": e.seconds})
                print(json.dumps(rows[-1]), file=sys.stderr)
    ratios = [r["ratio"] for r in rows]
    return {"rows": rows, "shapes_equal": sum(r["shape_equal"] for r in rows), "cases": len(rows),
            "ratio_min": min(ratios), "ratio_max": max(ratios)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calibrate", action="store_true", help="measure memory and time per node in Ω instead")
    p.add_argument("--estimate", action="store_true", help="check the job-size estimate against the density stage")
    p.add_argument("--rungs", type=int, default=len(CAL_LADDER), help="calibration rungs to run")
    p.add_argument("--scenarios", default="same,different,polls", help="comma-separated: same, different, polls")
    p.add_argument("--same", type=int, default=50, help="jobs on one cloud")
    p.add_argument("--different", type=int, default=20, help="jobs on different clouds")
    p.add_argument("--points", type=int, default=2000, help="points per cloud")
    p.add_argument("--pollers", type=int, default=200, help="concurrent status pollers")
    p.add_argument("--poll-interval", type=float, default=1.0, help="seconds between a poller's requests")
    p.add_argument("--poll-seconds", type=float, default=20.0, help="how long the paced pollers poll")
    p.add_argument("--saturate", action=argparse.BooleanOptionalAction, default=True,
                   help="also the unpaced storm (each poller --polls-each requests back to back)")
    p.add_argument("--polls-each", type=int, default=10, help="GET requests per poller in the unpaced storm")
    p.add_argument("--workers", type=int, default=2, help="worker processes of volseg serve")
    p.add_argument("--timeout", type=float, default=1200, help="seconds to wait for a scenario's jobs")
    p.add_argument("--json", help="also write the result to this file")
    args = p.parse_args(argv)
    args.scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    t0 = time.perf_counter()
    if args.estimate:
        result = run_estimate_accuracy(args)
    else:
        result = run_calibration(args) if args.calibrate else run_load(args)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    result["command"] = " ".join([Path(sys.executable).name, "benchmarks/bench_load.py", *(argv or sys.argv[1:])])
    result["max_rss_mb_of_this_process"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
