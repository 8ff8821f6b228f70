"""The guide dog: dm_control's suite quadruped, rescaled to Bioloid size.

The suite quadruped (107 kg, toes 1.6 m apart across the diagonal) is scaled uniformly by ``s`` with the
laws that keep its dynamics similar, so the same open-loop gait works at every size: lengths x s, explicit
masses x s^3 (densities unchanged, so geom masses follow), time x sqrt(s) (actuator filter, solref time
constants; the physics timestep is the caller's, see ``gait.GaitConfig``), solimp widths x s, actuator
gain and bias x s^4 (torque ~ m g L), joint damping x s^4.5, armature x s^5; gravity is unchanged.

Joint armature is the one exception. Armature models a motor's rotor inertia seen through its gearbox,
J_rotor x N^2. Similarity scaling keeps the big robot's rotor-to-link inertia ratio, but a Bioloid's joints
are hobby servos geared about 250:1 (AX-12A: 254:1), whose reflected rotor inertia is large next to their
small links: even a 1e-9 kg m^2 rotor reflects 6.5e-5 kg m^2 at 254:1 (MuJoCo Menagerie's Dynamixel-driven
ROBOTIS OP3 uses 0.045 kg m^2). So the armature is the similarity value (0.01 x s^5 = 9.8e-6 kg m^2 at
s = 0.25) times ``DEFAULT_ARMATURE_FACTOR`` = 6: 5.9e-5 kg m^2 per joint. It is what makes the default
5 ms timestep work: stiff position servos on near-massless links blow up at large steps. Measured at 5 ms
with the default gait: factors 1 (pure similarity, stable only up to 3 ms) and 2 fall; 3-5 pass 200 x 100
random macros but creep while standing (WAIT) after walking (3-4: 2.5-5 cm/s; 5: up to 0.9 cm/s, and
3 cm/s with floor friction x 1.5); 6 is the smallest with margin (WAIT drift <= 0.3 cm/s after random
macro sequences, <= 0.7 cm/s at friction x 1.5, where the old 2.5 ms / factor 1 default had 0.55 and
2 cm/s); from 6.25 on it does not creep at all.

Measured at s = 0.25 (``benchmarks/gait.py``, 5 ms): 1.674 kg; toe-to-toe diagonal (outer edges of the
toe spheres) 0.456 m at the spawn pose (every joint at 0), 0.404 m standing in the gait's WAIT pose (0.388 m
with factor 1 at 2.5 ms) and at most 0.405 m while walking; torso half-sizes 0.075 x 0.0675 x 0.05 m. Small
enough to turn inside a 1 m corridor. At 5 ms, MuJoCo's default ``refsafe`` raises every contact time
constant to 2 x timestep = 10 ms, twice the scaled 5 ms, so contacts are softer: walking into a wall pushes
the robot 1.9 mm into it (0.3 mm at 2.5 ms with the same armature) and the shins touch it too.

Every robot geom is in geom group 2, so a ray cast whose ``geomgroup`` excludes group 2 (the LiDAR) does
not see the robot's own legs. Robot geoms carry a large ``solmix``: in a contact with any other geom (floor,
wall, pedestrian), the robot's scaled solref/solimp win over the other geom's unscaled defaults, which would
make the small robot's contacts too soft. Friction and condim still mix as usual (max of the two), so the
floor must have condim >= 3, as MuJoCo's default has.
"""

from __future__ import annotations

import functools
import math
import os

import dm_control
import mujoco
import numpy as np
from dm_control import composer, mjcf

LEGS = ("front_left", "front_right", "back_right", "back_left")
"""Leg order used by the actuators, toes and touch sensors (the suite's order)."""

ROBOT_GEOM_GROUP = 2
"""Geom group of every robot geom; exclude it from a LiDAR's ``geomgroup``."""

_SUITE_XML = os.path.join(os.path.dirname(dm_control.__file__), "suite", "quadruped.xml")
_KEEP_MATERIALS = ("self", "effector", "eye", "site")
_SOLMIX = 1000.0

DEFAULT_ARMATURE_FACTOR = 6.0
"""Multiplier on the similarity-scaled joint armature: the servos' reflected rotor inertia (module docstring)."""


