"""gymnasium adapter: ``gymnasium.make("GuideDog/Simple-v0")`` / ``"GuideDog/Dynamic-v0"`` after
``import guidedog.envs``, so Stable-Baselines3 or CleanRL train on the same world.

One robot, ``Discrete(gait.num_macros)`` macro-actions and the flat observation vector that
:class:`~guidedog.envs.transforms.FlatObservation` builds for the TorchRL env (the same keys, scales and packing
function: :mod:`guidedog.envs.flat`); the dict of every sensor and event is in ``info``. Episodes truncate at the
world's own ``time_limit``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from guidedog.envs.events import EVENT_KEYS
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS, pack_observation, resolve_scales
from guidedog.envs.layout import Layout
from guidedog.envs.simulator import BatchedSimulator


class GuideDogGymEnv(gym.Env):
    """The guide-dog world for one robot as a ``gymnasium.Env``.

    ``observation_keys`` and ``scales``: what the flat observation holds, as for
    :class:`~guidedog.envs.transforms.FlatObservation` (the LiDAR's scale follows the world's ``max_range``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, layout: str | Layout = "simple", render_mode: str | None = None, render_size: int = 240,
                 observation_keys: Sequence[str] = DEFAULT_OBSERVATION_KEYS,
                 scales: Mapping[str, float] | None = None,
                 layouts: Sequence[str | Layout] | Iterator[Layout] | None = None, layout_every: int = 1,
                 max_pedestrians: int | None = None, max_wall_boxes: int | None = None, **options):
        """``layouts``, ``layout_every``, ``max_pedestrians``, ``max_wall_boxes``: a new maze every
        ``layout_every`` episodes, drawn from a list or taken from an iterator such as
        ``guidedog.envs.mazes.stream()``, as for
        :class:`~guidedog.envs.simulator.BatchedSimulator` (``layout`` is then ignored)."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.sim = BatchedSimulator(layout, num_envs=1, seed=options.pop("seed", None), layouts=layouts,
                                    layout_every=layout_every, max_pedestrians=max_pedestrians,
                                    max_wall_boxes=max_wall_boxes, **options)
        self.render_mode = render_mode
        self._render_size = render_size
        self._renderer = None
        self.observation_keys = tuple(observation_keys)
        self._scales = resolve_scales(self.observation_keys, scales, max_range=self.sim.lidar_cfg.max_range)
        self.action_space = spaces.Discrete(self.sim.gait.num_macros)
        self._values: dict[str, np.ndarray] = self.sim.observation()
        size = self._flat().shape[-1]
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)

    def _flat(self) -> np.ndarray:
        return pack_observation(self._values, self.observation_keys, self._scales)[0]

    def _info(self) -> dict:
        return {k: v[0] for k, v in self._values.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        self._values = self.sim.reset()
        return self._flat(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in Discrete({self.sim.gait.num_macros}), got {action!r}")
        self._values = self.sim.step(np.array([int(action)]))
        v = self._values
        info = self._info()
        info["events"] = {k: bool(v[k][0, 0]) for k in EVENT_KEYS}
        return (self._flat(), float(v["reward"][0, 0]), bool(v["terminated"][0, 0]), bool(v["truncated"][0, 0]),
                info)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._scene = self.sim.scene_model(0)  # its own copy: a pool's walls and pedestrians are per simulation
            self._renderer = mujoco.Renderer(self._scene, self._render_size, self._render_size)
        self.sim.scene_model(0, self._scene)  # this episode's maze, pedestrians and goal
        data = self.sim.batch.get_data(0)  # the state only: compute positions and cameras before drawing
        mujoco.mj_forward(self._scene, data)
        self._renderer.update_scene(data, camera="top_down")
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def register_envs() -> None:
    """Register the built-in layouts with gymnasium (idempotent)."""
    for layout in ("simple", "dynamic"):
        env_id = f"GuideDog/{layout.capitalize()}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="guidedog.envs.gym:GuideDogGymEnv", kwargs={"layout": layout},
                         max_episode_steps=None, disable_env_checker=False)
