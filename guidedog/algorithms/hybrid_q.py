"""Hybrid Q-learning (the thesis's future work): a Q-table on the grid state plus a neural residual on the observation.

``Q(s, a) = T[grid state, a] + f_theta(local observation)[a]``; one TD target trains both, the table in place with step
size alpha (tabular Q-learning's fast credit assignment), the residual by gradient descent (it sees the LiDAR, so
the pedestrians a grid state cannot). The table can start from the A* distance to the goal. See docs/hybrid_q.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import SoftUpdate

from guidedog.algorithms.common import linear
from guidedog.algorithms.parts import OffPolicyParts
from guidedog.algorithms.q import QConfig
from guidedog.algorithms.q import transforms as q_transforms
from guidedog.algorithms.registry import Algorithm, register
from guidedog.config import ConfigError, option
from guidedog.envs import resolve_layout
from guidedog.envs.transforms import FlatObservation, GridDiscretisation
from guidedog.modules.hybrid_q import HybridQ, distance_prior
from guidedog.objectives.hybrid_q import HybridQLoss


@dataclass
class HybridQConfig(QConfig):
    """Tabular ``q``'s config (its tuned defaults, so a comparison changes only the residual) plus the residual's."""

    init: float = option(0.0, "initial table value (added to the A* prior when astar_init)")
    astar_init: bool = option(False, "initialise the table with -astar_scale * A* distance (m) of the state's cell")
    astar_scale: float = option(1.0, "A* prior per metre of geodesic distance to the goal")
    hidden: tuple[int, ...] = option((64, 64), "residual MLP hidden sizes (its last layer starts at zero)",
                                      minimum=1)
    residual_starts: int = option(60_000, "frames before the residual learns (until then: tabular q exactly, so "
                                          "the network, which generalises, cannot steer early exploration)")
    residual_bound: float = option(1.0, "the residual is bound * tanh(mlp / bound), so the table carries the "
                                        "value (0: unbounded)")
    coupling: str = option("joint", "joint: table and residual both fit the hybrid TD error; decoupled: the "
                                    "table is tabular q, the residual fits y - T[s, a]; advantage: the table is "
                                    "tabular q, the residual fits y - max T[s] (objectives/hybrid_q.py)",
                         choices=("joint", "decoupled", "advantage"))
    next_action: str = option("table", "decoupled/advantage: the table bootstraps from max T[s'] (table) or from "
                                       "T[s', the hybrid's greedy action] (hybrid); joint needs table",
                            choices=("table", "hybrid"))
    residual_inputs: str = option("local", "what the residual reads: local (LiDAR, velocity, gyro, upright, "
                                           "collision bit) | all (also GPS, heading, goal vector)",
                                choices=("local", "all"))
    lr: float = option(5e-4, "Adam learning rate of the residual", minimum=0, maximum=1)
    loss: str = option("huber", "residual loss: huber | mse", choices=("huber", "mse"))
    target_tau: float = option(0.005, "Polyak rate of the residual's target copy per update (0: bootstrap from the "
                                      "online residual)")
    frames_per_batch: int = option(0, "frames collected between updates (all envs together); 0: num_envs")
    learning_starts: int = option(0, "random-action frames before learning (replay_size > 0)")

    def __post_init__(self):
        super().__post_init__()
        if self.average_frames:  # the average would have to cover the residual's weights too
            raise ConfigError("config key 'average_frames': hybrid_q's greedy policy reads the table and the residual; "
                              "only tabular q averages its table")
        if self.n_steps != 1:
            raise ConfigError("config key 'n_steps': hybrid_q's loss bootstraps one step ahead; only tabular q takes "
                              "n-step targets")
        # the table's own update rules, which HybridQLoss (one TD target for table and residual) does not apply
        for key in ("visit_steps", "consistent"):
            if getattr(self, key):
                raise ConfigError(f"config key {key!r}: a tabular q update rule that hybrid_q's loss does not "
                                  "apply; only tabular q takes it")


PLACE_FEATURES = ("gps", "heading", "goal_vector")  # what the grid state already encodes
LOCAL_OBSERVATION = "local_observation"  # the residual's input with residual_inputs=local


def local_keys(cfg: HybridQConfig) -> tuple[str, ...]:
    """The observation keys outside :data:`PLACE_FEATURES` (by default lidar, velocity, gyro, upright, collision):
    what the residual reads with ``residual_inputs=local``, scaled as in the flat observation."""
    keys = tuple(k for k in cfg.observation_keys if k not in PLACE_FEATURES)
    if not keys:
        raise ValueError(f"residual_inputs=local needs an observation key besides {PLACE_FEATURES}; "
                         f"observation_keys={cfg.observation_keys}")
    return keys


def transforms(cfg: HybridQConfig, layout) -> list:
    """Tabular q's (the same flat observation, grid state, reward and statistics) plus, with
    ``residual_inputs=local``, the residual's own flat vector "local_observation" of :func:`local_keys`."""
    out = q_transforms(cfg, layout)
    if cfg.residual_inputs == "local":
        out.insert(1, FlatObservation(local_keys(cfg), out_key=LOCAL_OBSERVATION))
    return out


