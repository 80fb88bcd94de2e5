"""gymnasium-robotics 1.4.2's FrankaKitchen-v1, the reference pdt's kitchen is checked against
(tests/py/test_kitchen.py through `pdt env replay`, py/tests/test_kitchen_env.py through
`pdt.make_env`), made to run under MuJoCo 3.17 (SPEC.md §11)."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import numpy as np


def _patch_joint_type_assert():
    """gymnasium-robotics 1.4.2 asserts `jnt_type in (mjJNT_HINGE, mjJNT_SLIDE)`, which MuJoCo
    3.12+'s enums answer False for numpy ints: the same lookups with the type cast to int
    (upstream's unreleased fix, PR #330)."""
    import mujoco
    import gymnasium_robotics.utils.mujoco_utils as mu

    t = mujoco.mjtJoint
    nq = {int(t.mjJNT_FREE): 7, int(t.mjJNT_BALL): 4, int(t.mjJNT_SLIDE): 1, int(t.mjJNT_HINGE): 1}
    # Upstream's ball-joint qvel size (4, not 3) is kept: the kitchen has no ball joint.
    nv = {int(t.mjJNT_FREE): 6, int(t.mjJNT_BALL): 4, int(t.mjJNT_SLIDE): 1, int(t.mjJNT_HINGE): 1}

    def joint(model, name):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert j != -1, name
        return j, int(model.jnt_type[j])

    def get_joint_qpos(model, data, name):
        j, kind = joint(model, name)
        a = model.jnt_qposadr[j]
        return data.qpos[a:a + nq[kind]].copy()

    def get_joint_qvel(model, data, name):
        j, kind = joint(model, name)
        a = model.jnt_dofadr[j]
        return data.qvel[a:a + nv[kind]].copy()

    mu.get_joint_qpos, mu.get_joint_qvel = get_joint_qpos, get_joint_qvel


_patch_joint_type_assert()
gym.register_envs(gymnasium_robotics)


def reference(options: dict, seed: int, actions: np.ndarray, state=None):
    """gymnasium-robotics' rollout. With `state`, the episode starts from it as pdt's
    set_state does: the state set, then the observation drawn (robot, then objects)."""
    env = gym.make("FrankaKitchen-v1", **options)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    first = obs["observation"]
    if state is not None:
        u.robot_env.set_state(*state)
        first = u._get_obs(u.robot_env._get_obs())["observation"]
    out = {"obs": [first.copy()], "rewards": [], "terminated": [], "truncated": [], "infos": []}
    for a in actions:
        o, r, term, trunc, info = env.step(a.astype(np.float64))
        out["obs"].append(o["observation"].copy())
        out["rewards"].append(r)
        out["terminated"].append(term)
        out["truncated"].append(trunc)
        out["infos"].append(info)
        if term or trunc:
            break
    env.close()
    return out
