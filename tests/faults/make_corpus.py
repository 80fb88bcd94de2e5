"""Writes the seed corpus of `pdt-fuzz` (fuzz/src/main.rs): real files of every kind pdt reads.

    python tests/faults/make_corpus.py PDT_BINARY OUT_DIR

* d4rl/: D4RL-layout HDF5 files written by h5py (tests/py/fixtures.py: medium-like with infos
  and metadata, replay-like, column-chunked, gzip, a maze2d stream);
* minari/: Minari datasets, one written by the real `minari` package from gymnasium episodes
  (when it is installed) and one by `pdt export --format minari`;
* datasets/: `pdt convert` outputs (shards and manifests);
* checkpoints/: tiny pre-trained, fine-tuned, DT and CQL checkpoints;
* configs/, experiments/: the repository's TOML files and the training test's config;
* recordings/: episodes for `pdt env replay`, taken from a recorded maze2d stream.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "tests" / "py"))

import fixtures as fx  # noqa: E402

TINY = """[model]
embed_dim = 8
n_layer = 1
context = 4
rtg_bins = 4
[train]
batch_size = 4
warmup_steps = 2
threads = 1
"""

MINARI = r"""
import sys
import gymnasium as gym, numpy as np, minari
from minari.data_collector import EpisodeBuffer
env = gym.make("Hopper-v5")
rng = np.random.default_rng(0)
bufs = []
for ep in range(2):
    o, _ = env.reset(seed=ep)
    obs, acts, rews, terms, truncs = [o], [], [], [], []
    for t in range(20):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        o, r, term, trunc, _ = env.step(a)
        obs.append(o); acts.append(a); rews.append(r); terms.append(term); truncs.append(trunc or t == 19)
        if term:
            break
    bufs.append(EpisodeBuffer(id=ep, seed=ep, observations=np.array(obs), actions=np.array(acts),
                              rewards=np.array(rews), terminations=np.array(terms),
                              truncations=np.array(truncs), infos={}))
minari.create_dataset_from_buffers(dataset_id="mujoco/hopper/seed-v0", buffer=bufs, env=env,
    algorithm_name="random", author="pdt", author_email="pdt@localhost",
    code_permalink="https://example.org", description="fuzz seed")
"""


def pdt(binary, *args):
    proc = subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        sys.exit(f"make_corpus: pdt {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def main(binary: Path, out: Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    dirs = {k: out / k for k in ("d4rl", "minari", "datasets", "checkpoints", "configs", "experiments", "recordings")}
    for d in dirs.values():
        d.mkdir(parents=True)
    scratch = out / ".scratch"
    scratch.mkdir()

    # Small files: a mutation anywhere is likely to land in structure, not in bulk data.
    fx.write_medium_like(dirs["d4rl"] / "medium.hdf5", n_traj=3, seed=1)
    fx.write_replay_like(dirs["d4rl"] / "replay.hdf5", seed=2)
    fx.write_column_chunked(dirs["d4rl"] / "chunked.hdf5", seed=3)
    fx.write_maze2d_stream(dirs["d4rl"] / "maze.hdf5", n=300, seed=4)

    for name, env in [("medium", "hopper"), ("replay", "hopper"), ("maze", "maze2d-umaze")]:
        pdt(binary, "convert", dirs["d4rl"] / f"{name}.hdf5", "-o", dirs["datasets"] / name, "--env", env)

    pdt(binary, "export", dirs["datasets"] / "medium", "-o", scratch / "minari", "--format", "minari",
        "--dataset-id", "pdt/hopper/seed-v0")
    shutil.copytree(scratch / "minari" / "pdt" / "hopper" / "seed-v0", dirs["minari"] / "exported")
    env = dict(os.environ, MINARI_DATASETS_PATH=str(scratch / "real"), PYTHONWARNINGS="ignore")
    made = subprocess.run([sys.executable, "-c", MINARI], env=env, capture_output=True, text=True, timeout=300)
    if made.returncode == 0:
        shutil.copytree(scratch / "real" / "mujoco" / "hopper" / "seed-v0", dirs["minari"] / "real")
    else:
        last = (made.stderr.strip().splitlines() or ["?"])[-1]
        print(f"make_corpus: no minari-written seed ({last})", file=sys.stderr)

    cfg = dirs["configs"] / "tiny.toml"
    cfg.write_text(TINY)
    for f in sorted((REPO / "configs").glob("*.toml")):
        shutil.copy(f, dirs["configs"] / f.name)
    (dirs["configs"] / "cql.toml").write_text("[cql]\nhidden = 16\nlayers = 1\nbatch_size = 8\nn_actions = 2\n[train]\nthreads = 1\n")
    for f in sorted((REPO / "experiments").glob("*.toml")):
        shutil.copy(f, dirs["experiments"] / f.name)

    data, ck = dirs["datasets"] / "medium", dirs["checkpoints"]
    pdt(binary, "pretrain", "--data", data, "--steps", "3", "--config", cfg, "--out", ck / "pre.mpk")
    pdt(binary, "finetune", "--checkpoint", ck / "pre.mpk", "--data", data, "--trajectories", "2",
        "--steps", "3", "--config", cfg, "--out", ck / "ft.mpk")
    pdt(binary, "train", "dt", "--data", data, "--trajectories", "2", "--steps", "3", "--config", cfg,
        "--out", ck / "dt.mpk")
    pdt(binary, "train", "cql", "--data", data, "--trajectories", "2", "--steps", "3", "--out", ck / "cql.mpk",
        "--config", dirs["configs"] / "cql.toml")
    for p in ck.glob("*.run"):
        shutil.rmtree(p)

    with h5py.File(dirs["d4rl"] / "maze.hdf5") as f:
        qpos, qvel, act = f["infos/qpos"][:], f["infos/qvel"][:], f["actions"][:]
    episodes = [{"qpos": qpos[i].tolist(), "qvel": qvel[i].tolist(), "actions": act[i:i + 3].tolist()}
                for i in (0, 50, 100)]
    (dirs["recordings"] / "maze.json").write_text(json.dumps({"env": "maze2d-umaze", "episodes": episodes}))
    shutil.rmtree(scratch)
    counts = {k: len(list(d.iterdir())) for k, d in dirs.items()}
    print(f"make_corpus: {out}: {counts}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve())
