"""pdt's envs as gymnasium 1.4.0's: registered ids, check_env, the common wrappers, info against
gymnasium's own envs, and the vector env against gymnasium's SyncVectorEnv over pdt's envs."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import SyncVectorEnv

import pdt

LOCOMOTION = ["HalfCheetah-v4", "HalfCheetah-v5", "Hopper-v4", "Hopper-v5", "Walker2d-v4",
              "Walker2d-v5"]


def checker_warnings(env, skip_render_check=False) -> set:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=skip_render_check)
    return {str(w.message) for w in caught if "is out of date" not in str(w.message)}


def test_every_env_is_registered():
    assert set(pdt.envs.ENV_IDS) == set(LOCOMOTION) | {
        "maze2d-umaze-v1", "maze2d-medium-v1", "maze2d-large-v1", "FrankaKitchen-v1"}
    for id, steps in pdt.envs.ENV_IDS.items():
        spec = gym.spec(f"pdt/{id}")
        assert spec.max_episode_steps == steps
        env = gym.make(f"pdt/{id}")
        assert isinstance(env.unwrapped, gym.Env) and isinstance(env.unwrapped, pdt.Env)
        assert env.unwrapped.id == id
        env.close()


@pytest.mark.parametrize("env_id", LOCOMOTION)
def test_check_env_warns_no_more_than_for_gymnasiums_env(env_id):
    # gymnasium's own envs warn about their unbounded observation spaces; pdt's may do that
    # and nothing else. pdt's render check draws a frame (MUJOCO_GL=egl, conftest.py);
    # gymnasium's would open a window for its "human" mode.
    ours = checker_warnings(gym.make(f"pdt/{env_id}").unwrapped)
    theirs = checker_warnings(gym.make(env_id).unwrapped, skip_render_check=True)
    assert ours <= theirs, ours - theirs


@pytest.mark.parametrize("env_id", ["maze2d-umaze-v1", "FrankaKitchen-v1"])
def test_check_env_passes_for_maze_and_kitchen(env_id):
    left = {w for w in checker_warnings(gym.make(f"pdt/{env_id}").unwrapped)
            if "infinity" not in w}
    assert not left, left


@pytest.mark.parametrize("env_id", LOCOMOTION)
def test_info_is_gymnasiums(env_id):
    ref = gym.make(env_id)
    env = gym.make(f"pdt/{env_id}")
    o_ref, info_ref = ref.reset(seed=1)
    _, info = env.reset(seed=1)
    # The reset noise comes from other generators; the keys and types are gymnasium's.
    assert {k: type(v) for k, v in info.items()} == {k: type(v) for k, v in info_ref.items()}
    env.unwrapped.set_state(ref.unwrapped.data.qpos, ref.unwrapped.data.qvel)
    ref.action_space.seed(2)
    for t in range(100):
        a = ref.action_space.sample()
        *_, info_ref = ref.step(a)
        o, r, term, trunc, info = env.step(a)
        assert list(info) == list(info_ref), t
        for k, v in info_ref.items():
            assert info[k] == v and np.asarray(info[k]).dtype == np.asarray(v).dtype, (t, k)
        if term:
            break


def test_time_limit_is_gymnasiums_wrapper():
    env = gym.make("pdt/HalfCheetah-v5", max_episode_steps=1200)
    env.reset(seed=0)
    a = np.zeros(6, np.float32)
    for t in range(1, 1201):
        *_, term, trunc, _ = env.step(a)
        assert not term and trunc == (t == 1200), t
    short = gym.wrappers.TimeLimit(pdt.make_env("Hopper-v4", time_limit=False), 7)
    short.reset(seed=0)
    flags = [short.step(np.zeros(3, np.float32))[3] for _ in range(7)]
    assert flags == [False] * 6 + [True]
    # pdt.make_env keeps its own limit: no wrappers needed.
    assert pdt.make_env("maze2d-umaze-v1").max_episode_steps == 300


def test_common_wrappers(tmp_path):
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("pdt/Hopper-v4"))
    env.reset(seed=0)
    total, steps, done = 0.0, 0, False
    rng = np.random.default_rng(0)
    while not done:
        _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
        total, steps, done = total + r, steps + 1, term or trunc
    assert info["episode"]["l"] == steps and np.isclose(info["episode"]["r"], total)

    norm = gym.wrappers.NormalizeObservation(gym.make("pdt/Walker2d-v5"))
    obs, _ = norm.reset(seed=0)
    norm.action_space.seed(0)
    for _ in range(20):
        obs, _, term, trunc, _ = norm.step(norm.action_space.sample())
        if term or trunc:
            obs, _ = norm.reset()
    assert obs.shape == (17,) and np.all(np.isfinite(obs))
    assert norm.obs_rms.count > 20

    video = gym.wrappers.RecordVideo(gym.make("pdt/HalfCheetah-v4", render_mode="rgb_array"),
                                     str(tmp_path / "video"), episode_trigger=lambda e: True,
                                     video_length=10)
    video.reset(seed=0)
    for _ in range(10):
        video.step(video.action_space.sample())
    video.close()
    assert sorted(p.suffix for p in (tmp_path / "video").iterdir()) == [".mp4"]


@pytest.mark.parametrize("env_id", LOCOMOTION)
def test_frames_are_gymnasiums_for_the_same_state(env_id):
    # After a step gymnasium draws the kinematics mj_step computed before its last
    # integration, pdt those of the state itself, so frames are compared at a set state.
    ref = gym.make(env_id, render_mode="rgb_array")
    env = gym.make(f"pdt/{env_id}", render_mode="rgb_array")
    ref.reset(seed=3)
    env.reset(seed=3)
    env.unwrapped.set_state(ref.unwrapped.data.qpos, ref.unwrapped.data.qvel)
    np.testing.assert_array_equal(env.render(), ref.render())
    env.close()
    ref.close()


@pytest.mark.parametrize("env_id", ["Hopper-v4", "maze2d-medium-v1", "FrankaKitchen-v1"])
def test_render_draws_the_state(env_id):
    env = gym.make(f"pdt/{env_id}", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (480, 480, 3) and first.dtype == np.uint8
    assert first.std() > 10, "a blank frame"
    act = np.full(env.action_space.shape, 0.5, np.float32)
    for _ in range(10):
        env.step(act)
    assert not np.array_equal(first, env.render())
    env.close()
    with pytest.raises(ValueError, match="render_mode 'human'"):
        pdt.make_env(env_id, render_mode="human")


# ---------------------------------------------------------------------------------------------
# The vector env


def assert_same_step(ours, theirs, what):
    for a, b, name in zip(ours[:-1], theirs[:-1], ["obs", "rewards", "terminated", "truncated"]):
        assert a.dtype == b.dtype, (what, name)
        np.testing.assert_array_equal(a, b, err_msg=f"{what}: {name}")
    info, info_ref = ours[-1], theirs[-1]
    assert list(info) == list(info_ref), what
    for k, v in info_ref.items():
        assert info[k].dtype == v.dtype, (what, k)
        np.testing.assert_array_equal(info[k], v, err_msg=f"{what}: info {k}")


@pytest.mark.parametrize("env_id,steps,limit", [("Hopper-v4", 300, None),
                                               ("Walker2d-v5", 150, None),
                                               ("HalfCheetah-v5", 70, 25),
                                               ("maze2d-umaze-v1", 40, 15)])
def test_vector_env_equals_sync_vector_env(env_id, steps, limit):
    n = 5
    kwargs = {} if limit is None else {"max_episode_steps": limit}
    ours = pdt.make_vec(env_id, n, threads=2, **kwargs)
    ref = SyncVectorEnv([lambda: gym.make(f"pdt/{env_id}", **kwargs) for _ in range(n)])
    assert ours.single_action_space == ref.single_action_space
    assert ours.single_observation_space == ref.single_observation_space
    assert ours.action_space == ref.action_space
    assert ours.observation_space == ref.observation_space
    assert ours.metadata["autoreset_mode"] == ref.metadata["autoreset_mode"]
    o, i = ours.reset(seed=7)
    o_ref, i_ref = ref.reset(seed=7)
    assert_same_step((o, i), (o_ref, i_ref), "reset")
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(steps):
        # Hard actions, so the hoppers and walkers fall and autoreset mid-run.
        a = rng.uniform(-1, 1, ref.action_space.shape).astype(np.float32)
        got, want = ours.step(a), ref.step(a)
        assert_same_step(got, want, f"step {t}")
        ends += int(np.sum(want[2] | want[3]))
        if t == steps // 2:
            mask = np.array([True, False, True, False, False])
            got, want = (ours.reset(seed=[11, None, 12, None, None], options={"reset_mask": mask}),
                         ref.reset(seed=[11, None, 12, None, None],
                                   options={"reset_mask": mask.copy()}))
            assert_same_step(got, want, f"masked reset at {t}")
    assert ends >= n, f"only {ends} episodes ended: the autoreset went untested"


def test_vector_env_threads_change_nothing():
    a = np.random.default_rng(1).uniform(-1, 1, (200, 6, 3)).astype(np.float32)
    runs = []
    for threads in (1, 2):
        env = pdt.make_vec("Hopper-v5", 6, threads=threads)
        env.reset(seed=0)
        runs.append([env.step(x)[0] for x in a])
    np.testing.assert_array_equal(np.stack(runs[0]), np.stack(runs[1]))


def test_gymnasium_make_vec_gives_pdts_vector_env():
    env = gym.make_vec("pdt/Hopper-v5", 3)
    assert isinstance(env, pdt.VecEnv) and env.num_envs == 3 and env.max_episode_steps == 1000
    assert isinstance(gym.make_vec("pdt/Hopper-v5", 2, max_episode_steps=9), pdt.VecEnv)
    assert gym.make_vec("pdt/Hopper-v5", 2, max_episode_steps=9).max_episode_steps == 9


def test_vector_env_refuses_bad_actions_before_moving():
    env = pdt.make_vec("Hopper-v4", 2, threads=1)
    o, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions are \[2, 3\]"):
        env.step(np.zeros((3, 3), np.float32))
    bad = np.zeros((2, 3), np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="sub-env 1's action 2 is NaN"):
        env.step(bad)
    # Nothing moved: the next step is the first step from the reset state.
    fresh = pdt.make_vec("Hopper-v4", 2, threads=1)
    fresh.reset(seed=0)
    np.testing.assert_array_equal(env.step(np.zeros((2, 3)))[0], fresh.step(np.zeros((2, 3)))[0])
    with pytest.raises(ValueError, match="not vectorized"):
        pdt.make_vec("FrankaKitchen-v1", 2)
    with pytest.raises(ValueError, match="at least one"):
        pdt.make_vec("Hopper-v4", 0)
