"""The navigation task as a dm_control composer ``Task``: the reference semantics of the guide-dog world.

One ``dm_env`` step is one macro-action (forward, turn left, turn right, wait): the task plays that macro's
precomputed trot control table over its physics substeps, records the contact sensors at every substep, then
casts the LiDAR and computes the events with the shared vectorised functions in :mod:`guidedog.envs.events`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping, Sequence

import mujoco
import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_env import specs

from guidedog.envs.bodies import yaw_quat
from guidedog.envs.events import (
    EVENT_KEYS,
    WORLD_OPTION_PREFIX,
    EventConfig,
    ThesisReward,
    detect_events,
    egocentric,
    heading_from_quat,
    obstacle_contact,
    upright_from_quat,
)
from guidedog.envs.gait import GaitConfig, Macro
from guidedog.envs.handler import (
    HANDLER_SHAPES,
    HandlerConfig,
    HandlerFollower,
    handler_observation,
    place_handler,
    wall_distance,
)
from guidedog.envs.layout import Layout, RouteHintConfig, resolve_layout
from guidedog.envs.lidar import LidarConfig, cast_lidar
from guidedog.envs.pedestrians import AGENT_RADIUS, PEDESTRIAN_RADIUS, BatchedRoutes, CrowdConfig
from guidedog.envs.world import MazeSource, World, WorldIndex

SETTLE_MACROS = 1  # wait macros played at reset so the first decision starts from a settled stance


def start_heading(layout: Layout) -> float:
    """Heading (radians) along the first step of the A* route, so the robot starts facing the way to go."""
    path = layout.shortest_path()
    (r0, c0), (r1, c1) = path[0], path[1]
    return float(np.arctan2(-(r1 - r0), c1 - c0))


class Navigate(composer.Task):
    """Walk the robot (the quadruped, or ``body="fast"``) from the layout's start to its goal past walls and
    pedestrians.

    ``layouts``: a new maze every ``layout_every`` episodes, drawn from a list with the episode's random state
    or taken from an iterator, in this one model: a wall pool and a pool of ``max_pedestrians`` pedestrian
    bodies (:class:`~guidedog.envs.world.MazeSource`), switched at each episode's start (the model fields of
    :func:`~guidedog.envs.world.switch_pool`), as the batched simulator does per simulation; ``layout`` is
    then ignored.

    ``handler``: a :class:`~guidedog.envs.handler.HandlerConfig`; with ``handler=True`` the handler walks behind
    the dog on the harness, pedestrians give way to it too, and the observation gains its keys.
    """

    def __init__(
        self,
        layout: Layout,
        gait: GaitConfig | None = None,
        events: EventConfig | None = None,
        lidar: LidarConfig | None = None,
        reward: ThesisReward | None = None,
        crowd: CrowdConfig | None = None,
        hint: RouteHintConfig | None = None,
        camera: bool = False,
        camera_size: tuple[int, int] = (64, 64),
        body: str = "quadruped",
        layouts: Sequence[str | Layout] | Iterator[Layout] | None = None,
        layout_every: int = 1,
        max_pedestrians: int | None = None,
        max_wall_boxes: int | None = None,
        handler: HandlerConfig | None = None,
    ):
        for key, value in (("max_pedestrians", max_pedestrians), ("max_wall_boxes", max_wall_boxes)):
            if layouts is None and value is not None:
                raise ValueError(f"{key} sizes a pool of per-episode mazes: give layouts= too")
        if not (isinstance(layout_every, int | np.integer) and layout_every >= 1):
            raise ValueError(f"layout_every must be a positive int of episodes, got {layout_every!r}")
        self._mazes = None if layouts is None else MazeSource(layouts, max_pedestrians, max_wall_boxes)
        if self._mazes is not None:
            layout = self._mazes.first
        self._layout_every, self._episodes_on_layout = int(layout_every), -1
        self._world = World(layout, gait, body=body, wall_pool=0 if self._mazes is None else self._mazes.max_wall_boxes,
                            pedestrians=None if self._mazes is None else self._mazes.max_pedestrians,
                            handler=handler)
        self._routes = self._world.routes if self._mazes is None else \
            BatchedRoutes(layout, 1, len(self._world.pedestrians))
        self._body = self._world.body
        self._layout = layout
        self._gait = self._world.gait
        self._events_cfg = events or EventConfig()
        self._lidar_cfg = lidar or LidarConfig()
        self._reward_fn = reward or ThesisReward()
        self._crowd = crowd or CrowdConfig()
        self._hint = hint or RouteHintConfig()
        self._steps_per_macro = self._body.steps_per_macro
        self.set_timesteps(control_timestep=self._gait.macro_duration, physics_timestep=self._body.timestep)
        self._index: WorldIndex | None = None
        self._start_yaw = start_heading(layout)
        self._start_geodesic = float(layout.geodesic_distance(layout.start_xy))
        self._contacts = np.zeros((self._steps_per_macro, 0))
        self._ped_targets = np.zeros((1, self._routes.count), dtype=np.int64)
        self._ped_speeds = np.zeros((1, self._routes.count))
        self._previous = np.array([int(Macro.WAIT)])
        self._noise = np.zeros((self._events_cfg.time_limit if self._body.noisy else 1, 3))
        self._controls = np.zeros((self._steps_per_macro, 0))
        self._handler_cfg = self._world.handler_cfg
        if self._handler_cfg.handler_shield:
            raise ValueError("'handler_shield' runs in the batched simulator (BatchedSimulator, the TorchRL env), "
                             "not in the dm_control task")
        self._follower = HandlerFollower(self._handler_cfg, 1, self._gait.macro_duration) if self._handler_cfg.on \
            else None
        self._handler_counts = self._handler_gaps = np.zeros((self._steps_per_macro, 0))
        self._build_observables(camera, camera_size)

    # ------------------------------------------------------------------ composition
    @property
    def root_entity(self):
        return self._world.arena

    @property
    def world(self) -> World:
        return self._world

    @property
    def layout(self) -> Layout:
        """This episode's layout (with ``layouts``, the maze drawn for it)."""
        return self._layout

    @property
    def event_config(self) -> EventConfig:
        return self._events_cfg

    @property
    def lidar_config(self) -> LidarConfig:
        return self._lidar_cfg

    @property
    def body(self):
        """The walker's driver (:mod:`guidedog.envs.bodies`)."""
        return self._body

    def action_spec(self, physics):
        return specs.DiscreteArray(self._gait.num_macros, name="macro")

    def _build_observables(self, camera: bool, camera_size: tuple[int, int]):
        n = self._steps_per_macro
        self._obs_keys = {
            "lidar": (self._lidar_cfg.num_beams,), "gps": (2,), "heading": (2,), "gyro": (3,),
            "accelerometer": (3,), "upright": (1,), "velocity": (3,), "goal_vector": (2,), "route_hint": (2,),
            "touch": (4,),
            **{key: (1,) for key in EVENT_KEYS},
            **({key: (size,) for key, size in HANDLER_SHAPES.items()} if self._follower is not None else {}),
        }
        self._obs = {key: np.zeros(shape) for key, shape in self._obs_keys.items()}  # specs before a reset
        self._task_observables = {}
        for key in self._obs_keys:
            obs = observable.Generic(lambda physics, k=key: self._obs[k].copy(), update_interval=n)
            obs.enabled = True
            self._task_observables[key] = obs
        cam = observable.MJCFCamera(self._world.robot.egocentric_camera, height=camera_size[0],
                                    width=camera_size[1], update_interval=n)
        cam.enabled = bool(camera)
        self._task_observables["egocentric_camera"] = cam

    @property
    def task_observables(self):
        return self._task_observables

    # ------------------------------------------------------------------ episode
    def initialize_episode(self, physics, random_state):
        idx = self._ensure_index(physics)
        data = physics.data.ptr
        self._steps = 0
        if self._mazes is not None:  # first: the maze's own routes make the draws below
            self._switch_maze(physics, random_state)
            positions, targets, speeds = (v[None] for v in self._routes.sample_world(0, random_state))
            positions, self._ped_targets, self._ped_speeds = positions, targets, speeds
        else:
            positions, self._ped_targets, self._ped_speeds = self._routes.sample(random_state)
        self._set_robot_pose(physics, self._layout.start_xy, yaw_quat(self._start_yaw))
        if self._routes.count:
            data.qpos[idx.ped_qpos] = positions[0]
            data.qvel[idx.ped_qvel] = 0.0
            data.ctrl[idx.ped_ctrl] = 0.0
        if self._body.noisy:
            self._noise = random_state.standard_normal(self._noise.shape)
        self._place_handler(physics)
        self._previous[:] = Macro.WAIT
        self._settle(physics)
        self._reset_follower(physics)
        self._compute_observation(physics.model.ptr, data, collided=np.zeros(1, bool))

    def _switch_maze(self, physics, random_state):
        """This episode's maze (a new one every ``layout_every`` episodes) switched on in the model: composer
        recompiles the physics at every reset, so the fields are set every episode."""
        if not 0 <= self._episodes_on_layout < self._layout_every:
            self._layout, self._episodes_on_layout = self._mazes.draw(random_state), 0
            self._start_yaw = start_heading(self._layout)
            self._start_geodesic = float(self._layout.geodesic_distance(self._layout.start_xy))
        self._episodes_on_layout += 1
        model = physics.model.ptr
        self._world.switch(model, self._layout, self._index)
        self._routes.set_world(0, self._layout)
        for site, xy in zip(self._index.marker_sites, (self._layout.goal_xy, self._layout.start_xy)):
            model.site_pos[site, :2] = xy

    def place_robot(self, physics, xy, yaw: float | None = None, quat=None, settle: bool = False):
        """Put the robot at ``xy`` (standing height, zero velocity) facing ``yaw`` or with orientation ``quat``.

        ``settle=True`` then plays wait macros so it stands; the observation and events are refreshed.
        """
        self._ensure_index(physics)
        quat = yaw_quat(self._start_yaw if yaw is None else yaw) if quat is None else np.asarray(quat, float)
        self._set_robot_pose(physics, xy, quat)
        self._place_handler(physics)
        if settle:
            self._settle(physics)
        self._reset_follower(physics)
        self._compute_observation(physics.model.ptr, physics.data.ptr, collided=np.zeros(1, bool))

    def _ensure_index(self, physics) -> WorldIndex:
        if self._index is None:
            self._index = WorldIndex.from_world(self._world, physics.model.ptr)
        return self._index

    def _set_robot_pose(self, physics, xy, quat):
        idx, data = self._index, physics.data.ptr
        quat = np.asarray(quat, float)
        quat = quat / np.linalg.norm(quat)
        if self._body.free_joint:
            data.qpos[idx.robot_qpos] = np.concatenate([np.asarray(xy, float), [self._world.robot.standing_height],
                                                        quat])
        else:
            data.qpos[idx.robot_qpos] = self._body.standing_qpos(xy, float(heading_from_quat(quat)),
                                                                 self._world.robot.standing_height)
        data.qvel[idx.robot_qvel] = 0.0

    def _place_handler(self, physics):
        """The handler on its side of the dog where it fits (:func:`~guidedog.envs.handler.place_handler`), still."""
        if self._follower is None:
            return
        idx, data = self._index, physics.data.ptr
        xy, quat = self._body.pose(data.qpos[idx.robot_qpos][None])
        active = np.arange(self._routes.count) < len(self._layout.pedestrians)
        walls = self._layout.walls
        data.qpos[idx.handler.qpos] = place_handler(
            xy[0], float(heading_from_quat(quat)[0]), self._handler_cfg,
            lambda points: wall_distance(points, walls, self._layout.size, self._layout.cell_size),
            data.qpos[idx.ped_qpos][active],
            PEDESTRIAN_RADIUS)
        data.qvel[idx.handler.qvel] = 0.0
        data.ctrl[idx.handler.ctrl] = 0.0

    def _reset_follower(self, physics):
        if self._follower is not None:
            idx, data = self._index, physics.data.ptr
            self._follower.reset(np.zeros(1, np.int64), data.qpos[idx.robot_qpos][None, :2],
                                 data.qpos[idx.handler.qpos][None])

    def _settle(self, physics):
        """Wait macros outside composer's substep loop, so the first decision starts from a settled stance."""
        idx, model, data = self._index, physics.model.ptr, physics.data.ptr
        wait = self._body.wait_controls()
        for _ in range(SETTLE_MACROS):
            for k in range(self._steps_per_macro):
                data.ctrl[idx.robot_ctrl] = wait[k]
                mujoco.mj_step(model, data)

    def _pedestrian_commands(self, data):
        idx = self._index
        if not self._routes.count:
            return
        pos = data.qpos[idx.ped_qpos][None]
        robot_xy = data.qpos[idx.robot_qpos][None, :2]
        agents = {} if idx.handler is None else {  # they give way to the handler too
            "agents": data.qpos[idx.handler.qpos][None, None],
            "agent_radius": np.array([AGENT_RADIUS, self._handler_cfg.handler_radius])}
        vel, self._ped_targets = self._routes.commands(pos, self._ped_targets, self._ped_speeds,
                                                       self._gait.macro_duration, robot_xy, crowd=self._crowd,
                                                       **agents)
        data.ctrl[idx.ped_ctrl] = vel[0]

    def before_step(self, physics, action, random_state):
        action = int(np.asarray(action).reshape(()))
        if not 0 <= action < self._gait.num_macros:
            raise ValueError(f"action must be a macro index in [0, {self._gait.num_macros}), got {action}")
        self._action = action
        self._substep = 0
        self._contacts = np.zeros((self._steps_per_macro, len(self._index.contact_rows)))
        data, idx = physics.data.ptr, self._index
        noise = self._noise[min(self._steps, len(self._noise) - 1)][None]
        controls, velocity = self._body.macro(np.array([action]), data.qpos[idx.robot_qpos][None], self._previous,
                                              noise, self._events["collision"])
        self._controls = controls[0]
        if velocity is not None:
            data.qvel[idx.robot_qvel] = velocity[0]
        self._previous[:] = action
        if self._follower is not None:
            xy, quat = self._body.pose(data.qpos[idx.robot_qpos][None])
            data.ctrl[idx.handler.ctrl] = self._follower.commands(xy, heading_from_quat(quat),
                                                                  data.qpos[idx.handler.qpos][None])[0]
            self._handler_counts = np.zeros((self._steps_per_macro, len(idx.handler.contact_rows)))
            self._handler_gaps = np.zeros((self._steps_per_macro, len(idx.handler.gap_rows)))
        self._pedestrian_commands(data)

    def before_substep(self, physics, action, random_state):
        physics.data.ptr.ctrl[self._index.robot_ctrl] = self._controls[self._substep]

    def after_substep(self, physics, random_state):
        idx = self._index
        sd = physics.data.ptr.sensordata
        self._contacts[self._substep] = sd[idx.contact_rows]
        if idx.handler is not None:
            self._handler_counts[self._substep] = sd[idx.handler.contact_rows]
            self._handler_gaps[self._substep] = sd[idx.handler.gap_rows]
        self._substep += 1

    def after_step(self, physics, random_state):
        self._steps += 1
        collided = obstacle_contact(self._contacts[None])
        self._compute_observation(physics.model.ptr, physics.data.ptr, collided, self._handler_counts[None],
                                  self._handler_gaps[None])

    def _compute_observation(self, model, data, collided, handler_counts=None, handler_gaps=None):
        """Observation and events from the state at the end of a macro (shared maths, batch of one)."""
        idx = self._index
        mujoco.mj_forward(model, data)
        xy, quat = self._body.pose(data.qpos[idx.robot_qpos][None])
        xy = xy.copy()
        heading = heading_from_quat(quat)
        upright = upright_from_quat(quat)
        events = detect_events(xy, upright, collided, np.array([self._steps]), self._layout.goal_xy,
                               self._events_cfg)
        self._events = events
        origin = data.xpos[idx.torso_body]
        sd = data.sensordata
        robot = self._world.robot
        self._obs = {
            "lidar": cast_lidar(model, data, origin, float(heading[0]), self._lidar_cfg),
            "gps": xy[0].copy(),
            "heading": np.array([np.cos(heading[0]), np.sin(heading[0])]),
            "gyro": sd[idx.sensor[robot.gyro.full_identifier]].copy(),
            "accelerometer": sd[idx.sensor[robot.accelerometer.full_identifier]].copy(),
            "upright": upright.copy(),
            "velocity": sd[idx.sensor[robot.velocimeter.full_identifier]].copy(),
            "goal_vector": egocentric(np.asarray(self._layout.goal_xy)[None] - xy, heading)[0],
            "route_hint": self._layout.route_hint(xy, heading, self._hint.route_hint_lookahead)[0],
            "touch": np.concatenate([sd[idx.sensor[s.full_identifier]] for s in robot.touch_sensors]),
            **{k: events[k].astype(float) for k in EVENT_KEYS},
        }
        if self._follower is not None:
            self._obs.update(self._handler_values(data, xy, heading, events, handler_counts, handler_gaps))
        self._reward = float(self._reward_fn(events, self._layout.geodesic_distance(xy), self._start_geodesic)[0])

    def _handler_values(self, data, xy, heading, events, counts, gaps) -> dict[str, np.ndarray]:
        """The handler's keys (:func:`~guidedog.envs.handler.handler_observation`), batch of one, floats."""
        h = self._index.handler
        sd = data.sensordata
        if counts is None:  # a reset: no contacts yet, the gaps as they stand
            counts, gaps = np.zeros((1, 1, len(h.contact_rows))), sd[h.gap_rows][None, None]
        handler_xy = data.qpos[h.qpos][None].copy()
        values = handler_observation(
            self._follower, np.zeros(1, np.int64), xy, heading, handler_xy, data.qvel[h.qvel][None].copy(), counts,
            gaps, sd[h.harness_row][None],
            wall_distance(handler_xy, self._layout.walls, self._layout.size, self._layout.cell_size),
            np.asarray(self._layout.goal_xy)[None], events["diverged"])
        return {k: v[0].astype(float) for k, v in values.items()}

    # ------------------------------------------------------------------ outcome
    @property
    def events(self) -> dict[str, np.ndarray]:
        """This macro-step's events (batch of one): collision, fell, reached_goal, timed_out, ..."""
        return self._events

    def get_reward(self, physics):
        return self._reward

    def should_terminate_episode(self, physics):
        return bool(self._events["terminated"][0] or self._events["truncated"][0])

    def get_discount(self, physics):
        return 0.0 if self._events["terminated"][0] else 1.0


