"""Type stubs of pdt's extension module (the public API is ``pdt``, in __init__.py)."""

from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_RTG_SAMPLES: int
DEFAULT_EPISODES: int
DEFAULT_SHARD_MIB: int
DEFAULT_TRAJECTORIES: Union[int, str]

class PdtError(Exception):
    """An error from pdt: a corrupt file, a checkpoint that does not fit, unstable physics."""

def convert(
    src: str,
    out: str,
    env: Optional[str],
    force: bool,
    shard_mib: int,
    threads: int,
    kitchen_reward: Optional[str] = None,
) -> str: ...
def export(dir: str, out: str, force: bool) -> int: ...
def export_minari(dir: str, root: str, dataset_id: Optional[str], gym_version: int,
                  force: bool) -> Tuple[str, str]: ...
def train(
    kind: str,
    data: str,
    out: str,
    settings: str,
    checkpoint: Optional[str] = None,
    config: Optional[str] = None,
    resume: bool = False,
    force: bool = False,
    run_dir: Optional[str] = None,
    eval_episodes: int = 0,
    epochs: Optional[int] = None,
    steps_per_epoch: Optional[int] = None,
    env: Optional[str] = None,
    mode: Optional[str] = None,
    target_return: Optional[Union[float, str]] = None,
    rtg_samples: Optional[int] = None,
    max_steps: Optional[int] = None,
) -> str: ...
def train_rl(
    kind: str,
    data: str,
    out: str,
    settings: str,
    pool: Optional[str] = None,
    config: Optional[str] = None,
    resume: bool = False,
    force: bool = False,
    run_dir: Optional[str] = None,
    eval_episodes: int = 0,
    epochs: Optional[int] = None,
    steps_per_epoch: Optional[int] = None,
    env: Optional[str] = None,
    max_steps: Optional[int] = None,
) -> str: ...
def evaluate(
    checkpoint: str,
    env: Optional[str] = None,
    episodes: int = 10,
    seed: int = 0,
    mode: Optional[str] = None,
    target_return: Optional[Union[float, str]] = None,
    rtg_samples: Optional[int] = None,
    max_steps: Optional[int] = None,
    threads: int = 0,
    record: Optional[str] = None,
) -> str: ...
def set_assets_dir(dir: str) -> None: ...
def cli(argv: List[str]) -> int: ...
def experiment_plan(file: str, runs: str, threads: Optional[int] = None) -> str: ...
def experiment_report(dir: str) -> str: ...
def datasets_dir() -> Path: ...

class _Dataset:
    def __init__(self, dir: str) -> None: ...
    def __len__(self) -> int: ...
    def info(self) -> str: ...
    def dir(self) -> str: ...
    def state_mean_std(self) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
    def trajectory(self, i: int) -> dict: ...
    def labelled_indices(self, n: str, seed: int) -> list[int]: ...

class _Policy:
    def __init__(self, path: str) -> None: ...
    def reset(
        self,
        mode: Optional[str] = None,
        target_return: Optional[Union[float, str]] = None,
        rtg_samples: Optional[int] = None,
        seed: int = 0,
    ) -> str: ...
    def act(self, obs: npt.NDArray[np.float64], reward: float) -> npt.NDArray[np.float32]: ...
    state_dim: int
    act_dim: int
    env: str
    kind: str
    best_return: Optional[float]

class _Env:
    def __init__(self, id: str, options: Optional[str] = None) -> None: ...
    def observation(self) -> npt.NDArray[np.float64]: ...
    def goals(
        self,
    ) -> List[Tuple[str, npt.NDArray[np.float64], npt.NDArray[np.float64]]]: ...
    def kitchen_info(self) -> Tuple[List[str], List[str], List[str]]: ...
    def reset(self, seed: Optional[int] = None) -> npt.NDArray[np.float64]: ...
    def step(
        self, action: npt.NDArray[np.float32]
    ) -> Tuple[npt.NDArray[np.float64], float, bool, bool]: ...
    def set_state(
        self, qpos: npt.NDArray[np.float64], qvel: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]: ...
    def qpos(self) -> npt.NDArray[np.float64]: ...
    def qvel(self) -> npt.NDArray[np.float64]: ...
    def action_bounds(self) -> Tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
    name: str
    obs_dim: int
    act_dim: int
    dt: float
    max_episode_steps: int
