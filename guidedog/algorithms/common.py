"""Env-side pieces every algorithm shares: observation keys, reward scheme, curriculum and statistics transforms."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from torchrl.envs import CatFrames, Compose

from guidedog.config import ConfigError, RunConfig, option
from guidedog.envs.bodies import BODIES
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS, HANDLER_OBSERVATION_KEYS, OBSERVATION_MODES, resolve_scales
from guidedog.envs.handler import HANDLER_CARRY, HANDLER_SIDES, HandlerConfig
from guidedog.envs.pedestrians import AVOIDANCE_MODES
from guidedog.envs.transforms import (
    ClearanceReward,
    EpisodeStatistics,
    FlatObservation,
    GridDiscretisation,
    GuideDogReward,
    HandlerReward,
    LidarProximity,
    NoveltyReward,
    ProgressReward,
    RecentActions,
    VisitMemory,
)

_HANDLER = HandlerConfig()  # the handler's defaults, the world's own
HANDLER_EVENTS = ("handler_collision", "near_miss")
END_ON_EVENTS = ("collision", *HANDLER_EVENTS)  # the bool events end_on may end a training episode at
# the weights of HandlerReward's terms (all 0: no transform)
HANDLER_REWARD_KEYS = ("handler_collision_reward", "handler_clearance_reward", "handler_tension_reward",
                       "handler_near_miss_reward", "handler_arrival_reward")


@dataclass
class NavigationConfig(RunConfig):
    """Observation keys, reward scheme and start curriculum (env-level choices every algorithm exposes)."""

    observation_keys: tuple[str, ...] = option(DEFAULT_OBSERVATION_KEYS, "env keys packed, in order and scaled, "
                                               "into the flat observation the networks read (drop gps for a "
                                               "map-free agent)")
    observation_mode: str = option("", "a preset of observation_keys: gps (the thesis's) | map_free (no absolute "
                                       "position) | route_hint (map_free + the direction ~1 m down the route); "
                                       "empty: observation_keys as given", choices=("", *OBSERVATION_MODES))
    frame_stack: int = option(1, "the flat observations of the last N macros side by side (TorchRL's CatFrames; "
                                 "an episode's first repeated until there are N), so a feed-forward network sees "
                                 "how the pedestrians move; 1: the current one only", minimum=1, maximum=8)
    visit_memory: int = option(0, "the side (odd, in 0.5 m cells) of an egocentric patch of the episode's visit "
                                  "counts appended to the observation (guidedog.envs.transforms.VisitMemory: "
                                  "where it has been, from drift-free odometry, no map); 0: off", minimum=0,
                               maximum=15)
    recent_actions: int = option(0, "the one-hot macros of the last N steps appended to the observation "
                                    "(guidedog.envs.transforms.RecentActions: a policy that sees which way it just "
                                    "turned can tell a cycle of turns from fresh decisions); 0: off", minimum=0,
                                 maximum=8)
    lidar_proximity: float = option(0.0, "the LiDAR's near field as its own input: per beam 1 - range / this many "
                                         "metres, clipped to [0, 1], appended to the observation "
                                         "(guidedog.envs.transforms.LidarProximity: the last centimetres before a "
                                         "wall resolved 4 m / this times finer than the ranges); 0: off", minimum=0)
    novelty_reward: float = option(0.0, "an episodic exploration bonus: this weight / sqrt(macro-steps ended in "
                                        "the 0.5 m square the dog stands in this episode) each macro "
                                        "(guidedog.envs.transforms.NoveltyReward over VisitMemory's counts); 0: off",
                                   minimum=0)
    reward: str = option("progress", "progress (potential-based shaping) | thesis (the thesis's scheme)",
                         choices=("progress", "thesis"))
    progress_scale: float = option(1.0, "progress reward per metre of geodesic distance gained")
    step_cost: float = option(0.01, "progress scheme: cost per macro-step")
    collision_reward: float = option(-1.0, "progress scheme: reward on a collision")
    fall_reward: float = option(-5.0, "progress scheme: reward on a fall")
    clearance_reward: float = option(0.0, "reward per metre the dog's post-step LiDAR minimum falls short of "
                                          "clearance_margin, added to either scheme (negative: a penalty for "
                                          "squeezing past pedestrians and walls before contact; 0: off)")
    clearance_margin: float = option(0.25, "the LiDAR minimum (m) below which clearance_reward applies", minimum=0)
    goal_reward: float = option(10.0, "progress scheme: reward on reaching the goal")
    curriculum_start: float = option(0.0, "probability of starting on a random route cell at frame 0")
    curriculum_end: float = option(0.0, "... at frame curriculum_frames (linear in between, then constant)")
    curriculum_frames: int = option(500_000, "frames over which the start curriculum anneals")
    curriculum_cells: str = option("route", "where a curriculum start lies: route (a cell of the A* route) | free "
                                            "(any free cell that reaches the goal, so side passages too)",
                                   choices=("route", "free"))
    goal: str = option("fixed", "training episodes' goal: fixed (the layout's) | random (a free cell at least "
                                "min_goal_distance from the start, drawn per episode; evaluation keeps the "
                                "layout's goal)", choices=("fixed", "random"))
    min_goal_distance: float = option(6.0, "goal=random: least geodesic distance (m) from the start", minimum=0)
    pedestrian_avoidance: str = option("stop", "how pedestrians give way to the dog: stop (the thesis's dynamic "
                                               "world) | sidestep (step aside in a corridor)",
                                       choices=AVOIDANCE_MODES)
    train_mazes: int = option(0, "train on this many generated mazes (the training stream of guidedog.envs.mazes "
                                 "from seed, never a held-out one), a different one per sub-env, a new one every "
                                 "layout_every episodes; 0: train on layout. Evaluations stay on layout", minimum=0)
    maze_pedestrians: int = option(0, "train_mazes: pedestrian loops per generated maze", minimum=0, maximum=8)
    layout_every: int = option(1, "train_mazes: episodes a sub-env plays on a maze before drawing the next",
                               minimum=1)
    body: str = option("quadruped", "the walker: quadruped (the physics robot; what results count on) | fast (a box "
                                    "moved per macro as the quadruped's macros move it, ~50x the experience per "
                                    "second; evaluations walk eval_body, the quadruped by default)",
                       choices=BODIES)
    eval_body: str = option("quadruped", "the walker of every evaluation (periodic, final, media, guidedog eval): "
                                         "quadruped (what results count on, whatever body trained) | fast | same "
                                         "(the training body)", choices=(*BODIES, "same"),
                            legacy="same")  # runs saved before it evaluated on their training body
    arcs: bool = option(False, "two more macros, ARC_LEFT and ARC_RIGHT: the trot turning while it walks (~14 "
                               "degrees and ~8 cm a macro), so the dog steers without stopping: 6 actions; off: the "
                               "thesis's 4")
    handler: bool = option(False, "the person at the other end of the harness walks behind the dog (docs/handler.md): "
                                  "its observation keys, events, team success; on | off")
    handler_radius: float = option(_HANDLER.handler_radius, "handler: its body's radius (m)")
    handler_length: float = option(_HANDLER.handler_length, "handler: the harness length L (m)")
    handler_side: str = option(_HANDLER.handler_side, "handler: where it walks: behind | left | right (of the dog)",
                               choices=HANDLER_SIDES)
    handler_lag: float = option(_HANDLER.handler_lag, "handler: it walks to where the handle was this long ago (s)")
    handler_speed: float = option(_HANDLER.handler_speed, "handler: its top speed (m/s)")
    handler_stiffness: float = option(_HANDLER.handler_stiffness, "handler: the taut harness's pull on the dog per "
                                                                  "metre of stretch (N/m; 0: it never slows the dog)")
    handler_side_rate: float = option(_HANDLER.handler_side_rate, "handler: how fast the handle swings to its side "
                                                                  "(rad per metre the dog walks)")
    near_miss_distance: float = option(_HANDLER.near_miss_distance, "handler: a pedestrian this close (m, body to "
                                                                    "body) is a near miss")
    arrival_margin: float = option(_HANDLER.arrival_margin, "handler: team success needs it within handler_length + "
                                                            "this (m) of the goal when the dog arrives")
    handler_carry: str = option(_HANDLER.handler_carry, "handler: whose velocity carries the delayed handle on: "
                                "dog (default) | handle (its own; the model before the twenty-third session, "
                                "in which a handler drifts around a dog that stands still)",
                                choices=HANDLER_CARRY, legacy="handle")  # runs saved before: the model they had
    handler_shield: bool = option(_HANDLER.handler_shield, "handler: the world replaces a macro whose predicted "
                                  "handler path meets a pedestrian or a wall with WAIT, or the safest macro "
                                  "(guidedog.envs.shield; it knows where the pedestrians are and walk)")
    shield_horizon: int = option(_HANDLER.shield_horizon, "handler_shield: macros it predicts ahead", minimum=2,
                                 maximum=20)
    shield_margin: float = option(_HANDLER.shield_margin, "handler_shield: the predicted clearance (m) a macro must "
                                  "keep to be played", minimum=0)
    handler_observation: bool = option(True, "handler: append its keys (handler_position, handler_velocity, "
                                             "harness_tension, handler_collision) to observation_keys")
    handler_collision_reward: float = option(0.0, "handler: reward on a handler collision (0: off)")
    handler_clearance_reward: float = option(0.0, "handler: reward per metre the handler's clearance falls short of "
                                                  "handler_clearance_margin (negative: a penalty; 0: off)")
    handler_clearance_margin: float = option(0.3, "handler: the clearance (m) below which that reward applies",
                                             minimum=0)
    handler_tension_reward: float = option(0.0, "handler: reward per metre of harness stretch (0: off)")
    handler_near_miss_reward: float = option(0.0, "handler: reward on each macro with a near miss (a pedestrian "
                                                  "within near_miss_distance of the handler; 0: off)")
    handler_arrival_reward: float = option(0.0, "handler: reward on reaching the goal with the handler within "
                                                "handler_length + arrival_margin of it, as team success needs "
                                                "(0: off)")
    end_on: tuple[str, ...] = option((), "training episodes also end (terminated, as a failure) at the first macro "
                                         "with any of these events: collision | handler_collision (handler on) | "
                                         "near_miss (handler on); evaluations play whole episodes. Empty: off",
                                     choices=END_ON_EVENTS, legacy=())  # PPO's default differs; runs before: off
    end_on_from: int = option(0, "end_on applies from this many training frames on (0: from the start); before, "
                                 "training episodes play on past those events", minimum=0, legacy=0)

    def __post_init__(self):
        super().__post_init__()
        keys = tuple(self.observation_keys)
        if self.observation_mode:
            preset = OBSERVATION_MODES[self.observation_mode]
            # keys a mode set (a recipe's observation_mode, resolved) give way to the mode named now: `recipes/
            # ppo_generalise.py observation_mode=map_free` overrides its route_hint; keys given by hand do not
            from_a_mode = {k for mode in OBSERVATION_MODES.values() for k in (mode, mode + HANDLER_OBSERVATION_KEYS)}
            if keys != DEFAULT_OBSERVATION_KEYS and keys not in from_a_mode:
                raise ConfigError(f"config keys 'observation_mode' ({self.observation_mode}) and 'observation_keys' "
                                  f"({','.join(keys)}) disagree: give one of them")
            keys = preset
        try:
            handler = self.handler_config()
        except ValueError as e:
            raise ConfigError(f"config key {e}") from None
        weights = [f for f in HANDLER_REWARD_KEYS if getattr(self, f)]
        if weights and not handler.on:
            raise ConfigError(f"config key {weights[0]!r} needs handler=on")
        self.end_on = tuple(self.end_on)  # each one of END_ON_EVENTS: checked with the other choices
        if self.end_on_from and not self.end_on:
            raise ConfigError("config key 'end_on_from' needs end_on (the events that end a training episode)")
        for event in self.end_on:
            if event in HANDLER_EVENTS and not handler.on:
                raise ConfigError(f"config key 'end_on': {event} needs handler=on")
        if handler.on and self.handler_observation and not set(HANDLER_OBSERVATION_KEYS) & set(keys):
            keys = keys + HANDLER_OBSERVATION_KEYS  # appended: a world without the handler keeps its sizes
        self.observation_keys = keys
        if self.visit_memory % 2 == 0 and self.visit_memory:
            raise ConfigError(f"config key 'visit_memory': the patch side must be odd (centred on the dog), got "
                              f"{self.visit_memory}")
        try:
            resolve_scales(self.observation_keys)  # every key needs a scale (guidedog.envs.flat)
        except ValueError as e:
            raise ConfigError(f"config key 'observation_keys': {e}") from None

    def handler_config(self) -> HandlerConfig:
        """The world's :class:`~guidedog.envs.handler.HandlerConfig` of these keys (a ``ValueError`` naming a bad
        one)."""
        return HandlerConfig(**{name: getattr(self, name) for name in HandlerConfig.option_names()})

    def with_handler(self) -> NavigationConfig:
        """This config with the handler in the world and the policy's observation unchanged: how a policy trained
        without one is evaluated with one (``guidedog eval RUN handler=on``), today's model of it (a run saved before
        ``handler_carry`` loads the old model, which only its own handler runs need)."""
        return dataclasses.replace(self, handler=True, handler_observation=False, handler_carry=_HANDLER.handler_carry)


def env_transforms(cfg: NavigationConfig, layout, grid: GridDiscretisation | None = None) -> list:
    """[FlatObservation, grid?, reward transform, HandlerReward?, EpisodeStatistics] for ``cfg``: every
    algorithm's env has "observation" (the flat vector of ``cfg.observation_keys``); the tabular ones give their
    ``grid`` state; the handler's reward terms only when the handler is on and one of their weights is not 0."""
    transforms = observation_transforms(cfg)
    if grid is not None:
        transforms.append(grid)
    transforms.append(reward_transform(cfg, layout))
    if cfg.handler and any(getattr(cfg, key) for key in HANDLER_REWARD_KEYS):
        transforms.append(handler_reward(cfg))
    transforms.append(EpisodeStatistics(handler=cfg.handler))
    return transforms