def grid_of(env):
    """The :class:`~guidedog.envs.transforms.GridDiscretisation` among ``env``'s transforms."""
    transform = getattr(env, "transform", None)
    candidates = list(transform) if transform is not None and hasattr(transform, "__iter__") else [transform]
    for t in candidates:
        if isinstance(t, GridDiscretisation):
            return t
    raise ValueError("hybrid_q needs a GridDiscretisation transform on its env (see transforms())")


def build(cfg: HybridQConfig, env) -> OffPolicyParts:
    if cfg.residual_inputs not in ("local", "all"):
        raise ValueError(f"residual_inputs must be 'local' or 'all', got {cfg.residual_inputs!r}")
    if cfg.target_tau < 0 or cfg.target_tau > 1:
        raise ValueError(f"target_tau must be in [0, 1], got {cfg.target_tau}")
    num_states = int(env.observation_spec["state"].space.n)
    observation_key = LOCAL_OBSERVATION if cfg.residual_inputs == "local" else "observation"
    if observation_key not in env.observation_spec.keys():
        raise ValueError(f"hybrid_q with residual_inputs={cfg.residual_inputs} reads {observation_key!r}, which the "
                         "env lacks: build it with this algorithm's transforms()")
    obs_size = int(env.observation_spec[observation_key].shape[-1])
    num_actions = int(env.action_spec.n)
    qnet = HybridQ(num_states, obs_size, num_actions, hidden=tuple(cfg.hidden), init=cfg.init,
                   residual_bound=cfg.residual_bound, observation_key=observation_key)
    if cfg.astar_init:
        prior = distance_prior(resolve_layout(cfg.layout), grid_of(env), scale=cfg.astar_scale)
        qnet.init_table_from(prior + cfg.init)
    greedy = TensorDictSequential(qnet, QValueModule(spec=env.action_spec_unbatched))
    explore = EGreedyModule(env.action_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                            annealing_num_steps=max(cfg.eps_frames, 1))
    loss = HybridQLoss(qnet, gamma=cfg.gamma, alpha=cfg.alpha, delay_residual=cfg.target_tau > 0,
                       loss_function=cfg.loss, coupling=cfg.coupling, next_action=cfg.next_action,
                       action_gap=cfg.action_gap)
    optimizer = torch.optim.Adam(qnet.residual.parameters(), lr=cfg.lr)

    def schedules(frames: int) -> dict:
        loss.alpha = linear(cfg.alpha, cfg.alpha_end, frames, cfg.alpha_frames)
        loss.residual_weight = 1.0 if frames >= cfg.residual_starts else 0.0
        return {"epsilon": float(explore.eps), "lr": cfg.lr, "alpha": loss.alpha}

    modules = {"qtable": qnet.qtable, "residual": qnet.residual, "explore": explore}
    target = None
    if loss.delay_residual:  # joint coupling: a Polyak-averaged target copy of the residual, moved by SoftUpdate
        target = SoftUpdate(loss, tau=cfg.target_tau)
        modules["residual_target"] = loss.target_residual_params
    online = cfg.replay_size == 0
    return OffPolicyParts(
        policy=TensorDictSequential(greedy, explore), greedy=greedy, loss=loss, modules=modules,
        frames_per_batch=cfg.frames_per_batch or cfg.num_envs, optimizer=optimizer, target_updater=target,
        exploration=explore, replay_size=cfg.replay_size, batch_size=cfg.batch_size,
        updates_per_batch=1 if online else cfg.updates_per_batch,
        learning_starts=0 if online else cfg.learning_starts, schedules=schedules,
        online_update=True, replay_keys=list(loss.in_keys),  # with replay: the fresh batch, then replayed ones
    )


register(Algorithm("hybrid_q", HybridQConfig, build, transforms, "off_policy",
                   "Q-table on the grid state + neural residual on the observation"))
