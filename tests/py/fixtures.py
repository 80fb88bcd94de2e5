"""h5py writers for D4RL-layout fixture files (good and bad).

Every good writer returns ``dict[str, np.ndarray]`` keyed by the HDF5 path of each dataset it
wrote (``observations``, ``infos/qpos``, ``metadata/policy/fc0/weight`` ...), holding exactly
the values written, so tests can compare every value that comes back out of ``pdt``.

Layouts follow the real D4RL files (SPEC.md section 4): float32 medium/expert, float64
medium-replay, bools stored by h5py as an HDF5 enum over int8, gzip chunked datasets (some in
column chunks), ``infos/*`` per-step arrays and a ``metadata/*`` tree of strings, scalars and
nested groups of policy weights.

Strings in ``metadata`` are returned as 0-d numpy arrays: ``np.bytes_`` for fixed-length ASCII
strings (as D4RL's ``np.string_`` writes them) and ``np.str_`` for variable-length UTF-8.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

GZIP = dict(compression="gzip", compression_opts=4)  # what h5py / D4RL use by default

# ---------------------------------------------------------------------------------------------
# helpers


def _lengths(rng: np.random.Generator, n: int, lo: int, hi: int) -> list[int]:
    return [int(x) for x in rng.integers(lo, hi + 1, size=n)]


def _random_walk(rng, n: int, dim: int, scale: float = 0.05, dtype=np.float32) -> np.ndarray:
    """A smooth-ish random walk, [n, dim], in float64 before the final cast."""
    x = np.cumsum(rng.normal(0.0, scale, size=(n, dim)), axis=0)
    x += rng.normal(0.0, 1.0, size=(1, dim))
    return x.astype(dtype)


def _flags_from_ends(lengths, kinds) -> tuple[np.ndarray, np.ndarray]:
    """kinds[i] in {"terminal", "timeout", "both", "none"} for the last step of trajectory i."""
    n = int(sum(lengths))
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    end = 0
    for length, kind in zip(lengths, kinds):
        end += length
        if kind in ("terminal", "both"):
            terminals[end - 1] = True
        if kind in ("timeout", "both"):
            timeouts[end - 1] = True
    return terminals, timeouts


def _next_obs(obs: np.ndarray, lengths, rng) -> np.ndarray:
    """next_observations[t] = observations[t+1] inside a trajectory; a fresh state at its end."""
    nxt = np.empty_like(obs)
    start = 0
    for length in lengths:
        end = start + length
        nxt[start : end - 1] = obs[start + 1 : end]
        nxt[end - 1] = obs[end - 1] + rng.normal(0, 0.05, size=obs.shape[1]).astype(obs.dtype)
        start = end
    return nxt


def _hopper_arrays(rng, lengths, kinds, dtype) -> dict[str, np.ndarray]:
    """Hopper-shaped arrays (obs 11, act 3, qpos 6, qvel 6), every array in ``dtype``."""
    n = int(sum(lengths))
    qpos = _random_walk(rng, n, 6, 0.02, np.float64)
    qpos[:, 1] = 1.25 + 0.05 * np.tanh(qpos[:, 1])  # z stays plausible
    qvel = _random_walk(rng, n, 6, 0.2, np.float64)
    obs = np.concatenate([qpos[:, 1:], np.clip(qvel, -10, 10)], axis=1)
    actions = np.tanh(_random_walk(rng, n, 3, 0.3, np.float64))
    rewards = 3.0 + 0.5 * np.sin(np.arange(n) / 17.0) + rng.normal(0, 0.1, size=n)
    terminals, timeouts = _flags_from_ends(lengths, kinds)
    obs = obs.astype(dtype)
    return {
        "observations": obs,
        "actions": actions.astype(dtype),
        "rewards": rewards.astype(dtype),
        "terminals": terminals,
        "timeouts": timeouts,
        "next_observations": _next_obs(obs, lengths, rng),
        "infos/qpos": qpos.astype(dtype),
        "infos/qvel": qvel.astype(dtype),
        "infos/action_log_probs": (-2.0 + rng.normal(0, 0.5, size=n)).astype(dtype),
    }


def _hopper_metadata(rng, dtype=np.float32) -> dict[str, np.ndarray]:
    """A D4RL-like metadata tree: fixed- and variable-length strings, scalars, policy weights."""
    return {
        "metadata/algorithm": np.array(b"SAC"),  # fixed-length |S3, like np.string_('SAC')
        "metadata/iteration": np.array(1000, dtype=np.int64),
        "metadata/discount": np.array(0.99, dtype=np.float64),
        "metadata/policy/fc0/weight": rng.normal(0, 0.3, size=(16, 11)).astype(dtype),
        "metadata/policy/fc0/bias": rng.normal(0, 0.1, size=(16,)).astype(dtype),
        "metadata/policy/last_fc/weight": rng.normal(0, 0.3, size=(3, 16)).astype(dtype),
        "metadata/policy/last_fc/bias": np.zeros(3, dtype=dtype),
        "metadata/policy/nonlinearity": np.array("relu"),  # variable-length UTF-8
        "metadata/policy/output_distribution": np.array(b"tanh_gaussian"),
    }


def _write(
    path,
    arrays: dict[str, np.ndarray],
    options: dict[str, dict] | None = None,
    default: dict | None = None,
) -> dict[str, np.ndarray]:
    """Write ``arrays`` to ``path``; ``options[key]`` (or ``default``) are create_dataset kwargs.

    Scalars and strings are always written contiguous (HDF5 cannot chunk a scalar)."""
    options = options or {}
    default = default or {}
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            value = np.asarray(value)
            if value.dtype.kind == "U":  # variable-length UTF-8 string
                f.create_dataset(key, data=str(value[()]), dtype=h5py.string_dtype("utf-8"))
            elif value.dtype.kind == "S":  # fixed-length ASCII, like np.string_
                f.create_dataset(key, data=value)
            elif value.ndim == 0:
                f.create_dataset(key, data=value)
            else:
                f.create_dataset(key, data=value, **options.get(key, default))
    return arrays


# ---------------------------------------------------------------------------------------------
# good fixtures


def write_medium_like(path, n_traj: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    """hopper-medium-v2-like: float32, gzip chunks of 1000 rows (the last chunk partial),
    next_observations, infos,
    metadata. Trajectories alternate terminal / timeout ends; the last one ends with neither
    flag (a trailing truncated piece)."""
    rng = np.random.default_rng(seed)
    lengths = _lengths(rng, n_traj, 200, 600)
    kinds = [("terminal", "timeout")[i % 2] for i in range(n_traj - 1)] + ["none"]
    arrays = _hopper_arrays(rng, lengths, kinds, np.float32)
    arrays.update(_hopper_metadata(rng))
    n = len(arrays["rewards"])
    opts = {}
    for key, value in arrays.items():
        if not key.startswith("metadata/"):
            opts[key] = dict(chunks=(min(1000, n),) + value.shape[1:], **GZIP)
    return _write(path, arrays, opts)


def write_replay_like(path, seed: int = 1) -> dict[str, np.ndarray]:
    """hopper-medium-replay-v2-like: every float array float64, contiguous (no filters), varied
    trajectory lengths including 1- and 2-step trajectories, one ending with BOTH flags, and a
    trailing unflagged piece. The metadata's policy weights are float64 too."""
    rng = np.random.default_rng(seed)
    lengths = [1, 37, 2, 180, 95, 3, 260, 44, 120, 71]
    kinds = ["terminal", "terminal", "timeout", "timeout", "both", "terminal", "timeout",
             "terminal", "timeout", "none"]  # fmt: skip
    arrays = _hopper_arrays(rng, lengths, kinds, np.float64)
    arrays.update(_hopper_metadata(rng, np.float64))
    return _write(path, arrays)  # contiguous