_OPTION_GROUPS = {"gait": GaitConfig, "events": EventConfig, "lidar": LidarConfig, "reward": ThesisReward,
                  "crowd": CrowdConfig, "hint": RouteHintConfig, "handler": HandlerConfig}
# world option name -> (config class, field); the thesis reward's fields carry a prefix (thesis_collision, ...)
_TASK_OPTIONS = {(WORLD_OPTION_PREFIX if cls is ThesisReward else "") + f.name: (cls, f.name)
                 for cls in _OPTION_GROUPS.values() for f in dataclasses.fields(cls)}


def split_options(options: Mapping) -> dict:
    """Route flat keyword options (``time_limit=300, num_beams=64, thesis_goal=50``) to the config dataclasses.

    Raises ``TypeError`` naming an unknown option (nothing is silently ignored).
    """
    grouped: dict[type, dict] = {}
    extra = {}
    for key, value in options.items():
        if key in ("camera", "camera_size"):
            extra[key] = value
        elif key in _TASK_OPTIONS:
            cls, name = _TASK_OPTIONS[key]
            grouped.setdefault(cls, {})[name] = value
        else:
            known = sorted([*_TASK_OPTIONS, "camera", "camera_size"])
            raise TypeError(f"unknown world option {key!r}; known options: {', '.join(known)}")
    return {group: cls(**grouped.get(cls, {})) for group, cls in _OPTION_GROUPS.items()} | extra


