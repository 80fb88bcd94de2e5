"""pdt's MuJoCo environments as gymnasium's: ``pdt.Env`` is a ``gymnasium.Env`` (when gymnasium
is installed), registered under the ``pdt/`` namespace, and ``pdt.make_vec`` a
``gymnasium.vector.VectorEnv`` stepping every sub-env in Rust in one call::

    import gymnasium as gym
    import pdt  # registers pdt/Hopper-v4, pdt/HalfCheetah-v5, pdt/maze2d-umaze-v1, ...

    env = gym.make("pdt/Hopper-v4")               # TimeLimit, OrderEnforcing, ... as usual
    envs = gym.make_vec("pdt/Hopper-v4", 16)      # pdt.VecEnv (the registered vector entry)

The physics is pdt's Rust code, bit-exact with gymnasium 1.4.0's HalfCheetah, Hopper and
Walker2d (v4 and v5), D4RL's maze2d and gymnasium-robotics 1.4.2's FrankaKitchen-v1. ``info``
carries gymnasium's keys (``x_position``, ``x_velocity``, ``reward_run`` / ``reward_forward``,
``reward_ctrl``, and v5's ``z_distance_from_origin`` and ``reward_survive``). Every env renders
(``render_mode="rgb_array"``) through the ``mujoco`` package's renderer, with the camera of
gymnasium's (or gymnasium-robotics') env of the same id, maze2d from above; headless machines
set ``MUJOCO_GL=egl``.
"""

from __future__ import annotations

import importlib
import json
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import _pdt

try:
    import gymnasium as _gym
    from gymnasium.vector import AutoresetMode as _AutoresetMode
    from gymnasium.vector.utils import batch_space as _batch_space
except ImportError:  # gymnasium is the `gym` extra; pdt's envs still step without it
    _gym = None

__all__ = ["Box", "Env", "KitchenEnv", "VecEnv", "make_env", "make_vec", "ENV_IDS"]

#: The ids pdt registers with gymnasium, each ``pdt/<id>``, and their episode lengths.
ENV_IDS: Dict[str, int] = {
    "HalfCheetah-v4": 1000,
    "HalfCheetah-v5": 1000,
    "Hopper-v4": 1000,
    "Hopper-v5": 1000,
    "Walker2d-v4": 1000,
    "Walker2d-v5": 1000,
    "maze2d-umaze-v1": 300,
    "maze2d-medium-v1": 600,
    "maze2d-large-v1": 800,
    "FrankaKitchen-v1": 280,
}


class Box:
    """A stand-in for ``gymnasium.spaces.Box`` when gymnasium is not installed: ``low``,
    ``high``, ``shape``, ``dtype``, ``sample()``, ``contains(x)``."""

    def __init__(self, low: np.ndarray, high: np.ndarray, dtype: Any):
        self.dtype = np.dtype(dtype)
        self.low = np.asarray(low, dtype=self.dtype)
        self.high = np.asarray(high, dtype=self.dtype)
        self.shape: Tuple[int, ...] = self.low.shape
        self._rng = np.random.default_rng()

    def seed(self, seed: Optional[int] = None) -> None:
        self._rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        lo = np.where(np.isfinite(self.low), self.low, -1.0)
        hi = np.where(np.isfinite(self.high), self.high, 1.0)
        return self._rng.uniform(lo, hi).astype(self.dtype)

    def contains(self, x: Any) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all(x >= self.low) and np.all(x <= self.high))

    __contains__ = contains

    def __repr__(self) -> str:
        return f"Box({self.low.min()}, {self.high.max()}, {self.shape}, {self.dtype})"


def _box(low: np.ndarray, high: np.ndarray, dtype: Any) -> Any:
    if _gym is None:
        return Box(low, high, dtype)
    return _gym.spaces.Box(low=np.asarray(low, dtype=dtype), high=np.asarray(high, dtype=dtype),
                           dtype=dtype)


