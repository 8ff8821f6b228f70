"""Tabular Q-learning (the thesis's eq. 1) on the grid state: a QTable, epsilon-greedy, TabularQLoss."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tensordict.nn import TensorDictSequential
from torchrl.modules import EGreedyModule, QValueModule

from guidedog.algorithms.common import NavigationConfig, check_epsilon, env_transforms, linear
from guidedog.algorithms.parts import OffPolicyParts
from guidedog.algorithms.registry import Algorithm, register
from guidedog.collectors.n_step import NStepTransitions
from guidedog.config import ConfigError, option
from guidedog.envs.transforms import GridDiscretisation
from guidedog.modules import QTable, QTableAverage
from guidedog.objectives import TabularQLoss


@dataclass
class QConfig(NavigationConfig):
    """Defaults tuned on `simple` (docs/results.md): what mattered was a small late step size (a greedy table
    policy stalls on WAIT wherever one noisy update pushed the better action below it), a step cost large next
    to the collision penalty, finer heading bins than one turn macro, the start curriculum and replay."""

    total_frames: int = option(150_000, "macro-steps to train for (about 5 minutes on 2 cores)",
                               minimum=1)
    step_cost: float = option(0.1, "progress scheme: cost per macro-step (waiting forever must cost more than a "
                                   "collision)")
    progress_scale: float = option(2.0, "progress reward per metre of geodesic distance gained")
    curriculum_start: float = option(0.8, "probability of starting on a random route cell at frame 0")
    curriculum_end: float = option(0.2, "... at frame curriculum_frames (fixed-start evaluation is unaffected)")
    curriculum_frames: int = option(120_000, "frames over which the start curriculum anneals")
    eval_every: int = option(10_000, "frames between greedy evaluations (the best one is kept in best.pt)",
                             minimum=0)
    gamma: float = option(0.99, "discount", minimum=0, maximum=1)
    alpha: float = option(0.2, "Q-table step size at frame 0")
    alpha_end: float = option(0.02, "step size after alpha_frames")
    alpha_frames: int = option(100_000, "frames over which alpha anneals linearly")
    visit_steps: bool = option(False, "floor each (state, action)'s step size at 1 / (its updates + 1): a pair "
                                      "first tried late moves to its target at once instead of creeping from init "
                                      "at alpha_end")
    average_frames: int = option(0, "the greedy policy (evaluations, last.pt, guidedog eval) acts on an exponential "
                                    "average of the table over about this many frames (Polyak-Ruppert averaging; "
                                    "exploration acts on the live table); 0: on the table itself", minimum=0)
    consistent: bool = option(False, "the consistent Bellman operator (Bellemare et al. 2016): a transition that "
                                     "stays in its grid state bootstraps from the same action, not the state's "
                                     "best, so a WAIT or a push into a wall is worth repeating itself")
    action_gap: float = option(0.0, "advantage learning (Bellemare et al. 2016): the TD target is lowered by this "
                                    "times the action's gap to the state's best, widening gaps by 1 / (1 - it) so "
                                    "table noise flips the greedy action less; 0: off", minimum=0, maximum=0.99)
    eps_init: float = option(1.0, "epsilon-greedy epsilon at frame 0", minimum=0, maximum=1)
    eps_end: float = option(0.05, "epsilon after eps_frames", minimum=0, maximum=1)
    eps_frames: int = option(100_000, "frames over which epsilon anneals linearly")
    heading_bins: int = option(16, "heading bins of the grid state (16: every turn macro, 27 deg, changes bin)")
    grid_subdivisions: int = option(1, "grid-state cells per maze cell, per side (2: 0.25 m cells)")
    obstacle_range: float = option(0.0, "a bit in the grid state: a LiDAR return within this many metres in the "
                                        "front arc (doubles the table; 0: off)", minimum=0)
    obstacle_arc: float = option(30.0, "obstacle_range: half-width of the front arc (degrees)", minimum=0,
                                 maximum=180)
    init: float = option(0.0, "initial Q value")
    replay_size: int = option(100_000, "0: learn from each collected batch online only (eq. 1 as in the thesis); "
                                       "else replay capacity: the same update also on replayed transitions")
    batch_size: int = option(1024, "replayed transitions per update (replay_size > 0)")
    updates_per_batch: int = option(4, "replayed updates per collected batch (replay_size > 0)")
    n_steps: int = option(1, "steps of collected reward each TD target sums before it bootstraps (1: eq. 1's "
                             "one-step target; n: the n-step return, online and replayed alike)", minimum=1)

    def __post_init__(self):
        super().__post_init__()
        check_epsilon(self)
        if self.frame_stack > 1:
            raise ConfigError("config key 'frame_stack': the table is indexed by the grid state, not the network "
                              "observation frame_stack stacks (ppo, dqn)")
        if self.consistent and self.action_gap:
            raise ConfigError("config key 'action_gap': with consistent=true the table diverges (a self-loop's "
                              "target grows faster than the entry); use one of the two")
        if self.consistent and self.n_steps > 1:
            raise ConfigError("config key 'consistent': the consistent operator compares s' with s, which an n-step "
                              "transition does not (use n_steps=1)")


def grid_state(cfg: QConfig, layout) -> GridDiscretisation:
    """The grid state the table is indexed by: ``layout``'s cells (split ``grid_subdivisions`` times), heading
    bins, and the obstacle-ahead bit when ``obstacle_range`` > 0."""
    return GridDiscretisation.from_layout(layout, heading_bins=cfg.heading_bins, subdivisions=cfg.grid_subdivisions,
                                          obstacle_range=cfg.obstacle_range,
                                          obstacle_arc=math.radians(cfg.obstacle_arc))


def transforms(cfg: QConfig, layout) -> list:
    return env_transforms(cfg, layout, grid_state(cfg, layout))


def average_rate(cfg: QConfig) -> float:
    """The table average's step per update for ``cfg.average_frames``: a batch makes one online update and
    ``updates_per_batch`` replayed ones, and the average forgets by ``1/e`` over ``average_frames`` frames (0: no
    average). A batch holds one step of every collecting env: ``num_envs`` robots in each of ``num_workers``
    processes, or of ``num_collectors`` Ray actors (the collector rounds each share up to whole env steps)."""
    if not cfg.average_frames:
        return 0.0
    updates = 1 + (cfg.updates_per_batch if cfg.replay_size > 0 else 0)
    collectors = cfg.num_collectors if cfg.collector == "ray" else cfg.num_workers
    return -math.expm1(-cfg.num_envs * collectors / (cfg.average_frames * updates))


def build(cfg: QConfig, env) -> OffPolicyParts:
    num_states = int(env.observation_spec["state"].space.n)
    table = QTable(num_states, int(env.action_spec.n), init=cfg.init, visits=cfg.visit_steps,
                   average=cfg.average_frames > 0)
    argmax = QValueModule(spec=env.action_spec_unbatched)
    acting = TensorDictSequential(table, argmax)
    greedy = TensorDictSequential(QTableAverage(table), argmax) if cfg.average_frames else acting
    explore = EGreedyModule(env.action_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                            annealing_num_steps=max(cfg.eps_frames, 1))
    loss = TabularQLoss(table, gamma=cfg.gamma, alpha=cfg.alpha, visit_steps=cfg.visit_steps,
                        average_rate=average_rate(cfg), consistent=cfg.consistent, action_gap=cfg.action_gap)
    n_step = NStepTransitions(cfg.n_steps, cfg.gamma) if cfg.n_steps > 1 else None

    def schedules(frames: int) -> dict:
        loss.alpha = linear(cfg.alpha, cfg.alpha_end, frames, cfg.alpha_frames)
        return {"epsilon": float(explore.eps), "lr": loss.alpha}

    return OffPolicyParts(
        policy=TensorDictSequential(acting, explore), greedy=greedy, loss=loss,
        modules={"qtable": table, "explore": explore}, frames_per_batch=cfg.num_envs, exploration=explore,
        replay_size=cfg.replay_size, batch_size=cfg.batch_size, updates_per_batch=cfg.updates_per_batch,
        online_update=True, replay_keys=list(loss.in_keys) + ([loss.tensor_keys.discount] if n_step else []),
        schedules=schedules, n_step=n_step,
    )


register(Algorithm("q", QConfig, build, transforms, "off_policy", "tabular Q-learning on the grid state"))
