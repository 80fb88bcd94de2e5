"""Fixtures of the fault-injection suite; the helpers of tests/py (pdtlib, fixtures) are shared.

``FAULTS_POINTS`` sets the kill points per command: a few in `just test`, 50 in `just faults`.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "py"))

import pdtlib  # noqa: E402


@pytest.fixture(scope="session")
def pdt() -> Path:
    path = pdtlib.pdt_path()
    if not path.is_file() or not os.access(path, os.X_OK):
        pytest.fail(f"pdt binary not found at {path}: build it first or point PDT_BIN at it", pytrace=False)
    return path


@pytest.fixture(scope="session")
def points() -> int:
    return int(os.environ.get("FAULTS_POINTS", "3"))