def write_column_chunked(path, seed: int = 2) -> dict[str, np.ndarray]:
    """float32 hopper-like file whose datasets are gzip-chunked in column chunks ((256, 1),
    (1000, 2) over 3 columns, ...) with edge chunks that do not divide the data, the shuffle
    filter on ``rewards`` and ``infos/qpos``, and an integer info (``infos/step``, int64). No
    ``next_observations``; a small metadata tree."""
    rng = np.random.default_rng(seed)
    lengths = [400, 1000, 613, 250, 82]
    kinds = ["timeout", "timeout", "terminal", "timeout", "none"]
    arrays = _hopper_arrays(rng, lengths, kinds, np.float32)
    del arrays["next_observations"]
    step = np.concatenate([np.arange(length, dtype=np.int64) for length in lengths])
    arrays["infos/step"] = step
    arrays["metadata/algorithm"] = np.array(b"BC")
    arrays["metadata/seed"] = np.array(7, dtype=np.int32)
    opts = {
        "observations": dict(chunks=(256, 1), **GZIP),
        "actions": dict(chunks=(1000, 2), **GZIP),
        "rewards": dict(chunks=(128,), shuffle=True, **GZIP),
        "terminals": dict(chunks=(500,), **GZIP),
        "timeouts": dict(chunks=(700,), **GZIP),
        "infos/qpos": dict(chunks=(300, 3), shuffle=True, **GZIP),
        "infos/qvel": dict(chunks=(2345, 1), **GZIP),
        "infos/action_log_probs": dict(chunks=(1000,), **GZIP),
        "infos/step": dict(chunks=(999,), **GZIP),
    }
    return _write(path, arrays, opts)


