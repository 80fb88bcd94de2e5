"""What pip installed: an abi3 wheel whose extension loads the mujoco package's libmujoco, one
copy per process even beside gymnasium's MuJoCo envs; and pdt without gymnasium."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco

import pdt


def test_the_wheel_is_abi3_for_python_3_9_and_up():
    dist = importlib.metadata.distribution("pdt-py")
    wheel = dist.read_text("WHEEL")
    assert "Tag: cp39-abi3-" in wheel, wheel
    requires = dist.requires or []
    assert "mujoco==3.17.0" in requires and any(r.startswith("numpy") for r in requires)
    ext = [f for f in dist.files if f.name.startswith("_pdt") and f.name.endswith(".so")]
    assert [f.name for f in ext] == ["_pdt.abi3.so"]
    assert (Path(pdt.__file__).parent / "_pdt.pyi").is_file()
    assert (Path(pdt.__file__).parent / "py.typed").is_file()


def test_one_libmujoco_per_process_the_mujoco_packages():
    pdt.make_env("Hopper-v4").reset(seed=0)
    gym.make("Hopper-v4").reset(seed=0)
    maps = Path("/proc/self/maps").read_text().splitlines()
    loaded = {line.split()[-1] for line in maps if "libmujoco.so" in line}
    expected = Path(mujoco.__file__).parent / "libmujoco.so.3.17.0"
    assert loaded == {str(expected.resolve())}, loaded


NO_GYMNASIUM = r"""
import sys
import importlib.abc

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "gymnasium":
            raise ModuleNotFoundError(name)
        return None

sys.meta_path.insert(0, Block())
import numpy as np
import pdt

env = pdt.make_env("maze2d-umaze")
assert type(env.action_space) is pdt.Box, type(env.action_space)
assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32
a = env.action_space.sample()
assert a in env.action_space and env.action_space.contains(a)
assert env.observation_space.shape == (4,)
obs, _ = env.reset(seed=1)
env.step(a)
print("ok")
"""


def test_pdt_works_without_gymnasium_for_maze2d():
    out = subprocess.run([sys.executable, "-c", NO_GYMNASIUM], capture_output=True, text=True,
                         env={k: v for k, v in os.environ.items() if k != "PDT_ASSETS"})
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
