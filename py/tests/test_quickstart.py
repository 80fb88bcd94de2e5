"""docs/quickstart.py, as a user runs it after `pip install`: it builds its registry dataset,
trains PDT and DT, evaluates both and draws its two figures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import REPO

PNG = b"\x89PNG\r\n\x1a\n"


def test_quickstart_runs_and_draws(tmp_path):
    p = subprocess.run([sys.executable, str(REPO / "docs" / "quickstart.py"), str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "PDT (pre-train + 10 labels): return" in p.stdout and "DT (10 labels): return" in p.stdout
    for name in ("curves.png", "scores.png"):
        png = (tmp_path / name).read_bytes()
        assert png.startswith(PNG) and len(png) > 10_000, name
    assert (tmp_path / "datasets" / "pdt" / "halfcheetah-medium-v0" / "manifest.json").is_file()
