"""Writes the demo's input: a hopper-shaped file in the D4RL HDF5 layout (float32, gzip chunks,
next_observations, infos, metadata), made with h5py exactly as D4RL's own files are.

The data is a random walk, not a robot: real MuJoCo datasets arrive with `pdt collect`
(issue 5) and then replace this file in `just demo`.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "py"))
import fixtures  # noqa: E402

out = Path(sys.argv[1])
out.parent.mkdir(parents=True, exist_ok=True)
arrays = fixtures.write_medium_like(out, n_traj=40, seed=0)
print(f"wrote {out} ({len(arrays['rewards'])} transitions)")