def observation_transforms(cfg: NavigationConfig) -> list:
    """The network's "observation": the flat vector of ``cfg.observation_keys`` (with ``lidar_proximity``,
    LidarProximity's near field after them; with ``visit_memory``, the VisitMemory patch next; with
    ``recent_actions``, RecentActions' one-hot macros last) and, with
    ``frame_stack`` N > 1, TorchRL's CatFrames over it (the last N side by side, oldest first; reset per sub-env
    at episode starts)."""
    # with visit_memory its patch is computed first and packed after the configured keys, recent_actions' last
    remember = cfg.visit_memory or cfg.novelty_reward  # the novelty bonus counts on VisitMemory's grid
    transforms = [VisitMemory(patch=cfg.visit_memory or 1)] if remember else []
    if cfg.recent_actions:
        transforms.append(RecentActions(cfg.recent_actions))
    if cfg.lidar_proximity:
        transforms.append(LidarProximity(cfg.lidar_proximity))
    extra = (("lidar_proximity",) * bool(cfg.lidar_proximity) + ("visit_memory",) * bool(cfg.visit_memory)
             + ("recent_actions",) * bool(cfg.recent_actions))
    transforms.append(FlatObservation((*cfg.observation_keys, *extra)))
    if cfg.frame_stack > 1:
        transforms.append(CatFrames(N=cfg.frame_stack, dim=-1, in_keys=["observation"]))
    return transforms


