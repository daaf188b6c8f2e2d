"""Make the README's pictures of samples/dumbbell.ply with a real ``volseg serve``.

    .venv/bin/python docs/images/generate.py

Starts the service on a free port with a temporary store (like the tests do), uploads
``samples/dumbbell.ply``, runs a 2-region and a 4-region job, and saves what
``GET /v1/jobs/{id}/preview.png`` returns — the labels of both and eigenfunction 1 —
into this directory.  With Debian's ``chromium`` installed it also saves a screenshot of
the page (``GET /``) showing the 2-region job, taken with Playwright's Python client.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SPEC = {"grid": {"spacing_factor": 1.2}, "eigen": {"k": 8}}
CHROMIUM = Path("/usr/bin/chromium")


def _live():
    spec = importlib.util.spec_from_file_location("volseg_test_live", REPO / "tests" / "live.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _job(client, live, cloud_id: str, regions: int) -> str:
    spec = dict(SPEC, segmentation={"regions": regions})
    r = client.post("/v1/jobs", json={"cloud_id": cloud_id, "spec": spec})
    r.raise_for_status()
    job, _ = live.wait_job(client, r.json()["id"], timeout=600)
    if job["status"] != "succeeded":
        raise SystemExit(f"the {regions}-region job did not succeed: {job}")
    return job["id"]


def _page_screenshot(url: str, job_id: str, out: Path) -> None:
    from playwright.sync_api import sync_playwright

    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=args)
        page = browser.new_page(viewport={"width": 1280, "height": 1000})
        page.goto(f"{url}/?job={job_id}")
        page.wait_for_selector("#view[data-colouring=labels]", state="attached", timeout=60_000)
        page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        page.screenshot(path=str(out))
        browser.close()


def main() -> None:
    live = _live()
    with tempfile.TemporaryDirectory() as tmp:
        svc = live.LiveService(Path(tmp), redis_url=live.external_redis_url()).start()
        try:
            with svc.client(timeout=120) as c:
                data = (REPO / "samples" / "dumbbell.ply").read_bytes()
                r = c.post("/v1/clouds", files={"file": ("dumbbell.ply", data, "application/octet-stream")})
                r.raise_for_status()
                cloud = r.json()["id"]
                two, four = _job(c, live, cloud, 2), _job(c, live, cloud, 4)
                pictures = {
                    "dumbbell-labels.png": (two, {}),
                    "dumbbell-4-regions.png": (four, {}),
                    "dumbbell-mode-1.png": (two, {"mode": 1}),
                }
                for name, (job, extra) in pictures.items():
                    r = c.get(f"/v1/jobs/{job}/preview.png", params={"width": 800, "height": 600, **extra})
                    r.raise_for_status()
                    (HERE / name).write_bytes(r.content)
                    print(f"wrote {HERE / name}")
                if CHROMIUM.exists():
                    _page_screenshot(svc.url, two, HERE / "page.png")
                    print(f"wrote {HERE / 'page.png'}")
                else:
                    print(f"no {CHROMIUM}: page screenshot skipped")
        finally:
            svc.stop()


if __name__ == "__main__":
    main()