def load(layout: str | Layout = "simple", seed: int | None = 0, body: str = "quadruped",
         layouts: Sequence[str | Layout] | Iterator[Layout] | None = None, layout_every: int = 1,
         max_pedestrians: int | None = None, max_wall_boxes: int | None = None, **options) -> composer.Environment:
    """The guide-dog world as a ``dm_env.Environment`` (a composer environment).

    ``layout``: a built-in name, a path, map text or a :class:`Layout`. ``seed`` fixes the pedestrians' speeds
    and phases. ``options`` are fields of :class:`GaitConfig`, :class:`EventConfig`, :class:`LidarConfig`,
    :class:`CrowdConfig` and :class:`ThesisReward` (its fields prefixed ``thesis_``), e.g. ``time_limit=300``,
    ``num_beams=64``, ``thesis_goal=50``, plus ``camera=True`` for the egocentric camera observation, and the
    handler's (:class:`~guidedog.envs.handler.HandlerConfig`: ``handler=True``, ``handler_length=0.7``, ...).
    ``body``: "quadruped" (default) or "fast" (:mod:`guidedog.envs.bodies`). ``layouts``, ``layout_every``,
    ``max_pedestrians``, ``max_wall_boxes``: a new maze every ``layout_every`` episodes from a list (drawn with
    the seeded random state) or an iterator, wall pool and pedestrian pool switched in this one model
    (:class:`Navigate`); with the same seed and actions it runs as
    ``BatchedSimulator(layouts=..., num_envs=1, seed=seed)``.
    """
    task = Navigate(resolve_layout(layout), body=body, layouts=layouts, layout_every=layout_every,
                    max_pedestrians=max_pedestrians, max_wall_boxes=max_wall_boxes, **split_options(options))
    return composer.Environment(task, random_state=seed, legacy_step=False, strip_singleton_obs_buffer_dim=True,
                                raise_exception_on_physics_error=False)
