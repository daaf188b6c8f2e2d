"""The curl examples of docs/service.md, run verbatim (subprocess bash + curl) against the live server."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import nrrd
import numpy as np
import plyfile
import pytest

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)

DOCS = [live.REPO / "docs" / "service.md", live.REPO / "README.md"]


def curl_blocks(doc: Path) -> list[str]:
    text = doc.read_text()
    blocks = re.findall(r"<!-- curl-example -->\s*```bash\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 4, f"{doc.name} lost its curl examples"
    return blocks


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_curl_examples_run_as_documented(service, tmp_path: Path, doc: Path):
    script = "set -euo pipefail\n" + "\n".join(curl_blocks(doc))
    # as a user runs them: from a folder with the repository's samples, volseg not importable
    shutil.copytree(live.REPO / "samples", tmp_path / "samples")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(VOLSEG=service.url, PATH=os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")]))
    proc = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}"
    assert "succeeded" in proc.stdout
    ply = plyfile.PlyData.read(str(tmp_path / "dumbbell-2-regions.ply"))
    labels = ply["vertex"]["label"]
    assert len(labels) == 3000 and set(np.unique(labels)) == {0, 1}
    rows = (tmp_path / "dumbbell-labels.csv").read_text().splitlines()
    assert rows[0] == "index,label" and len(rows) == 3001
    vol, header = nrrd.read(str(tmp_path / "mode1.nrrd"), index_order="F")
    assert vol.ndim == 3 and "space origin" in header
    assert '"eigenvalues"' in proc.stdout
    if doc.name == "service.md":  # the box's labelled mesh: its 12 triangles, as face-labels lists them
        box = plyfile.PlyData.read(str(tmp_path / "box-2-regions.ply"))
        corners = np.stack(box["face"]["vertex_indices"])
        assert corners.shape == (12, 3) and corners.max() == 7 and box["vertex"].count > 1000
        rows = (tmp_path / "box-faces.csv").read_text().splitlines()
        assert rows[0] == "index,label" and [int(r.split(",")[1]) for r in rows[1:]] == list(box["face"]["label"])
        vertex_labels = box["vertex"]["label"]
        assert set(vertex_labels) == {0, 1} and all(
            label in vertex_labels[row] for label, row in zip(box["face"]["label"], corners))
    if doc.name == "service.md":  # the list of the cloud's finished jobs starts with the one just made
        job_id = json.loads((tmp_path / "job.json").read_text())["id"]
        listed = json.loads((tmp_path / "jobs.json").read_text())
        assert listed["jobs"][0]["id"] == job_id and listed["jobs"][0]["status"] == "succeeded"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_the_python_in_the_examples_needs_only_the_standard_library(doc: Path):
    """A user's ``python3`` has no numpy and no volseg (the examples once made the sample cloud with
    ``from volseg.shapes import dumbbell``, which worked only where the venv's python came first)."""
    import ast

    one_liners = [m.group(2) for block in curl_blocks(doc)
                  for m in re.finditer(r"python3 -c (['\"])(.*?)\1", block)]
    assert one_liners, f"{doc.name}: no python3 one-liners found (the pattern is stale)"
    for code in one_liners:
        for node in ast.walk(ast.parse(code)):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) else [])
            assert all(n.split(".")[0] in sys.stdlib_module_names for n in names), (doc.name, code)
