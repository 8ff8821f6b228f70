"""The composed world: maze arena + quadruped + pedestrians + the contact sensors that detect collisions.

Built once with dm_control's mjcf/composer. The dm_control task steps it through composer; the batched TorchRL
env compiles the same MJCF into one ``MjModel`` and steps many copies of it. :class:`WorldIndex` holds the
addresses (qpos slices, sensor rows, actuator ids) both need, read from the compiled model by name.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from guidedog.envs.arena import HIDDEN_GROUP, OBSTACLE_GROUP, MazeArena
from guidedog.envs.bodies import FastBodyDriver, QuadrupedBody, make_body
from guidedog.envs.gait import GaitConfig
from guidedog.envs.handler import GAP_CUTOFF, Handler, HandlerConfig
from guidedog.envs.layout import Layout, resolve_layout
from guidedog.envs.pedestrians import Pedestrian, PedestrianRoutes


class World:
    """Arena, robot and pedestrians for one layout, plus contact sensors robot-vs-walls and robot-vs-people.

    Collision sensing uses native ``<contact>`` sensors (the cheapest collision test): one counts the contacts
    of the robot's whole subtree with the walls body, one with the crowd body. Every robot geom counts, toes
    included: walking head-on into a wall, the toes are often the only geoms that touch it.
    """

    def __init__(self, layout: Layout, gait: GaitConfig | None = None, wall_pool: bool = False,
                 body: str | QuadrupedBody | FastBodyDriver = "quadruped", pedestrians: int | None = None,
                 handler: HandlerConfig | None = None):
        """``body``: "quadruped" (default), "fast", or a body object of :mod:`guidedog.envs.bodies`.
        ``pedestrians``: how many pedestrian bodies the world holds (default: the layout's pedestrians), a pool
        for worlds that switch layouts; those beyond a layout's own are parked by whoever switches them.
        ``handler``: with ``handler=True``, the handler (:mod:`guidedog.envs.handler`) joins the world, after
        everything else (so every other address in the model stays where it was); off, nothing of it is built."""
        self.layout = layout
        self.gait = gait or GaitConfig()
        self.wall_pool = wall_pool
        self.body = make_body(body, self.gait) if isinstance(body, str) else body
        self.arena = MazeArena(layout, timestep=self.body.timestep, wall_pool=wall_pool)
        self.robot = self.body.entity()
        if self.body.free_joint:
            self.arena.add_free_entity(self.robot)
        else:  # planar joints place it; implicit integration keeps its and the pedestrians' actuators stable
            self.arena.attach(self.robot)
            option = self.arena.mjcf_model.option
            option.integrator = "implicitfast"
            option.noslip_iterations = 0  # noslip serves the quadruped's feet; nothing here touches the floor
            self.arena.floor.contype = self.arena.floor.conaffinity = 0  # so the floor needs no collision tests
        self.routes = PedestrianRoutes(layout)
        slots = self.routes.count if pedestrians is None else pedestrians
        if not (isinstance(slots, int | np.integer) and slots >= self.routes.count):
            raise ValueError(f"pedestrians must be an int >= the {self.routes.count} pedestrians of layout "
                             f"{layout.name!r}, got {pedestrians!r}")
        self.pedestrians = [Pedestrian(name=f"ped{i}") for i in range(int(slots))]
        for ped in self.pedestrians:
            self.arena.attach(ped, attach_site=self.arena.crowd_site)
        sensors = self.arena.mjcf_model.sensor
        targets = {"walls": {"body2": self.arena.walls_body}, "crowd": {"subtree2": self.arena.crowd_body}}
        self.contact_sensors = [
            sensors.add("contact", name=f"robot_{label}", subtree1=self.robot.root_body, data="found", **target)
            for label, target in targets.items()
        ]
        self.handler_cfg = handler or HandlerConfig()
        self.handler = self._add_handler(targets) if self.handler_cfg.on else None

    def _add_handler(self, targets: dict) -> Handler:
        """The handler entity, the harness tendon (a dead-band spring: slack up to the harness length), no contacts
        between it and the dog, and its sensors: contacts with walls and with the crowd, the harness length, and
        the surface gap to each pedestrian body."""
        cfg, model = self.handler_cfg, self.arena.mjcf_model
        handler = Handler(radius=cfg.handler_radius, harness_height=self.robot.standing_height)
        self.arena.attach(handler)
        for body in [self.robot.root_body, *self.robot.root_body.find_all("body")]:
            model.contact.add("exclude", body1=body, body2=handler.root_body)
        harness = model.tendon.add("spatial", name="harness", stiffness=cfg.handler_stiffness,
                                   springlength=(0.0, cfg.handler_length), width=0.01, rgba=(0.9, 0.8, 0.1, 1))
        harness.add("site", site=self.robot.imu_site)
        harness.add("site", site=handler.harness_site)
        sensors = model.sensor
        self.handler_contact_sensors = [
            sensors.add("contact", name=f"handler_{label}", subtree1=handler.root_body, data="found", **target)
            for label, target in targets.items()
        ]
        self.harness_sensor = sensors.add("tendonpos", name="harness_length", tendon=harness)
        self.handler_gap_sensors = [sensors.add("distance", name=f"handler_gap_{i}", geom1=handler.geom,
                                                geom2=ped.geom, cutoff=GAP_CUTOFF)
                                    for i, ped in enumerate(self.pedestrians)]
        return handler

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self.arena.mjcf_model

    def compile(self) -> mujoco.MjModel:
        """The world as one compiled ``MjModel`` (for ``mujoco.batch`` / ``mujoco.rollout``); a pool world's is
        switched to its layout (the free cells' contacts and the unused pedestrians off)."""
        model = mjcf.Physics.from_mjcf_model(self.mjcf_model).model.ptr
        if self.wall_pool:
            self.switch(model, self.layout)
        return model

    def switch(self, model: mujoco.MjModel, layout: Layout, index: WorldIndex | None = None) -> None:
        """Switch a compiled pool world's own model fields to ``layout`` (its walls and its pedestrians)."""
        index = index or WorldIndex.from_world(self, model)
        fields = {f: getattr(model, f) for f in POOL_GEOM_FIELDS}
        switch_pool(fields, index, layout.walls, np.arange(len(self.pedestrians)) < len(layout.pedestrians))


@dataclass
class WorldIndex:
    """Where each quantity lives in a compiled world model, looked up by name."""

    robot_qpos: slice  # quadruped's free joint: x y z qw qx qy qz; fast body's planar joints: x y yaw
    robot_qvel: slice  # free joint: vx vy vz wx wy wz (world frame linear, local angular); planar: vx vy wz
    robot_ctrl: np.ndarray  # actuator ids of the robot's motors (the quadruped's 12, the fast body's 3)
    ped_qpos: np.ndarray  # (P, 2) qpos addresses of each pedestrian's x, y slide joints
    ped_qvel: np.ndarray  # (P, 2)
    ped_ctrl: np.ndarray  # (P, 2) actuator ids
    torso_body: int
    imu_site: int
    sensor: dict  # name -> slice into sensordata
    contact_rows: np.ndarray  # sensordata rows of the robot-vs-walls and robot-vs-crowd contact counts
    robot_bodies: np.ndarray  # body ids of the robot (excluded from its own LiDAR)
    wall_cells: np.ndarray | None = None  # (rows, cols) geom ids of a wall pool's per-cell boxes, else None
    ped_geoms: np.ndarray | None = None  # (P,) geom ids of the pedestrians' bodies
    marker_sites: np.ndarray | None = None  # site ids of the goal and start markers
    handler: HandlerIndex | None = None  # the handler's addresses (a world with the handler only)

    @classmethod
    def from_world(cls, world: World, model: mujoco.MjModel) -> WorldIndex:
        physics_names = _FullNames(world)
        joints = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in physics_names.robot_joints]
        qadr, dadr = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
        nq, nv = (7, 6) if len(joints) == 1 else (len(joints), len(joints))  # a free joint, or 1-dof joints
        if len(joints) > 1 and not (np.all(np.diff(qadr) == 1) and np.all(np.diff(dadr) == 1)):
            raise ValueError("the robot's joints must be consecutive in qpos")
        robot_qpos = slice(qadr[0], qadr[0] + nq)
        robot_qvel = slice(dadr[0], dadr[0] + nv)
        robot_ctrl = np.array([_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in physics_names.robot_actuators])
        joint, actuator = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR
        ped_j = np.array([[_id(model, joint, n) for n in pair] for pair in physics_names.ped_joints],
                         dtype=np.int64).reshape(-1, 2)
        ped_a = np.array([[_id(model, actuator, n) for n in pair] for pair in physics_names.ped_act],
                         dtype=np.int64).reshape(-1, 2)
        sensor = {}
        for i in range(model.nsensor):
            adr, dim = model.sensor_adr[i], model.sensor_dim[i]
            sensor[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i)] = slice(adr, adr + dim)
        contact_rows = np.array([sensor[n].start for n in physics_names.contact_sensors])
        torso = _id(model, mujoco.mjtObj.mjOBJ_BODY, physics_names.torso)
        robot_bodies = np.array([b for b in range(model.nbody) if _is_descendant(model, b, torso)])
        wall_cells = None
        if world.wall_pool:
            walls = world.arena.walls_body
            rows, cols = world.layout.shape
            wall_cells = np.array([[_id(model, mujoco.mjtObj.mjOBJ_GEOM, walls.find("geom", f"wall_{r}_{c}")
                                        .full_identifier) for c in range(cols)] for r in range(rows)])
        return cls(
            robot_qpos=robot_qpos,
            robot_qvel=robot_qvel,
            robot_ctrl=robot_ctrl,
            ped_qpos=model.jnt_qposadr[ped_j] if ped_j.size else np.zeros((0, 2), np.int64),
            ped_qvel=model.jnt_dofadr[ped_j] if ped_j.size else np.zeros((0, 2), np.int64),
            ped_ctrl=ped_a,
            torso_body=torso,
            imu_site=_id(model, mujoco.mjtObj.mjOBJ_SITE, physics_names.imu_site),
            sensor=sensor,
            contact_rows=contact_rows,
            robot_bodies=robot_bodies,
            wall_cells=wall_cells,
            ped_geoms=np.array([_id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in physics_names.ped_geoms],
                               dtype=np.int64),
            marker_sites=np.array([_id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in ("goal", "start")]),
            handler=HandlerIndex.from_world(world, model, sensor) if world.handler is not None else None,
        )


