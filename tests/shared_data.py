"""Where the shared test data lives (``../shared/data``, or ``VOLSEG_SHARED_DATA``).

``tests/conftest.py`` loads this file as the module ``volseg_test_shared_data`` (pytest runs with
``--import-mode=importlib``, where ``tests/`` is not a package), so a test module imports it with
``from volseg_test_shared_data import SHARED_DATA, shared_path`` however pytest was started.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("VOLSEG_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """Path under the shared data; skips the calling test with a clear message if absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared test data not found: {p} (set VOLSEG_SHARED_DATA or check out ../shared/data)")
    return p
