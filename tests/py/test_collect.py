"""`pdt collect` (issue 5): D4RL-layout files recorded in real MuJoCo, read back with h5py,
converted by `pdt convert`, and replayed: every sampled transition's (qpos, qvel, action) must
reproduce its next observation in gymnasium (locomotion) or in pdt's maze2d (which gymnasium
does not have)."""

from __future__ import annotations

import hashlib
import json

import gymnasium as gym
import h5py
import numpy as np
import pytest

from pdtlib import check_ok
from test_bad_input import assert_clean_error

D4RL_KEYS = {"observations", "actions", "rewards", "terminals", "timeouts", "next_observations",
             "infos/qpos", "infos/qvel", "metadata/algorithm"}


def keys(f: h5py.File) -> set[str]:
    out = set()
    f.visititems(lambda name, obj: out.add(name) if isinstance(obj, h5py.Dataset) else None)
    return out


@pytest.fixture(scope="module")
def hopper(tmp_path_factory, pdt):
    import pdtlib

    d = tmp_path_factory.mktemp("collect")
    cache = d / "cache"
    out = d / "hopper-medium-v2.hdf5"
    proc = pdtlib.run_pdt(pdt, "collect", "hopper", "--quality", "medium", "--episodes", "6",
                          "--budget-steps", "40k", "--policy-cache", cache, "-o", out, "--json")
    check_ok(proc)
    return d, cache, out, json.loads(proc.stdout)


def test_hopper_medium_has_the_d4rl_layout_and_genuine_transitions(hopper):
    d, cache, out, summary = hopper
    assert summary["trajectories"] == 6 and summary["policy_eval_return"]["expert"] > 0
    with h5py.File(out) as f:
        assert keys(f) >= D4RL_KEYS | {"metadata/policy/weights", "metadata/policy/obs_mean"}
        assert f["metadata/algorithm"][()] == b"ARS V2-t (pdt)"
        assert f["metadata/policy/weights"].shape == (3, 11)
        obs, act, qpos = f["observations"][:], f["actions"][:], f["infos/qpos"][:]
        term, tout = f["terminals"][:], f["timeouts"][:]
    assert obs.dtype == np.float32 and qpos.dtype == np.float64 and obs.shape[1] == 11
    assert np.abs(act).max() <= 1.0
    assert (term | tout).sum() == 6 and (term | tout)[-1]
    assert_replays("Hopper-v4", out)


def assert_replays(env_id: str, path, samples: int = 300) -> None:
    """Every sampled transition's (qpos, qvel, action) reproduces its observation, next
    observation, reward and termination in gymnasium."""
    with h5py.File(path) as f:
        obs, act, rew = f["observations"][:], f["actions"][:], f["rewards"][:]
        nxt, qpos, qvel = f["next_observations"][:], f["infos/qpos"][:], f["infos/qvel"][:]
        term = f["terminals"][:]
    env = gym.make(env_id).unwrapped
    rng = np.random.default_rng(0)
    for i in rng.choice(len(obs), size=min(samples, len(obs)), replace=False):
        env.reset(seed=0)
        env.set_state(qpos[i], qvel[i])
        np.testing.assert_allclose(env._get_obs().astype(np.float32), obs[i], atol=1e-6)
        o, r, t, _, _ = env.step(act[i])
        np.testing.assert_allclose(o.astype(np.float32), nxt[i], rtol=1e-5, atol=1e-5)
        assert r == pytest.approx(rew[i], rel=1e-5, abs=1e-4)
        assert bool(t) == bool(term[i])