def _info(raw: Sequence[Tuple[str, float, bool]]) -> Dict[str, Any]:
    """gymnasium's info types: ``reward_ctrl`` float32 (a float32 action's cost), the rest
    float64."""
    return {k: (np.float32(v) if f32 else np.float64(v)) for k, v, f32 in raw}


# gymnasium's camera module of each locomotion id, for rendering.
_CAMERA_MODULES = {
    "HalfCheetah-v4": "half_cheetah_v4",
    "HalfCheetah-v5": "half_cheetah_v5",
    "Hopper-v4": "hopper_v4",
    "Hopper-v5": "hopper_v5",
    "Walker2d-v4": "walker2d_v4",
    "Walker2d-v5": "walker2d_v5",
}


def _camera(id: str, model: Any) -> Dict[str, Any]:
    """The camera gymnasium's env of the same id renders with: its module's for locomotion,
    gymnasium-robotics' for the kitchen; maze2d (D4RL's, no gymnasium env) is seen from
    above."""
    if id in _CAMERA_MODULES:
        module = importlib.import_module(f"gymnasium.envs.mujoco.{_CAMERA_MODULES[id]}")
        return dict(module.DEFAULT_CAMERA_CONFIG)
    if id == "FrankaKitchen-v1":
        from gymnasium_robotics.envs.franka_kitchen import franka_env

        return dict(franka_env.DEFAULT_CAMERA_CONFIG)
    walls = np.array([model.geom_pos[g] for g in range(model.ngeom)
                      if model.geom(g).name.startswith("wall")])
    lo, hi = walls.min(axis=0), walls.max(axis=0)
    return {"distance": 1.3 * float(max(hi - lo)) + 1.0, "elevation": -90.0, "azimuth": 90.0,
            "lookat": (lo + hi) / 2}


_EnvBase: Any = _gym.Env if _gym is not None else object


