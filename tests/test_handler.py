"""The handler (issue 16): a person on the harness behind the dog, in the dm_control task and the batched
simulator, with both bodies and with generated mazes; its events, measures and config errors."""

import numpy as np
import pytest

import guidedog.envs as ge
from guidedog.envs import BASIC_MACROS, Layout, Macro, mazes
from guidedog.envs.handler import HANDLER_KEYS, HandlerConfig, HandlerFollower
from guidedog.envs.simulator import BatchedSimulator

CORRIDOR = """
####################
#S.................#
#..................#
#.................G#
####################
"""
# a 1-cell (0.5 m) doorway in a wall across a 1.5 m corridor at column 8: the dog (0.3 m) passes, a handler of
# radius 0.3 (0.6 m) does not
DOORWAY = """
####################
#S......#..........#
#..................#
#.......#.........G#
####################
"""


def corridor(text=CORRIDOR):
    return Layout.from_text(text, shape=(5, 20))


def walk(sim, macros, action=Macro.FORWARD):
    """Step sub-env 0 ``macros`` times with one action; the observations of every step."""
    return [sim.step(np.array([int(action)])) for _ in range(macros)]


@pytest.mark.parametrize("body", ["quadruped", "fast"])
def test_the_handler_follows_a_straight_walk_at_the_harness_length(body):
    sim = BatchedSimulator(corridor(), num_envs=1, seed=0, body=body, handler=True)
    sim.reset()
    sim.place_robot([0], [-3.5, 0.0], 0.0)
    steps = walk(sim, 50)
    distance = np.array([np.linalg.norm(o["handler_position"][0]) for o in steps])
    along = np.array([o["handler_position"][0] for o in steps[20:]])
    assert steps[-1]["gps"][0, 0] > 0.0  # the dog walked ~3.5 m
    np.testing.assert_allclose(distance[20:], 0.7, atol=0.03)  # the harness length, in step
    assert (along[:, 0] < -0.6).all()  # behind the dog
    assert max(o["harness_tension"][0, 0] for o in steps[20:]) < 0.03  # slack or barely taut
    assert not any(o["handler_collision"][0, 0] or o["near_miss"][0, 0] for o in steps)
    # it walked the path, straight: ~4 m turning as little as the dog (the fast body drifts ~0.25 rad in 50 macros)
    walked = sum(o["handler_step"][0, 0] for o in steps)
    assert walked > 2.5 and sum(o["handler_turn"][0, 0] for o in steps[5:]) / walked < 0.2


@pytest.mark.parametrize("body", ["quadruped", "fast"])
def test_a_wall_stops_the_handler_and_the_tension_rises_and_slows_the_dog(body):
    """A doorway the dog fits through and a broad handler does not: the handler stays at the wall, the harness
    stretches, and its pull slows the dog (against the same walk with a harness that pulls nobody)."""
    ends = {}
    for stiffness in (10.0, 0.0):
        sim = BatchedSimulator(corridor(DOORWAY), num_envs=1, seed=0, body=body, handler=True, handler_radius=0.3,
                               handler_stiffness=stiffness)
        sim.reset()
        sim.place_robot([0], [-1.5, 0.0], 0.0)
        steps = walk(sim, 45)
        tension = np.array([o["harness_tension"][0, 0] for o in steps])
        handler_x = sim.handler_positions[0, 0]
        assert handler_x < -1.0 - 0.15  # held back in the doorway's mouth (the wall's face at x = -1, the corners
        # 0.25 m either side of its centre: a 0.3 m radius stops 0.17 m short of the face)
        assert tension[-1] > 0.3 and tension[-1] > tension[5] + 0.25  # stretched, more and more
        assert any(o["handler_collision"][0, 0] for o in steps)
        ends[stiffness] = steps[-1]["gps"][0, 0]
    assert ends[10.0] < ends[0.0] - 0.1  # the taut harness held the dog back


def test_a_handler_collision_counts_when_only_the_handler_touches_a_wall():
    """A handler on the dog's left walking along the wall on that side: the handler scrapes the wall, the dog
    (0.55 m from it) touches nothing."""
    sim = BatchedSimulator(corridor(), num_envs=1, seed=0, body="fast", handler=True, handler_side="left")
    sim.reset()
    sim.place_robot([0], [-3.5, 0.2], 0.0)  # the wall face at y = 0.75
    sim.body.motion = type(sim.body.motion)(noise=False)  # a straight walk
    steps = walk(sim, 20)
    assert not any(o["collision"][0, 0] for o in steps)
    assert sum(o["handler_collision"][0, 0] for o in steps) >= 10
    assert min(o["handler_clearance"][0, 0] for o in steps) < 0.01


