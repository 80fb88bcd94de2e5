"""pdt.make_env("FrankaKitchen-v1", **kwargs) against gymnasium-robotics 1.4.2 in the same
process: the dict observations, rewards, flags and task lists equal the reference's, bit for
bit, for a seeded episode with changed keyword arguments; pdt's flat view is D4RL's 60."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import pdt

pytest.importorskip("gymnasium_robotics")
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2] / "tests" / "py"))
from kitchen_ref import reference  # noqa: E402


def test_make_env_steps_like_gymnasium_robotics():
    kwargs = dict(tasks_to_complete=["microwave", "kettle"], robot_noise_ratio=0.02,
                  remove_task_when_completed=False, max_episode_steps=30)
    acts = np.random.default_rng(3).uniform(-1, 1, (30, 9)).astype(np.float32)
    ref = reference(kwargs, 5, acts)
    env = pdt.make_env("FrankaKitchen-v1", **kwargs)
    assert isinstance(env, pdt.KitchenEnv) and env.max_episode_steps == 30
    obs, info = env.reset(seed=5)
    assert np.array_equal(obs["observation"], ref["obs"][0])
    assert sorted(obs["desired_goal"]) == ["kettle", "microwave"]
    assert np.array_equal(obs["desired_goal"]["microwave"], [-0.75])
    # D4RL's 60: robot qpos 9, object qpos 21, then the goal at its qpos indices.
    assert env.d4rl_obs.shape == (60,) and env.d4rl_obs[30 + 22] == -0.75
    for t, a in enumerate(acts):
        obs, r, term, trunc, info = env.step(a)
        assert np.array_equal(obs["observation"], ref["obs"][t + 1]), t
        assert (r, term, trunc) == (ref["rewards"][t], ref["terminated"][t], ref["truncated"][t])
        assert sorted(info["tasks_to_complete"]) == sorted(ref["infos"][t]["tasks_to_complete"])
    assert trunc
    assert env.observation_space["observation"].shape == (59,)


def test_bad_keyword_arguments_are_clear_errors():
    with pytest.raises(ValueError, match='"dishes"'):
        pdt.make_env("FrankaKitchen-v1", tasks_to_complete=["dishes"])
    with pytest.raises(ValueError, match="noise"):
        pdt.make_env("FrankaKitchen-v1", noise=1)
    with pytest.raises(ValueError, match="FrankaKitchen-v1's"):
        pdt.make_env("Hopper-v4", max_episode_steps=5)