class Env(_EnvBase):  # type: ignore[misc]
    """A MuJoCo environment stepped by pdt's Rust code: a ``gymnasium.Env`` when gymnasium is
    installed (``check_env`` passes; wrappers apply), gymnasium's API otherwise.

    Actions are float32 (the action space's dtype); observations float64. ``info`` carries
    gymnasium 1.4.0's keys for the same id. ``render_mode="rgb_array"`` renders
    (``width`` x ``height``). By default the env truncates its own episodes after
    :attr:`max_episode_steps`; the registered envs (``gymnasium.make("pdt/Hopper-v4")``) leave
    that to gymnasium's ``TimeLimit``, as gymnasium's own envs do.
    """

    metadata: Dict[str, Any] = {"render_modes": []}

    def __init__(self, id: str = "Hopper-v4", render_mode: Optional[str] = None,
                 width: int = 480, height: int = 480, *, time_limit: bool = True,
                 _env: Any = None):
        self._env = _env if _env is not None else _pdt._Env(id)
        self.id: str = self._env.name
        if not time_limit:
            self._env.set_time_limit(None)
        low, high = self._env.action_bounds()
        self.action_space = _box(low, high, np.float32)
        inf = np.full(self._env.obs_dim, np.inf)
        self.observation_space = _box(-inf, inf, np.float64)
        modes = ["rgb_array"] if _gym is not None else []
        self.metadata = {"render_modes": modes, "render_fps": int(np.round(1.0 / self._env.dt))}
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"{self.id}: render_mode {render_mode!r} is not one of {modes}"
                             + ("" if modes else " (rendering needs gymnasium: pip install "
                                                 "'pdt-py[gym]')"))
        self.render_mode = render_mode
        self._size = (width, height)
        self._renderer: Any = None

    def reset(self, *, seed: Optional[int] = None,
              options: Optional[Dict[str, Any]] = None) -> Tuple[Any, Dict[str, Any]]:
        """Starts an episode; ``seed`` reseeds the reset noise (None continues its stream)."""
        if _gym is not None:
            super().reset(seed=seed)
        obs = self._env.reset(seed)
        return obs, _info(self._env.info())

    def step(self, action: Any) -> Tuple[Any, float, bool, bool, Dict[str, Any]]:
        """``(obs, reward, terminated, truncated, info)``. A wrong-length or non-finite action
        is a ``ValueError`` and leaves the physics untouched; unstable physics (MuJoCo's
        BADQACC etc.) is a ``pdt.PdtError``."""
        a = np.ascontiguousarray(action, dtype=np.float32)
        if a.ndim != 1:
            a = a.reshape(-1) if a.size == self._env.act_dim else a
        if a.ndim != 1:
            raise ValueError(f"{self.id}: an action is 1-D, got shape {a.shape}")
        obs, reward, terminated, truncated = self._env.step(a)
        return obs, reward, terminated, truncated, _info(self._env.info())

    def render(self) -> Optional[np.ndarray]:
        """The current frame as a [height, width, 3] uint8 array (``render_mode="rgb_array"``),
        drawn by the ``mujoco`` package from a copy of this env's state (the same model file),
        with the camera of gymnasium's env of the same id; None without a render mode."""
        if self.render_mode is None:
            return None
        if self._renderer is None:
            import mujoco
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            is_file, source = self._env.model_source()
            model = (mujoco.MjModel.from_xml_path(source) if is_file
                     else mujoco.MjModel.from_xml_string(source))
            model.vis.global_.offwidth, model.vis.global_.offheight = self._size
            self._model, self._data = model, mujoco.MjData(model)
            self._renderer = MujocoRenderer(model, self._data, _camera(self.id, model),
                                            width=self._size[0], height=self._size[1])
        import mujoco

        self._data.qpos[:] = self._env.qpos()
        self._data.qvel[:] = self._env.qvel()
        mujoco.mj_forward(self._model, self._data)
        return self._renderer.render(self.render_mode)

    def set_state(self, qpos: Any, qvel: Any) -> Any:
        """Sets the physics state (gymnasium's ``set_state``) and returns the observation."""
        return self._env.set_state(
            np.ascontiguousarray(qpos, dtype=np.float64), np.ascontiguousarray(qvel, dtype=np.float64)
        )

    @property
    def qpos(self) -> np.ndarray:
        return self._env.qpos()

    @property
    def qvel(self) -> np.ndarray:
        return self._env.qvel()

    @property
    def dt(self) -> float:
        """Seconds per step (timestep x frame skip)."""
        return self._env.dt

    @property
    def max_episode_steps(self) -> int:
        """Steps after which an episode is truncated (1000; maze2d 300/600/800)."""
        return self._env.max_episode_steps

    @property
    def unwrapped(self) -> "Env":
        return self

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "Env":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"pdt.Env({self.id})"

    __str__ = __repr__


