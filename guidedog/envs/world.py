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

from guidedog.envs.arena import HIDDEN_GROUP, OBSTACLE_GROUP, WALL_HEIGHT, MazeArena, box_geometry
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

    def __init__(self, layout: Layout, gait: GaitConfig | None = None, wall_pool: int = 0,
                 body: str | QuadrupedBody | FastBodyDriver = "quadruped", pedestrians: int | None = None,
                 handler: HandlerConfig | None = None):
        """``wall_pool``: 0 (the layout's own merged wall boxes), or a pool of that many boxes for worlds that
        switch layouts (:class:`~guidedog.envs.arena.MazeArena`).
        ``body``: "quadruped" (default), "fast", or a body object of :mod:`guidedog.envs.bodies`.
        ``pedestrians``: how many pedestrian bodies the world holds (default: the layout's pedestrians), a pool
        for worlds that switch layouts; those beyond a layout's own are parked by whoever switches them.
        ``handler``: with ``handler=True``, the handler (:mod:`guidedog.envs.handler`) joins the world, after
        everything else (so every other address in the model stays where it was); off, nothing of it is built."""
        self.layout = layout
        self.gait = gait or GaitConfig()
        self.wall_pool = int(wall_pool)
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
        bodies = {"walls": {"body2": self.arena.walls_body}, "crowd": {"subtree2": self.arena.crowd_body}}
        targets = {kind: bodies[kind] for kind in CONTACT_KINDS}  # the sensors in CONTACT_KINDS's order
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
        switch_pool(fields, index, layout, np.arange(len(self.pedestrians)) < len(layout.pedestrians))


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
    wall_boxes: np.ndarray | None = None  # (K,) geom ids of a wall pool's boxes, else None
    wall_tree: WallTree | None = None  # the bounding-volume tree of a wall pool's body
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
        wall_boxes = wall_tree = None
        if world.wall_pool:
            walls = world.arena.walls_body
            wall_boxes = np.array([_id(model, mujoco.mjtObj.mjOBJ_GEOM, walls.find("geom", f"wall_{k}").full_identifier)
                                   for k in range(world.wall_pool)])
            wall_tree = WallTree.from_model(model, _id(model, mujoco.mjtObj.mjOBJ_BODY, walls.full_identifier))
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
            wall_boxes=wall_boxes,
            wall_tree=wall_tree,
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
    as many as its first maze has (a stream of mazes with k pedestrians each needs no more), and how many wall
    boxes: ``max_wall_boxes``, default the most merged boxes any layout of a list needs, or for an iterator
    ``STREAM_WALL_BOXES``. A maze with more pedestrians or boxes than the pool, or on another grid, is a
    one-line error naming it."""

    def __init__(self, layouts: Sequence[str | Layout] | Iterator[Layout], max_pedestrians: int | None = None,
                 max_wall_boxes: int | None = None):
        for key, value, least in (("max_pedestrians", max_pedestrians, 0), ("max_wall_boxes", max_wall_boxes, 1)):
            if value is not None and not (isinstance(value, int | np.integer) and value >= least):
                raise ValueError(f"{key} must be an int >= {least}, got {value!r}")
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
        most = max(len(m.wall_boxes) for m in drawn)
        if max_wall_boxes is None:
            max_wall_boxes = most if self.stream is None else max(most, STREAM_WALL_BOXES)
        self.max_wall_boxes = int(max_wall_boxes)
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
        boxes = len(maze.wall_boxes)
        if boxes > self.max_wall_boxes:
            raise ValueError(f"maze {maze.name!r} needs {boxes} wall boxes, more than the pool of "
                             f"{self.max_wall_boxes}: raise max_wall_boxes")
        return maze

    def draw(self, rng: np.random.RandomState) -> Layout:
        """The next maze: the iterator's next (checked), or one of the list picked with ``rng``."""
        if self.stream is not None:
            return self.checked(next(self.stream))
        return self.layouts[rng.randint(len(self.layouts))]


CONTACT_KINDS = ("walls", "crowd")  # what the robot's (and the handler's) contact sensors watch, in their order
POOL_GEOM_FIELDS = ("geom_contype", "geom_conaffinity", "geom_group", "geom_rgba", "geom_pos", "geom_size",
                    "geom_aabb", "geom_rbound", "bvh_aabb")
PARKED_BOX = ((0.0, 0.0, -5.0), (0.01, 0.01, 0.01))  # an unused pool box: small, 5 m under the floor
STREAM_WALL_BOXES = 32  # a stream's wall pool: a third more than the most (24) 500 default stream mazes need


