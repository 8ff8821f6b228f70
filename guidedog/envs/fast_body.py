"""The fast body: a box on planar joints that moves, per macro, as the quadruped's macro moves it.

Why: the quadruped's trot is 60 physics steps of 12 servos a macro; learning to navigate unseen mazes needs
tens of millions of macro-steps. The fast body keeps everything else of the world (arena, pedestrians, LiDAR,
contact sensors, events, rewards) and swaps the walker, as dm_control's locomotion tasks swap walkers, for a
footprint-sized box on slide-x, slide-y and hinge-z joints driven by velocity actuators, 3 physics steps a
macro. What a macro does comes from a model fitted on the quadruped (:class:`FastMotion`): the mean and spread
of the forward displacement, lateral drift and yaw change of each macro, conditioned on the previous macro
(forward-after-forward differs from forward-after-turn) and on whether the robot is touching something (the
macro before collided: the trotting quadruped then barely advances, its toes catch, and it backs off as it
turns). Collisions are real MuJoCo contacts of the box with walls and pedestrians, the LiDAR the same ray cast
from the same height.

Geometry (measured on the quadruped by ``benchmarks/fast_body.py``): standing, the toe spheres' outer edges
lie 0.149 m from the torso's centre along x and y (0.157 m at most while walking), the torso's centre 0.147 m
above the floor (0.147-0.165 m walking); total mass 1.674 kg. The box is 0.30 x 0.30 m, from 2 cm above the
floor (no floor contact, so nothing but walls and people slow it) to the torso's top, its centre at 0.15 m.
The fast body has no feet: its touch sensors exist (same keys) and read 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from dm_control import composer, mjcf

from guidedog.envs.gait import BASIC_MACROS, Macro
from guidedog.envs.robot import LEGS, ROBOT_GEOM_GROUP, WalkerSensors

HALF_EXTENT = 0.15  # metres: the standing quadruped's toe edges from its centre, along x and along y
TORSO_HEIGHT = 0.15  # metres: the standing quadruped's torso centre above the floor (the LiDAR's origin)
TOP = 0.20  # metres: the quadruped torso's top while standing
MASS = 1.674  # kg: the quadruped's
SUBSTEPS = 4  # physics steps a macro (75 ms each at the default 0.3 s macro); see the module docstring
RESPONSE = 200.0  # 1/s: velocity actuator gain per unit inertia; the implicit integrator keeps it stable
PUSH = 4.0  # N: the actuators' force limit (torque: PUSH x HALF_EXTENT): the quadruped trotting into a wall pushes it
# with 4.3 N on average (13.9 N at most), so the fast body holds its velocity against people and walls no harder
# than the legs can (in free space holding a velocity needs no force)


# Fitted by ``python benchmarks/fast_body.py --fit`` (the quadruped, default gait, 5 ms, flat floor, 512 random
# macro sequences of 60): per (previous macro, macro), the mean and standard deviation of the macro's forward
# displacement (m), lateral displacement (m, +left) and yaw change (rad), in the frame of the macro's start.
# Rows: previous macro; columns: macro; both in Macro order (FORWARD, TURN_LEFT, TURN_RIGHT, WAIT).
_MEAN = np.array([
    [[0.08538, -0.00128, -0.00192], [0.02771, -0.00401, 0.35912],
     [0.03318, 0.00257, -0.34939], [0.01108, -0.00043, 0.01972]],
    [[0.05108, 0.00401, 0.11432], [0.00009, 0.00023, 0.47336],
     [0.00056, 0.00023, -0.25981], [0.00008, 0.00015, 0.04303]],
    [[0.05062, -0.00609, -0.09192], [-0.00027, -0.00024, 0.25934],
     [0.00007, -0.00014, -0.47530], [0.00021, -0.00045, -0.04314]],
    [[0.05016, -0.00048, -0.00797], [0.00195, 0.00032, 0.35729],
     [0.00282, -0.00000, -0.36455], [0.00035, -0.00003, -0.00027]],
])
_STD = np.array([
    [[0.00256, 0.00169, 0.00520], [0.00179, 0.00204, 0.00574],
     [0.00170, 0.00201, 0.00734], [0.00151, 0.00243, 0.00561]],
    [[0.00126, 0.00101, 0.00579], [0.00081, 0.00086, 0.00562],
     [0.00085, 0.00066, 0.00336], [0.00065, 0.00080, 0.00343]],
    [[0.00128, 0.00113, 0.00532], [0.00059, 0.00092, 0.00404],
     [0.00079, 0.00084, 0.00400], [0.00080, 0.00088, 0.00362]],
    [[0.00461, 0.00299, 0.04058], [0.00299, 0.00128, 0.03876],
     [0.00426, 0.00081, 0.03778], [0.00085, 0.00043, 0.00769]],
])
# Macros that start in contact (the macro before collided), fitted by the same command on 6 training-stream mazes
# (random free-cell starts, random macros): the quadruped's mean displacement per (previous, macro) in contact,
# plus one correction (its difference from what the fast body then realised, walls included), and its spread.
_CONTACT_MEAN = np.array([
    [[0.00949, 0.00040, 0.00648], [-0.00321, -0.00878, 0.16208],
     [-0.00785, 0.01761, -0.19761], [-0.00058, 0.00415, -0.05308]],
    [[0.01684, -0.00574, -0.09741], [-0.01727, -0.02087, 0.23300],
     [-0.00978, -0.00743, -0.35419], [-0.00589, -0.00538, -0.00692]],
    [[0.01403, 0.00037, 0.15373], [-0.00272, 0.00636, 0.29275],
     [-0.01596, 0.01966, -0.25572], [-0.00185, 0.00341, -0.04741]],
    [[0.01439, 0.00067, 0.03061], [-0.00246, -0.00870, 0.24865],
     [-0.00800, 0.01024, -0.20573], [0.00099, -0.00004, -0.00200]],
])
_CONTACT_STD = np.array([
    [[0.01028, 0.00509, 0.09192], [0.00713, 0.00475, 0.07129],
     [0.00718, 0.00497, 0.07608], [0.00620, 0.00237, 0.03680]],
    [[0.00983, 0.00530, 0.08678], [0.00778, 0.00786, 0.07674],
     [0.00622, 0.00556, 0.05781], [0.00309, 0.00240, 0.02144]],
    [[0.00911, 0.00454, 0.06972], [0.00307, 0.00488, 0.02499],
     [0.00675, 0.00740, 0.07906], [0.00195, 0.00203, 0.00920]],
    [[0.00813, 0.00474, 0.10314], [0.00522, 0.00502, 0.05541],
     [0.00501, 0.00638, 0.06505], [0.00098, 0.00068, 0.00131]],
])

# With arcs (``GaitConfig(arcs=True)``, 6 macros, Macro order): the same two protocols, refitted with the arcs in
# the random sequences, by ``python benchmarks/fast_body.py --fit --arcs`` (the 4 x 4 block differs from the tables
# above only by the sampling: the thesis's macros do the same with arcs on).
_ARC_MEAN = np.array([
    [[0.08455, -0.00040, -0.00124], [0.02709, -0.00321, 0.35846],
     [0.03287, 0.00344, -0.34763], [0.01150, 0.00059, 0.01762],
     [0.08487, 0.00429, 0.18054], [0.08407, -0.00530, -0.18702]],
    [[0.05134, 0.00431, 0.11155], [0.00007, 0.00049, 0.47000],
     [0.00094, 0.00057, -0.25978], [0.00021, 0.00031, 0.04335],
     [0.05148, 0.01063, 0.29004], [0.04931, -0.00160, -0.06093]],
    [[0.05108, -0.00647, -0.09305], [-0.00051, -0.00043, 0.25988],
     [0.00022, -0.00036, -0.47313], [0.00033, -0.00080, -0.04274],
     [0.05278, -0.00057, 0.07662], [0.04790, -0.01227, -0.26547]],
    [[0.05195, -0.00116, -0.01620], [0.00333, 0.00074, 0.35656],
     [0.00448, -0.00004, -0.36326], [0.00067, -0.00009, -0.00009],
     [0.05318, 0.00562, 0.16372], [0.05096, -0.00648, -0.18017]],
    [[0.08479, 0.00557, 0.05278], [0.02678, -0.00040, 0.41062],
     [0.03388, 0.00700, -0.28920], [0.01335, 0.00300, 0.04549],
     [0.08400, 0.01071, 0.23670], [0.08514, 0.00020, -0.13347]],
    [[0.08396, -0.00662, -0.05539], [0.02583, -0.00621, 0.30515],
     [0.03148, -0.00025, -0.40347], [0.00877, -0.00109, -0.00506],
     [0.08463, -0.00174, 0.12505], [0.08271, -0.01129, -0.24026]],
])
_ARC_STD = np.array([
    [[0.00228, 0.00184, 0.00475], [0.00177, 0.00203, 0.00665],
     [0.00144, 0.00210, 0.00707], [0.00153, 0.00222, 0.00527],
     [0.00248, 0.00186, 0.00605], [0.00211, 0.00207, 0.00581]],
    [[0.00135, 0.00123, 0.00656], [0.00084, 0.00098, 0.00567],
     [0.00088, 0.00085, 0.00360], [0.00072, 0.00089, 0.00291],
     [0.00115, 0.00142, 0.00662], [0.00176, 0.00107, 0.01090]],
    [[0.00143, 0.00134, 0.00605], [0.00063, 0.00110, 0.00385],
     [0.00074, 0.00094, 0.00385], [0.00075, 0.00092, 0.00305],
     [0.00145, 0.00126, 0.00320], [0.00166, 0.00097, 0.00653]],
    [[0.00507, 0.00311, 0.03384], [0.00320, 0.00171, 0.03319],
     [0.00461, 0.00101, 0.03396], [0.00093, 0.00043, 0.00526],
     [0.00448, 0.00280, 0.03592], [0.00549, 0.00287, 0.03396]],
    [[0.00212, 0.00215, 0.00576], [0.00169, 0.00208, 0.00663],
     [0.00149, 0.00223, 0.00596], [0.00120, 0.00198, 0.00312],
     [0.00244, 0.00217, 0.00584], [0.00184, 0.00222, 0.00533]],
    [[0.00209, 0.00199, 0.00720], [0.00155, 0.00228, 0.01011],
     [0.00165, 0.00221, 0.00894], [0.00283, 0.00162, 0.00860],
     [0.00234, 0.00201, 0.00798], [0.00243, 0.00209, 0.00823]],
])
_ARC_CONTACT_MEAN = np.array([
    [[0.00718, 0.00016, 0.00232], [-0.00488, -0.00937, 0.15047],
     [-0.00870, 0.01807, -0.19415], [-0.00144, 0.00398, -0.05839],
     [0.00859, -0.00339, 0.01500], [0.00629, 0.00364, -0.01986]],
    [[0.01478, -0.00654, -0.11007], [-0.01905, -0.02184, 0.22484],
     [-0.01059, -0.00795, -0.35689], [-0.00675, -0.00584, -0.01122],
     [0.01286, -0.00643, -0.02916], [0.01469, -0.00894, -0.13886]],
    [[0.01290, 0.00038, 0.15623], [-0.00363, 0.00629, 0.28993],
     [-0.01735, 0.02096, -0.23152], [-0.00190, 0.00311, -0.04757],
     [0.01928, -0.00131, 0.21575], [0.00761, 0.00303, 0.06630]],
    [[0.01166, 0.00014, 0.02369], [-0.00214, -0.00929, 0.25095],
     [-0.00733, 0.01132, -0.20852], [0.00027, -0.00028, -0.00132],
     [0.01065, -0.00109, 0.05582], [0.01070, 0.00196, 0.01876]],
    [[0.00457, -0.00326, -0.02708], [-0.00850, -0.01505, 0.15596],
     [-0.00936, 0.01085, -0.24814], [-0.00502, 0.00151, -0.06464],
     [0.00583, -0.00702, -0.00501], [0.00439, 0.00028, -0.03577]],
    [[0.00850, 0.00406, 0.01785], [0.00244, -0.00372, 0.15332],
     [-0.00878, 0.02197, -0.18056], [0.00372, 0.00527, -0.05098],
     [0.01049, 0.00031, 0.03588], [0.00803, 0.00822, 0.00748]],
])
_ARC_CONTACT_STD = np.array([
    [[0.00837, 0.00466, 0.07640], [0.00573, 0.00464, 0.05734],
     [0.00643, 0.00451, 0.06138], [0.00582, 0.00225, 0.03115],
     [0.00836, 0.00471, 0.07375], [0.00851, 0.00447, 0.08003]],
    [[0.00843, 0.00527, 0.06555], [0.00655, 0.00549, 0.05933],
     [0.00612, 0.00574, 0.05783], [0.00287, 0.00226, 0.01894],
     [0.00867, 0.00515, 0.07278], [0.00984, 0.00583, 0.07306]],
    [[0.00797, 0.00451, 0.06833], [0.00279, 0.00514, 0.02351],
     [0.00581, 0.00570, 0.05650], [0.00194, 0.00194, 0.00787],
     [0.00819, 0.00535, 0.06128], [0.00944, 0.00490, 0.07109]],
    [[0.00782, 0.00421, 0.09118], [0.00497, 0.00475, 0.05221],
     [0.00531, 0.00685, 0.07312], [0.00063, 0.00044, 0.00160],
     [0.00742, 0.00481, 0.07916], [0.00653, 0.00400, 0.08775]],
    [[0.00846, 0.00457, 0.08029], [0.00663, 0.00438, 0.05638],
     [0.00627, 0.00577, 0.08299], [0.00517, 0.00215, 0.02875],
     [0.00953, 0.00511, 0.08036], [0.00810, 0.00456, 0.08520]],
    [[0.00904, 0.00451, 0.07209], [0.00591, 0.00524, 0.06744],
     [0.00732, 0.00435, 0.06198], [0.00322, 0.00219, 0.02752],
     [0.00921, 0.00557, 0.08154], [0.00921, 0.00461, 0.08239]],
])


@dataclass(frozen=True)
class FastMotion:
    """What each macro does to the body: ``mean[prev, macro]`` and ``std[prev, macro]`` of (forward, lateral,
    yaw) per macro, in the macro's start frame, and ``contact_mean`` / ``contact_std`` for a macro that starts in
    contact (None: the free tables always). Noise: independent normals scaled by the std (``noise=False``: the
    means only). The tables are (M, M, 3) for M macros: 4 (the default, the thesis's actions) or 6 (with arcs,
    :meth:`fitted`)."""

    mean: np.ndarray = field(default_factory=lambda: _MEAN.copy())
    std: np.ndarray = field(default_factory=lambda: _STD.copy())
    contact_mean: np.ndarray | None = field(default_factory=lambda: _CONTACT_MEAN.copy())
    contact_std: np.ndarray | None = field(default_factory=lambda: _CONTACT_STD.copy())
    noise: bool = True

    def __post_init__(self):
        if (self.contact_mean is None) != (self.contact_std is None):
            raise ValueError("give both contact_mean and contact_std, or neither")
        m = np.shape(self.mean)[0] if np.ndim(self.mean) else 0
        for name in ("mean", "std", *(("contact_mean", "contact_std") if self.contact_mean is not None else ())):
            value = np.asarray(getattr(self, name), dtype=float)
            if m not in (BASIC_MACROS, len(Macro)) or value.shape != (m, m, 3) or not np.isfinite(value).all():
                raise ValueError(f"fast body motion {name} must be finite with shape (4, 4, 3) or (6, 6, 3) like "
                                 f"mean's, got {value.shape}")
        spreads = [self.std] + ([self.contact_std] if self.contact_std is not None else [])
        if any((np.asarray(std) < 0).any() for std in spreads):
            raise ValueError("fast body motion std must be >= 0")

    @property
    def num_macros(self) -> int:
        return len(self.mean)

    @classmethod
    def fitted(cls, arcs: bool = False, noise: bool = True) -> FastMotion:
        """The model fitted on the quadruped's default gait: its 4 macros, or (``arcs=True``) its 6."""
        if not arcs:
            return cls(noise=noise)
        return cls(_ARC_MEAN.copy(), _ARC_STD.copy(), _ARC_CONTACT_MEAN.copy(), _ARC_CONTACT_STD.copy(), noise)

    def displacement(self, previous: np.ndarray, actions: np.ndarray, normals: np.ndarray,
                     contact: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) forward, lateral, yaw of this macro for each robot; ``normals`` (N, 3) standard normal draws;
        ``contact`` (N,): the macro before collided, so the contact tables apply (if the model has them)."""
        mean, std = np.asarray(self.mean)[previous, actions], np.asarray(self.std)[previous, actions]
        if contact is not None and self.contact_mean is not None and np.any(contact):
            touching = np.asarray(contact, dtype=bool)[:, None]
            mean = np.where(touching, np.asarray(self.contact_mean)[previous, actions], mean)
            std = np.where(touching, np.asarray(self.contact_std)[previous, actions], std)
        return mean + std * normals if self.noise else mean


class FastBody(WalkerSensors, composer.Entity):
    """A footprint-sized box on planar joints (slide x, slide y, hinge z) with velocity actuators, and the
    quadruped's sensors under the same names (IMU site "torso", accelerometer, gyro, velocimeter, framequat,
    four touch sensors). Attach it with ``arena.attach`` (no free joint): its joints place it in the world."""

    def _build(self, name: str = "dog", timestep: float = 0.1):
        self._mjcf_root = root = mjcf.RootElement(model=name)
        root.default.geom.group = ROBOT_GEOM_GROUP
        self._torso = torso = root.worldbody.add("body", name="torso", pos=(0, 0, TORSO_HEIGHT))
        self._joints = [
            torso.add("joint", name="root_x", type="slide", axis=(1, 0, 0)),
            torso.add("joint", name="root_y", type="slide", axis=(0, 1, 0)),
            torso.add("joint", name="root_yaw", type="hinge", axis=(0, 0, 1)),
        ]
        bottom = 0.02 - TORSO_HEIGHT
        half_height = (TOP - TORSO_HEIGHT - bottom) / 2
        self._geom = torso.add(
            "geom", name="body", type="box", size=(HALF_EXTENT, HALF_EXTENT, half_height),
            pos=(0, 0, bottom + half_height), mass=MASS, rgba=(0.7, 0.5, 0.3, 1), friction=(1.0, 0.005, 0.0001),
            priority=1, solmix=1000.0,
        )
        torso.add("geom", name="nose", type="sphere", size=(0.03,), pos=(HALF_EXTENT, 0, 0.02), mass=0,
                  rgba=(0.2, 0.2, 0.2, 1), contype=0, conaffinity=0)
        torso.add("site", name="torso", size=(0.01,), group=5)
        torso.add("camera", name="egocentric", pos=(HALF_EXTENT, 0, 0.03), xyaxes=(0, -1, 0, 0, 0, 1), fovy=90)
        inertia_xy, inertia_yaw = MASS, MASS * (2 * (2 * HALF_EXTENT) ** 2) / 12
        self._actuators = [
            root.actuator.add("velocity", name=f"v_{j.name[5:]}", joint=j, kv=RESPONSE * inertia, ctrlrange=(-5, 5),
                              ctrllimited=True, forcelimited=True, forcerange=(-limit, limit))
            for j, inertia, limit in zip(self._joints, (inertia_xy, inertia_xy, inertia_yaw),
                                         (PUSH, PUSH, PUSH * HALF_EXTENT))
        ]
        self._toe_sites = [torso.add("site", name=f"toe_{leg}", pos=(sx * 0.129, sy * 0.129, 0.02 - TORSO_HEIGHT),
                                     size=(0.02,), group=5)
                           for leg, (sx, sy) in zip(LEGS, ((1, 1), (1, -1), (-1, -1), (-1, 1)))]
        s = root.sensor
        s.add("accelerometer", name="accelerometer", site="torso")
        s.add("gyro", name="gyro", site="torso")
        s.add("velocimeter", name="velocimeter", site="torso")
        s.add("framequat", name="orientation", objtype="site", objname="torso")
        for leg, site in zip(LEGS, self._toe_sites):
            s.add("touch", name=f"touch_{leg}", site=site)

    @property
    def root_body(self):
        return self._torso

    @property
    def joints(self) -> list:
        """slide x, slide y, hinge z: qpos is the world pose (x, y, yaw) as the body sits at the origin."""
        return list(self._joints)

    @property
    def actuators(self) -> list:
        """Velocity actuators of x, y (m/s, world frame) and yaw (rad/s)."""
        return list(self._actuators)

    @property
    def body_geoms(self) -> list:
        return [self._geom]

    @property
    def foot_geoms(self) -> list:
        return []

    @property
    def standing_height(self) -> float:
        return TORSO_HEIGHT