class KitchenEnv(Env):
    """FrankaKitchen-v1 as gymnasium-robotics 1.4.2 gives it, bit for bit (its observation noise
    follows numpy's stream for the seed): observations are its dict, ``observation`` (59),
    ``achieved_goal`` and ``desired_goal`` (per task), and ``info`` its task lists. ``Env``'s
    flat view, D4RL's 60-dim layout, is what datasets and training use (``d4rl_obs``)."""

    def __init__(self, id: str = "FrankaKitchen-v1", render_mode: Optional[str] = None,
                 *, time_limit: bool = True, _env: Any = None, **options: Any):
        if _env is None:
            if "tasks_to_complete" in options:
                options["tasks_to_complete"] = list(options["tasks_to_complete"])
            _env = _pdt._Env(id, json.dumps(options) if options else None)
        super().__init__(id, render_mode, time_limit=time_limit, _env=_env)
        tasks = [t for t, _, _ in self._env.goals()]
        if _gym is None:
            self.observation_space = None
        else:
            spaces = _gym.spaces
            per_task = {t: spaces.Box(-np.inf, np.inf, shape=g.shape, dtype="float64")
                        for t, g, _ in self._env.goals()}
            self.observation_space = spaces.Dict({
                "desired_goal": spaces.Dict(dict(per_task)),
                "achieved_goal": spaces.Dict(dict(per_task)),
                "observation": spaces.Box(-np.inf, np.inf, shape=(59,), dtype="float64"),
            })
        self.tasks: List[str] = tasks
        self.d4rl_obs: Optional[np.ndarray] = None

    def _obs(self, flat: np.ndarray) -> Dict[str, Any]:
        self.d4rl_obs = flat
        goals = self._env.goals()
        return {"observation": self._env.observation(),
                "achieved_goal": {t: a for t, a, _ in goals},
                "desired_goal": {t: g for t, _, g in goals}}

    def _kitchen_info(self) -> Dict[str, Any]:
        remaining, step, episode = self._env.kitchen_info()
        return {"tasks_to_complete": list(remaining), "step_task_completions": list(step),
                "episode_task_completions": list(episode)}

    def reset(self, *, seed: Optional[int] = None,
              options: Optional[Dict[str, Any]] = None) -> Tuple[Any, Dict[str, Any]]:
        """Starts an episode; ``seed`` gives numpy's noise stream for it, as the reference's."""
        flat, _ = super().reset(seed=seed)
        return self._obs(flat), self._kitchen_info()

    def step(self, action: Any) -> Tuple[Any, float, bool, bool, Dict[str, Any]]:
        flat, reward, terminated, truncated, _ = super().step(action)
        return self._obs(flat), reward, terminated, truncated, self._kitchen_info()

    def set_state(self, qpos: Any, qvel: Any) -> Any:
        """Sets the physics state, then draws the observation (the next target reads it)."""
        return self._obs(super().set_state(qpos, qvel))


def make_env(id: str, **kwargs: Any) -> Env:
    """An environment by name: gymnasium's ("Hopper-v4", "HalfCheetah-v5", "Walker2d-v4"),
    pdt's ("hopper", "walker2d-v5") or D4RL's ("hopper-medium-replay-v2", "maze2d-umaze-v1"),
    and "FrankaKitchen-v1" (a :class:`KitchenEnv`), which takes gymnasium-robotics' keyword
    arguments: ``tasks_to_complete``, ``robot_noise_ratio``, ``object_noise_ratio``,
    ``remove_task_when_completed``, ``terminate_on_tasks_completed`` and ``max_episode_steps``.
    ``render_mode`` is :class:`Env`'s. The env truncates its own episodes (no wrappers);
    ``gymnasium.make("pdt/" + id)`` gives the same env with gymnasium's wrappers. The locomotion
    robots need gymnasium==1.4.0's XMLs, the kitchen gymnasium-robotics==1.4.2's scene
    (``pip install 'pdt-py[gym]'``), or ``PDT_ASSETS`` / ``PDT_KITCHEN_ASSETS``."""
    render_mode = kwargs.pop("render_mode", None)
    time_limit = kwargs.pop("time_limit", True)
    if "tasks_to_complete" in kwargs:
        kwargs["tasks_to_complete"] = list(kwargs["tasks_to_complete"])
    env = _pdt._Env(id, json.dumps(kwargs) if kwargs else None)
    if env.name == "FrankaKitchen-v1":
        return KitchenEnv(id, render_mode, time_limit=time_limit, _env=env)
    return Env(id, render_mode, time_limit=time_limit, _env=env)


def _registered(id: str, **kwargs: Any) -> Env:
    """gymnasium's entry point for ``pdt/<id>``: the env without its own time limit, which
    ``gymnasium.make`` adds as ``TimeLimit``."""
    return make_env(id, time_limit=False, **kwargs)


_VecBase: Any = _gym.vector.VectorEnv if _gym is not None else object


