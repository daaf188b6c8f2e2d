"""The figures docs/evaluation.md reports are the code's.

Two kinds of check:

* **The report quotes the committed JSONs.**  Every number of the report's summary tables (at a
  glance, the main table, volumetric − surface, noise and its change from clean, per category, one
  setting changed at a time, per model) is read back from the Markdown and compared with the value the committed
  ``docs/evaluation/*.json`` give, at the precision the report prints it (a shown 0.279 must be
  the value rounded to three decimals).  Cheap; needs no shared data.
* **The committed JSONs are what the code computes.**  The whole 38-model run of ``volseg evaluate``
  — both protocols, the defaults, from an empty stage cache — is made again, volumetric and the
  surface baseline, and compared model by model with ``volumetric.json`` and ``surface.json``: every
  metric, every region, part and segment count and every request of a given K.  A change that moves
  a figure fails here until the JSONs and the report are made again (the message gives the
  commands).  About 2½ min on 2 cores (2 min 38 s for both methods on 2026-12-23).  The noisy and
  the turned runs are not made again here (another 2½ min each); the figures of the noisy runs that
  the report quotes are still checked against their JSONs by the first test.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
from volseg_test_shared_data import shared_path

REPO = Path(__file__).resolve().parents[2]
REPORT = REPO / "docs" / "evaluation.md"
RESULTS = REPO / "docs" / "evaluation"

#: the report's column headings → the JSON's metric names
MAIN_COLUMNS = ["CD", "HD", "HD_Rm", "HD_Rf", "RI_error", "GCE_areaset", "LCE_areaset"]  # main and noise tables
GLANCE_COLUMNS = ["CD", "HD", "RI_error", "GCE_facecount", "LCE_facecount"]  # "At a glance", changes, differences


def _result(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


def _section(heading: str) -> str:
    """The report's text from the heading line ``heading`` to the next heading of any level."""
    text = REPORT.read_text()
    start = text.index(f"\n{heading}\n")
    end = text.find("\n#", start + len(heading) + 2)
    return text[start: end if end >= 0 else len(text)]


