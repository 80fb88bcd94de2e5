"""pdt.make_env against gymnasium 1.4.0 in the same process (one libmujoco for both): from the
same state and with the same actions, every observation, reward and flag is bit-identical."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pdt

IDS = ["HalfCheetah-v4", "HalfCheetah-v5", "Hopper-v4", "Hopper-v5", "Walker2d-v4", "Walker2d-v5"]


@pytest.mark.parametrize("env_id", IDS)
def test_make_env_steps_like_gymnasium(env_id):
    ref = gym.make(env_id)
    env = pdt.make_env(env_id)
    assert env.id == env_id
    assert env.action_space == ref.action_space
    assert env.observation_space.shape == ref.observation_space.shape
    assert env.observation_space.dtype == ref.observation_space.dtype
    assert env.dt == ref.unwrapped.dt and env.max_episode_steps == ref.spec.max_episode_steps
    ref.action_space.seed(3)
    for episode in range(2):
        # The reset noise comes from different generators (numpy's PCG64, pdt's ChaCha8): start
        # pdt from the state gymnasium drew, then step both with the same actions.
        o_ref, info_ref = ref.reset(seed=10 + episode)
        o, info = env.reset(seed=10 + episode)
        assert list(info) == list(info_ref)  # the values: test_gym.py
        assert o.dtype == np.float64 and o.shape == o_ref.shape
        o = env.set_state(ref.unwrapped.data.qpos, ref.unwrapped.data.qvel)
        np.testing.assert_array_equal(o, o_ref)
        for t in range(200):
            a = ref.action_space.sample()
            o_ref, r_ref, term_ref, trunc_ref, _ = ref.step(a)
            o, r, term, trunc, _ = env.step(a)
            np.testing.assert_array_equal(o, o_ref, err_msg=f"step {t}")
            assert (r, term, trunc) == (r_ref, term_ref, trunc_ref), f"step {t}"
            if term or trunc:
                break


def test_set_state_gives_gymnasiums_observation():
    ref = gym.make("Hopper-v4")
    env = pdt.make_env("Hopper-v4")
    ref.reset(seed=0)
    env.reset(seed=0)
    qpos = np.array([0.1, 1.2, -0.1, 0.2, -0.3, 0.1])
    qvel = np.linspace(-1, 1, 6)
    ref.unwrapped.set_state(qpos, qvel)
    obs = env.set_state(qpos, qvel)
    np.testing.assert_array_equal(obs, ref.unwrapped._get_obs())
    np.testing.assert_array_equal(env.qpos, qpos)
    np.testing.assert_array_equal(env.qvel, qvel)


def test_maze2d_is_d4rls_point_maze():
    env = pdt.make_env("maze2d-umaze-v1")
    assert env.max_episode_steps == 300 and env.observation_space.shape == (4,)
    np.testing.assert_array_equal(env.action_space.low, [-1, -1])
    obs, _ = env.reset(seed=0)
    # The particle starts in a free cell near (1.2, 1.2) in maze-cell coordinates (+-0.1).
    assert obs.shape == (4,)
    steps = 0
    done = False
    while not done:
        obs, reward, terminated, truncated, _ = env.step([1.0, 1.0])
        steps += 1
        done = terminated or truncated
    assert steps == 300 and truncated and not terminated


def test_bad_actions_are_value_errors_and_leave_the_physics_alone():
    env = pdt.make_env("hopper")
    env.reset(seed=0)
    before = env.qpos.copy()
    with pytest.raises(ValueError, match="3"):
        env.step([0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        env.step([0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="1-D"):
        env.step(np.zeros((2, 2)))
    np.testing.assert_array_equal(env.qpos, before)
    with pytest.raises(ValueError, match="qpos"):
        env.set_state(np.zeros(2), np.zeros(6))
    with pytest.raises(ValueError, match="unknown env"):
        pdt.make_env("Ant-v4")


def test_stepping_a_finished_episode_is_a_pdt_error():
    env = pdt.make_env("hopper")
    env.reset(seed=0)
    done = False
    while not done:  # a hopper pushed hard falls within a few dozen steps
        _, _, terminated, truncated, _ = env.step([1.0, -1.0, 1.0])
        done = terminated or truncated
    with pytest.raises(pdt.PdtError, match="reset"):
        env.step([0.0, 0.0, 0.0])
    env.reset()
    env.step([0.0, 0.0, 0.0])
