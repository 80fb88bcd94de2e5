"""Fixtures for the tests of the installed ``pdt`` package (``pip install ./py``).

They run in the virtual environment scripts/py_venv.sh makes, against the package pip
installed there, never against the source tree.
"""

from __future__ import annotations

import os
from pathlib import Path

# Rendering (check_env's render check, RecordVideo) on a machine without a display: Mesa's EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

import h5py
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
HOPPER = REPO / "datasets" / "hopper-medium-replay"

# A model small enough to train in seconds on two cores; the same data path and loop as the
# defaults.
TINY = dict(n_layer=1, embed_dim=16, n_head=1, context=5, rtg_bins=8, batch_size=8,
            warmup_steps=5, log_every=5, save_every=1000, threads=2)


@pytest.fixture(scope="session")
def hopper_dataset() -> Path:
    assert (HOPPER / "manifest.json").is_file(), f"the shipped dataset is missing at {HOPPER}"
    return HOPPER


def write_hopper_hdf5(path: Path, lengths=(7, 5, 9), seed=0, infos=True) -> dict:
    """A real D4RL-layout file written by h5py: hopper dims, one trajectory per length, the
    last one cut off by a timeout; float64 qpos/qvel infos like D4RL's. Returns the arrays."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    arrays = {
        "observations": rng.normal(size=(n, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32),
        "rewards": rng.normal(1.0, 0.5, size=n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": np.zeros(n, dtype=bool),
    }
    ends = np.cumsum(lengths) - 1
    arrays["terminals"][ends[:-1]] = True
    arrays["timeouts"][ends[-1]] = True
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        if infos:
            arrays["infos/qpos"] = rng.normal(size=(n, 6))
            arrays["infos/qvel"] = rng.normal(size=(n, 6))
            f.create_dataset("infos/qpos", data=arrays["infos/qpos"])
            f.create_dataset("infos/qvel", data=arrays["infos/qvel"])
    arrays["lengths"] = list(lengths)
    return arrays