def test_a_near_miss_is_a_pedestrian_within_0_3_m_of_the_handler():
    layout = Layout.from_text(CORRIDOR.strip() + "\npedestrian 0.5: 2,8 2,9", shape=(5, 20))  # walls >= 0.55 m away
    sim = BatchedSimulator(layout, num_envs=1, seed=0, body="fast", handler=True)
    sim.reset()
    for gap, near in ((0.45, False), (0.2, True)):  # the handler `gap` from the pedestrian, the dog beyond it
        ped = sim.pedestrian_positions[0, 0]
        sim.place_robot([0], ped + [0.2 + 0.2 + gap + 0.7, 0.0], 0.0)
        np.testing.assert_allclose(sim.handler_positions[0], ped + [0.4 + gap, 0.0], atol=1e-9)
        obs = sim.step(np.array([int(Macro.WAIT)]))  # the pedestrian waits for it or walks away
        assert bool(obs["near_miss"][0, 0]) == near, gap
        np.testing.assert_allclose(obs["handler_clearance"][0, 0], gap, atol=0.02)


@pytest.mark.parametrize("body", ["quadruped", "fast"])
def test_n1_batched_reproduces_the_dm_control_task_with_the_handler(body):
    """The same code path in both worlds: every key bit for bit, the handler's included."""
    env = ge.load("dynamic", seed=5, body=body, handler=True, time_limit=60)
    sim = BatchedSimulator("dynamic", num_envs=1, seed=5, body=body, handler=True, time_limit=60)
    ts, obs = env.reset(), sim.reset()
    for key in HANDLER_KEYS:
        assert np.array_equal(ts.observation[key], obs[key][0].astype(float)), key
    handler_qpos = env.task._index.handler.qpos
    for a in np.random.default_rng(1).integers(0, BASIC_MACROS, size=70):
        ts, obs = env.step(a), sim.step(np.array([a]))
        for key in ("gps", "lidar", *HANDLER_KEYS):
            assert np.array_equal(ts.observation[key], obs[key][0].astype(float)), key
        assert ts.reward == obs["reward"][0, 0]
        assert np.array_equal(env.physics.data.ptr.qpos[handler_qpos], sim.handler_positions[0])
        assert np.array_equal(env.physics.data.ptr.qpos[env.task._index.ped_qpos], sim.pedestrian_positions[0])
        if ts.last():
            ts, obs = env.reset(), sim.reset()


def test_generated_mazes_with_the_handler_run_as_the_dm_control_task():
    four = [mazes.generate(s, pedestrians=k) for s, k in ((1, 2), (3, 3), (4, 1))]
    env = ge.load(seed=3, body="fast", layouts=four, time_limit=8, handler=True, pedestrian_avoidance="sidestep")
    sim = BatchedSimulator(layouts=four, num_envs=1, seed=3, body="fast", time_limit=8, handler=True,
                           pedestrian_avoidance="sidestep")
    ts, obs = env.reset(), sim.reset()
    for a in np.random.default_rng(2).integers(0, BASIC_MACROS, size=30):
        ts, obs = env.step(a), sim.step(np.array([a]))
        for key in ("gps", "handler_position", "harness_tension", "handler_collision"):
            np.testing.assert_allclose(np.ravel(ts.observation[key]), np.ravel(obs[key][0]), rtol=0, atol=1e-9)
        if ts.last():
            ts, obs = env.reset(), sim.reset()
    pool = BatchedSimulator(layouts=four, num_envs=3, seed=0, body="fast", handler=True)
    pool.reset()
    for _ in range(5):
        out = pool.step(np.zeros(3, dtype=np.int64))
    assert out["handler_position"].shape == (3, 2) and np.isfinite(out["handler_clearance"]).all()


@pytest.mark.parametrize("body", ["quadruped", "fast"])
def test_handler_off_is_todays_world_bit_for_bit(body):
    """handler=False (the default) builds nothing of it: the same model and the same trajectory."""
    a, b = BatchedSimulator("dynamic", num_envs=2, seed=4, body=body), \
        BatchedSimulator("dynamic", num_envs=2, seed=4, body=body, handler=False)
    assert (a.model.nbody, a.model.nu, a.model.nsensor, a.model.ntendon) == \
        (b.model.nbody, b.model.nu, b.model.nsensor, b.model.ntendon)
    assert not any(k.startswith("handler") for k in a.reset())
    b.reset()
    for act in np.random.default_rng(0).integers(0, BASIC_MACROS, size=(25, 2)):
        oa, ob = a.step(act), b.step(act)
        for key in oa:
            assert np.array_equal(oa[key], ob[key]), key
    assert set(a.observation()) == set(b.observation())


def test_the_handler_state_restores_exactly():
    sim = BatchedSimulator("dynamic", num_envs=2, seed=1, body="fast", handler=True)
    sim.reset()
    actions = np.random.default_rng(3).integers(0, BASIC_MACROS, size=(20, 2))
    for act in actions[:10]:
        sim.step(act)
    state = sim.get_state()
    first = [sim.step(act) for act in actions[10:]]
    other = BatchedSimulator("dynamic", num_envs=2, seed=99, body="fast", handler=True)
    other.reset()
    other.set_state(state)
    for act, expected in zip(actions[10:], first):
        out = other.step(act)
        for key in HANDLER_KEYS:
            assert np.array_equal(out[key], expected[key]), key