def handler_reward(cfg: NavigationConfig) -> HandlerReward:
    """The handler's reward terms with the config's weights (put after the dog's reward)."""
    return HandlerReward(cfg.handler_collision_reward, cfg.handler_clearance_reward, cfg.handler_clearance_margin,
                         cfg.handler_tension_reward, cfg.handler_near_miss_reward, cfg.handler_arrival_reward)


def reward_transform(cfg: NavigationConfig, layout):
    """The reward scheme ``cfg.reward`` names, as a transform: the progress shaping with its weights, or the
    thesis's scheme scaled to ``layout``; followed by the clearance term when ``cfg.clearance_reward`` is not 0 and
    the novelty bonus when ``cfg.novelty_reward`` is (it reads VisitMemory's count: observation_transforms adds
    that transform)."""
    if cfg.reward == "progress":
        scheme = ProgressReward(k=cfg.progress_scale, step_cost=cfg.step_cost, collision=cfg.collision_reward,
                                fall=cfg.fall_reward, goal=cfg.goal_reward)
    elif cfg.reward == "thesis":
        scheme = GuideDogReward.from_layout(layout)
    else:
        raise ValueError(f"reward must be 'progress' or 'thesis', got {cfg.reward!r}")
    terms = ([ClearanceReward(cfg.clearance_reward, cfg.clearance_margin)] if cfg.clearance_reward else []) + (
        [NoveltyReward(cfg.novelty_reward)] if cfg.novelty_reward else [])
    if not terms:
        return scheme  # the world of every run before the terms existed, transform for transform
    return Compose(scheme, *terms)


def curriculum_probability(cfg: NavigationConfig, frames: int) -> float:
    """Start-curriculum probability at ``frames``: linear from curriculum_start to curriculum_end."""
    if cfg.curriculum_frames <= 0:
        return cfg.curriculum_end
    t = min(max(frames / cfg.curriculum_frames, 0.0), 1.0)
    return cfg.curriculum_start + t * (cfg.curriculum_end - cfg.curriculum_start)


def linear(start: float, end: float, frames: int, horizon: int) -> float:
    """Linear schedule from ``start`` to ``end`` over ``horizon`` frames, constant after."""
    if horizon <= 0:
        return end
    t = min(max(frames / horizon, 0.0), 1.0)
    return start + t * (end - start)


def check_epsilon(cfg) -> None:
    """Epsilon-greedy anneals downwards (TorchRL's EGreedyModule refuses otherwise): a config error, not a crash."""
    if cfg.eps_init < cfg.eps_end:
        raise ConfigError(f"config keys eps_init={cfg.eps_init} < eps_end={cfg.eps_end}: epsilon anneals downwards")
