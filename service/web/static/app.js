/*
 * The volseg page: upload a cloud, run a job, watch its stages, look at the parts in
 * 3-D, download the results — through the public API only:
 *
 *   POST /v1/clouds?mesh=auto|vertices     upload (multipart field `file`)
 *   POST /v1/jobs                          {cloud_id, spec}
 *   GET  /v1/jobs/{id}                     polled while the job runs (?job=<id> in the
 *                                          page's address opens that job; GET /v1/clouds/{id})
 *   DELETE /v1/jobs/{id}                   cancel
 *   GET  /v1/jobs/{id}/points.bin          positions + labels (the 3-D view)
 *   GET  /v1/jobs/{id}/points.bin?mode=k   an eigenfunction's values (recolouring)
 *   GET  /v1/jobs/{id}/eigenvalues         the modes offered for colouring
 *   GET  /v1/jobs/{id}/labels.ply, /labels?format=csv|npy, /preview.png   downloads
 *   GET  /v1/jobs/{id}/face-labels?format=csv                       (of a mesh)
 *
 * plus /ui/palette.json: the labelled PLY's palette and the diverging map, the same
 * colours preview.png uses.  `?renderer=2d` in the page's URL forces the canvas
 * fallback of the 3-D view.
 */
(function () {
  "use strict";

  const $ = (id) => document.getElementById(id);
  const STAGES = ["density", "eigensolve", "segmentation"];
  const POLL_MS = 300;

  const state = {
    palette: null,
    viewer: null,
    cloud: null,          // the uploaded cloud's description
    positionsFor: null,   // cloud id whose positions the viewer holds
    job: null,            // the job shown in section 3
    shown: null,          // the finished job shown in section 4
    labels: null,         // its labels (Int32Array)
    values: new Map(),    // "jobId:mode" -> decoded points.bin of a mode
    runs: [],             // jobs on this cloud, oldest first
    pollTimer: null,
    apiKey: null,         // only when the server has API keys on (it answered 401)
    file: null,           // the last file chosen, uploaded again when the mesh option changes
    uploads: 0,           // uploads started, so that a slower earlier one cannot overwrite a later one
    colourRequest: 0,
  };

  // ------------------------------------------------------------------ HTTP

  class ApiError extends Error {
    constructor(status, problem) {
      super(problem && problem.detail ? problem.detail : `HTTP ${status}`);
      this.status = status;
      this.code = problem && problem.code;
      this.problem = problem;
    }
  }

  async function request(path, options = {}) {
    let r;
    if (state.apiKey) options = { ...options, headers: { ...(options.headers || {}), "X-API-Key": state.apiKey } };
    try {
      r = await fetch(path, options);
    } catch (e) {
      throw new ApiError(0, { detail: "the server could not be reached (" + e.message + ")", code: "network" });
    }
    if (!r.ok) {
      let problem = null;
      const type = r.headers.get("content-type") || "";
      if (type.includes("json")) { try { problem = await r.json(); } catch (e) { problem = null; } }
      if (r.status === 401) askForKey();
      throw new ApiError(r.status, problem || { detail: `${r.status} ${r.statusText}` });
    }
    return r;
  }
  const getJSON = async (path, options) => (await request(path, options)).json();
  const getBytes = async (path) => (await request(path)).arrayBuffer();

  // ------------------------------------------------------------------ API keys (VOLSEG_API_KEYS)

  const KEY_STORE = "volseg-api-key";

  function askForKey() {
    show($("key-box"), true);
    $("api-key").focus();
  }

  function wireKey() {
    try { state.apiKey = sessionStorage.getItem(KEY_STORE) || null; } catch (e) { state.apiKey = null; }
    if (state.apiKey) show($("key-box"), true);
    $("key-save").addEventListener("click", () => {
      state.apiKey = $("api-key").value.trim() || null;
      try {
        if (state.apiKey) sessionStorage.setItem(KEY_STORE, state.apiKey); else sessionStorage.removeItem(KEY_STORE);
      } catch (e) { /* storage off: the key lasts as long as the page */ }
      $("api-key").value = "";
      $("key-help").textContent = state.apiKey ? "Key set for this tab. Upload the cloud again if it was refused."
        : "No key set.";
    });
    // with a key, a link cannot carry it: download through fetch and a blob instead
    for (const id of ["dl-ply", "dl-csv", "dl-npy", "dl-faces", "dl-preview"]) {
      $(id).addEventListener("click", async (e) => {
        if (!state.apiKey) return;
        e.preventDefault();
        try {
          const r = await request($(id).getAttribute("href"));
          const disposition = r.headers.get("content-disposition") || "";
          const m = /filename="([^"]+)"/.exec(disposition);
          const url = URL.createObjectURL(await r.blob());
          const a = el("a", { href: url, download: m ? m[1] : "download" });
          document.body.append(a);
          a.click();
          a.remove();
          setTimeout(() => URL.revokeObjectURL(url), 60000);
        } catch (err) {
          showError($("job-error"), "The download failed:", err);
        }
      });
    }
  }

  // ------------------------------------------------------------------ points.bin (see service/web/binary.py)

  function decodePoints(buffer) {
    const dv = new DataView(buffer);
    const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 8));
    if (magic !== "VSPOINTS" || dv.getUint32(8, true) !== 1) throw new Error("not a points.bin version 1");
    const n = dv.getUint32(12, true);
    const kind = dv.getUint8(16), bytes = dv.getUint8(17), flags = dv.getUint8(18);
    const out = {
      n,
      kind: kind === 1 ? "labels" : "values",
      mode: dv.getInt32(20, true),
      origin: [dv.getFloat64(24, true), dv.getFloat64(32, true), dv.getFloat64(40, true)],
      lo: dv.getFloat32(48, true),
      hi: dv.getFloat32(52, true),
      eigenvalue: dv.getFloat32(56, true),
      count: dv.getUint32(60, true),
      positions: null,
    };
    let off = 64;
    if (flags & 1) { out.positions = new Float32Array(buffer, off, 3 * n); off += 12 * n; }
    if (kind === 1) {
      const raw = bytes === 1 ? new Uint8Array(buffer, off, n) : new Uint16Array(buffer, off, n);
      const missing = bytes === 1 ? 255 : 65535;
      out.labels = Int32Array.from(raw, (v) => (v === missing ? -1 : v));
    } else {
      out.values = new Float32Array(buffer, off, n);
    }
    return out;
  }

  // ------------------------------------------------------------------ colours (as service/web/colours.py)

  function labelColours(labels) {
    const pal = state.palette.labels, grey = state.palette.unlabelled;
    const rgb = new Uint8Array(labels.length * 3);
    for (let i = 0; i < labels.length; i++) {
      const c = labels[i] < 0 ? grey : pal[labels[i] % pal.length];
      rgb[3 * i] = c[0]; rgb[3 * i + 1] = c[1]; rgb[3 * i + 2] = c[2];
    }
    return rgb;
  }

  function divergingScale(values) {
    let m = 0;
    for (let i = 0; i < values.length; i++) { const a = Math.abs(values[i]); if (a > m) m = a; }
    return m || 1;
  }

  function divergingColours(values) {
    const map = state.palette.diverging, undef = state.palette.undefined;
    const last = map.length - 1;
    const scale = divergingScale(values);
    const rgb = new Uint8Array(values.length * 3);
    for (let i = 0; i < values.length; i++) {
      const v = values[i];
      let c = undef;
      if (Number.isFinite(v)) {
        const t = (Math.max(-1, Math.min(1, v / scale)) + 1) / 2 * last;
        const lo = Math.min(Math.floor(t), last - 1), w = t - lo;
        c = [0, 1, 2].map((a) => Math.round(map[lo][a] * (1 - w) + map[lo + 1][a] * w));
      }
      rgb[3 * i] = c[0]; rgb[3 * i + 1] = c[1]; rgb[3 * i + 2] = c[2];
    }
    return rgb;
  }

  const css = (c) => `rgb(${c[0]}, ${c[1]}, ${c[2]})`;

  // ------------------------------------------------------------------ little helpers

  function show(el, on) { el.hidden = !on; }
  /** v with `digits` significant digits, without trailing zeros after the point (1000 stays 1000). */
  function fmt(v, digits = 4) {
    if (!Number.isFinite(v)) return "—";
    const [mant, exp] = Number(v).toPrecision(digits).split("e");
    const m = mant.includes(".") ? mant.replace(/0+$/, "").replace(/\.$/, "") : mant;
    return exp === undefined ? m : `${m}e${exp}`;
  }
  function bytesText(n) { return n < 1024 ? `${n} B` : n < 1048576 ? `${(n / 1024).toFixed(1)} KiB` : `${(n / 1048576).toFixed(1)} MiB`; }
  function el(tag, props = {}, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(props)) {
      if (k === "class") e.className = v; else if (k === "dataset") Object.assign(e.dataset, v); else e[k] = v;
    }
    for (const c of children) e.append(c);
    return e;
  }
  function showError(box, title, err) {
    box.replaceChildren(el("strong", { textContent: title }), document.createTextNode(err.message || String(err)));
    if (err.code) box.append(el("span", { textContent: ` (${err.code})` }));
    show(box, true);
  }

  // ------------------------------------------------------------------ 1. the cloud

  async function upload(file) {
    const status = $("cloud-status"), errBox = $("cloud-error");
    show(errBox, false);
    status.className = "status";
    status.textContent = `Uploading ${file.name} (${bytesText(file.size)})…`;
    $("run").disabled = true;
    const body = new FormData();
    body.append("file", file, file.name);
    state.file = file;
    const seq = ++state.uploads; // only the latest upload's answer counts (the mesh option changed meanwhile)
    // a mesh's vertices alone, or (the default) with points added on its faces where they leave gaps
    const mesh = $("mesh-vertices").checked ? "vertices" : "auto";
    try {
      const cloud = await getJSON(`/v1/clouds?mesh=${mesh}`, { method: "POST", body });
      if (seq !== state.uploads) return;
      setCloud(cloud, file.name);
      status.textContent = "Cloud ready: choose the settings and press Segment.";
      status.className = "status ok";
    } catch (e) {
      if (seq !== state.uploads) return;
      status.textContent = "";
      showError(errBox, `${file.name} could not be read:`, e);
      state.cloud = null;
      show($("cloud-info"), false);
    }
  }

  function setCloud(cloud, name) {
    if (!state.cloud || state.cloud.id !== cloud.id) {
      state.runs = [];
      renderHistory();
      loadRuns(cloud.id);
    }
    state.cloud = cloud;
    $("cloud-name").textContent = name || cloud.filename || "(no name)";
    const added = cloud.mesh ? cloud.mesh.surface_samples : 0; // points added on a mesh's faces (CAD exports)
    $("cloud-points").textContent = cloud.points.toLocaleString("en-US") + (added
      ? ` (${(cloud.points - added).toLocaleString("en-US")} vertices + ${added.toLocaleString("en-US")} added on the faces)`
      : "");
    const lo = cloud.bbox.min, hi = cloud.bbox.max;
    $("cloud-bbox").textContent = ["x", "y", "z"].map((a, i) => `${a} ${fmt(lo[i])} … ${fmt(hi[i])}`).join(", ");
    $("cloud-format").textContent = cloud.format;
    show($("cloud-info"), true);
    $("run").disabled = false;
    $("run-help").textContent = "Runs a job on this cloud. Change the settings and press Segment again "
      + "to compare: stages already computed for this cloud are reused from the cache.";
  }

  /** The earlier runs on a cloud (GET /v1/jobs?cloud_id=…), so that "Runs on this cloud" holds
   *  them after a reload, a shared link or the same file uploaded again; oldest first. */
  async function loadRuns(cloudId) {
    let listed;
    try {
      listed = (await getJSON(`/v1/jobs?cloud_id=${cloudId}&limit=100`)).jobs;
    } catch (e) {
      return; // the page's own runs are still listed
    }
    if (!state.cloud || state.cloud.id !== cloudId) return; // another cloud meanwhile
    const known = new Set(state.runs.map((r) => r.job.id));
    const earlier = listed.filter((job) => !known.has(job.id)).map((job) => ({ job, spec: job.spec }));
    state.runs = earlier.concat(state.runs).sort((a, b) => Date.parse(a.job.created_at) - Date.parse(b.job.created_at));
    renderHistory();
  }

  function wireUpload() {
    const input = $("file"), drop = $("drop");
    input.addEventListener("change", () => { if (input.files.length) upload(input.files[0]); });
    ["dragenter", "dragover"].forEach((t) => drop.addEventListener(t, (e) => {
      e.preventDefault(); drop.classList.add("over");
    }));
    ["dragleave", "drop"].forEach((t) => drop.addEventListener(t, () => drop.classList.remove("over")));
    drop.addEventListener("drop", (e) => {
      e.preventDefault();
      const f = e.dataTransfer && e.dataTransfer.files[0];
      if (f) upload(f);
    });
    $("mesh-vertices").addEventListener("change", () => { if (state.file) upload(state.file); });
    // a file dropped outside the box must not make the browser leave the page
    window.addEventListener("dragover", (e) => e.preventDefault());
    window.addEventListener("drop", (e) => e.preventDefault());
  }

  // ------------------------------------------------------------------ 2. settings

  function regions() { return $("regions-auto").checked ? "auto" : Number($("regions").value); }

  function renderModes() {
    const k = Math.max(2, Math.min(64, Math.floor(+$("k").value) || 10));
    const box = $("modes");
    const chosen = new Set([...box.querySelectorAll("input:checked")].map((i) => +i.value));
    box.replaceChildren();
    for (let m = 1; m < k; m++) {
      const input = el("input", { type: "checkbox", name: "modes", value: String(m), checked: chosen.has(m), id: `mode-${m}` });
      box.append(el("label", { htmlFor: `mode-${m}` }, input, document.createTextNode(` ${m}`)));
    }
  }

  function readSpec() {
    const k = Number($("k").value);
    const spacing = Number($("spacing").value);
    const modes = [...$("modes").querySelectorAll("input:checked")].map((i) => +i.value);
    const r = regions();
    const problems = [];
    if (r !== "auto" && !(Number.isInteger(r) && r >= 2 && r <= 64)) problems.push("Regions: a whole number from 2 to 64, or tick “choose automatically”.");
    if (!Number.isInteger(k) || k < 2 || k > 64) problems.push("Eigenpairs: a whole number from 2 to 64.");
    if (!(spacing > 0.1 && spacing <= 10)) problems.push("Grid spacing factor: a number above 0.1 and at most 10.");
    if (modes.length > 16) problems.push("Eigenfunctions used: at most 16 modes.");
    if (modes.some((m) => m > k - 1)) problems.push(`Eigenfunctions used: with k = ${k} the modes are 1 to ${k - 1}.`);
    const segmentation = { regions: r };
    if (modes.length) segmentation.modes = modes; // none ticked: the service's automatic choice
    return { problems, spec: { grid: { spacing_factor: spacing }, eigen: { k }, segmentation } };
  }

  /** Put a job's spec into the form (a job opened from the address), so that Segment varies it. */
  function fillForm(spec) {
    const seg = spec.segmentation || {};
    $("regions-auto").checked = seg.regions === "auto";
    $("regions").disabled = seg.regions === "auto";
    if (seg.regions !== "auto" && seg.regions) $("regions").value = String(seg.regions);
    if (spec.eigen && spec.eigen.k) $("k").value = String(spec.eigen.k);
    if (spec.grid && spec.grid.spacing_factor) $("spacing").value = String(spec.grid.spacing_factor);
    $("modes").replaceChildren();
    renderModes();
    for (const m of Array.isArray(seg.modes) ? seg.modes : []) {
      const box = $(`mode-${m}`);
      if (box) box.checked = true;
    }
  }

  function wireSettings() {
    $("regions-auto").addEventListener("change", () => { $("regions").disabled = $("regions-auto").checked; });
    $("k").addEventListener("input", renderModes);
    renderModes();
    $("spec-form").addEventListener("submit", async (e) => {
      e.preventDefault();
      const errBox = $("form-error");
      show(errBox, false);
      if (!state.cloud) return;
      const { problems, spec } = readSpec();
      if (problems.length) {
        errBox.textContent = problems.join(" ");
        show(errBox, true);
        return;
      }
      $("run").disabled = true;
      try {
        const job = await getJSON("/v1/jobs", {
          method: "POST",
          headers: { "Content-Type": "application/json" },
          body: JSON.stringify({ cloud_id: state.cloud.id, spec }),
        });
        startJob(job);
      } catch (err) {
        showError(errBox, "The job was not accepted:", err);
        $("run").disabled = false;
      }
    });
    $("cancel").addEventListener("click", async () => {
      if (!state.job) return;
      try { await request(`/v1/jobs/${state.job.id}`, { method: "DELETE" }); } catch (e) { /* finished meanwhile */ }
    });
  }

  // ------------------------------------------------------------------ 3. the job

  /** Keep the job in the address (?job=<id>), so that a reload or a shared link shows it again. */
  function rememberJob(id) {
    const params = new URLSearchParams(location.search);
    params.set("job", id);
    history.replaceState(null, "", `${location.pathname}?${params}`);
  }

  async function openJob(id) {
    if (!/^[A-Za-z0-9_-]{16,64}$/.test(id)) { // the API's job id pattern: its 422 would quote the pattern
      showError($("cloud-error"), `Job ${id} could not be opened:`,
        { message: " the page's address names no job of this server (a job id is 16 to 64 letters, digits, - and _)." });
      return;
    }
    try {
      const job = await getJSON(`/v1/jobs/${encodeURIComponent(id)}`);
      const cloud = await getJSON(`/v1/clouds/${job.cloud_id}`);
      setCloud(cloud, cloud.filename);
      fillForm(job.spec);
      $("cloud-status").textContent = `Job ${id.slice(0, 8)}… on this cloud (from the page's address).`;
      startJob(job);
    } catch (e) {
      showError($("cloud-error"), `Job ${id} could not be opened:`, e);
    }
  }

  function startJob(job) {
    rememberJob(job.id);
    state.job = job;
    const listed = state.runs.find((r) => r.job.id === job.id); // the list of earlier runs may hold it
    if (listed) listed.job = job;
    else state.runs.push({ job, spec: job.spec });
    show($("job"), true);
    show($("job-error"), false);
    show($("cancel"), true);
    renderJob(job);
    renderHistory();
    clearTimeout(state.pollTimer);
    poll(job.id);
  }

  async function poll(id) {
    let job;
    try {
      job = await getJSON(`/v1/jobs/${id}`);
    } catch (e) {
      if (state.job && state.job.id === id) {
        showError($("job-error"), "Lost track of the job:", e);
        finishJob();
      }
      return;
    }
    if (!state.job || state.job.id !== id) return;
    state.job = job;
    const run = state.runs.find((r) => r.job.id === id);
    if (run) run.job = job;
    renderJob(job);
    renderHistory();
    if (job.status === "succeeded") {
      finishJob();
      await showResult(job);
    } else if (job.status === "failed" || job.status === "cancelled") {
      finishJob();
    } else {
      state.pollTimer = setTimeout(() => poll(id), POLL_MS);
    }
  }

  function finishJob() {
    show($("cancel"), false);
    $("run").disabled = !state.cloud;
  }

  function seconds(job) {
    if (!job.finished_at || !job.created_at) return null;
    return (Date.parse(job.finished_at) - Date.parse(job.created_at)) / 1000;
  }

  function cachedBadge(cached) {
    if (cached === true) return el("span", { class: "badge", textContent: "cached" });
    if (cached === false) return el("span", { class: "badge computed", textContent: "computed" });
    return document.createTextNode("—");
  }

  const HINTS = {
    limit_exceeded: "Try a larger grid spacing factor (a coarser grid).",
    time_limit: "Try a larger grid spacing factor or fewer eigenpairs.",
    out_of_memory: "Try a larger grid spacing factor (a coarser grid).",
    degenerate_input: "The cloud is too flat or too small for a volume around it.",
  };

  function renderJob(job) {
    const bar = $("job-progress");
    bar.value = job.progress;
    bar.textContent = `${Math.round(job.progress * 100)} %`;
    const status = $("job-status");
    status.className = "status";
    const short = job.id.slice(0, 8);
    if (job.status === "succeeded") {
      const cached = STAGES.filter((s) => job.stages[s].cached);
      const t = seconds(job);
      status.textContent = `Job ${short}… finished` + (t !== null ? ` in ${t.toFixed(1)} s` : "")
        + (cached.length ? ` (${cached.join(" and ")} from the cache).` : ".");
      status.className = "status ok";
    } else if (job.status === "failed") {
      status.textContent = `Job ${short}… failed.`;
      const e = job.error || { detail: "no reason given", code: "unknown" };
      const box = $("job-error");
      box.replaceChildren(
        el("strong", { textContent: `The job failed${e.stage ? ` in the ${e.stage} stage` : ""}:` }),
        document.createTextNode(e.detail || ""),
        el("span", { textContent: e.code ? ` (${e.code})` : "" }),
      );
      if (HINTS[e.code]) box.append(el("p", { textContent: HINTS[e.code] }));
      show(box, true);
    } else if (job.status === "cancelled") {
      status.textContent = `Job ${short}… was cancelled.`;
    } else {
      const running = STAGES.find((s) => ["running", "waiting"].includes(job.stages[s].status));
      status.textContent = `Job ${short}… ${job.status}` + (running ? `: ${running} (${Math.round(job.stages[running].progress * 100)} %)` : "") + ` — ${Math.round(job.progress * 100)} % in all`;
    }
    for (const s of STAGES) {
      const st = job.stages[s];
      const row = document.querySelector(`#stages tr[data-stage="${s}"]`);
      const cell = row.querySelector(".st");
      cell.dataset.status = st.status;
      let text = st.status;
      if (st.status === "running") text += ` ${Math.round(st.progress * 100)} %`;
      if (st.message && ["running", "waiting", "failed"].includes(st.status)) text += ` — ${st.message}`;
      cell.textContent = text;
      row.querySelector(".sec").textContent = st.seconds === null || st.seconds === undefined ? "—" : st.seconds.toFixed(2);
      row.querySelector(".cached").replaceChildren(cachedBadge(st.cached));
    }
  }

  function specText(spec) {
    const seg = spec.segmentation;
    const modes = Array.isArray(seg.modes) ? `mode${seg.modes.length > 1 ? "s" : ""} ${seg.modes.join(", ")}` : "automatic modes";
    const regionsText = seg.regions === "auto" ? "automatic regions" : `${seg.regions} regions`;
    return `${regionsText}, ${modes}, k = ${spec.eigen.k}, spacing ${spec.grid.spacing_factor}`;
  }

  function renderHistory() {
    const list = $("history");
    list.replaceChildren();
    state.runs.forEach((run, i) => {
      const job = run.job;
      const t = seconds(job);
      const cached = STAGES.filter((s) => job.stages[s].cached).join(", ");
      const li = el("li", { dataset: { job: job.id } },
        document.createTextNode(`${specText(run.spec)} — ${job.status}` + (t !== null ? `, ${t.toFixed(1)} s` : "")
          + (cached ? ` (cached: ${cached})` : "")));
      if (state.shown && state.shown.id === job.id) li.setAttribute("aria-current", "true");
      if (job.status === "succeeded" && !(state.shown && state.shown.id === job.id)) {
        const b = el("button", { type: "button", class: "secondary", textContent: "Show" });
        b.setAttribute("aria-label", `Show run ${i + 1}: ${specText(run.spec)}`);
        b.addEventListener("click", () => showResult(job));
        li.append(document.createTextNode(" "), b);
      }
      list.append(li);
    });
  }

  // ------------------------------------------------------------------ 4. the result

  async function showResult(job) {
    const base = `/v1/jobs/${job.id}`;
    try {
      const fresh = state.positionsFor !== job.cloud_id;
      const pts = decodePoints(await getBytes(`${base}/points.bin` + (fresh ? "" : "?positions=false")));
      state.shown = job;
      state.labels = pts.labels;
      show($("result-empty"), false);
      show($("result-body"), true);
      if (fresh) {
        state.viewer.setCloud(pts.positions, pts.n);
        state.positionsFor = job.cloud_id;
      }
      const ev = await getJSON(`${base}/eigenvalues`);
      // a given K that came out with fewer regions says so, and why (GET …/segmentation's regions_short)
      const short = (await getJSON(`${base}/segmentation`)).regions_short;
      $("regions-note").textContent = short
        ? `${short.found} of the ${short.requested} regions asked for: ${short.reason}.` : "";
      show($("regions-note"), Boolean(short));
      const select = $("colour-by");
      const found = pts.count;
      select.replaceChildren(el("option", { value: "labels", textContent: `Labels (${found} region${found === 1 ? "" : "s"})` }));
      ev.eigenvalues.forEach((lam, m) => {
        if (m === 0) return; // the constant mode
        select.append(el("option", { value: String(m), textContent: `Eigenfunction ${m} (λ = ${fmt(lam)})` }));
      });
      select.value = "labels";
      applyLabels();
      for (const [id, suffix] of [["dl-ply", "labels.ply"], ["dl-csv", "labels?format=csv"], ["dl-npy", "labels?format=npy"],
        ["dl-faces", "face-labels?format=csv"]]) {
        $(id).href = `${base}/${suffix}`;
      }
      // a mesh uploaded with its faces has a label per triangle too
      const cloud = state.cloud && state.cloud.id === job.cloud_id ? state.cloud : null;
      show($("dl-faces"), Boolean(cloud && cloud.mesh && cloud.mesh.faces_stored));
      $("dl-preview").href = `${base}/preview.png?width=1200&height=900`;
      renderHistory();
    } catch (e) {
      showError($("job-error"), "The result could not be shown:", e);
    }
  }

  function applyLabels() {
    const labels = state.labels;
    state.viewer.setColours(labelColours(labels));
    $("view").dataset.colouring = "labels";
    $("view").dataset.job = state.shown.id;
    const counts = new Map();
    for (const l of labels) counts.set(l, (counts.get(l) || 0) + 1);
    const ids = [...counts.keys()].sort((a, b) => a - b);
    const pal = state.palette.labels;
    const body = el("tbody");
    for (const l of ids) {
      const c = l < 0 ? state.palette.unlabelled : pal[l % pal.length];
      const sw = el("span", { class: "swatch" });
      sw.style.background = css(c);
      sw.setAttribute("aria-hidden", "true");
      body.append(el("tr", { dataset: { label: String(l) } },
        el("th", { scope: "row" }, sw, document.createTextNode(l < 0 ? "unlabelled" : `region ${l}`)),
        el("td", { textContent: counts.get(l).toLocaleString("en-US") }),
        el("td", { textContent: `${(100 * counts.get(l) / labels.length).toFixed(1)} %` })));
    }
    const table = el("table", {},
      el("caption", { class: "visually-hidden", textContent: "Regions and their sizes" }),
      el("thead", {}, el("tr", {}, el("th", { scope: "col", textContent: "Region" }),
        el("th", { scope: "col", textContent: "Points" }), el("th", { scope: "col", textContent: "Share" }))),
      body);
    $("legend").replaceChildren(table);
  }

  async function applyMode(mode) {
    const job = state.shown;
    const key = `${job.id}:${mode}`;
    const ticket = ++state.colourRequest;
    let data = state.values.get(key);
    if (!data) {
      try {
        data = decodePoints(await getBytes(`/v1/jobs/${job.id}/points.bin?mode=${mode}&positions=false`));
      } catch (e) {
        showError($("job-error"), `Eigenfunction ${mode} could not be loaded:`, e);
        return;
      }
      state.values.set(key, data);
    }
    if (ticket !== state.colourRequest || state.shown !== job) return; // another choice came since
    state.viewer.setColours(divergingColours(data.values));
    $("view").dataset.colouring = `mode-${mode}`;
    const m = divergingScale(data.values);
    const bar = el("div", { class: "colourbar" });
    bar.style.background = `linear-gradient(to right, ${state.palette.diverging.map(css).join(", ")})`;
    bar.setAttribute("role", "img");
    bar.setAttribute("aria-label", `colour scale from −${fmt(m, 3)} (blue) through 0 (light grey) to +${fmt(m, 3)} (red)`);
    const ticks = el("div", { class: "colourbar-ticks" },
      el("span", { textContent: `−${fmt(m, 3)}` }), el("span", { textContent: "0" }), el("span", { textContent: `+${fmt(m, 3)}` }));
    const nan = data.count ? ` ${data.count} points have no value (grey).` : "";
    $("legend").replaceChildren(
      el("p", { textContent: `Eigenfunction ${mode}, λ = ${fmt(data.eigenvalue)}: blue negative, red positive; the sign is arbitrary, the zero set (light grey) is where the shape divides.${nan}` }),
      bar, ticks);
  }

  function wireResult() {
    $("colour-by").addEventListener("change", (e) => {
      const v = e.target.value;
      if (v === "labels") { state.colourRequest++; applyLabels(); } else applyMode(+v);
    });
    const size = $("point-size"), out = $("point-size-value");
    size.addEventListener("input", () => { out.textContent = size.value; state.viewer.setPointSize(+size.value); });
    $("reset-view").addEventListener("click", () => state.viewer.resetView());
    $("zoom-in").addEventListener("click", () => state.viewer.zoomBy(1 / 1.25));
    $("zoom-out").addEventListener("click", () => state.viewer.zoomBy(1.25));
  }

  // ------------------------------------------------------------------ start

  async function main() {
    try {
      state.palette = await getJSON("/ui/palette.json");
    } catch (e) {
      showError($("cloud-error"), "The page could not load its colours:", e);
      return;
    }
    const renderer = new URLSearchParams(location.search).get("renderer") === "2d" ? "2d" : "auto";
    state.viewer = new PointViewer($("view"), {
      background: state.palette.background,
      renderer,
      pointSize: +$("point-size").value,
    });
    const note = { webgl: "Drawn with WebGL.", "2d": "Drawn with the canvas-2D fallback.", none: "This browser can draw neither WebGL nor a 2-D canvas; use the preview picture." };
    $("renderer-note").textContent = note[state.viewer.renderer] || "";
    wireKey();
    wireUpload();
    wireSettings();
    wireResult();
    document.body.dataset.ready = "true";
    const wanted = new URLSearchParams(location.search).get("job");
    if (wanted) openJob(wanted);
  }

  main();
})();
