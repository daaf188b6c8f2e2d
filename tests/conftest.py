"""Shared fixtures: where the shared data lives, small generated shapes.

It also loads two helper files as modules, so that every test module shares one copy of each
(pytest runs with ``--import-mode=importlib``, where ``tests/`` is not a package):
``tests/live.py`` (the live-process helpers) as ``volseg_test_live`` (``import volseg_test_live as
live``), and ``tests/shared_data.py`` as ``volseg_test_shared_data`` (``from volseg_test_shared_data
import shared_path``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def _load_helper(name: str, filename: str):
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / filename)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


#: Test files that take minutes; they run first, so that under pytest-xdist (``-n 2 --dist
#: loadfile``, pyproject.toml) the other process works through the rest meanwhile instead of
#: waiting for one of them at the end.
LONG_FILES = ("test_evaluation_figures.py",)


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in LONG_FILES)  # stable: every file keeps its order


_load_helper("volseg_test_live", "live.py")
SHARED_DATA = _load_helper("volseg_test_shared_data", "shared_data.py").SHARED_DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"shared test data not found: {SHARED_DATA}")
    return SHARED_DATA