def test_sac_behaviour_writes_its_replay_and_policy_and_they_replay(run, tmp_path):
    """`--behaviour sac`: medium-replay is the run's own replay buffer up to the medium policy
    (1,500 steps: uniform random actions, as SAC's first steps), the policy's weights go into
    metadata/policy under rlkit's names, and a second quality reuses the kept run."""
    cache = tmp_path / "cache"
    replay = tmp_path / "halfcheetah-medium-replay.hdf5"
    proc = run("collect", "halfcheetah", "--behaviour", "sac", "--quality", "medium-replay",
               "--sac-steps", "1500", "--policy-cache", cache, "-o", replay, "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["sac"]["env_steps"] == 1500 and s["sac"]["snapshots"] == 1, s
    assert s["transitions"] == 1500 and s["trajectories"] == 2, s
    with h5py.File(replay) as f:
        assert keys(f) >= D4RL_KEYS | {"metadata/policy/fc0/weight", "metadata/policy/fc1/bias",
                                       "metadata/policy/last_fc/weight",
                                       "metadata/policy/last_fc_log_std/weight"}
        assert f["metadata/algorithm"][()] == b"SAC (pdt)"
        assert f["metadata/policy/fc0/weight"].shape == (256, 17)
        assert f["metadata/policy/last_fc/weight"].shape == (6, 256)
        assert f["timeouts"][:].sum() == 1
    assert_replays("HalfCheetah-v4", replay, samples=150)

    expert = tmp_path / "halfcheetah-expert.hdf5"
    proc = run("collect", "halfcheetah", "--behaviour", "sac", "--quality", "expert", "--episodes", "2",
               "--sac-steps", "1500", "--policy-cache", cache, "-o", expert, "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["trajectories"] == 2 and s["transitions"] == 2000, s
    assert_replays("HalfCheetah-v4", expert, samples=100)


def test_the_same_seed_writes_the_same_bytes_and_convert_takes_it(hopper, run, tmp_path):
    d, cache, out, _ = hopper
    again = tmp_path / "hopper-medium-v2.hdf5"
    check_ok(run("collect", "hopper", "--quality", "medium", "--episodes", "6", "--budget-steps", "40k",
                 "--policy-cache", cache, "-o", again, "--threads", "1"))
    assert hashlib.sha256(out.read_bytes()).digest() == hashlib.sha256(again.read_bytes()).digest()
    proc = run("convert", again, "-o", tmp_path / "conv", "--json")
    check_ok(proc)
    assert json.loads(proc.stdout)["env"] == "hopper"


def test_medium_replay_random_and_medium_expert(hopper, run, tmp_path):
    d, cache, _, summary = hopper
    for quality, check in [
        ("medium-replay", lambda s: s["trajectories"] == 4),  # subsampled from every training rollout
        ("random", lambda s: s["trajectories"] == 4 and s["return_mean"] < summary["return_mean"]),
        ("medium-expert", lambda s: s["trajectories"] == 4),
    ]:
        out = tmp_path / f"hopper-{quality}.hdf5"
        proc = run("collect", "hopper", "--quality", quality, "--episodes", "4", "--budget-steps", "40k",
                   "--policy-cache", cache, "-o", out, "--json")
        check_ok(proc)
        s = json.loads(proc.stdout)
        assert check(s), (quality, s)
        with h5py.File(out) as f:
            assert keys(f) >= D4RL_KEYS


def test_maze2d_stream_keeps_d4rls_quirks_and_replays(run, tmp_path):
    out = tmp_path / "maze2d-umaze-v1.hdf5"
    check_ok(run("collect", "maze2d-umaze", "--steps", "3000", "-o", out))
    with h5py.File(out) as f:
        assert keys(f) >= D4RL_KEYS | {"infos/goal"}
        obs, act, rew, nxt = f["observations"][:], f["actions"][:], f["rewards"][:], f["next_observations"][:]
        qpos, qvel, goal, tout = f["infos/qpos"][:], f["infos/qvel"][:], f["infos/goal"][:], f["timeouts"][:]
        assert not f["terminals"][:].any()
    assert len(obs) == 3000 and tout.sum() >= 5
    # Goals change only right after a timeout; the reward is judged on the current state.
    changes = np.nonzero(np.any(goal[1:] != goal[:-1], axis=1))[0]
    assert set(changes) <= set(np.nonzero(tout)[0])
    np.testing.assert_array_equal(rew, (np.linalg.norm(qpos - goal, axis=1) <= 0.5).astype(np.float32))
    # Genuine stream: each next observation is the following step's observation.
    np.testing.assert_array_equal(nxt[:-1], obs[1:])
    idx = np.random.default_rng(1).choice(len(obs), size=200, replace=False)
    episodes = [{"qpos": qpos[i].tolist(), "qvel": qvel[i].tolist(), "actions": [act[i].tolist()]} for i in idx]
    rec = tmp_path / "replay.json"
    rec.write_text(json.dumps({"env": "maze2d-umaze", "episodes": episodes}))
    p = run("env", "replay", rec)
    check_ok(p)
    for i, ep in zip(idx, json.loads(p.stdout)["episodes"]):
        np.testing.assert_allclose(np.float32(ep["obs"][0]), nxt[i], atol=1e-6)


def test_collect_errors_are_one_line(run, tmp_path):
    out = tmp_path / "x.hdf5"
    out.write_bytes(b"keep me")
    assert_clean_error(run("collect", "maze2d-umaze", "--steps", "10", "-o", out), "exists")
    assert out.read_bytes() == b"keep me"
    assert_clean_error(run("collect", "ant", "-o", tmp_path / "y.hdf5"), "unknown env 'ant'")
    assert_clean_error(run("collect", "kitchen", "--quality", "medium", "-o", tmp_path / "y.hdf5"),
                       "kitchen's qualities are its scripted controller's plans")
    assert_clean_error(run("collect", "hopper", "--quality", "partial", "-o", tmp_path / "y.hdf5"),
                       "partial is a kitchen quality")
    assert_clean_error(run("collect", "hopper", "--kitchen-reward", "once", "-o",
                           tmp_path / "y.hdf5"), "--kitchen-reward is kitchen's")
    # One algorithm's budget flag with the other algorithm.
    assert_clean_error(run("collect", "hopper", "--behaviour", "sac", "--budget-steps", "10k",
                           "-o", tmp_path / "y.hdf5"), "--sac-steps")
    assert_clean_error(run("collect", "hopper", "--sac-steps", "10k", "-o", tmp_path / "y.hdf5"),
                       "--behaviour sac")