class VecEnv(_VecBase):  # type: ignore[misc]
    """``num_envs`` copies of one env stepped in Rust in one call (:func:`make_vec`): a
    ``gymnasium.vector.VectorEnv`` equal to ``gymnasium.vector.SyncVectorEnv`` over
    ``gymnasium.make("pdt/<id>")`` envs, its observations, rewards, flags and info arrays
    (with their ``_key`` masks) included, and its autoreset (``NEXT_STEP``: the step after an
    episode ends resets that sub-env, ignoring its action, with reward 0). ``reset(seed=s)``
    seeds sub-env i with s + i; ``options={"reset_mask": mask}`` resets only those."""

    def __init__(self, id: str, num_envs: int, *, threads: int = 0,
                 max_episode_steps: Optional[int] = None):
        self._v = _pdt._VecEnv(id, num_envs, threads, max_episode_steps)
        self.id: str = self._v.name
        self.num_envs: int = num_envs
        low, high = self._v.action_bounds()
        self.single_action_space = _box(low, high, np.float32)
        inf = np.full(self._v.obs_dim, np.inf)
        self.single_observation_space = _box(-inf, inf, np.float64)
        self._act_dim = len(low)
        if _gym is not None:
            self.action_space = _batch_space(self.single_action_space, num_envs)
            self.observation_space = _batch_space(self.single_observation_space, num_envs)
            self.metadata = {"autoreset_mode": _AutoresetMode.NEXT_STEP, "render_modes": [],
                             "render_fps": int(np.round(1.0 / self._v.dt))}
        self.render_mode = None

    def reset(self, *, seed: Union[int, Sequence[Optional[int]], None] = None,
              options: Optional[Dict[str, Any]] = None) -> Tuple[np.ndarray, Dict[str, Any]]:
        n = self.num_envs
        if _gym is not None:
            super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is None:
            seeds: List[Optional[int]] = [None] * n
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"If seeds are passed as a list the length must match "
                                 f"num_envs={n} but got length={len(seeds)}.")
        mask = None
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if not isinstance(mask, np.ndarray) or mask.shape != (n,) or mask.dtype != np.bool_:
                raise ValueError(f"options['reset_mask'] must be a bool numpy array of shape ({n},)")
            if not mask.any():
                raise ValueError("options['reset_mask'] must reset at least one sub-env")
            mask = mask.tolist()
        return self._v.reset(seeds, mask)

    def step(self, actions: Any) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          Dict[str, Any]]:
        a = np.ascontiguousarray(actions, dtype=np.float32)
        if a.ndim == 1 and a.size == self.num_envs * self._act_dim:
            a = a.reshape(self.num_envs, self._act_dim)
        return self._v.step(a)

    @property
    def max_episode_steps(self) -> int:
        return self._v.max_episode_steps

    def close_extras(self, **kwargs: Any) -> None:
        pass

    def __repr__(self) -> str:
        return f"pdt.VecEnv({self.id}, num_envs={self.num_envs})"


def make_vec(id: str, num_envs: int, *, threads: int = 0,
             max_episode_steps: Optional[int] = None) -> VecEnv:
    """``num_envs`` copies of env ``id`` (the names :func:`make_env` takes, kitchen excepted)
    as one :class:`VecEnv`, stepped on ``threads`` threads (0: every core; the results do not
    depend on it). ``gymnasium.make_vec("pdt/<id>", n)`` returns the same."""
    return VecEnv(id, num_envs, threads=threads, max_episode_steps=max_episode_steps)


def _registered_vec(num_envs: int, id: str, max_episode_steps: Optional[int] = None,
                    threads: int = 0, **kwargs: Any) -> VecEnv:
    if kwargs:
        raise ValueError(f"pdt/{id}: the vector env takes no options {sorted(kwargs)}")
    return make_vec(id, num_envs, threads=threads, max_episode_steps=max_episode_steps)


def register_envs() -> None:
    """Registers ``pdt/<id>`` for every id in :data:`ENV_IDS` with gymnasium (``import pdt``
    does it); ``gymnasium.make_vec`` of a locomotion or maze id gives a :class:`VecEnv`."""
    if _gym is None:
        return
    for id, steps in ENV_IDS.items():
        name = f"pdt/{id}"
        if name in _gym.registry:
            continue
        _gym.register(
            id=name,
            entry_point="pdt.envs:_registered",
            vector_entry_point=None if id.startswith("Franka") else "pdt.envs:_registered_vec",
            max_episode_steps=steps,
            kwargs={"id": id},
        )
