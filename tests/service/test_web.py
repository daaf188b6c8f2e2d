"""The browser page (``GET /``) in a real headless Chromium against the live service, and its endpoints.

The browser is Debian's ``chromium`` (``apt-get install chromium``) driven by Playwright's
Python client — Playwright's own browser downloads are never used.  Without
``/usr/bin/chromium`` the browser tests skip with a message; the endpoint tests
(``points.bin``, the assets) still run.  Every page is opened in a context whose requests
to anywhere but the live server are aborted *and* recorded, so a stray request fails
the test that made it.
"""

from __future__ import annotations

import io
import os
import re
import tomllib
from html.parser import HTMLParser
from importlib import resources
from pathlib import Path

import numpy as np
import plyfile
import pytest

from service.web.binary import HEADER, decode
from volseg.output import LABEL_PALETTE, UNLABELLED_COLOUR, label_colors
from volseg.params import Spec, eigen_key, grid_key

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)

CHROMIUM = os.environ.get("VOLSEG_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
#: The form settings of every job the page runs here: a coarse grid, few eigenpairs (seconds).
FORM = {"#k": "6", "#spacing": "1.5"}
JOB_TIMEOUT_MS = 180_000


# --------------------------------------------------------------------------- endpoints (no browser)


def test_points_bin_labels_match_the_api(client, first_job, dumbbell):
    _, pts = dumbbell
    job_id = first_job["job"]["id"]
    r = client.get(f"/v1/jobs/{job_id}/points.bin")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    data = r.content
    n = len(pts)
    assert len(data) == HEADER.size + 12 * n + 1 * n  # uint8 labels
    d = decode(data)
    assert d["n"] == n and d["kind"] == "labels" and d["mode"] == -1 and np.isnan(d["eigenvalue"])
    labels = np.array(client.get(f"/v1/jobs/{job_id}/labels").json()["labels"])
    np.testing.assert_array_equal(d["labels"], labels)
    assert d["count"] == labels.max() + 1 and d["hi"] == labels.max()
    np.testing.assert_allclose(d["positions"] + d["origin"], pts, atol=1e-6 * np.abs(pts).max())
    np.testing.assert_allclose(d["origin"], (pts.min(axis=0) + pts.max(axis=0)) / 2)
    r = client.get(f"/v1/jobs/{job_id}/points.bin", params={"positions": "false"})
    assert len(r.content) == HEADER.size + n and decode(r.content)["positions"] is None
    np.testing.assert_array_equal(decode(r.content)["labels"], labels)


def test_points_bin_mode_matches_the_eigenfunction_at_the_points(client, first_job):
    job_id = first_job["job"]["id"]
    r = client.get(f"/v1/jobs/{job_id}/points.bin", params={"mode": 1})
    assert r.status_code == 200, r.text
    d = decode(r.content)
    ref = client.get(f"/v1/jobs/{job_id}/eigenfunctions/1/points").json()
    values = np.array([np.nan if v is None else v for v in ref["values"]])
    assert d["kind"] == "values" and d["mode"] == 1 and d["n"] == len(values)
    np.testing.assert_allclose(d["values"], values.astype(np.float32), rtol=1e-6, equal_nan=True)
    assert d["eigenvalue"] == pytest.approx(ref["eigenvalue"], rel=1e-6)
    finite = values[np.isfinite(values)]
    assert d["lo"] == pytest.approx(finite.min(), rel=1e-6) and d["hi"] == pytest.approx(finite.max(), rel=1e-6)
    assert d["count"] == int(np.isnan(values).sum())


def test_points_bin_errors(client, first_job):
    job_id = first_job["job"]["id"]
    for params, status in [({"mode": 63}, 404), ({"mode": -1}, 422), ({"mode": "x"}, 422), ({"positions": "maybe"}, 422)]:
        r = client.get(f"/v1/jobs/{job_id}/points.bin", params=params)
        assert r.status_code == status and r.headers["content-type"] == "application/problem+json", (params, r.text)
    r = client.get("/v1/jobs/AAAAAAAAAAAAAAAAAAAAAAAA/points.bin")
    assert r.status_code == 404 and r.json()["code"] == "not_found"


def test_openapi_documents_the_binary_format_and_leaves_the_page_out(client):
    paths = client.get("/openapi.json").json()["paths"]
    op = paths["/v1/jobs/{job_id}/points.bin"]["get"]
    assert "VSPOINTS" in op["description"] and "float32" in op["description"]
    assert "application/octet-stream" in op["responses"]["200"]["content"]
    assert {p["name"] for p in op["parameters"]} >= {"job_id", "mode", "positions"}
    assert "/" not in paths and not any(p.startswith("/ui") for p in paths)


def test_page_and_assets_are_served_from_the_package(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "script-src 'self'" in csp and "connect-src 'self'" in csp
    for src in re.findall(r'(?:src|href)="(/ui/[^"]+)"', r.text):
        a = client.get(src)
        assert a.status_code == 200, src
        assert a.content == resources.files("service.web").joinpath("static", src.removeprefix("/ui/")).read_bytes()
    assert "http://" not in r.text and "https://" not in r.text  # nothing from elsewhere
    for name in ("app.js", "viewer.js", "style.css"):
        text = client.get(f"/ui/{name}").text
        assert not re.search(r"""(?:src=|url\(|import |fetch\()["']?https?://""", text), name
    bad = client.get("/ui/secret.txt")
    assert bad.status_code == 404 and bad.headers["content-type"] == "application/problem+json"
    assert client.get("/ui/..%2Fapi.py").status_code == 404


def test_palette_is_the_ply_palette(client):
    pal = client.get("/ui/palette.json").json()
    assert pal["labels"] == LABEL_PALETTE.tolist() and pal["unlabelled"] == UNLABELLED_COLOUR.tolist()
    assert len(pal["diverging"]) >= 3


def test_the_first_labels_stand_out_from_the_views_background():
    """The colours of labels 0-7 (automatic partitions have 7.3 regions on the benchmark) contrast by
    at least 2.5:1 (WCAG relative luminance) with the dark background of the page's view and of
    preview.png, and are told apart from one another and from the unlabelled grey; the palette's
    black (1.46:1) made the eighth region vanish."""
    from service.web.colours import BACKGROUND

    def luminance(rgb):
        c = np.asarray(rgb, dtype=np.float64) / 255.0
        c = np.where(c <= 0.03928, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        return float(c @ [0.2126, 0.7152, 0.0722])

    background = luminance([int(BACKGROUND[i:i + 2], 16) for i in (1, 3, 5)])
    css = (live.REPO / "service" / "web" / "static" / "style.css").read_text()
    assert f"--view-bg: {BACKGROUND.lower()};" in css.lower()  # the page's view has the previews' background
    first = LABEL_PALETTE[:8]
    for rgb in first:
        lum = luminance(rgb)
        assert (max(lum, background) + 0.05) / (min(lum, background) + 0.05) >= 2.5, rgb
    colours = np.vstack([first, UNLABELLED_COLOUR]).astype(np.int64)
    gaps = np.abs(colours[:, None, :] - colours[None, :, :]).sum(axis=2)
    assert gaps[np.triu_indices(len(colours), 1)].min() >= 60


def test_static_files_are_package_data():
    config = tomllib.loads((live.REPO / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["service"]
    static = live.REPO / "service" / "web" / "static"
    files = sorted(p for p in static.iterdir() if p.is_file())
    assert {p.name for p in files} >= {"index.html", "app.js", "viewer.js", "style.css"}
    for p in files:
        rel = p.relative_to(live.REPO / "service").as_posix()
        assert any(Path(rel).match(g) for g in globs), f"{rel} is not package data ({globs})"


class _Inputs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.inputs: dict[str, dict] = {}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "input" and "id" in a:
            self.inputs[a["id"]] = a


def test_form_defaults_are_the_spec_defaults():
    html = resources.files("service.web").joinpath("static", "index.html").read_text()
    p = _Inputs()
    p.feed(html)
    spec = Spec()
    assert int(p.inputs["k"]["value"]) == spec.eigen.k
    assert float(p.inputs["spacing"]["value"]) == spec.grid.spacing_factor
    assert int(p.inputs["regions"]["value"]) == spec.segmentation.regions


# --------------------------------------------------------------------------- the browser


@pytest.fixture(scope="module")
def playwright():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM}: install Debian's (apt-get install chromium) for the browser tests")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:  # pragma: no cover - it is in the test extras
        pytest.skip("the playwright Python client is not installed")
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(playwright):
    b = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
    try:
        yield b
    finally:
        b.close()


class Page:
    """A page in its own context, with every request and console error recorded."""

    def __init__(self, browser, service, **context):
        self.origin = service.url
        context.setdefault("viewport", {"width": 1280, "height": 900})
        self.context = browser.new_context(accept_downloads=True, **context)
        self.requests: list[str] = []
        self.errors: list[str] = []
        self.context.route(re.compile(r"^(?!" + re.escape(self.origin) + r"/).*"), lambda route: route.abort())
        self.page = self.context.new_page()
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))

    def open(self, query: str = "") -> "Page":
        self.page.goto(self.origin + "/" + query)
        self.page.wait_for_selector("body[data-ready=true]", state="attached")
        return self

    def foreign(self) -> list[str]:
        return [u for u in self.requests if not (u.startswith(self.origin + "/") or u.startswith(("data:", "blob:")))]

    def settle(self) -> None:
        """Wait until the view has drawn what was last asked of it (two animation frames)."""
        self.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")

    def view_pixels(self, path: Path | None = None) -> np.ndarray:
        from PIL import Image

        self.settle()
        png = self.page.locator("#view").screenshot()
        if path is not None:
            path.write_bytes(png)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)

    def run_job(self, cloud: Path, **fields) -> str:
        """Upload through the page's file input, press Segment, wait for the 3-D view; the job id."""
        pg = self.page
        pg.set_input_files("#file", str(cloud))
        pg.wait_for_selector("#run:not([disabled])")
        for sel, value in {**FORM, **fields}.items():
            pg.fill(sel, value)
        before = pg.get_attribute("#view", "data-job")
        pg.click("#run")
        pg.wait_for_function(
            "(before) => { const v = document.getElementById('view');"
            " const done = document.querySelector('#job-error:not([hidden])');"
            " return done || (v.dataset.colouring === 'labels' && v.dataset.job && v.dataset.job !== before); }",
            arg=before,
            timeout=JOB_TIMEOUT_MS,
        )
        assert pg.is_hidden("#job-error"), pg.inner_text("#job-error")
        return pg.get_attribute("#view", "data-job")

    def close(self) -> None:
        self.context.close()


def palette_counts(img: np.ndarray, colours, tol: int = 2) -> list[int]:
    return [int(np.all(np.abs(img - np.asarray(c, dtype=np.int16)) <= tol, axis=-1).sum()) for c in colours]


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("web-screenshots")
    print(f"screenshots of the page: {d}")
    return d


@pytest.fixture(scope="module")
def cloud_file(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """A dumbbell no other test uploads (its first job computes every stage)."""
    data, pts = live.dumbbell_ply(1500, seed=6)
    path = tmp_path_factory.mktemp("web-cloud") / "web-dumbbell.ply"
    path.write_bytes(data)
    return path, pts


@pytest.fixture(scope="module")
def session(browser, service, cloud_file, shots):
    """One page that has uploaded the dumbbell through its file input and run a job on it."""
    p = Page(browser, service).open()
    assert not p.errors, p.errors
    p.page.screenshot(path=str(shots / "page-empty.png"), full_page=True)
    job_id = p.run_job(cloud_file[0])
    p.page.screenshot(path=str(shots / "page-labels.png"), full_page=True)
    p.job_id = job_id
    yield p
    p.close()


def test_page_loads_with_no_console_error_and_no_foreign_request(browser, service, shots):
    p = Page(browser, service).open()
    try:
        p.settle()
        assert p.errors == []
        assert p.foreign() == []
        assert p.requests[0] == service.url + "/" and any(u.endswith("/ui/viewer.js") for u in p.requests)
        assert p.page.get_attribute("#view", "data-renderer") in ("webgl", "2d")
        # every form control has a label (or an aria-label), and the canvas says how to use it
        unlabelled = p.page.evaluate(
            """() => [...document.querySelectorAll('input, select, textarea')]
                 .filter(e => !(e.labels && e.labels.length) && !e.getAttribute('aria-label')
                              && !e.getAttribute('aria-labelledby'))
                 .map(e => e.id || e.name || e.outerHTML)"""
        )
        assert unlabelled == []
        assert "arrow keys" in p.page.get_attribute("#view", "aria-label")
        # every number the form starts with, and the tests' own, is one the browser calls valid (a
        # step of 0.05 from the minimum 0.11 once made the default spacing 0.85 :invalid)
        invalid = p.page.evaluate(
            """values => [...document.querySelectorAll('input[type=number]')].flatMap(e => {
                 const out = e.validity.valid ? [] : [e.id + '=' + e.value];
                 if (values[e.id] !== undefined) {
                   e.value = values[e.id];
                   if (!e.validity.valid) out.push(e.id + '=' + e.value);
                 }
                 return out; })""",
            {k.lstrip("#"): v for k, v in FORM.items()},
        )
        assert invalid == []
    finally:
        p.close()


def test_uploading_through_the_file_input_runs_a_job_to_completion(session, client, cloud_file):
    _, pts = cloud_file
    pg = session.page
    assert pg.inner_text("#cloud-points") == f"{len(pts):,}"
    assert "x " in pg.inner_text("#cloud-bbox")
    job = client.get(f"/v1/jobs/{session.job_id}").json()
    assert job["status"] == "succeeded"
    assert job["spec"]["eigen"]["k"] == 6 and job["spec"]["grid"]["spacing_factor"] == 1.5
    for stage in ("density", "eigensolve", "segmentation"):
        row = pg.locator(f'#stages tr[data-stage="{stage}"]')
        assert row.locator(".st").inner_text().startswith("succeeded")
        assert float(row.locator(".sec").inner_text()) >= 0
        assert row.locator(".cached").inner_text() == ("cached" if job["stages"][stage]["cached"] else "computed")
    assert "finished" in pg.inner_text("#job-status")
    assert pg.is_hidden("#cancel") and pg.is_enabled("#run")  # ready for another run on the cloud
    assert session.errors == [] and session.foreign() == []


def test_canvas_shows_at_least_two_label_colours(session, client, shots):
    img = session.view_pixels(shots / "view-labels.png")
    labels = np.array(client.get(f"/v1/jobs/{session.job_id}/labels").json()["labels"])
    counts = palette_counts(img, LABEL_PALETTE[: labels.max() + 1])
    assert sum(c >= 50 for c in counts) >= 2, counts
    # the legend lists every region with its size, in the same colours
    rows = session.page.locator("#legend tbody tr")
    assert rows.count() == len(np.unique(labels))
    sizes = [int(rows.nth(i).locator("td").first.inner_text().replace(",", "")) for i in range(rows.count())]
    assert sizes == np.bincount(labels).tolist()
    # every region asked for is there: no note under the legend
    assert session.page.is_hidden("#regions-note")


def test_fewer_regions_than_asked_for_are_explained_under_the_legend(browser, service, client, tmp_path):
    """64 regions asked of a cloud of 300 points, where no region may keep fewer than 8: the page
    shows as many as there are and says, under the legend, how many of the 64 and why — the API's
    regions_short."""
    data, _ = live.dumbbell_ply(300, seed=9)
    path = tmp_path / "small-dumbbell.ply"
    path.write_bytes(data)
    p = Page(browser, service).open()
    try:
        job_id = p.run_job(path, **{"#regions": "64"})
        short = client.get(f"/v1/jobs/{job_id}/segmentation").json()["regions_short"]
        assert short is not None and short["requested"] == 64 and 2 <= short["found"] < 64
        labels = np.array(client.get(f"/v1/jobs/{job_id}/labels").json()["labels"])
        assert np.unique(labels).size == short["found"] == p.page.locator("#legend tbody tr").count()
        assert p.page.is_visible("#regions-note")
        note = p.page.inner_text("#regions-note")
        assert note == f"{short['found']} of the 64 regions asked for: {short['reason']}.", note
        assert "no region could be split further into parts of at least 8 points" in note
        assert p.errors == [] and p.foreign() == []
    finally:
        p.close()


def test_download_button_yields_the_labelled_ply_of_the_api(session, client, tmp_path):
    pg = session.page
    with pg.expect_download() as info:
        pg.click("#dl-ply")
    download = info.value
    path = tmp_path / download.suggested_filename
    download.save_as(str(path))
    assert download.suggested_filename.endswith(".ply")
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    labels = np.array(client.get(f"/v1/jobs/{session.job_id}/labels").json()["labels"])
    np.testing.assert_array_equal(vertex["label"], labels)
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    np.testing.assert_array_equal(colours, label_colors(labels))
    assert path.read_bytes() == client.get(f"/v1/jobs/{session.job_id}/labels.ply").content
    assert pg.is_hidden("#dl-faces")  # a point cloud has no faces
    with pg.expect_download() as info:
        pg.click("#dl-csv")
    rows = Path(info.value.path()).read_text().splitlines()
    assert rows[0] == "index,label" and [int(r.split(",")[1]) for r in rows[1:]] == labels.tolist()
    with pg.expect_download() as info:
        pg.click("#dl-npy")
    np.testing.assert_array_equal(np.load(info.value.path()), labels)


def test_switching_to_an_eigenfunction_changes_the_colours(session, client, shots):
    pg = session.page
    before = session.view_pixels()
    pal = LABEL_PALETTE[:2]
    assert min(palette_counts(before, pal)) >= 50
    options = pg.locator("#colour-by option").all_inner_texts()
    k = client.get(f"/v1/jobs/{session.job_id}/eigenvalues").json()["eigenvalues"]
    assert len(options) == 1 + (len(k) - 1)  # labels + every non-constant mode
    pg.select_option("#colour-by", "1")
    pg.wait_for_selector("#view[data-colouring=mode-1]", state="attached")
    after = session.view_pixels(shots / "view-mode-1.png")
    changed = np.any(np.abs(before - after) > 24, axis=-1).mean()
    assert changed > 0.02, f"only {changed:.1%} of the view changed"
    assert sum(palette_counts(after, pal)) < sum(palette_counts(before, pal)) / 10
    blue = ((after[..., 2] - after[..., 0]) > 60).sum()
    red = ((after[..., 0] - after[..., 2]) > 60).sum()
    assert blue > 50 and red > 50, (blue, red)  # a diverging map, both signs
    assert "λ =" in pg.inner_text("#legend")
    pg.select_option("#colour-by", "labels")
    pg.wait_for_selector("#view[data-colouring=labels]", state="attached")
    assert min(palette_counts(session.view_pixels(), pal)) >= 50
    assert session.errors == [] and session.foreign() == []


def test_keyboard_and_buttons_move_the_view(session):
    pg = session.page

    def inner() -> np.ndarray:  # without the border, where the focus ring is drawn
        return session.view_pixels()[8:-8, 8:-8]

    start = inner()
    pg.focus("#view")
    for _ in range(4):
        pg.keyboard.press("ArrowLeft")
    turned = inner()
    assert np.any(np.abs(start - turned) > 24, axis=-1).mean() > 0.01
    pg.keyboard.press("+")
    pg.keyboard.press("Shift+ArrowUp")
    assert np.any(inner() != turned)
    pg.keyboard.press("0")  # reset
    np.testing.assert_array_equal(inner(), start)
    pg.click("#zoom-in")
    zoomed = inner()
    assert (palette_counts(zoomed, LABEL_PALETTE[:1])[0] > palette_counts(start, LABEL_PALETTE[:1])[0])
    pg.click("#reset-view")
    np.testing.assert_array_equal(inner(), start)
    pg.fill("#point-size", "8")
    pg.dispatch_event("#point-size", "input")
    bigger = inner()
    assert sum(palette_counts(bigger, LABEL_PALETTE[:2])) > 1.5 * sum(palette_counts(start, LABEL_PALETTE[:2]))
    pg.fill("#point-size", "4")
    pg.dispatch_event("#point-size", "input")
    # every control can be reached with the Tab key
    pg.focus("#file")
    seen = set()
    for _ in range(80):
        pg.keyboard.press("Tab")
        seen.add(pg.evaluate("() => document.activeElement.id"))
    assert {"regions", "k", "spacing", "run", "view", "colour-by", "point-size", "dl-ply", "dl-csv"} <= seen, seen


def test_rerun_with_other_modes_shows_cached_stages(session, client):
    pg = session.page
    first = session.job_id
    pg.check("#mode-1")
    pg.check("#mode-2")
    pg.click("#run")
    pg.wait_for_function(
        "(first) => { const v = document.getElementById('view');"
        " return v.dataset.colouring === 'labels' && v.dataset.job && v.dataset.job !== first; }",
        arg=first,
        timeout=JOB_TIMEOUT_MS,
    )
    second = pg.get_attribute("#view", "data-job")
    job = client.get(f"/v1/jobs/{second}").json()
    assert job["cloud_id"] == client.get(f"/v1/jobs/{first}").json()["cloud_id"]
    assert job["spec"]["segmentation"]["modes"] == [1, 2]
    for stage in ("density", "eigensolve"):
        assert job["stages"][stage]["cached"] is True
        assert pg.locator(f'#stages tr[data-stage="{stage}"] .cached').inner_text() == "cached"
    assert pg.locator('#stages tr[data-stage="segmentation"] .cached').inner_text() == "computed"
    assert "from the cache" in pg.inner_text("#job-status")
    assert pg.locator("#history li").count() == 2
    assert "cached: density, eigensolve" in pg.locator("#history li").nth(1).inner_text()
    assert pg.get_attribute("#dl-ply", "href") == f"/v1/jobs/{second}/labels.ply"
    session.page.uncheck("#mode-1")
    session.page.uncheck("#mode-2")
    assert session.errors == [] and session.foreign() == []


def test_a_reload_lists_the_earlier_runs_on_the_cloud_and_shows_one(browser, service, session, client):
    """The page opened at ?job=<first run> (a reload, a shared link) lists every run on the cloud —
    from GET /v1/jobs?cloud_id=… — oldest first, and a later run's Show button draws that run."""
    first = session.job_id
    cloud_id = client.get(f"/v1/jobs/{first}").json()["cloud_id"]
    runs = [j["id"] for j in client.get(f"/v1/jobs?cloud_id={cloud_id}").json()["jobs"]][::-1]
    assert len(runs) >= 2 and runs[0] == first  # the session's first run and the re-run of the test before
    p = Page(browser, service).open(f"?job={first}")
    try:
        pg = p.page
        pg.wait_for_function("(first) => document.getElementById('view').dataset.job === first", arg=first,
                             timeout=JOB_TIMEOUT_MS)
        pg.wait_for_function("(n) => document.querySelectorAll('#history li').length === n", arg=len(runs))
        items = pg.locator("#history li")
        assert [items.nth(i).get_attribute("data-job") for i in range(len(runs))] == runs
        assert items.nth(0).get_attribute("aria-current") == "true"
        assert "k = 6" in items.nth(0).inner_text() and "modes 1, 2" not in items.nth(0).inner_text()
        assert "modes 1, 2" in items.nth(1).inner_text() and "cached: density, eigensolve" in items.nth(1).inner_text()
        items.nth(1).locator("button").click()
        pg.wait_for_function("(id) => document.getElementById('view').dataset.job === id", arg=runs[1],
                             timeout=JOB_TIMEOUT_MS)
        assert pg.get_attribute("#dl-ply", "href") == f"/v1/jobs/{runs[1]}/labels.ply"
        assert p.errors == [] and p.foreign() == []
    finally:
        p.close()


def test_readable_at_a_phone_width(browser, service, session, shots):
    p = Page(browser, service, viewport={"width": 375, "height": 740}, device_scale_factor=2, is_mobile=True)
    try:
        p.open(f"?job={session.job_id}")
        p.page.wait_for_selector("#view[data-colouring=labels]", state="attached", timeout=JOB_TIMEOUT_MS)
        p.page.screenshot(path=str(shots / "page-phone.png"), full_page=True)
        # the job's settings are in the form, ready to be varied
        assert p.page.input_value("#k") == "6" and p.page.input_value("#spacing") == "1.5"
        width = p.page.evaluate("() => document.documentElement.scrollWidth")
        assert width <= 375, f"the page is {width} px wide at a 375 px viewport"
        box = p.page.locator("#view").bounding_box()
        assert box["width"] <= 375 and box["height"] >= 200
        assert min(palette_counts(p.view_pixels(), LABEL_PALETTE[:2])) >= 50
        font = p.page.evaluate("() => parseFloat(getComputedStyle(document.querySelector('.help')).fontSize)")
        assert font >= 13
        assert p.errors == [] and p.foreign() == []
    finally:
        p.close()


@pytest.fixture(scope="module")
def browser_without_webgl(playwright):
    """A second Chromium with WebGL switched off, as on machines without it."""
    b = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS + ["--disable-webgl"], headless=True)
    try:
        yield b
    finally:
        b.close()


@pytest.mark.parametrize("where", ["no WebGL", "?renderer=2d"])
def test_canvas_fallback_draws_the_labels(request, browser, service, session, shots, where):
    if where == "no WebGL":
        p = Page(request.getfixturevalue("browser_without_webgl"), service).open(f"?job={session.job_id}")
    else:
        p = Page(browser, service).open(f"?renderer=2d&job={session.job_id}")
    try:
        p.page.wait_for_selector("#view[data-colouring=labels]", state="attached", timeout=JOB_TIMEOUT_MS)
        assert p.page.get_attribute("#view", "data-renderer") == "2d"
        assert "canvas-2D fallback" in p.page.inner_text("#renderer-note")
        img = p.view_pixels(shots / f"view-labels-2d-{'nowebgl' if where == 'no WebGL' else 'forced'}.png")
        assert min(palette_counts(img, LABEL_PALETTE[:2])) >= 50
        p.page.select_option("#colour-by", "2")
        p.page.wait_for_selector("#view[data-colouring=mode-2]", state="attached")
        assert sum(palette_counts(p.view_pixels(), LABEL_PALETTE[:2])) < sum(palette_counts(img, LABEL_PALETTE[:2])) / 10
        p.page.focus("#view")
        p.page.keyboard.press("ArrowRight")
        assert p.page.get_attribute("#view", "data-renderer") == "2d"
        assert p.errors == [] and p.foreign() == []
    finally:
        p.close()


def test_a_cad_stl_shows_its_vertices_and_the_points_added_on_its_faces(browser, service, client, tmp_path):
    data, corners = live.cad_dumbbell_stl()
    path = tmp_path / "bracket.stl"
    path.write_bytes(data)
    p = Page(browser, service).open()
    try:
        p.page.set_input_files("#file", str(path))
        p.page.wait_for_selector("#run:not([disabled])")
        cloud = client.post("/v1/clouds", files={"file": ("bracket.stl", data)}).json()  # the same cloud
        added = cloud["mesh"]["surface_samples"]
        assert added > 0
        assert p.page.inner_text("#cloud-points") == (
            f"{cloud['points']:,} ({corners:,} vertices + {added:,} added on the faces)")
        assert p.page.inner_text("#cloud-format") == "stl"
        # its vertices alone, and back: the option uploads the file again, as ?mesh=vertices / auto
        with p.page.expect_response(lambda r: "/v1/clouds?mesh=vertices" in r.url and r.status == 201):
            p.page.check("#mesh-vertices")
        p.page.wait_for_function("() => document.getElementById('cloud-points').textContent === '24'")
        with p.page.expect_response(lambda r: "/v1/clouds?mesh=auto" in r.url and r.status == 201):
            p.page.uncheck("#mesh-vertices")
        p.page.wait_for_function("() => document.getElementById('cloud-points').textContent.includes('added on the faces')")
        # a mesh's result offers its face labels too: the API's, one per triangle
        job_id = p.run_job(path)
        assert p.page.is_visible("#dl-faces")
        assert p.page.get_attribute("#dl-faces", "href") == f"/v1/jobs/{job_id}/face-labels?format=csv"
        with p.page.expect_download() as info:
            p.page.click("#dl-faces")
        rows = Path(info.value.path()).read_text().splitlines()
        faces = client.get(f"/v1/jobs/{job_id}/face-labels").json()["labels"]
        assert len(faces) == 36 and [int(r.split(",")[1]) for r in rows[1:]] == faces
        assert info.value.suggested_filename == f"face-labels-{job_id}.csv"
        assert p.errors == [] and p.foreign() == []
    finally:
        p.close()


def test_face_labels_are_offered_only_for_a_cloud_whose_faces_are_stored(browser, service, client):
    """Opened by ?job=: a mesh's job offers its face labels; the same mesh stored by an earlier volseg
    (no faces kept, `mesh.faces_stored` false) does not, though its `mesh.triangles` is 36."""
    data, _ = live.cad_dumbbell_stl()
    new = client.post("/v1/clouds", files={"file": ("bracket.stl", data, "model/stl")}).json()
    old_id = live.store_as_before_faces(service.store, new["id"])
    assert client.get(f"/v1/clouds/{old_id}").json()["mesh"]["triangles"] == 36
    for cloud_id, offered in [(new["id"], True), (old_id, False)]:
        job = client.post("/v1/jobs", json={"cloud_id": cloud_id, "spec": live.SMALL_SPEC}).json()
        p = Page(browser, service).open(f"?job={job['id']}")
        try:
            p.page.wait_for_function("(id) => document.getElementById('view').dataset.job === id", arg=job["id"],
                                     timeout=JOB_TIMEOUT_MS)
            p.page.wait_for_selector("#view[data-colouring=labels]", state="attached", timeout=JOB_TIMEOUT_MS)
            assert p.page.is_visible("#dl-ply") and p.page.is_visible("#dl-faces") is offered
            assert p.errors == [] and p.foreign() == []
        finally:
            p.close()


def test_a_slow_earlier_upload_does_not_overwrite_a_later_one(browser, service, tmp_path):
    """The mesh option changed while the first upload was on its way: the page shows the second."""
    data, corners = live.cad_dumbbell_stl()
    path = tmp_path / "bracket.stl"
    path.write_bytes(data)
    p = Page(browser, service).open()
    held = []
    try:
        p.page.route("**/v1/clouds?mesh=auto", lambda route: held.append(route))
        p.page.set_input_files("#file", str(path))
        p.page.wait_for_function("() => document.getElementById('cloud-status').textContent.startsWith('Uploading')")
        with p.page.expect_response(lambda r: "/v1/clouds?mesh=vertices" in r.url and r.status == 201):
            p.page.check("#mesh-vertices")
        p.page.wait_for_function("() => document.getElementById('cloud-points').textContent === '24'")
        assert len(held) == 1
        with p.page.expect_response(lambda r: "/v1/clouds?mesh=auto" in r.url and r.status == 201):
            held[0].continue_()
        p.settle()
        assert p.page.inner_text("#cloud-points") == f"{corners}"
        assert p.page.inner_text("#cloud-status") == "Cloud ready: choose the settings and press Segment."
        assert p.errors == [] and p.foreign() == []
    finally:
        p.close()


def test_an_unreadable_file_gets_a_clear_message(browser, service, tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    p = Page(browser, service).open()
    try:
        p.page.set_input_files("#file", str(bad))
        p.page.wait_for_selector("#cloud-error:not([hidden])")
        text = p.page.inner_text("#cloud-error")
        assert "broken.ply could not be read" in text and "(" in text  # the problem's detail and code
        assert p.page.is_disabled("#run")
        assert p.foreign() == []
    finally:
        p.close()


def test_a_failed_job_gets_a_clear_message(browser, service, client, tmp_path):
    """A real failure in a worker: the cached eigenpairs of a cloud are corrupted on disk, so the
    segmentation stage of the next job on it fails (``corrupt_artifact``) — the page says why."""
    data, _ = live.dumbbell_ply(900, seed=7)
    path = tmp_path / "doomed.ply"
    path.write_bytes(data)
    cloud = client.post("/v1/clouds", files={"file": ("doomed.ply", data, "application/octet-stream")}).json()
    spec = {"grid": {"spacing_factor": 1.5}, "eigen": {"k": 6}}
    r = client.post("/v1/jobs", json={"cloud_id": cloud["id"], "spec": spec})
    assert r.status_code == 202, r.text
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    s = Spec.model_validate(job["spec"])
    ek = eigen_key(grid_key(cloud["id"], s.density, s.grid), s.eigen)
    art = service.store / "eigen" / ek[:2] / ek
    assert art.is_dir(), art
    for f in art.glob("*.npy"):
        raw = bytearray(f.read_bytes())
        raw[-1] ^= 0xFF
        f.write_bytes(bytes(raw))
    p = Page(browser, service).open()
    try:
        p.page.set_input_files("#file", str(path))
        p.page.wait_for_selector("#run:not([disabled])")
        for sel, value in FORM.items():
            p.page.fill(sel, value)
        p.page.check("#mode-2")  # another segmentation: density and eigensolve are cached
        p.page.click("#run")
        p.page.wait_for_selector("#job-error:not([hidden])", timeout=JOB_TIMEOUT_MS)
        text = p.page.inner_text("#job-error")
        assert "The job failed in the segmentation stage" in text, text
        assert "corrupt_artifact" in text and "submit the job again" in text, text
        assert "failed" in p.page.inner_text("#job-status")
        assert p.page.locator('#stages tr[data-stage="segmentation"] .st').inner_text().startswith("failed")
        assert p.foreign() == []
    finally:
        p.close()


def test_the_api_documentation_page_works_offline(browser, service, client):
    """/docs (Swagger UI, linked from the page) draws every operation from the server's own assets:
    it loaded Swagger UI from a CDN, so on a machine without internet it was a blank page."""
    p = Page(browser, service)
    try:
        p.page.goto(service.url + "/docs")
        p.page.wait_for_selector(".opblock-summary", timeout=20_000)
        shown = set(p.page.eval_on_selector_all(".opblock-summary-path", "els => els.map(e => e.dataset.path)"))
        paths = set(client.get("/openapi.json").json()["paths"])
        assert shown == paths and "/v1/clouds" in shown, (shown ^ paths)
        assert p.foreign() == [] and p.errors == [], (p.foreign(), p.errors)
    finally:
        p.close()


def test_an_address_naming_no_job_says_so(browser, service):
    """/?job=<anything>: a malformed id (the API's 422 quotes the id's pattern) and an unknown one (404)
    each get a sentence in the page, and the page stays usable."""
    for job, words in (("doesnotexist", "names no job of this server"), ("A" * 24, "no job " + "A" * 24)):
        p = Page(browser, service).open(f"?job={job}")
        try:
            p.page.wait_for_selector("#cloud-error:not([hidden])")
            text = p.page.inner_text("#cloud-error")
            assert text.startswith(f"Job {job} could not be opened:") and words in text, text
            assert "pattern" not in text and p.page.is_enabled("#file")
            assert [e for e in p.errors if not e.startswith("Failed to load resource")] == []  # (the 404 itself)
        finally:
            p.close()