def _scale_element(el, s: float) -> None:
    """Scale one element's attributes (explicit or default-class) by the similarity laws."""
    sq = math.sqrt(s)

    def mul(attr, factor, index=None):
        value = getattr(el, attr, None)
        if value is None:
            return
        value = np.array(value, dtype=float)
        if index is None:
            value = value * factor
        else:
            value[index] *= factor
        setattr(el, attr, value)

    tag = el.tag
    if tag in ("body", "camera", "light"):
        mul("pos", s)
    elif tag in ("geom", "site"):
        for attr in ("pos", "size", "fromto", "margin", "gap"):
            mul(attr, s)
        if tag == "geom":
            mul("mass", s**3)
            mul("solref", sq, 0)
            mul("solimp", s, 2)
    elif tag == "joint":
        mul("pos", s)
        mul("damping", s**4.5)
        mul("armature", s**5)
        mul("solreflimit", sq, 0)
        mul("solimplimit", s, 2)
    elif tag == "general":
        mul("gainprm", s**4)
        mul("biasprm", s**4)
        mul("dynprm", sq)
    elif tag == "equality":
        mul("solref", sq, 0)
        mul("solimp", s, 2)


def _walk(el):
    yield el
    for child in el.all_children():
        yield from _walk(child)


def quadruped_mjcf(scale: float = 0.25, armature_factor: float = DEFAULT_ARMATURE_FACTOR) -> mjcf.RootElement:
    """The suite quadruped scaled by ``scale``, as a standalone MJCF model named "dog" (no freejoint).

    Built from the suite's own XML so that every part (leg geometry, tendons, couplings, actuator
    classes) stays the suite's; only the world (floor, walls, ball, terrain, target, lights), the
    rangefinders and the suite's sensors are removed, and our sensors are added.

    ``armature_factor`` multiplies the similarity-scaled joint armature (0.01 x s^5); the default, 6,
    models geared servos and is what makes the default 5 ms timestep stable; 1 is pure similarity, stable
    only up to 3 ms (see the module docstring).
    """
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    if not armature_factor > 0:
        raise ValueError(f"armature_factor must be positive, got {armature_factor}")
    root = mjcf.from_path(_SUITE_XML)
    root.model = "dog"

    # World, visual and global options belong to the arena, not to the robot.
    for tag in ("option", "visual"):
        el = getattr(root, tag, None)
        if el is not None:
            el.remove()
    for el in list(root.asset.all_children()):
        if not (el.tag == "material" and el.name in _KEEP_MATERIALS):
            el.remove()
    torso = root.find("body", "torso")
    for el in list(root.worldbody.all_children()):
        if el is not torso:
            el.remove()
    torso.find("joint", "root").remove()
    torso.find("light", "light").remove()
    for el in list(torso.all_children()):
        if el.tag == "site" and (el.name.startswith("rf_") or el.name in ("workspace", "torso_touch")):
            el.remove()
    for el in list(root.sensor.all_children()):
        el.remove()
    for cls in ("rangefinder", "wall"):
        root.default.find("default", cls).remove()
    # The freejoint frame the arena adds is the torso's origin.
    torso.pos = None

    # Angles in radians: dm_control's attach() keeps the parent's compiler, and composer's arena says
    # angle="radian", so degree-valued ranges/eulers would be misread there.
    for el in _walk(root):
        if el.tag == "joint" and getattr(el, "range", None) is not None:
            el.range = np.deg2rad(el.range)
        if el.tag in ("body", "geom", "site", "camera") and getattr(el, "euler", None) is not None:
            el.euler = np.deg2rad(el.euler)
    root.compiler.angle = "radian"

    # Make implicit MuJoCo defaults explicit so that they scale too.
    root.default.joint.solreflimit = [0.02, 1.0]

    for el in _walk(root):
        _scale_element(el, scale)
    root.default.find("default", "body").joint.armature *= armature_factor

    # After scaling: group and contact-mixing weight of every robot geom (see module docstring).
    root.default.geom.group = ROBOT_GEOM_GROUP
    root.default.geom.solmix = _SOLMIX

    root.sensor.add("accelerometer", name="accelerometer", site="torso")
    root.sensor.add("gyro", name="gyro", site="torso")
    root.sensor.add("velocimeter", name="velocimeter", site="torso")
    root.sensor.add("framequat", name="orientation", objtype="site", objname="torso")
    for leg in LEGS:
        root.sensor.add("touch", name=f"touch_{leg}", site=f"toe_{leg}")
    return root


