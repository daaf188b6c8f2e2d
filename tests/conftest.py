"""Shared fixtures: where the shared data lives, small generated shapes.

It also loads ``tests/live.py`` (the live-process helpers) as the module ``volseg_test_live``,
so that the service and worker tests share one copy (``import volseg_test_live as live``;
pytest runs with ``--import-mode=importlib``, where ``tests/`` is not a package).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _load_live():
    name = "volseg_test_live"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / "live.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


_load_live()
SHARED_DATA = Path(os.environ.get("VOLSEG_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data; skips the calling test with a clear message if absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared test data not found: {p} (set VOLSEG_SHARED_DATA or check out ../shared/data)")
    return p


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"shared test data not found: {SHARED_DATA}")
    return SHARED_DATA