@dataclass
class WallTree:
    """The bounding-volume tree MuJoCo compiled for a wall pool's body, to refit when its boxes move: its leaves
    (node and geom ids), its inner nodes level by level from the deepest up (each level's nodes and their
    children), and the body's inertial frame, in which MuJoCo keeps a body's bounding volumes."""

    leaves: np.ndarray  # (L,) leaf node ids
    leaf_geoms: np.ndarray  # (L,) the geom id of each leaf
    levels: list[tuple[np.ndarray, np.ndarray]]  # per depth, deepest first: inner node ids (m,), children (m, 2)
    rotation: np.ndarray  # (3, 3) the inertial frame's axes in the body frame (columns)
    offset: np.ndarray  # (3,) the inertial frame's origin in the body frame
    root: int  # the root node id
    kids: dict[int, tuple[int, int]]  # inner node -> its two children
    size: dict[int, int]  # node -> how many leaves lie under it

    @classmethod
    def from_model(cls, model: mujoco.MjModel, body: int) -> WallTree:
        first, count = model.body_bvhadr[body], model.body_bvhnum[body]
        nodes = np.arange(first, first + count)
        geoms = model.bvh_nodeid[nodes]
        children = model.bvh_child[nodes] + first  # MuJoCo counts children from the body's first node
        inner, depth = geoms < 0, model.bvh_depth[nodes]
        levels = [(nodes[inner & (depth == d)], children[inner & (depth == d)])
                  for d in sorted(set(depth[inner].tolist()), reverse=True)]
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.body_iquat[body])
        kids = {int(n): (int(a), int(b)) for n, (a, b) in zip(nodes[inner], children[inner])}
        size = dict.fromkeys(nodes[~inner].tolist(), 1)  # leaves under each node, counted from the deepest level up
        for level_nodes, level_children in levels:
            for n, (a, b) in zip(level_nodes, level_children):
                size[int(n)] = size[int(a)] + size[int(b)]
        return cls(nodes[~inner], geoms[~inner], levels, rotation.reshape(3, 3), model.body_ipos[body].copy(),
                   int(first), kids, size)

    def assign(self, centres: np.ndarray) -> dict[int, int]:
        """Which box (an index into ``centres`` (n, 2), or -1 for none) each leaf geom holds: split at every node
        along the boxes' wider extent, the left subtree taking as many as it has leaves. So each subtree holds
        boxes near each other, and the leaves left over fill whole subtrees at the right, which a caller parks
        far from the maze: the compiled tree culls them at their top and culls the maze as tightly as its
        shape allows, whatever the pool's size."""
        out: dict[int, int] = {}

        leaf_of = dict(zip(self.leaves.tolist(), self.leaf_geoms.tolist()))

        def place(node: int, members: np.ndarray) -> None:
            if node in leaf_of:
                out[leaf_of[node]] = int(members[0]) if len(members) else -1
                return
            left, right = self.kids[node]
            if len(members) > 1:
                pts = centres[members]
                axis = int(np.argmax(pts.max(axis=0) - pts.min(axis=0)))
                members = members[np.argsort(pts[:, axis], kind="stable")]
            k = min(len(members), self.size[left])
            place(left, members[:k]), place(right, members[k:])

        place(self.root, np.arange(len(centres)))
        return out

    def refit(self, bvh_aabb: np.ndarray, geom_pos: np.ndarray, geom_size: np.ndarray) -> None:
        """Set every node's (centre, half-size) box in ``bvh_aabb`` to bound its axis-aligned box geoms."""
        bvh_aabb[self.leaves, :3] = (geom_pos[self.leaf_geoms] - self.offset) @ self.rotation
        bvh_aabb[self.leaves, 3:] = geom_size[self.leaf_geoms] @ np.abs(self.rotation)
        for nodes, children in self.levels:
            box = bvh_aabb[children]  # (m, 2, 6)
            lo = (box[..., :3] - box[..., 3:]).min(axis=1)
            hi = (box[..., :3] + box[..., 3:]).max(axis=1)
            bvh_aabb[nodes, :3], bvh_aabb[nodes, 3:] = (lo + hi) / 2, (hi - lo) / 2


def switch_pool(fields: dict[str, np.ndarray], index: WorldIndex, layout: Layout, active: np.ndarray) -> None:
    """Set one simulation of a pool world to a maze: ``fields`` are its writable ``POOL_GEOM_FIELDS`` (a row of
    ``Batch.expand``'s, or a model's own), ``layout`` the maze whose merged wall boxes (:attr:`Layout.wall_boxes`) the
    pool's boxes become (placed on the tree's leaves by :meth:`WallTree.assign`), ``active`` (P,) the pedestrian
    bodies in use. Off (the pool's other boxes, parked pedestrians): no contacts, a group the LiDAR does not see,
    transparent; an unused box is also parked small under the floor (``PARKED_BOX``). The boxes' bounding
    volumes (their own and the body's tree) are refitted, so MuJoCo's collision culling and ray casts stay
    exact."""
    boxes = layout.wall_boxes
    ids = index.wall_boxes
    if len(boxes) > len(ids):
        raise ValueError(f"maze {layout.name!r} needs {len(boxes)} wall boxes, more than the pool's {len(ids)}: "
                         "raise max_wall_boxes")
    n, k = len(boxes), len(ids)
    geometry = box_geometry(layout, np.array(boxes).reshape(n, 4))
    holds = index.wall_tree.assign(geometry[:, :2])  # leaf geom -> box, or -1: subtrees stay compact
    host = np.array([holds[int(g)] for g in ids])
    used = host >= 0
    fill = geometry[np.maximum(host, 0)] if n else np.zeros((k, 4))
    pos, size = fields["geom_pos"], fields["geom_size"]
    half = WALL_HEIGHT / 2
    pos[ids] = np.where(used[:, None], np.column_stack([fill[:, :2], np.full(k, half)]), PARKED_BOX[0])
    size[ids] = np.where(used[:, None], np.column_stack([fill[:, 2:], np.full(k, half)]), PARKED_BOX[1])
    fields["geom_aabb"][ids, 3:] = size[ids]
    fields["geom_rbound"][ids] = np.linalg.norm(size[ids], axis=1)
    index.wall_tree.refit(fields["bvh_aabb"], pos, size)
    for geoms, on in ((ids, used), (index.ped_geoms, np.asarray(active, bool))):
        fields["geom_contype"][geoms] = on
        fields["geom_conaffinity"][geoms] = on
        fields["geom_group"][geoms] = np.where(on, OBSTACLE_GROUP, HIDDEN_GROUP)
        fields["geom_rgba"][geoms, 3] = on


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