def write_maze2d_stream(path, n: int = 2200, seed: int = 3) -> dict[str, np.ndarray]:
    """maze2d-umaze-v1-like: obs 4 (qpos ++ qvel), act 2, ONE long stream; ``terminals`` all
    False, ``timeouts`` True where the goal changes (every 50..150 steps, irregular),
    ``infos/goal`` [N, 2], ``infos/qpos`` [N, 2], ``infos/qvel`` [N, 2], sparse 0/1 float32
    rewards; the stream ends without a flag. No next_observations, no metadata."""
    rng = np.random.default_rng(seed)
    cuts = []
    t = 0
    while True:
        t += int(rng.integers(50, 151))
        if t >= n - 10:
            break
        cuts.append(t - 1)  # index of the last step before a goal change
    timeouts = np.zeros(n, dtype=bool)
    timeouts[cuts] = True
    goal = np.empty((n, 2), dtype=np.float32)
    start = 0
    for end in cuts + [n - 1]:
        goal[start : end + 1] = rng.uniform(0.5, 3.5, size=2).astype(np.float32)
        start = end + 1
    pos = np.empty((n, 2), dtype=np.float64)
    vel = np.empty((n, 2), dtype=np.float64)
    act = np.empty((n, 2), dtype=np.float64)
    p = rng.uniform(0.5, 3.5, size=2)
    v = np.zeros(2)
    for i in range(n):
        pos[i], vel[i] = p, v
        a = np.clip(10.0 * (goal[i] - p) - v + rng.normal(0, 0.1, size=2), -1, 1)
        act[i] = a
        v = np.clip(v + 0.01 * a * 10.0, -5, 5)
        p = p + 0.01 * v
    obs = np.concatenate([pos, vel], axis=1).astype(np.float32)
    rewards = (np.linalg.norm(obs[:, :2] - goal, axis=1) <= 0.5).astype(np.float32)
    arrays = {
        "observations": obs,
        "actions": act.astype(np.float32),
        "rewards": rewards,
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": timeouts,
        "infos/goal": goal,
        "infos/qpos": pos.astype(np.float32),
        "infos/qvel": vel.astype(np.float32),
    }
    opts = {k: dict(chunks=True, **GZIP) for k in arrays}  # h5py auto chunking
    return _write(path, arrays, opts)


# FrankaKitchen's target tasks in the paper's order: qpos indices and goals (SPEC.md §11).
KITCHEN_TARGETS = [("microwave", [22], [-0.75]),
                   ("kettle", [23, 24, 25, 26, 27, 28, 29], [-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06]),
                   ("light switch", [17, 18], [-0.69, -0.05]),
                   ("slide cabinet", [19], [0.37])]


def kitchen_rewards(obs: np.ndarray, lengths, rule: str) -> np.ndarray:
    """The labels pdt computes at conversion, written again from SPEC.md §11: each step scored
    on the state it led to (the trajectory's next observation; the last step on its own)."""
    done = lambda o, i: np.linalg.norm(o[KITCHEN_TARGETS[i][1]] - KITCHEN_TARGETS[i][2]) < 0.3  # noqa: E731
    out, start = [], 0
    for length in lengths:
        nxt, paid = 0, [False] * 4
        for t in range(start, start + length):
            after = obs[min(t + 1, start + length - 1)].astype(np.float64)
            if rule == "count":
                r = sum(done(after, i) for i in range(4))
            elif rule == "once":
                new = [i for i in range(4) if not paid[i] and done(after, i)]
                for i in new:
                    paid[i] = True
                r = len(new)
            else:
                r = 0
                while nxt < 4 and done(after, nxt):
                    nxt, r = nxt + 1, r + 1
            out.append(r)
        start += length
    return np.array(out, dtype=np.float32)


def write_kitchen_like(path, seed: int = 4) -> dict[str, np.ndarray]:
    """kitchen-mixed-v0-like: obs 60, act 9, a few demonstrations, each ending with
    ``terminals`` True; ``timeouts`` present and all False. Each demonstration moves the target
    tasks' qpos to their goals one after another (the last one out of the paper's order);
    ``rewards`` counts the tasks done (the file's own labels, which conversion replaces). No
    infos group, no metadata, no next_observations; nothing is truncated."""
    rng = np.random.default_rng(seed)
    lengths = [212, 167, 240, 189]
    n = sum(lengths)
    terminals, timeouts = _flags_from_ends(lengths, ["terminal"] * len(lengths))
    obs = _random_walk(rng, n, 60, 0.02)
    orders = [[0, 1, 2, 3], [0, 1, 2, 3], [0, 2, 1, 3], [1, 0, 3, 2]]
    start = 0
    for length, order in zip(lengths, orders):
        for k, i in enumerate(order):
            _, idx, goal = KITCHEN_TARGETS[i]
            at = start + (k + 1) * length // 5
            obs[at:start + length, idx] = np.asarray(goal, dtype=obs.dtype)
        start += length
    rewards = kitchen_rewards(obs, lengths, "count")
    arrays = {
        "observations": obs,
        "actions": np.clip(_random_walk(rng, n, 9, 0.1), -1, 1),
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": timeouts,
    }
    return _write(path, arrays, default=dict(chunks=True, **GZIP))