@dataclass
class HandlerIndex:
    """Where the handler lives in a compiled world model."""

    qpos: np.ndarray  # (2,) qpos addresses of its x, y slide joints
    qvel: np.ndarray  # (2,)
    ctrl: np.ndarray  # (2,) actuator ids
    contact_rows: np.ndarray  # sensordata rows of its contact counts with the walls and the crowd
    harness_row: int  # sensordata row of the harness tendon's length
    gap_rows: np.ndarray  # (P,) sensordata rows of its surface gap to each pedestrian body

    @classmethod
    def from_world(cls, world: World, model: mujoco.MjModel, sensor: dict) -> HandlerIndex:
        handler = world.handler
        joints = np.array([_id(model, mujoco.mjtObj.mjOBJ_JOINT, j.full_identifier) for j in handler.joints])
        return cls(
            qpos=model.jnt_qposadr[joints], qvel=model.jnt_dofadr[joints],
            ctrl=np.array([_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a.full_identifier) for a in handler.actuators]),
            contact_rows=np.array([sensor[s.full_identifier].start for s in world.handler_contact_sensors]),
            harness_row=sensor[world.harness_sensor.full_identifier].start,
            gap_rows=np.array([sensor[s.full_identifier].start for s in world.handler_gap_sensors], dtype=np.int64),
        )