def test_the_follower_walks_where_the_handle_was_a_lag_ago():
    """The law itself: a dog stepping 0.1 m a macro along x; the handler aims at the handle's end one lag back,
    carried on at its velocity then, and never faster than its top speed."""
    cfg = HandlerConfig(handler=True, handler_lag=0.6, handler_speed=1.2)
    f = HandlerFollower(cfg, 1, 0.3)
    f.reset(np.array([0]), np.array([[0.0, 0.0]]), np.array([[-0.7, 0.0]]))
    handler = np.array([[-0.7, 0.0]])
    for k in range(1, 8):
        velocity = f.commands(np.array([[0.1 * k, 0.0]]), np.zeros(1), handler)
        handler = handler + velocity * 0.3
    # in a steady walk it keeps the harness length behind the dog (where it will be at the macro's end)
    np.testing.assert_allclose(handler[0], [0.1 * 8 - 0.7, 0.0], atol=1e-9)
    for _ in range(3):  # the dog far ahead: the handler learns of it a lag later, then walks at its top speed
        far = f.commands(np.array([[10.0, 0.0]]), np.zeros(1), handler)
    assert np.linalg.norm(far) == pytest.approx(1.2)


@pytest.mark.parametrize("option, value, key", [
    ("handler_length", -1.0, "handler_length"), ("handler_side", "above", "handler_side"),
    ("handler_radius", 2.0, "handler_radius"), ("handler_lag", "soon", "handler_lag"),
    ("handler", "yes", "handler"), ("handler_speed", 0.0, "handler_speed"),
])
def test_a_bad_handler_option_is_a_one_line_error_naming_it(option, value, key):
    with pytest.raises(ValueError) as e:
        ge.load("simple", **{"handler": True, option: value})
    message = str(e.value)
    assert key in message and "\n" not in message
    with pytest.raises(TypeError, match="unknown world option 'handler_lenght'"):
        BatchedSimulator("simple", handler=True, handler_lenght=1.0)


def test_the_trajectory_picture_draws_the_handler_path(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from guidedog.envs.draw import draw_layout

    sim = BatchedSimulator("simple", num_envs=1, seed=0, body="fast", handler=True)
    sim.reset()
    dog, handler = [], []
    for _ in range(10):
        dog.append(sim.step(np.array([int(Macro.FORWARD)]))["gps"][0])
        handler.append(sim.handler_positions[0])
    ax = draw_layout(sim.layout, trajectories=[np.array(dog)], handler_trajectories=[np.array(handler)])
    lines = {line.get_label(): line for line in ax.get_lines()}
    np.testing.assert_allclose(lines["handler"].get_xydata(), np.array(handler))
    ax.figure.savefig(tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 1000


@pytest.mark.parametrize("carry, drifts", [("dog", False), ("handle", True)])
def test_a_handler_beside_a_standing_dog_settles(carry, drifts):
    """The carry-on is the dog's velocity: a handler that stepped sideways beside a dog that stands still stops
    there. Carried on at the handle's own velocity (the model before) it kept stepping: the handle pivots toward
    the handler, so its own step moved the handle, and it followed that on, circling the dog."""
    f = HandlerFollower(HandlerConfig(handler=True, handler_carry=carry), 1, 0.3)
    dog = np.array([[0.0, 0.0]])
    f.reset(np.array([0]), dog, np.array([[-0.7, 0.0]]))
    handler = np.array([[-0.7, 0.05]])  # nudged 5 cm sideways (a bump)
    path = 0.0
    for _ in range(100):  # 30 s
        step = f.commands(dog, np.zeros(1), handler) * 0.3
        handler, path = handler + step, path + float(np.linalg.norm(step))
    assert (path > 1.0) is drifts, path
    if not drifts:
        assert path < 0.1 and np.linalg.norm(handler) == pytest.approx(0.7, abs=0.01)


def test_a_run_saved_before_handler_carry_keeps_its_handler_model(tmp_path):
    """A handler run saved before the key walks the model it trained in; a run without a handler, evaluated with
    one, gets today's."""
    import json

    from guidedog.algorithms.ppo import PPOConfig
    from guidedog.config import config_json, load_config

    for handler in (True, False):
        data = json.loads(config_json(PPOConfig(handler=handler)))
        del data["handler_carry"], data["handler_shield"], data["shield_horizon"], data["shield_margin"]
        (tmp_path / "config.json").write_text(json.dumps(data))
        cfg = load_config(PPOConfig, tmp_path / "config.json")
        assert cfg.handler_carry == "handle" and cfg.handler_shield is False
        if not handler:  # guidedog eval RUN handler=on
            assert cfg.with_handler().handler_carry == "dog"
    assert PPOConfig().handler_carry == "dog"