def _rows(section: str) -> dict[str, list[str]]:
    """Table rows of a Markdown section: first cell → the other cells (stripped, bold marks removed)."""
    rows = {}
    for line in section.splitlines():
        if not line.startswith("|") or line.startswith("|---"):
            continue
        cells = [c.strip().replace("**", "") for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def _number(shown: str) -> tuple[float, int]:
    """A printed number (Unicode minus, optional sign) and its count of decimals."""
    s = shown.strip().replace("−", "-")
    decimals = len(s.split(".")[1]) if "." in s else 0
    return float(s), decimals


def _agrees(shown: str, value: float) -> bool:
    """``shown`` is ``value`` rounded to the decimals it prints (either way of rounding a half)."""
    number, decimals = _number(shown)
    return abs(number - value) <= 0.5 * 10.0 ** -decimals + 1e-12


def _check(label: str, shown: list[str], values: list[float], problems: list[str]) -> None:
    for cell, value in zip(shown, values):
        if not _agrees(cell, value):
            problems.append(f"{label}: the report shows {cell}, the JSON gives {value:.5f}")


def _check_differences(what: str, rows: dict, comparison: dict, problems: list[str]) -> None:
    """The rows "auto" and "by segmentation" of a table of differences "d [low, high]" (GCE and LCE by
    face count) against :func:`volseg.evaluate.compare_results`."""
    for label, protocol in [("auto", "auto"), ("by segmentation", "by-segmentation")]:
        for cell, metric in zip(rows[label], GLANCE_COLUMNS):
            c = comparison[protocol][metric]
            shown = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", cell)
            assert shown, f"{what}, {label}, {metric}: cannot read {cell!r}"
            _check(f"{what}, {label}, {metric}", list(shown.groups()), [c["difference"], c["low"], c["high"]],
                   problems)


def _summary(result: dict, protocol: str) -> dict:
    return result["summary"][protocol]["all"]


# --------------------------------------------------------------------------- the report against the JSONs


def test_the_report_quotes_the_committed_figures():
    volumetric, surface = _result("volumetric"), _result("surface")
    noise1, noise05 = _result("volumetric_noise1"), _result("volumetric_noise0.5")
    human = volumetric["human"]
    problems: list[str] = []

    glance = _rows(_section("## At a glance"))
    for label, result, protocol in [
        ("volseg, K chosen by the method (`auto`)", volumetric, "auto"),
        ("volseg, K of each human segmentation", volumetric, "by-segmentation"),
        ("the surface baseline, `auto`", surface, "auto"),
        ("`auto` with 1 % Gaussian noise (seed 0)", noise1, "auto"),
    ]:
        s = _summary(result, protocol)
        _check(f"At a glance, {label}", glance[label], [s[m] for m in GLANCE_COLUMNS], problems)
    _check("At a glance, two people", glance["two people, on the same models"],
           [human[m] for m in GLANCE_COLUMNS], problems)

    # the main table and the noise table share their first rows; every row is checked where it appears
    results, noise = _rows(_section("## Results (38 models)")), _rows(_section("### Noise"))
    main = {**noise, **results}
    for label, result, protocol in [
        ("volseg volumetric, auto, mean K {k}", volumetric, "auto"),
        ("volseg volumetric, by-segmentation", volumetric, "by-segmentation"),
        ("volseg surface, auto, mean K {k}", surface, "auto"),
        ("volseg surface, by-segmentation", surface, "by-segmentation"),
        ("volseg volumetric, auto, noise 0.5 %, mean K {k}", noise05, "auto"),
        ("volseg volumetric, by-segmentation, noise 0.5 %", noise05, "by-segmentation"),
        ("volseg volumetric, auto, noise 1 %, mean K {k}", noise1, "auto"),
        ("volseg volumetric, by-segmentation, noise 1 %", noise1, "by-segmentation"),
    ]:
        s = _summary(result, protocol)
        label = label.format(k=f"{s.get('mean_regions', 0):.1f}")  # the mean K in the label is checked too
        assert label in main, f"no row {label!r} in the main or the noise table"
        _check(label, main[label], [s[m] for m in MAIN_COLUMNS] + [s["models"]], problems)
    _check("human vs human", main["human vs human (same models)"],
           [human[m] for m in MAIN_COLUMNS] + [human["models"]], problems)

    # volumetric − surface, model by model, with the bootstrap intervals of `volseg evaluate --compare`
    from volseg.evaluate import compare_results

    _check_differences("volumetric − surface", results, compare_results(volumetric, surface), problems)

    # the change from clean under noise (face-count GCE and LCE)
    for label, result in [("1 % (seed 0, the committed JSON)", noise1), ("0.5 %", noise05)]:
        for cell, protocol in zip(noise[label], ("auto", "by-segmentation")):
            change = [_summary(result, protocol)[m] - _summary(volumetric, protocol)[m] for m in GLANCE_COLUMNS]
            _check(f"noise change {label}, {protocol}", cell.split(" / "), change, problems)

    # per category (volumetric, auto)
    categories = _rows(_section("### Per category (volumetric, auto)"))
    for category, s in volumetric["summary"]["auto"]["by_category"].items():
        _check(f"per category, {category}", categories[category], [s[m] for m in MAIN_COLUMNS] + [s["models"]],
               problems)

    # per model: the counts exactly, the four figures at their precision
    per_model = _rows(_section("### Per model (volumetric)"))
    assert len(per_model) == len(volumetric["models"]) + 1  # + the heading row
    for m in volumetric["models"]:
        cells = per_model[m["model_id"]]
        auto, by = m["auto"], m["by-segmentation"]
        counts = [m["category"], m["eigen"]["variant"], str(auto["regions"]), str(auto["part_merge"].get("merged", 0)),
                  str(auto["sub_parts"].get("added", 0)), str(auto["segments"]),
                  "yes" if auto["thickness"].get("applied") else "no"]
        if cells[:7] != counts:
            problems.append(f"per model, {m['model_id']}: the report shows {cells[:7]}, the JSON gives {counts}")
        _check(f"per model, {m['model_id']}", cells[7:],
               [auto["metrics"]["RI_error"], auto["metrics"]["HD"], by["metrics"]["RI_error"], by["metrics"]["HD"]],
               problems)

    # one setting changed at a time (benchmarks/bench_ablations.py): a row per variant, its label the
    # variant's name (with a note in brackets for some)
    ablations = _rows(_section("### Automatic modes and the other choices"))
    for name, row in _result("ablations")["rows"].items():
        label = next((lab for lab in ablations if lab == name or lab.startswith(name + " (")), None)
        if label is None:
            problems.append(f"ablations: no row for {name!r}")
            continue
        a, b = row["auto"], row["by-segmentation"]
        _check(f"ablations, {name}", ablations[label],
               [a[m] for m in GLANCE_COLUMNS] + [a["mean_regions"]] + [b[m] for m in GLANCE_COLUMNS], problems)

    # holes punched in every cloud: both methods' averages
    holes = _rows(_section("### Holes (`--holes`)"))
    for label, name, protocol in [
        ("volseg volumetric, auto, 4 holes of 3 %, mean K {k}", "volumetric_holes4", "auto"),
        ("volseg volumetric, by-segmentation, 4 holes of 3 %", "volumetric_holes4", "by-segmentation"),
        ("volseg surface, auto, 4 holes of 3 %, mean K {k}", "surface_holes4", "auto"),
        ("volseg surface, by-segmentation, 4 holes of 3 %", "surface_holes4", "by-segmentation"),
    ]:
        sh = _summary(_result(name), protocol)
        label = label.format(k=f"{sh.get('mean_regions', 0):.1f}")
        assert label in holes, f"no row {label!r} in the holes section"
        _check(label, holes[label], [sh[m] for m in MAIN_COLUMNS] + [sh["models"]], problems)

    # meshes read with their faces: the averages of both methods, volumetric − surface, the four models
    samples, surface_samples = _result("volumetric_surface_samples"), _result("surface_surface_samples")
    section = _section("### Meshes read with their faces (`--surface-samples`)")
    rows = _rows(section)
    for label, result, protocol in [
        ("volseg volumetric, auto, surface samples, mean K {k}", samples, "auto"),
        ("volseg volumetric, by-segmentation, surface samples", samples, "by-segmentation"),
        ("volseg surface, auto, surface samples, mean K {k}", surface_samples, "auto"),
        ("volseg surface, by-segmentation, surface samples", surface_samples, "by-segmentation"),
    ]:
        sm = _summary(result, protocol)
        label = label.format(k=f"{sm.get('mean_regions', 0):.1f}")
        assert label in rows, f"no row {label!r} in the surface samples section"
        _check(label, rows[label], [sm[m] for m in MAIN_COLUMNS] + [sm["models"]], problems)
    _check_differences("surface samples, volumetric − surface", rows, compare_results(samples, surface_samples),
                       problems)
    plain = {m["model_id"]: m for m in volumetric["models"]}
    sampled = [m for m in samples["models"] if m["surface_samples"]]
    shown_models = [label for label in rows if label and label.split()[-1].isdigit()]
    assert sorted(label.split()[-1] for label in shown_models) == sorted(m["model_id"] for m in sampled)
    for m in sampled:
        cells = rows[f"{m['category']} {m['model_id']}"]
        counts = f"{m['points']:,} + {m['surface_samples']:,}"
        if cells[0] != counts:
            problems.append(f"surface samples, {m['model_id']}: the report shows {cells[0]}, the JSON {counts}")
        before, after = plain[m["model_id"]]["auto"], m["auto"]
        for cell, metric in zip(cells[1:6], GLANCE_COLUMNS):
            _check(f"surface samples, {m['model_id']}, {metric}", cell.split(" → "),
                   [before["metrics"][metric], after["metrics"][metric]], problems)
        if cells[6] != f"{before['segments']} → {after['segments']}":
            problems.append(f"surface samples, {m['model_id']}: segments {cells[6]} shown, "
                            f"{before['segments']} → {after['segments']} in the JSONs")

    assert not problems, "docs/evaluation.md and docs/evaluation/*.json disagree:\n" + "\n".join(problems)


def test_the_report_check_sees_a_wrong_figure():
    """The comparison the test above relies on: a figure off by one in its last decimal is caught."""
    assert _agrees("0.279", 0.27864) and _agrees("−0.009", -0.00873) and _agrees("+0.0012", 0.00121)
    assert not _agrees("0.347", 0.34649) and not _agrees("0.280", 0.27864) and not _agrees("+0.0013", 0.00121)


# --------------------------------------------------------------------------- the JSONs against the code


def _differences(committed: dict, fresh: dict, tolerance: float = 1e-6) -> list[str]:
    """Every figure of ``fresh`` that is not ``committed``'s: the metrics to ``tolerance``, the counts exactly."""
    out = []
    old = {m["model_id"]: m for m in committed["models"]}
    new = {m["model_id"]: m for m in fresh["models"]}
    if sorted(old) != sorted(new):
        return [f"models {sorted(old)} committed, {sorted(new)} now"]
    for mid, m in new.items():
        for protocol in ("auto", "by-segmentation"):
            if (protocol in m) != (protocol in old[mid]):
                out.append(f"model {mid}: {protocol} failed in one run only ({m.get('error')})")
                continue
            a, b = old[mid][protocol], m[protocol]
            for metric, value in a["metrics"].items():
                now = b["metrics"][metric]
                if (value is None) != (now is None) or (value is not None and abs(value - now) > tolerance):
                    out.append(f"model {mid} {protocol} {metric}: {value} committed, {now} now")
            keys = ["regions", "parts", "segments", "region_points"] if protocol == "auto" else ["requests"]
            for key in keys:
                if a[key] != b[key]:
                    out.append(f"model {mid} {protocol} {key}: {a[key]} committed, {b[key]} now")
    return out


@pytest.fixture(scope="module")
def fresh_runs(tmp_path_factory):
    """The 38-model runs of both methods, from one empty stage cache (the surface baseline reuses the
    density stage of the volumetric run, as `volseg evaluate --method surface` on the same cache does)."""
    from volseg.evaluate import BenchmarkConfig, run_benchmark

    psb = shared_path("psb")
    cache = tmp_path_factory.mktemp("stages")
    config = BenchmarkConfig()
    surface = BenchmarkConfig(eigen=config.eigen.model_copy(update={"method": "surface"}))
    runs = {"volumetric": run_benchmark(psb, config, cache_dir=cache, jobs=2),
            "surface": run_benchmark(psb, surface, cache_dir=cache, jobs=2)}
    # the clouds a mesh upload gives: only 4 models' points differ, the other 34 reuse their stages
    for name, base in [("volumetric_surface_samples", config), ("surface_surface_samples", surface)]:
        runs[name] = run_benchmark(psb, dataclasses.replace(base, surface_samples=True), cache_dir=cache, jobs=2)
    return runs


@pytest.mark.shared_data
@pytest.mark.parametrize("method, command", [
    pytest.param("volumetric", "volseg evaluate --jobs 2 -o docs/evaluation/volumetric.json", id="volumetric"),
    pytest.param("surface", "volseg evaluate --jobs 2 --method surface -o docs/evaluation/surface.json",
                 id="surface"),
    pytest.param("volumetric_surface_samples", "volseg evaluate --jobs 2 --surface-samples "
                 "-o docs/evaluation/volumetric_surface_samples.json", id="volumetric-surface-samples"),
    pytest.param("surface_surface_samples", "volseg evaluate --jobs 2 --surface-samples --method surface "
                 "-o docs/evaluation/surface_surface_samples.json", id="surface-surface-samples"),
])
def test_the_committed_figures_are_what_the_code_computes(fresh_runs, method, command):
    committed, fresh = _result(method), fresh_runs[method]
    assert committed["config"] == fresh["config"], (
        f"the defaults changed since docs/evaluation/{method}.json was made; make it again: {command}")
    problems = _differences(committed, fresh)
    assert not problems, (
        f"{len(problems)} figures of docs/evaluation/{method}.json are no longer the code's (make it again with "
        f"`{command}`, then the report's tables):\n" + "\n".join(problems[:40]))


def test_the_figure_check_sees_a_changed_model():
    """:func:`_differences` finds a metric moved past the tolerance and a changed count, and nothing else."""
    committed = _result("volumetric")
    fresh = json.loads(json.dumps(committed))
    assert _differences(committed, fresh) == []
    fresh["models"][3]["auto"]["metrics"]["HD"] += 1e-5
    fresh["models"][3]["auto"]["metrics"]["CD"] += 1e-8  # within the tolerance
    fresh["models"][7]["by-segmentation"]["requests"][0]["segments"] += 1
    found = _differences(committed, fresh)
    assert len(found) == 2
    assert found[0].startswith(f"model {committed['models'][3]['model_id']} auto HD")
    assert found[1].startswith(f"model {committed['models'][7]['model_id']} by-segmentation requests")
