"""The package is typed: `mypy --strict` passes on a program that uses the whole API
(typed/usage.py), and that program runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import HOPPER

USAGE = Path(__file__).parent / "typed" / "usage.py"


def test_mypy_strict_passes_on_the_whole_api():
    p = subprocess.run([sys.executable, "-m", "mypy", "--strict", "--no-incremental",
                        str(USAGE)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr


def test_mypy_sees_a_type_error(tmp_path):
    # The check is real: a wrong attribute of a result fails it.
    bad = tmp_path / "bad.py"
    bad.write_text("import pdt\n\ns: float = pdt.evaluate('x.mpk').d4rl_normalised_mean\n")
    p = subprocess.run([sys.executable, "-m", "mypy", "--strict", "--no-incremental", str(bad)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 1 and "d4rl_normalised_mean" in p.stdout, p.stdout


def test_the_typed_program_runs(tmp_path):
    p = subprocess.run([sys.executable, str(USAGE), str(HOPPER), str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and "the typed API ran" in p.stdout, p.stderr[-3000:]
