"""pytest fixtures for the end-to-end tests that drive the real ``pdt`` binary.

* ``pdt``: path of the binary (env var ``PDT_BIN``, default ``<repo>/target/debug/pdt``);
  a missing binary FAILS the tests (never a skip).
* ``run``: ``run(*args) -> subprocess.CompletedProcess`` with text stdout/stderr; never raises
  on a non-zero exit.
* ``read_shards``: ``read_shards(dir) -> pdtlib.Shards``: manifest.json, every shard read with
  the Python ``mcap`` package, every trajectory decoded with numpy per docs/FORMAT.md, and the
  decoded ``d4rl_metadata.msgpack`` attachment.

The helpers live in pdtlib.py so that test modules can import them.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import pdtlib


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "wgpu: needs a pdt built with the wgpu device (`just test-wgpu`; `just test` deselects)",
    )


@pytest.fixture(scope="session")
def pdt() -> Path:
    path = pdtlib.pdt_path()
    if not path.is_file() or not os.access(path, os.X_OK):
        pytest.fail(
            f"pdt binary not found (or not executable) at {path}: build it first "
            f"(cargo build -p pdt-cli) or point PDT_BIN at it",
            pytrace=False,
        )
    return path


@pytest.fixture(scope="session")
def run(pdt):
    """run(*args, env=None) -> CompletedProcess(text=True); never raises on a non-zero exit."""

    def _run(*args, timeout: float = pdtlib.RUN_TIMEOUT_S, env: dict | None = None):
        return pdtlib.run_pdt(pdt, *args, timeout=timeout, env=env)

    return _run


@pytest.fixture(name="read_shards", scope="session")
def _read_shards_fixture():
    return pdtlib.read_shards