class _FullNames:
    """Fully-qualified (attachment-prefixed) names of the elements the index needs."""

    def __init__(self, world: World):
        robot = world.robot
        if world.body.free_joint:
            frame = world.arena.mjcf_model.find("attachment_frame", robot.mjcf_model.model)
            self.robot_joints = [frame.freejoint.full_identifier]
        else:
            self.robot_joints = [j.full_identifier for j in robot.joints]
        self.robot_actuators = [a.full_identifier for a in robot.actuators]
        self.torso = robot.root_body.full_identifier
        self.imu_site = robot.imu_site.full_identifier
        self.ped_joints = [[j.full_identifier for j in p.joints] for p in world.pedestrians]
        self.ped_act = [[a.full_identifier for a in p.actuators] for p in world.pedestrians]
        self.ped_geoms = [p.geom.full_identifier for p in world.pedestrians]
        self.contact_sensors = [s.full_identifier for s in world.contact_sensors]


class MazeSource:
    """Where a pool world's mazes come from: a list (each draw picks one with the drawing world's random stream)
    or an iterator such as ``guidedog.envs.mazes.stream()`` (each draw takes the next), and how many pedestrian
    bodies the pool holds: ``max_pedestrians``, default the most any layout of a list has, or for an iterator
    as many as its first maze has (a stream of mazes with k pedestrians each needs no more). A maze with more
    pedestrians than the pool, or on another grid, is a one-line error naming it."""

    def __init__(self, layouts: Sequence[str | Layout] | Iterator[Layout], max_pedestrians: int | None = None):
        if max_pedestrians is not None and not (isinstance(max_pedestrians, int | np.integer)
                                                and max_pedestrians >= 0):
            raise ValueError(f"max_pedestrians must be an int >= 0, got {max_pedestrians!r}")
        self.layouts: list[Layout] | None = None
        self.stream: Iterator[Layout] | None = None
        if isinstance(layouts, Iterator):
            self.stream = layouts
            drawn = [resolve_layout(next(layouts))]
        elif isinstance(layouts, str | Layout) or not isinstance(layouts, Sequence):
            raise ValueError(f"layouts must be a list of layouts or an iterator of them, got {type(layouts).__name__}")
        else:
            self.layouts = drawn = [resolve_layout(x) for x in layouts]
            if not drawn:
                raise ValueError("layouts is empty: give at least one layout")
        self.first = drawn[0]
        most = max(len(m.pedestrians) for m in drawn)
        self.max_pedestrians = most if max_pedestrians is None else int(max_pedestrians)
        for maze in drawn:
            self.checked(maze)

    def checked(self, maze: str | Layout) -> Layout:
        maze = resolve_layout(maze)
        first = self.first
        if maze.shape != first.shape or maze.cell_size != first.cell_size:
            raise ValueError(f"layouts must share one grid: {maze.name!r} is {maze.shape} of {maze.cell_size} m "
                             f"cells, {first.name!r} {first.shape} of {first.cell_size}")
        if len(maze.pedestrians) > self.max_pedestrians:
            raise ValueError(f"maze {maze.name!r} has {len(maze.pedestrians)} pedestrians, more than the pool of "
                             f"{self.max_pedestrians} pedestrian bodies: raise max_pedestrians")
        return maze

    def draw(self, rng: np.random.RandomState) -> Layout:
        """The next maze: the iterator's next (checked), or one of the list picked with ``rng``."""
        if self.stream is not None:
            return self.checked(next(self.stream))
        return self.layouts[rng.randint(len(self.layouts))]


