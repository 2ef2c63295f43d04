"""Shared test helpers: where the real media live, and a skip when they don't."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURES = REPO_ROOT.parent / "shared" / "fixtures"


def fixture_path(rel: str) -> Path:
    """A file under ../shared/fixtures, or a clean skip when it is absent."""
    p = FIXTURES / rel
    if not p.exists():
        pytest.skip(f"real media not available: {p}")
    return p


@pytest.fixture
def fixtures_dir() -> Path:
    if not FIXTURES.is_dir():
        pytest.skip(f"real media not available: {FIXTURES}")
    return FIXTURES