GOOD_WRITERS = {
    "medium": write_medium_like,
    "replay": write_replay_like,
    "column_chunked": write_column_chunked,
    "maze2d": write_maze2d_stream,
    "kitchen": write_kitchen_like,
}

# ---------------------------------------------------------------------------------------------
# bad fixtures (each returns what the error message must name)


def _small_medium(seed: int = 10) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lengths = [300, 200, 250]
    arrays = _hopper_arrays(rng, lengths, ["terminal", "timeout", "timeout"], np.float32)
    arrays.update(_hopper_metadata(rng))
    return arrays


def _gzip_all(arrays):
    return {k: dict(chunks=True, **GZIP) for k, v in arrays.items() if np.ndim(v) > 0}


def write_missing_actions(path) -> dict[str, np.ndarray]:
    arrays = _small_medium()
    del arrays["actions"]
    return _write(path, arrays, _gzip_all(arrays))


def write_length_mismatch(path) -> dict[str, np.ndarray]:
    """``rewards`` has 7 fewer rows than ``observations`` (and everything else)."""
    arrays = _small_medium()
    arrays["rewards"] = arrays["rewards"][:-7].copy()
    return _write(path, arrays, _gzip_all(arrays))


def write_nan_observations(path) -> tuple[int, int]:
    """NaN at observations[517, 7] (the first in row-major order), another at [600, 2]."""
    arrays = _small_medium()
    arrays["observations"][517, 7] = np.nan
    arrays["observations"][600, 2] = np.nan
    _write(path, arrays, _gzip_all(arrays))
    return 517, 7


def write_inf_rewards(path) -> int:
    """+inf at rewards[333] (the first bad value), NaN at rewards[401]."""
    arrays = _small_medium()
    arrays["rewards"][333] = np.inf
    arrays["rewards"][401] = np.nan
    _write(path, arrays, _gzip_all(arrays))
    return 333


def write_nan_infos_qpos(path) -> tuple[int, int]:
    """NaN at infos/qpos[42, 3] (the first), another at [700, 0]; observations are clean."""
    arrays = _small_medium()
    arrays["infos/qpos"][42, 3] = np.nan
    arrays["infos/qpos"][700, 0] = np.nan
    _write(path, arrays, _gzip_all(arrays))
    return 42, 3


def write_obs_1d(path) -> dict[str, np.ndarray]:
    """``observations`` is 1-D [N] (only its first column); every other array is fine."""
    arrays = _small_medium()
    arrays["observations"] = arrays["observations"][:, 0].copy()
    del arrays["next_observations"]
    return _write(path, arrays, _gzip_all(arrays))


def write_truncated(path, fraction: float = 0.6) -> int:
    """A good gzip-chunked file cut to ``fraction`` of its bytes. Returns the original size."""
    arrays = _small_medium()
    _write(path, arrays, _gzip_all(arrays))
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(int(size * fraction))
    return size


def write_not_hdf5(path) -> None:
    Path(path).write_text("observations,actions,rewards\n0.1,0.2,1.0\nthis is not HDF5\n")


# ---------------------------------------------------------------------------------------------
# reference logic on the arrays


def expected_splits(arrays) -> list[tuple[int, int, bool]]:
    """(start, end, truncated) for each trajectory: ends where terminals | timeouts; a trailing
    piece with neither flag is kept and truncated."""
    done = np.asarray(arrays["terminals"], bool) | np.asarray(arrays["timeouts"], bool)
    n = len(done)
    out = []
    start = 0
    for end in np.flatnonzero(done) + 1:
        out.append((start, int(end), False))
        start = int(end)
    if start < n:
        out.append((start, n, True))
    return out


def per_step_keys(arrays) -> list[str]:
    return [k for k in arrays if not k.startswith("metadata/")]


def info_keys(arrays) -> list[str]:
    return [k for k in arrays if k.startswith("infos/")]


def metadata_keys(arrays) -> list[str]:
    return [k for k in arrays if k.startswith("metadata/")]


def as_stored(key: str, value: np.ndarray) -> np.ndarray:
    """What pdt stores for a per-step array: floats as float32, bools/ints unchanged."""
    value = np.asarray(value)
    if value.dtype.kind == "f":
        return value.astype(np.float32)
    return value