POOL_GEOM_FIELDS = ("geom_contype", "geom_conaffinity", "geom_group", "geom_rgba")


def switch_pool(fields: dict[str, np.ndarray], index: WorldIndex, walls: np.ndarray, active: np.ndarray) -> None:
    """Set one simulation of a pool world to a maze: ``fields`` are its writable ``POOL_GEOM_FIELDS`` (a row of
    ``Batch.expand``'s, or a model's own), ``walls`` (R, C) the wall cells switched on, ``active`` (K,) the
    pedestrian bodies in use. Off (free cells, parked pedestrians): no contacts, a group the LiDAR does not see,
    transparent. Nothing moves or resizes, so MuJoCo's bounding volumes stay valid."""
    for ids, on in ((index.wall_cells, np.asarray(walls, dtype=bool)), (index.ped_geoms, np.asarray(active, bool))):
        fields["geom_contype"][ids] = on
        fields["geom_conaffinity"][ids] = on
        fields["geom_group"][ids] = np.where(on, OBSTACLE_GROUP, HIDDEN_GROUP)
        fields["geom_rgba"][ids, 3] = on


def _id(model: mujoco.MjModel, kind, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise KeyError(f"{name!r} not found in the compiled world model")
    return i


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = model.body_parentid[body]
    return False


LIDAR_GEOMGROUP = np.array([i == OBSTACLE_GROUP for i in range(6)], dtype=np.uint8)