class WalkerSensors:
    """What the world reads of a walker, found by name in its MJCF model (``self._mjcf_root``): the IMU site
    "torso" with its accelerometer, gyro, velocimeter and framequat "orientation", the touch sensors
    ``touch_<leg>`` and the camera "egocentric". Every walker names them so, so one world reads any walker."""

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def imu_site(self):
        return self._mjcf_root.find("site", "torso")

    @property
    def egocentric_camera(self):
        return self._mjcf_root.find("camera", "egocentric")

    @property
    def accelerometer(self):
        return self._mjcf_root.find("sensor", "accelerometer")

    @property
    def gyro(self):
        return self._mjcf_root.find("sensor", "gyro")

    @property
    def velocimeter(self):
        return self._mjcf_root.find("sensor", "velocimeter")

    @property
    def orientation_sensor(self):
        """framequat of the IMU site (world frame)."""
        return self._mjcf_root.find("sensor", "orientation")

    @property
    def touch_sensors(self) -> list:
        """One per leg, in ``LEGS`` order."""
        return [self._mjcf_root.find("sensor", f"touch_{leg}") for leg in LEGS]


class Quadruped(WalkerSensors, composer.Entity):
    """The scaled quadruped as a composer entity; attach it with ``arena.add_free_entity``.

    ``foot_geoms`` are the 4 toe spheres: measured over 300 random macros, they are the only robot geoms
    that touch the floor (the lower-leg capsules never do). Caution for collision counting: walking
    head-on into a wall, the toes touch it first and, for seconds, are often the only geoms touching it
    (``benchmarks/gait.py`` lists them), so exempting foot contacts with walls hides such collisions.
    """

    def _build(self, scale: float = 0.25, name: str = "dog", armature_factor: float = DEFAULT_ARMATURE_FACTOR):
        self._scale = float(scale)
        self._armature_factor = float(armature_factor)
        self._mjcf_root = quadruped_mjcf(scale, armature_factor)
        self._mjcf_root.model = name
        find = self._mjcf_root.find
        self._torso = find("body", "torso")
        self._actuators = [
            find("actuator", f"{kind}_{leg}") for leg in LEGS for kind in ("yaw", "lift", "extend")
        ]
        self._toe_geoms = [find("geom", f"toe_{leg}") for leg in LEGS]
        self._toe_sites = [find("site", f"toe_{leg}") for leg in LEGS]

    @property
    def scale(self) -> float:
        return self._scale

    @property
    def armature_factor(self) -> float:
        """Multiplier on the similarity-scaled joint armature (``DEFAULT_ARMATURE_FACTOR`` unless given)."""
        return self._armature_factor

    @property
    def root_body(self):
        """The torso (the body the arena's free joint moves; its origin is the frame's)."""
        return self._torso

    @property
    def actuators(self) -> list:
        """12 actuators: (yaw, lift, extend) for front_left, front_right, back_right, back_left."""
        return list(self._actuators)

    @property
    def toe_geoms(self) -> list:
        return list(self._toe_geoms)

    @property
    def toe_sites(self) -> list:
        return list(self._toe_sites)

    @property
    def foot_geoms(self) -> list:
        """Geoms whose contacts are footfalls, not collisions: the 4 toe spheres."""
        return list(self._toe_geoms)

    @property
    def body_geoms(self) -> list:
        """All robot geoms (all in geom group 2)."""
        return list(self._mjcf_root.find_all("geom"))

    @property
    def standing_height(self) -> float:
        """Torso z to spawn at (joints at 0, upright) so that the toes start 2 mm above a z=0 floor."""
        return _standing_height(self._scale)


@functools.lru_cache(maxsize=8)
def _standing_height(scale: float) -> float:
    root = quadruped_mjcf(scale)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    toes = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"toe_{leg}") for leg in LEGS]
    lowest = min(data.geom_xpos[g, 2] - model.geom_size[g, 0] for g in toes)
    return float(-lowest + 0.008 * scale)
