"""N copies of the guide-dog world stepped together in C: the numpy core of the batched TorchRL env and gym.

One compiled world model, ``mujoco.batch.Batch`` running the N simulations on a thread pool: a macro-action is
one ``Batch.rollout`` of the precomputed control tables (no Python per physics step), the LiDAR one
``Batch.ray`` for all robots, and events/observations the same vectorised functions the dm_control task uses,
so with ``num_envs=1`` and the same seed and actions this reproduces ``guidedog.envs.load(...)`` step for step.
It returns named keys only; the flat vector a network reads is :func:`guidedog.envs.flat.pack_observation`'s.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import time
from collections import OrderedDict, defaultdict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import mujoco
import mujoco.batch
import numpy as np

from guidedog.envs.bodies import make_body
from guidedog.envs.events import (
    EVENT_KEYS,
    clip_ranges,
    detect_events,
    egocentric,
    heading_from_quat,
    lidar_directions,
    touched_by_sensor,
    upright_from_quat,
)
from guidedog.envs.gait import Macro
from guidedog.envs.handler import HandlerFollower, handler_observation, place_handler, wall_distance
from guidedog.envs.layout import Layout, resolve_layout
from guidedog.envs.lidar import LidarConfig
from guidedog.envs.pedestrians import AGENT_RADIUS, PEDESTRIAN_RADIUS, BatchedRoutes
from guidedog.envs.shield import HandlerShield
from guidedog.envs.task import SETTLE_MACROS, split_options, start_heading
from guidedog.envs.world import (
    CONTACT_KINDS,
    LIDAR_GEOMGROUP,
    POOL_GEOM_FIELDS,
    MazeSource,
    World,
    WorldIndex,
    switch_pool,
)

# MjData's integration state (mjSTATE_INTEGRATION): mujoco.batch binds these as views of each simulation's state
MJ_STATE_FIELDS = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state", "ctrl", "qfrc_applied",
                   "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata", "plastic")
DIVERGED_SPEED = 1e3  # |qvel| (m/s or rad/s) beyond anything this world's bodies reach: the physics broke down
SPAWN_CLEARANCE = 0.8  # metres between a curriculum start and any pedestrian (radius 0.2 + robot + margin)


@dataclass
class ResetDistribution:
    """Where sub-environments start: the fixed start (default, and always for evaluation) or, with probability
    ``probability``, a random cell chosen by ``mode`` with a random heading — a curriculum needs no env edits.

    mode "route": a cell of the A* route (not the goal cell). mode "band": any free cell whose geodesic distance
    to the goal lies in ``band`` metres (the start is then moved up to a quarter cell away from walls, so it may
    sit in a neighbouring cell). ``probability`` is the default; :meth:`BatchedSimulator.reset` takes one per
    sub-env instead (how the TorchRL env's "reset_probability" input anneals a curriculum).

    goal "fixed": the layout's goal. goal "random": every episode draws its goal among the free cells at least
    ``min_goal_distance`` metres (geodesic) from the layout's start, and the start follows ``mode`` relative to
    that goal (the fixed start, a cell of the A* route to it, or a cell in the distance band around it).
    """

    mode: str = "start"
    probability: float = 1.0
    band: tuple[float, float] = (0.0, float("inf"))
    goal: str = "fixed"
    min_goal_distance: float = 6.0

    def __post_init__(self):
        if self.mode not in ("start", "route", "band"):
            raise ValueError(f"reset mode must be 'start', 'route' or 'band', got {self.mode!r}")
        if self.goal not in ("fixed", "random"):
            raise ValueError(f"reset goal must be 'fixed' or 'random', got {self.goal!r}")
        if not self.min_goal_distance >= 0:
            raise ValueError(f"min_goal_distance must be >= 0 metres, got {self.min_goal_distance}")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"reset probability must be in [0, 1], got {self.probability}")
        if not 0.0 <= self.band[0] <= self.band[1]:
            raise ValueError(f"reset band must be 0 <= lo <= hi metres, got {self.band}")


@dataclass(frozen=True, eq=False)
class EpisodeLayout:
    """A sub-env's layout for the current episode (the base layout, or it with another goal) and what resets
    and observations need of it, computed once per goal."""

    layout: Layout
    start_yaw: float
    start_geodesic: float
    route_points: np.ndarray
    maze: Layout  # the maze it was made from (``layout`` is it, or it with another goal)


@dataclass
class Randomisation:
    """Per-env randomisation drawn from each sub-env's seed at every reset; off (None) by default.

    friction: range of a multiplier on every geom's sliding friction. pedestrian_speed: range of a multiplier
    on the pedestrians' seeded speeds.
    """

    friction: tuple[float, float] | None = None
    pedestrian_speed: tuple[float, float] | None = None


class BatchedSimulator:
    """The world for ``num_envs`` robots; ``reset(ids)`` and ``step(actions)`` return dicts of numpy arrays."""

    def __init__(
        self,
        layout: str | Layout = "simple",
        num_envs: int = 1,
        seed: int | None = None,
        num_threads: int | None = None,
        reset: ResetDistribution | None = None,
        randomisation: Randomisation | None = None,
        layouts: Sequence[str | Layout] | Iterator[Layout] | None = None,
        layout_every: int = 1,
        body: str = "quadruped",
        max_pedestrians: int | None = None,
        max_wall_boxes: int | None = None,
        **options,
    ):
        """``layouts``: a different maze in every sub-env, all in this one batch: a list (each reset draws one
        from the sub-env's stream) or an iterator such as ``guidedog.envs.mazes.stream()`` (each draw takes the
        next), a new one every ``layout_every`` episodes. The world then holds a pool of ``max_wall_boxes`` wall
        boxes (default: the most merged boxes a layout of the list needs; 32 for an iterator), placed, sized and
        switched on or off per simulation (``Batch.expand``: no recompilation); ``layout`` is ignored. It also
        holds a pool of ``max_pedestrians`` pedestrian bodies (default: the most any layout of a list has; for an
        iterator, as many as its first maze has): sub-env i's first ones walk its own maze's loops (per-world routes,
        :class:`~guidedog.envs.pedestrians.BatchedRoutes`), the others are parked outside the grid, with no
        contacts, hidden from the LiDAR and transparent. A maze with more pedestrians than the pool is an error.

        ``body``: "quadruped" (default) or "fast" (:mod:`guidedog.envs.bodies`): the same world with the walker
        swapped. ``handler=True`` (and the other ``handler_*`` options, :class:`~guidedog.envs.handler.HandlerConfig`):
        the handler follows each dog on its harness, as in :class:`~guidedog.envs.task.Navigate`."""
        if not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if not (isinstance(layout_every, int | np.integer) and layout_every >= 1):
            raise ValueError(f"layout_every must be a positive int of episodes, got {layout_every!r}")
        configs = split_options(options)
        if configs.pop("camera", False):
            raise ValueError("the batched simulator has no camera observation; use guidedog.envs.load(camera=True)")
        configs.pop("camera_size", None)
        for key, value in (("max_pedestrians", max_pedestrians), ("max_wall_boxes", max_wall_boxes)):
            if layouts is None and value is not None:
                raise ValueError(f"{key} sizes a pool of per-sub-env mazes: give layouts= too")
        self.mazes = None if layouts is None else MazeSource(layouts, max_pedestrians, max_wall_boxes)
        if self.mazes is not None:
            layout = self.mazes.first
        self.layout = resolve_layout(layout)
        self.layout_every = int(layout_every)
        self.gait, self.events_cfg = configs["gait"], configs["events"]
        self.lidar_cfg: LidarConfig = configs["lidar"]
        self.hint_cfg = configs["hint"]
        self.reward_fn = configs["reward"]
        self.crowd = configs["crowd"]
        self.num_envs = int(num_envs)
        self.reset_distribution = reset or ResetDistribution()
        self.randomisation = randomisation or Randomisation()
        self.body = make_body(body, self.gait)
        pool = self.mazes is not None
        self.world = World(self.layout, self.gait, wall_pool=self.mazes.max_wall_boxes if pool else 0, body=self.body,
                           pedestrians=self.mazes.max_pedestrians if pool else None, handler=configs["handler"])
        self.model = self.world.compile()
        self.index = WorldIndex.from_world(self.world, self.model)
        # the controller's routes: the one layout's, or per sub-env over the pool of bodies
        self.routes = BatchedRoutes(self.layout, self.num_envs, len(self.world.pedestrians)) if pool else \
            self.world.routes
        self.max_pedestrians = self.routes.count  # pedestrian bodies in the world
        threads = num_threads if num_threads is not None else min(self.num_envs, os.cpu_count() or 1)
        self.batch = mujoco.batch.Batch(self.model, self.num_envs, nthread=threads)
        self.steps_per_macro = self.body.steps_per_macro
        self._episodes: OrderedDict[tuple[int, tuple[int, int]], EpisodeLayout] = OrderedDict()  # LRU, per maze+goal
        self._goal_candidates: dict[int, np.ndarray] = {}
        base = self._episode_layout(self.layout, self.layout.goal)
        self.episode_layouts: list[EpisodeLayout] = [base] * self.num_envs  # what each sub-env's episode runs
        self._goal_xy = np.tile(np.asarray(self.layout.goal_xy, dtype=float), (self.num_envs, 1))
        self._start_geodesic = np.full(self.num_envs, base.start_geodesic)
        self._distance_maps = np.broadcast_to(self.layout.distance_map, (self.num_envs, *self.layout.shape)).copy()
        self._hint_points = np.broadcast_to(self.layout.route_hint_points(self.hint_cfg.route_hint_lookahead),
                                            (self.num_envs, *self.layout.shape, 2)).copy()
        self._qpos, self._qvel = self.batch.bind("qpos"), self.batch.bind("qvel")
        self._time = self.batch.bind("time")
        self._ctrl = self.batch.bind("ctrl")
        self._xpos, self._sensordata = self.batch.bind("xpos"), self.batch.bind("sensordata")
        n, p = self.num_envs, self.routes.count
        self.steps = np.zeros(n, dtype=np.int64)
        self.episodes_on_layout = np.full(n, -1, dtype=np.int64)  # -1: no maze drawn yet (a wall pool only)
        if self.world.wall_pool:
            self._pool_fields = {f: self.batch.expand(f) for f in POOL_GEOM_FIELDS}
        self.start_probability = np.zeros(n)  # the curriculum probability each sub-env's episode started with
        self.ped_targets = np.zeros((n, p), dtype=np.int64)
        self.ped_speeds = np.zeros((n, p))
        self.previous_action = np.full(n, int(Macro.WAIT), dtype=np.int64)  # what the fast body's model conditions on
        # the fast body's per-macro noise, drawn at reset for the whole episode (one draw per sub-env, not per step)
        self._body_noise = np.zeros((n, self.events_cfg.time_limit if self.body.noisy else 1, 3))
        self._base_friction = self.model.geom_friction.copy()
        self._control = np.zeros((n, self.steps_per_macro, self.model.nu))
        self.handler_cfg = self.world.handler_cfg
        self.follower = HandlerFollower(self.handler_cfg, n, self.gait.macro_duration) if self.handler_cfg.on else None
        self.shield = HandlerShield.of(self.handler_cfg, self.gait.macro_duration, self.gait.arcs) \
            if self.handler_cfg.handler_shield else None
        self.shielded = np.zeros(n, dtype=bool)  # whose last macro the shield replaced
        self._obs: dict[str, np.ndarray] = {}
        self.profile = False  # when True, seconds per part of step() accumulate in self.timings
        self.timings: dict[str, float] = defaultdict(float)
        self.seed(seed)
        # allocate the observation buffers from the default state, without drawing from the seeded streams
        self.batch.reset()
        if self.world.wall_pool:  # every sub-env starts on the first maze, its unused pedestrians parked
            for i in range(n):
                self._switch(i, self.layout)
        self._touched = np.zeros((n, len(CONTACT_KINDS)), dtype=bool)
        self._observe(np.arange(n), collided=np.zeros(n, dtype=bool))

    @contextmanager
    def _timed(self, part: str):
        if not self.profile:
            yield
            return
        t0 = time.perf_counter()
        yield
        self.timings[part] += time.perf_counter() - t0

    # ------------------------------------------------------------------ seeding
    def seed(self, seed: int | None) -> None:
        """Sub-env i draws from ``RandomState(seed + i)``: the same stream ``load(seed=seed + i)`` uses."""
        base = int(np.random.SeedSequence().generate_state(1)[0] >> 1) if seed is None else int(seed)
        self.seed_value = base
        self.rngs = [np.random.RandomState((base + i) % 2**32) for i in range(self.num_envs)]

    # ------------------------------------------------------------------ reset
    def reset(self, ids=None, probability=None) -> dict[str, np.ndarray]:
        """Reset the sub-envs ``ids`` (all if None); returns the observation of every sub-env.

        ``probability``: one curriculum start probability per id (or one for all of them) in place of
        ``reset_distribution.probability``; ignored, like that one, when the distribution's mode is "start".
        """
        ids = np.arange(self.num_envs) if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.size == 0:
            return self.observation()
        dist = self.reset_distribution
        if probability is None:
            probability = np.full(len(ids), dist.probability)
        else:
            probability = np.asarray(probability, dtype=float).reshape(-1)
            if probability.size not in (1, ids.size):
                raise ValueError(f"expected one reset probability per reset sub-env ({ids.size}) or one for all, "
                                 f"got {probability.size}")
            probability = np.broadcast_to(probability, ids.shape)
            if not np.all((probability >= 0.0) & (probability <= 1.0)):
                raise ValueError(f"reset probabilities must be in [0, 1], got {probability}")
        self.start_probability[ids] = 0.0 if dist.mode == "start" else probability
        idx = self.index
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        for i in ids:
            maze = self._draw_maze(i)  # first: a maze's own routes make the draws below
            if self.world.wall_pool:
                positions, targets, speeds = self.routes.sample_world(i, self.rngs[i])
                walking = int(self.routes.counts[i])
            else:
                positions, targets, speeds = (v[0] for v in self.routes.sample(self.rngs[i]))
                walking = self.routes.count
            if dist.goal == "random":
                goals = self._goal_cells(maze)
                self._set_episode(i, self._episode_layout(maze, goals[self.rngs[i].randint(len(goals))]))
            elif self.episode_layouts[i].layout is not maze:
                self._set_episode(i, self._episode_layout(maze, maze.goal))
            xy, yaw = self._sample_start(self.rngs[i], positions[:walking], self.start_probability[i],
                                         self.episode_layouts[i])
            self._qpos[i, idx.robot_qpos] = self.body.standing_qpos(xy, yaw, self.world.robot.standing_height)
            self._qvel[i, idx.robot_qvel] = 0.0
            if self.routes.count:
                if self.randomisation.pedestrian_speed is not None and walking:
                    speeds = speeds * self.rngs[i].uniform(*self.randomisation.pedestrian_speed)
                self._qpos[i, idx.ped_qpos] = positions
                self._qvel[i, idx.ped_qvel] = 0.0
                self.ped_targets[i], self.ped_speeds[i] = targets, speeds
            if self.randomisation.friction is not None:
                friction = self.batch.expand("geom_friction")
                friction[i] = self._base_friction * [self.rngs[i].uniform(*self.randomisation.friction), 1, 1]
            if self.body.noisy:
                self._body_noise[i] = self.rngs[i].standard_normal(self._body_noise.shape[1:])
            self._place_handler(i)
        self._ctrl[ids] = 0.0
        settle = np.zeros((len(ids), self.steps_per_macro, self.model.nu))
        settle[:, :, idx.robot_ctrl] = self.body.wait_controls()
        with self._timed("settle physics"):
            for _ in range(SETTLE_MACROS):
                self.batch.rollout(self.steps_per_macro, control=settle, record=(), ids=ids)
        self.steps[ids] = 0
        self.previous_action[ids] = Macro.WAIT
        self._reset_follower(ids)
        self._touched[ids] = False
        self._observe(ids, collided=np.zeros(len(ids), dtype=bool))
        return self.observation()

    def _place_handler(self, i: int) -> None:
        """Sub-env ``i``'s handler on its side of the dog where it fits, still (no random draw)."""
        if self.follower is None:
            return
        idx = self.index
        xy, quat = self.body.pose(self._qpos[i : i + 1, idx.robot_qpos])
        layout = self.episode_layouts[i].layout
        walls = layout.walls
        peds = self._qpos[i, idx.ped_qpos][np.arange(self.routes.count) < len(layout.pedestrians)]
        self._qpos[i, idx.handler.qpos] = place_handler(
            xy[0], float(heading_from_quat(quat)[0]), self.handler_cfg,
            lambda points: wall_distance(points, walls, layout.size, layout.cell_size), peds, PEDESTRIAN_RADIUS)
        self._qvel[i, idx.handler.qvel] = 0.0

    def _reset_follower(self, ids: np.ndarray) -> None:
        if self.follower is not None:
            h = self.index.handler
            self.follower.reset(ids, self._qpos[ids][:, self.index.robot_qpos][:, :2], self._qpos[ids][:, h.qpos])

    def _episode_layout(self, maze: Layout, goal: tuple[int, int]) -> EpisodeLayout:
        """``maze`` with ``goal`` as its goal (cached, least recently used out): its distance map, A* route and
        start heading."""
        goal = (int(goal[0]), int(goal[1]))
        key = (id(maze), goal)
        if key in self._episodes:
            self._episodes.move_to_end(key)
        else:
            layout = maze if goal == tuple(maze.goal) else dataclasses.replace(maze, goal=goal)
            self._episodes[key] = EpisodeLayout(
                layout, start_heading(layout), float(layout.geodesic_distance(layout.start_xy)),
                layout.centred(layout.shortest_path()[:-1]), maze)
            while len(self._episodes) > 4 * self.num_envs + 8:
                self._episodes.popitem(last=False)
        return self._episodes[key]

    def _goal_cells(self, maze: Layout) -> np.ndarray:
        """Free cells at least ``min_goal_distance`` (geodesic) from ``maze``'s start: random goals' candidates."""
        if id(maze) not in self._goal_candidates:
            if len(self._goal_candidates) > 4 * self.num_envs + 8:
                self._goal_candidates.clear()
            from_start = maze.distance_from(maze.start) * maze.cell_size
            ok = np.isfinite(from_start) & (from_start >= self.reset_distribution.min_goal_distance)
            blocked = {tuple(c) for route in maze.pedestrians for c in route.waypoints}
            cells = [tuple(c) for c in np.argwhere(ok) if tuple(c) not in blocked]
            if not cells:
                raise ValueError(f"layout {maze.name!r}: no free cell lies "
                                 f"{self.reset_distribution.min_goal_distance} m or more from the start: lower "
                                 "min_goal_distance")
            self._goal_candidates[id(maze)] = np.array(cells, dtype=np.int64)
        return self._goal_candidates[id(maze)]

    def _draw_maze(self, i: int) -> Layout:
        """The maze sub-env ``i`` runs next: the same one until ``layout_every`` episodes ran on it. A new maze's
        episode (its goal or a random one) is left to :meth:`reset`, which sets it next."""
        current = self.episode_layouts[i].maze
        if self.mazes is None:
            return current
        if 0 <= self.episodes_on_layout[i] < self.layout_every:
            self.episodes_on_layout[i] += 1
            return current
        maze = self.mazes.draw(self.rngs[i])
        self._switch(i, maze, own_goal=False)
        self.episodes_on_layout[i] = 1
        return maze

    def set_maze(self, i: int, maze: str | Layout) -> None:
        """Switch sub-env ``i`` to ``maze`` now: its walls, its pedestrians' routes (they stand at the start of
        their loops until a reset draws their phases and speeds; the unused bodies are parked) and its goal. Its
        next reset places the robot in it and counts as its first episode there (``layout_every``)."""
        if not self.world.wall_pool:
            raise ValueError("this simulator compiled one maze; build it with layouts=[...] to switch mazes")
        self._switch(i, self.mazes.checked(maze))
        self.episodes_on_layout[i] = 0

    def _switch(self, i: int, maze: Layout, own_goal: bool = True) -> None:
        """Sub-env ``i``'s walls and pedestrians become ``maze``'s and, with ``own_goal``, its episode the maze's
        own goal. Without it the caller sets the episode next (reset: a random goal, or the maze's own): building the
        own goal's distance map, A* route and route hints there only to replace them took about a sixth of a
        random-goal reset (old/new, measured in turns: 16.1/13.3 and 13.7/11.9 ms an episode, 256 sub-envs of 1000
        mazes)."""
        self.routes.set_world(i, maze)
        switch_pool({f: v[i] for f, v in self._pool_fields.items()}, self.index, maze, self.routes.active[i])
        if self.routes.count:
            idx = self.index
            self._qpos[i, idx.ped_qpos], self.ped_targets[i], self.ped_speeds[i] = self.routes.placed(i)
            self._qvel[i, idx.ped_qvel] = 0.0
        if own_goal:
            self._set_episode(i, self._episode_layout(maze, maze.goal))

    def _set_episode(self, i: int, episode: EpisodeLayout) -> None:
        """Sub-env ``i`` runs ``episode`` (a maze and a goal): its goal, the start's distance to it, and its
        distance map and route hint points, rows of the arrays every step reads in one vectorised call."""
        self.episode_layouts[i] = episode
        self._goal_xy[i] = episode.layout.goal_xy
        self._start_geodesic[i] = episode.start_geodesic
        self._distance_maps[i] = episode.layout.distance_map
        self._hint_points[i] = episode.layout.route_hint_points(self.hint_cfg.route_hint_lookahead)

    def _sample_start(self, rng: np.random.RandomState, pedestrians: np.ndarray, probability: float,
                      episode: EpisodeLayout) -> tuple[np.ndarray, float]:
        """The fixed start, or with ``probability`` a curriculum start at least ``SPAWN_CLEARANCE`` from every
        pedestrian (a robot spawned inside one would be thrown over); after 20 crowded draws, the fixed start."""
        dist = self.reset_distribution
        layout = episode.layout
        # the draw is consumed only when a curriculum is on, so the default stream matches load(seed)
        if dist.mode == "start" or rng.uniform() >= probability:
            return layout.start_xy, episode.start_yaw
        if dist.mode == "route":
            candidates = episode.route_points
        else:
            d = layout.distance_map * layout.cell_size
            lo, hi = dist.band
            cells = np.argwhere(np.isfinite(d) & (d >= lo) & (d <= hi) & (d > 0))
            if len(cells) == 0:
                raise ValueError(f"no free cell has a geodesic distance to the goal within {dist.band} m")
            candidates = layout.centred(cells)
        for _ in range(20):
            xy = candidates[rng.randint(len(candidates))]
            if len(pedestrians) == 0 or np.linalg.norm(pedestrians - xy, axis=-1).min() >= SPAWN_CLEARANCE:
                return np.asarray(xy, dtype=float), float(rng.uniform(-np.pi, np.pi))
        return layout.start_xy, episode.start_yaw

    def place_robot(self, ids, xy, yaw: float) -> None:
        """Teleport robots ``ids`` to ``xy`` facing ``yaw`` (standing height, zero velocity), mid-episode."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        pose = self.body.standing_qpos(xy, yaw, self.world.robot.standing_height)
        self._qpos[np.ix_(ids, np.arange(self.index.robot_qpos.start, self.index.robot_qpos.stop))] = pose
        self._qvel[np.ix_(ids, np.arange(self.index.robot_qvel.start, self.index.robot_qvel.stop))] = 0.0
        for i in ids:  # the handler moves with its dog
            self._place_handler(i)
        self._reset_follower(ids)

    # ------------------------------------------------------------------ step
    def step(self, actions) -> dict[str, np.ndarray]:
        """Play one macro-action per sub-env; returns observations, events, reward, terminated, truncated."""
        with self._timed("step"):
            return self._step(actions)

    def _step(self, actions) -> dict[str, np.ndarray]:
        actions = np.asarray(actions).reshape(-1)
        if actions.shape != (self.num_envs,):
            raise ValueError(f"expected {self.num_envs} actions, got shape {actions.shape}")
        if actions.dtype.kind not in "iu" or actions.min() < 0 or actions.max() >= self.gait.num_macros:
            raise ValueError(f"actions must be macro indices in [0, {self.gait.num_macros}), got {actions}")
        idx = self.index
        if self.shield is not None:
            actions, self.shielded = self.shield.choose(actions, self._shield_clearances())
        control = self._control
        noise = self._body_noise[np.arange(self.num_envs), np.minimum(self.steps, self._body_noise.shape[1] - 1)]
        control[:, :, idx.robot_ctrl], velocity = self.body.macro(actions, self._qpos[:, idx.robot_qpos],
                                                                  self.previous_action, noise,
                                                                  self._obs["collision"][:, 0])
        if velocity is not None:
            self._qvel[:, idx.robot_qvel] = velocity
        self.previous_action[:] = actions
        agents = {}
        if self.follower is not None:
            h = idx.handler
            xy, quat = self.body.pose(self._qpos[:, idx.robot_qpos])
            control[:, :, h.ctrl] = self.follower.commands(xy, heading_from_quat(quat), self._qpos[:, h.qpos])[:, None]
            agents = {"agents": self._qpos[:, h.qpos][:, None], "agent_radius": np.array(
                [AGENT_RADIUS, self.handler_cfg.handler_radius])}  # pedestrians give way to the handler too
        if self.routes.count:
            positions = self._qpos[:, idx.ped_qpos]
            vel, self.ped_targets = self.routes.commands(positions, self.ped_targets, self.ped_speeds,
                                                         self.gait.macro_duration,
                                                         self._qpos[:, idx.robot_qpos][:, :2], crowd=self.crowd,
                                                         **agents)
            control[:, :, idx.ped_ctrl.reshape(-1)] = vel.reshape(self.num_envs, 1, -1)
        time_before = self._time.copy()
        with self._timed("physics rollout"):
            record = self.batch.rollout(self.steps_per_macro, control=control, record=("sensordata",))
        self.steps += 1
        self._touched = touched_by_sensor(record["sensordata"][:, :, idx.contact_rows])
        self._observe(np.arange(self.num_envs), self._touched.any(axis=1), diverged=self._diverged(time_before),
                      record=record["sensordata"])
        return self.observation()

    def _shield_clearances(self) -> np.ndarray:
        """(N, M) the handler's predicted clearance for each sub-env's every macro (:mod:`guidedog.envs.shield`)."""
        idx, h = self.index, self.index.handler
        xy, quat = self.body.pose(self._qpos[:, idx.robot_qpos])
        ids = np.arange(self.num_envs)

        def walls(points):
            world = np.broadcast_to(ids.reshape(-1, *([1] * (points.ndim - 2))), points.shape[:-1])
            return wall_distance(points, self.routes.walls, self.layout.size, self.layout.cell_size, world=world)

        return self.shield.clearances(self.previous_action, self._obs["collision"][:, 0], xy, heading_from_quat(quat),
                                      self._qpos[:, h.qpos], self.follower, self._qpos[:, idx.ped_qpos],
                                      self._qvel[:, idx.ped_qvel], PEDESTRIAN_RADIUS, walls)

    def _diverged(self, time_before: np.ndarray) -> np.ndarray:
        """Sub-envs whose physics broke down during the macro: a state that is not finite, a speed no body of
        this world reaches (|qvel| > DIVERGED_SPEED; the trot stays below ~20), or a clock that did not advance
        by the macro's duration (MuJoCo resets a simulation whose state blew up)."""
        finite = np.isfinite(self._qpos).all(axis=1) & np.isfinite(self._qvel).all(axis=1)
        fast = np.abs(np.nan_to_num(self._qvel, nan=np.inf)).max(axis=1) > DIVERGED_SPEED
        duration = self.steps_per_macro * self.model.opt.timestep
        return ~finite | fast | ~np.isclose(self._time - time_before, duration, rtol=0, atol=duration * 1e-6)

    # ------------------------------------------------------------------ observation
    def _observe(self, ids: np.ndarray, collided: np.ndarray, diverged: np.ndarray | None = None,
                 record: np.ndarray | None = None) -> None:
        """``record``: the macro's sensordata at every physics step (None at a reset)."""
        idx = self.index
        with self._timed("forward"):
            self.batch.forward(ids)
        qpos = self._qpos[ids]
        xy, quat = self.body.pose(qpos[:, idx.robot_qpos])
        heading = heading_from_quat(quat)
        upright = upright_from_quat(quat)
        goal_xy = self._goal_xy[ids]
        events = detect_events(xy, upright, collided, self.steps[ids], goal_xy, self.events_cfg, diverged)
        sd = self._sensordata[ids]
        robot = self.world.robot

        def sensor(element):
            return sd[:, idx.sensor[element.full_identifier]]

        origin = self._xpos[ids, idx.torso_body]
        with self._timed("lidar rays"):
            lidar = self._cast_lidar(ids, origin, heading)
        geodesic = self._geodesic(ids, xy)
        values = {
            "lidar": lidar,
            "gps": xy,
            "heading": np.stack([np.cos(heading), np.sin(heading)], axis=-1),
            "gyro": sensor(robot.gyro),
            "accelerometer": sensor(robot.accelerometer),
            "upright": upright[:, None],
            "velocity": sensor(robot.velocimeter),
            "goal_vector": egocentric(goal_xy - xy, heading),
            "route_hint": self._route_hint(ids, xy, heading),
            "touch": np.concatenate([sensor(s) for s in robot.touch_sensors], axis=-1),
            "geodesic_distance": geodesic[:, None],
            **{k: events[k][:, None] for k in EVENT_KEYS},
            "terminated": events["terminated"][:, None],
            "truncated": events["truncated"][:, None],
            "reward": self.reward_fn(events, geodesic, self._start_geodesic[ids])[:, None],
        }
        if self.follower is not None:
            values.update(self._handler_values(ids, xy, heading, goal_xy, events["diverged"], sd, record))
        broken = events["diverged"]
        if broken.any():  # what a broken simulation shows must not poison a learner: finite numbers, episode over
            for k, v in values.items():
                if v.dtype.kind == "f" and k != "geodesic_distance":
                    v[broken] = np.nan_to_num(v[broken], nan=0.0, posinf=0.0, neginf=0.0)
        if not self._obs:
            self._obs = {k: np.zeros((self.num_envs, *v.shape[1:]), dtype=v.dtype) for k, v in values.items()}
        for k, v in values.items():
            self._obs[k][ids] = v

    def _one_episode(self, ids: np.ndarray) -> EpisodeLayout | None:
        """The episode layout all of ``ids`` share, or None if their mazes or goals differ."""
        first = self.episode_layouts[ids[0]]
        return first if all(self.episode_layouts[i] is first for i in ids) else None

    def _handler_values(self, ids, xy, heading, goal_xy, diverged, sd, record) -> dict[str, np.ndarray]:
        """The handler's keys (:func:`~guidedog.envs.handler.handler_observation`) of sub-envs ``ids``."""
        h = self.index.handler
        if record is None:  # a reset: no contacts yet, the gaps as they stand
            counts, gaps = np.zeros((len(ids), 1, len(h.contact_rows))), sd[:, None, h.gap_rows]
        else:
            counts, gaps = record[ids][:, :, h.contact_rows], record[ids][:, :, h.gap_rows]
        handler_xy = self._qpos[ids][:, h.qpos]
        wall_gap = wall_distance(handler_xy, self.routes.walls, self.layout.size, self.layout.cell_size, world=ids)
        return handler_observation(self.follower, ids, xy, heading, handler_xy, self._qvel[ids][:, h.qvel], counts,
                                   gaps, sd[:, h.harness_row], wall_gap, goal_xy, diverged)

    def _geodesic(self, ids: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Metres to each sub-env's own goal along the grid: one vectorised call over every sub-env's own map."""
        one = self._one_episode(ids)
        if one is not None:
            return one.layout.geodesic_distance(xy)
        return self.layout.geodesic_distance(xy, maps=self._distance_maps, rows=ids)

    def _route_hint(self, ids: np.ndarray, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """The direction (robot frame) down each sub-env's own route."""
        lookahead = self.hint_cfg.route_hint_lookahead
        one = self._one_episode(ids)
        if one is not None:
            return one.layout.route_hint(xy, heading, lookahead=lookahead)
        return self.layout.route_hint(xy, heading, lookahead=lookahead, points=self._hint_points, rows=ids)

    @property
    def start_geodesic(self) -> float:
        """The fixed start's geodesic distance to the layout's goal (metres)."""
        return self._episode_layout(self.layout, self.layout.goal).start_geodesic

    @property
    def goal_xy(self) -> np.ndarray:
        """Each sub-env's current goal, (N, 2) metres."""
        return self._goal_xy.copy()

    def _cast_lidar(self, ids: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
        cfg = self.lidar_cfg
        vec = lidar_directions(cfg.num_beams, heading)
        pnt = np.broadcast_to(origin[:, None, :], vec.shape)
        dist, _ = self.batch.ray(pnt, vec, geomgroup=LIDAR_GEOMGROUP, ids=ids)
        return clip_ranges(dist, cfg.max_range)

    def observation(self) -> dict[str, np.ndarray]:
        """The latest values for all sub-envs (copies)."""
        return {k: v.copy() for k, v in self._obs.items()}

    @property
    def observation_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Per-sub-env shape and dtype of every key :meth:`step` returns."""
        return {k: (v.shape[1:], v.dtype) for k, v in self._obs.items()}

    # ------------------------------------------------------------------ state (exact resume)
    def get_state(self) -> dict:
        """Everything the sub-envs' future depends on: MuJoCo's integration state of every simulation (qpos, qvel,
        act, ctrl, warm start, time, ...: ``mjSTATE_INTEGRATION``), the episode counters, the pedestrians' targets
        and speeds, each sub-env's random stream and the latest observation. :meth:`set_state` restores it bit
        for bit into a simulator of the same layout and size."""
        state = {
            "physics": {f: self.batch.bind(f).copy() for f in MJ_STATE_FIELDS},
            "steps": self.steps.copy(), "start_probability": self.start_probability.copy(),
            "ped_targets": self.ped_targets.copy(), "ped_speeds": self.ped_speeds.copy(),
            "rngs": [rng.get_state() for rng in self.rngs], "seed": self.seed_value,
            "observation": self.observation(),
            "goals": [tuple(int(v) for v in e.layout.goal) for e in self.episode_layouts],
            "mazes": [e.maze.to_text() for e in self.episode_layouts] if self.world.wall_pool else None,
            "maze_names": [e.maze.name for e in self.episode_layouts],
            "episodes_on_layout": self.episodes_on_layout.copy(),
            "previous_action": self.previous_action.copy(), "body_noise": self._body_noise.copy(),
        }
        if self.follower is not None:
            state["handler"] = self.follower.get_state()
        if self.randomisation.friction is not None:
            state["friction"] = self.batch.expand("geom_friction").copy()
        return state

    def set_state(self, state: dict) -> None:
        if len(state["rngs"]) != self.num_envs:
            raise ValueError(f"a state of {len(state['rngs'])} sub-envs does not fit {self.num_envs}")
        mazes = state.get("mazes")  # first: switching a maze places its pedestrians, which the physics then restores
        if mazes is not None:
            names = state.get("maze_names") or ["custom"] * len(mazes)
            for i, (text, name) in enumerate(zip(mazes, names)):
                if text != self.episode_layouts[i].maze.to_text():
                    self._switch(i, self.mazes.checked(Layout.from_text(text, name=name, shape=self.layout.shape,
                                                                   cell_size=self.layout.cell_size)))
        for f, value in state["physics"].items():
            self.batch.bind(f)[...] = value
        self.steps[:], self.start_probability[:] = state["steps"], state["start_probability"]
        self.ped_targets[...], self.ped_speeds[...] = state["ped_targets"], state["ped_speeds"]
        for rng, saved in zip(self.rngs, state["rngs"]):
            rng.set_state(saved)
        self.seed_value = state["seed"]
        if "friction" in state:
            self.batch.expand("geom_friction")[...] = state["friction"]
        for k, v in state["observation"].items():
            self._obs[k][...] = v
        if "previous_action" in state:
            self.previous_action[:], self._body_noise[...] = state["previous_action"], state["body_noise"]
        if "episodes_on_layout" in state:
            self.episodes_on_layout[:] = state["episodes_on_layout"]
        if self.follower is not None:
            self.follower.set_state(state["handler"])
        for i, goal in enumerate(state.get("goals", [])):
            self._set_episode(i, self._episode_layout(self.episode_layouts[i].maze, goal))

    def scene_model(self, i: int = 0, model: mujoco.MjModel | None = None) -> mujoco.MjModel:
        """The world model as sub-env ``i`` has it, for drawing: a copy (or ``model``, updated in place) with its
        maze's walls and pedestrians (a pool's per-simulation fields) and its goal and start markers."""
        model = model if model is not None else copy.deepcopy(self.model)
        if self.world.wall_pool:
            for f, values in self._pool_fields.items():
                getattr(model, f)[...] = values[i]
        episode = self.episode_layouts[i]
        for site, xy in zip(self.index.marker_sites, (self._goal_xy[i], episode.layout.start_xy)):
            model.site_pos[site, :2] = xy
        return model

    @property
    def pedestrian_positions(self) -> np.ndarray:
        """(N, P, 2) metres: every pedestrian body's position, the parked ones of a pool included."""
        return self._qpos[:, self.index.ped_qpos].copy()

    @property
    def touched(self) -> dict[str, np.ndarray]:
        """What each sub-env's dog touched during its last macro, by kind (:data:`CONTACT_KINDS`: ``walls``,
        ``crowd``), (N,) bools each (all False after a reset). The ``collision`` event is their or; this says which
        (``benchmarks/contacts.py``)."""
        return {kind: self._touched[:, k].copy() for k, kind in enumerate(CONTACT_KINDS)}

    @property
    def handler_positions(self) -> np.ndarray | None:
        """(N, 2) metres: every handler's position (None without the handler)."""
        return None if self.follower is None else self._qpos[:, self.index.handler.qpos].copy()

    @property
    def pedestrian_active(self) -> np.ndarray:
        """(N, P) bool: which pedestrian bodies walk their sub-env's maze (all of them without a pool)."""
        if self.world.wall_pool:
            return self.routes.active.copy()
        return np.ones((self.num_envs, self.routes.count), dtype=bool)
