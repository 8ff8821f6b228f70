"""The batched TorchRL environment: ``make_env(layout, num_envs)`` -> an ``EnvBase`` with ``batch_size=[N]``.

A thin TensorDict adapter over :class:`~guidedog.envs.simulator.BatchedSimulator`: TorchRL's fixed cost is paid
once per macro-step for all N robots, and the physics of all N runs in C on a thread pool. It emits named keys
only; :class:`~guidedog.envs.transforms.FlatObservation` builds the flat vector a network reads.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from guidedog.envs.events import EVENT_KEYS
from guidedog.envs.layout import Layout
from guidedog.envs.simulator import BatchedSimulator, Randomisation, ResetDistribution

_NOT_OBSERVATIONS = ("reward", "terminated", "truncated")
RESET_PROBABILITY = "reset_probability"  # state key: the curriculum start probability, read at reset
END_ON_ACTIVE = "end_on_active"  # input key (optional, (N, 1) bool): whether end_on ends episodes this step


class GuideDogEnv(EnvBase):
    """The guide-dog world for ``num_envs`` robots as a TorchRL environment.

    Observation keys, each its own entry at the world's float64 precision (what a network reads is built from
    them by :class:`~guidedog.envs.transforms.FlatObservation`): "lidar", "gps", "heading" (cos, sin), "gyro",
    "accelerometer", "upright", "velocity", "goal_vector" (egocentric), "route_hint" (the direction, in the
    robot's frame, to a point ~1 m down the geodesic route), "touch", "geodesic_distance" (metres to the goal along
    the grid) and the bool events "collision", "fell", "reached_goal", "timed_out", "diverged" (the physics broke
    down: the episode ends, the sub-env is reset). The action is a ``Categorical(gait.num_macros)`` macro index
    (4; 6 with ``arcs=True``). Reward: the thesis scheme (:class:`~guidedog.envs.ThesisReward`; swap it with a
    reward transform).

    ``end_on`` (bool event keys, e.g. ``("collision",)``): an episode also ends, terminated, at the first macro
    with any of them, so a learner pays for a collision with the rest of the episode (training worlds only:
    ``world_options`` passes the ``end_on`` config key when training). An input key "end_on_active" (bool
    ``(N, 1)``, optional) switches it per step: a schedule's policy module writes it (``end_on_from``).

    State key "reset_probability" (float32 ``(N, 1)`` in [0, 1]): the probability that a sub-env's episode
    starts at a curriculum cell (the reset distribution's mode says which) instead of the fixed start. Every
    reset reports the probability in force for each sub-env (0 when the mode is "start"). Given in the input of
    ``reset`` or ``step`` (a policy module that writes it each step: TorchRL carries state keys from step to
    step, in collector workers too), it is the probability of the next reset of each sub-env, auto-resets
    included; until one is given, ``reset_distribution.probability``.
    """

    batch_locked = True

    def __init__(
        self,
        layout: str | Layout = "simple",
        num_envs: int = 1,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        num_threads: int | None = None,
        reset: ResetDistribution | dict | None = None,
        randomisation: Randomisation | dict | None = None,
        end_on: tuple[str, ...] = (),
        **options,
    ):
        if isinstance(reset, dict):
            reset = ResetDistribution(**reset)
        if isinstance(randomisation, dict):
            randomisation = Randomisation(**randomisation)
        self.sim = BatchedSimulator(layout, num_envs=num_envs, seed=seed, num_threads=num_threads, reset=reset,
                                    randomisation=randomisation, **options)
        super().__init__(device=device, batch_size=torch.Size([self.sim.num_envs]))
        shapes = self.sim.observation_shapes
        self.end_on = tuple(end_on)
        for event in self.end_on:
            if event not in shapes or shapes[event][1] != np.bool_:
                events = [k for k, (_, dtype) in shapes.items() if dtype == np.bool_]
                raise ValueError(f"end_on: {event!r} is not a bool event of this world ({', '.join(events)})")
        self._requested_probability: np.ndarray | None = None  # the last "reset_probability" input, per sub-env
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n = self.sim.num_envs
        shapes = self.sim.observation_shapes
        obs = {}
        for key, (shape, dtype) in shapes.items():
            if key in _NOT_OBSERVATIONS:
                continue
            if dtype == np.bool_:
                obs[key] = Categorical(2, shape=(n, *shape), dtype=torch.bool, device=self.device)
            elif key == "lidar":
                obs[key] = Bounded(0.0, self.sim.lidar_cfg.max_range, shape=(n, *shape), dtype=torch.float64,
                                   device=self.device)
            else:
                obs[key] = Unbounded(shape=(n, *shape), dtype=torch.float64, device=self.device)
        self.observation_spec = Composite(obs, shape=(n,), device=self.device)
        self.state_spec = Composite(
            {RESET_PROBABILITY: Bounded(0.0, 1.0, shape=(n, 1), dtype=torch.float32, device=self.device)},
            shape=(n,), device=self.device,
        )
        self.action_spec = Categorical(self.sim.gait.num_macros, shape=(n,), dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device)
             for k in ("done", "terminated", "truncated")},
            shape=(n,), device=self.device,
        )

    @property
    def layout(self) -> Layout:
        return self.sim.layout

    @property
    def reset_distribution(self) -> ResetDistribution:
        """Mode, band and default probability of the curriculum starts; the "reset_probability" input, once
        given, overrides the probability."""
        return self.sim.reset_distribution

    # ------------------------------------------------------------------ TorchRL hooks
    def _to_tensordict(self, values: dict[str, np.ndarray], with_reward: bool) -> TensorDict:
        out = {key: torch.from_numpy(value) for key, value in values.items() if key not in _NOT_OBSERVATIONS}
        terminated = torch.from_numpy(values["terminated"])
        truncated = torch.from_numpy(values["truncated"])
        out["terminated"], out["truncated"], out["done"] = terminated, truncated, terminated | truncated
        if with_reward:
            out["reward"] = torch.from_numpy(values["reward"].astype(np.float32))
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _remember_probability(self, tensordict: TensorDictBase | None) -> None:
        value = None if tensordict is None else tensordict.get(RESET_PROBABILITY, None)
        if value is not None:
            self._requested_probability = value.detach().reshape(self.sim.num_envs).cpu().numpy().astype(float)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        ids = None
        if tensordict is not None and "_reset" in tensordict.keys():
            ids = np.flatnonzero(tensordict.get("_reset").reshape(self.sim.num_envs).cpu().numpy())
        # an auto-reset (step_and_maybe_reset) passes only "_reset": the probability then comes from the last step
        self._remember_probability(tensordict)
        requested = self._requested_probability
        probability = None
        if requested is not None:
            probability = requested if ids is None else requested[ids]
        values = self.sim.reset(ids, probability=probability)
        values["terminated"] = np.zeros_like(values["terminated"])
        values["truncated"] = np.zeros_like(values["truncated"])
        out = self._to_tensordict(values, with_reward=False)
        start = torch.from_numpy(self.sim.start_probability.astype(np.float32)).reshape(self.sim.num_envs, 1)
        out.set(RESET_PROBABILITY, start.to(self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.dtype.is_floating_point:
            raise TypeError(f"action must be integer macro indices (Categorical({self.sim.gait.num_macros})), "
                            f"got dtype {action.dtype}")
        self._remember_probability(tensordict)
        values = self.sim.step(action.reshape(self.sim.num_envs).cpu().numpy())
        if self.end_on:  # the episode ends here, a termination (no bootstrap), the sub-env resets like any other
            hit = np.logical_or.reduce([values[event] for event in self.end_on])
            active = tensordict.get(END_ON_ACTIVE, None)  # absent: always on; a schedule writes it (end_on_from)
            if active is not None:
                hit = hit & active.reshape(hit.shape).cpu().numpy().astype(bool)
            values = {**values, "terminated": values["terminated"] | hit, "truncated": values["truncated"] & ~hit}
        return self._to_tensordict(values, with_reward=True)

    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(seed)

    def get_state(self) -> dict:
        """The simulator's state (:meth:`BatchedSimulator.get_state`) and the last reset-time input: what a
        checkpoint needs to continue these sub-envs exactly."""
        return {"sim": self.sim.get_state(), "requested_probability": self._requested_probability}

    def set_state(self, state: dict) -> None:
        self.sim.set_state(state["sim"])
        self._requested_probability = state["requested_probability"]


def make_env(layout: str | Layout = "simple", num_envs: int = 1, seed: int | None = None, **options) -> GuideDogEnv:
    """The guide-dog world as a batched TorchRL env; ``options`` as :func:`guidedog.envs.load` plus ``reset``
    (a :class:`ResetDistribution` or dict), ``randomisation``, ``num_threads`` and ``device``.

    ``layouts`` (a list, or an iterator such as ``guidedog.envs.mazes.stream(pedestrians=2)``), ``layout_every``
    and ``max_pedestrians``: a different maze in every sub-env, pedestrians included, in one batch
    (:class:`~guidedog.envs.simulator.BatchedSimulator`)."""
    return GuideDogEnv(layout, num_envs=num_envs, seed=seed, **options)


__all__ = ["END_ON_ACTIVE", "EVENT_KEYS", "RESET_PROBABILITY", "GuideDogEnv", "Randomisation", "ResetDistribution",
           "make_env"]
