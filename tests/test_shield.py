"""The handler shield (issue 16): what it predicts for each macro, what it plays instead, and that in a world
with pedestrians it keeps the handler out of contact more often than the same macros unshielded."""

import numpy as np
import pytest

import guidedog.envs as ge
from guidedog.algorithms.ppo import PPOConfig
from guidedog.config import ConfigError
from guidedog.envs.gait import Macro
from guidedog.envs.handler import HandlerConfig, HandlerFollower
from guidedog.envs.shield import HandlerShield
from guidedog.envs.simulator import BatchedSimulator

FORWARD, LEFT, RIGHT, WAIT = (int(m) for m in (Macro.FORWARD, Macro.TURN_LEFT, Macro.TURN_RIGHT, Macro.WAIT))


def walking_team():
    """A dog 10 macros into a steady walk along +x, now at the origin; its handler 0.7 m behind."""
    cfg = HandlerConfig(handler=True, handler_shield=True)
    follower = HandlerFollower(cfg, 1, 0.3)
    dog, handler = np.array([[-0.85, 0.0]]), np.array([[-1.55, 0.0]])
    follower.reset(np.array([0]), dog, handler)
    for _ in range(10):
        handler = handler + follower.commands(dog, np.zeros(1), handler) * 0.3
        dog = dog + [[0.085, 0.0]]
    return HandlerShield.of(cfg, 0.3, arcs=False), follower, dog, handler


def clearances(shield, follower, dog, handler, ped_xy, ped_vel=(0.0, 0.0)):
    return shield.clearances(np.array([FORWARD]), np.zeros(1, bool), dog, np.zeros(1), handler, follower,
                             np.array([[ped_xy]], float), np.array([[ped_vel]], float), 0.2,
                             lambda points: np.full(points.shape[:-1], 5.0))[0]


def test_walking_on_past_a_standing_pedestrian_is_replaced_by_waiting():
    """A pedestrian stands beside the handler's path, 0.25 m ahead of it: walking on brings the handler within
    the margin of it, waiting does not; the shield plays WAIT for FORWARD and leaves a safe turn alone."""
    shield, follower, dog, handler = walking_team()
    np.testing.assert_allclose(handler, [[-0.7, 0.0]], atol=1e-9)
    c = clearances(shield, follower, dog, handler, (-0.45, 0.42))
    assert c[FORWARD] < shield.margin <= c[WAIT]
    assert c[FORWARD] < c[LEFT] and c[FORWARD] < c[RIGHT]
    played, replaced = shield.choose(np.array([FORWARD]), c[None])
    assert played.tolist() == [WAIT] and replaced.tolist() == [True]
    played, replaced = shield.choose(np.array([LEFT]), c[None])
    assert played.tolist() == [LEFT] and replaced.tolist() == [False]
    # far from everyone every macro is safe and played
    far = clearances(shield, follower, dog, handler, (5.0, 5.0))
    assert (far >= shield.margin).all() and shield.choose(np.array([FORWARD]), far[None])[0].tolist() == [FORWARD]


def test_a_pedestrian_walking_into_the_handler_is_seen_coming():
    """Constant-velocity pedestrians: one 0.8 m behind the handler walking at it at 1 m/s is within the margin
    whatever the dog does; the same one standing still is not."""
    shield, follower, dog, handler = walking_team()
    coming = clearances(shield, follower, dog, handler, (-1.5, 0.0), (1.0, 0.0))
    standing = clearances(shield, follower, dog, handler, (-1.5, 0.0))
    assert (coming < 0).all() and (standing >= shield.margin).all()
    # nothing safer to offer: the policy's macro is played
    played, replaced = shield.choose(np.array([FORWARD]), coming[None])
    assert played.tolist() == [FORWARD] and replaced.tolist() == [False]


def test_choose_waits_if_it_can_else_takes_the_safest_safe_macro():
    shield, *_ = walking_team()
    clearance = np.array([[0.00, 0.30, 0.20, 0.10],    # FORWARD unsafe, WAIT safe -> WAIT
                          [0.00, 0.30, 0.20, 0.01],    # WAIT unsafe too -> the safest safe macro, LEFT
                          [0.01, 0.02, 0.03, 0.04],    # nothing safe -> the policy's
                          [0.20, 0.00, 0.00, 0.00]])   # the policy's is safe -> kept
    played, replaced = shield.choose(np.array([FORWARD, FORWARD, FORWARD, FORWARD]), clearance)
    assert played.tolist() == [WAIT, LEFT, FORWARD, FORWARD]
    assert replaced.tolist() == [True, True, False, False]


def test_in_the_dynamic_world_the_shield_cuts_handler_collisions():
    """The same random macros on `dynamic` (fast body, 8 robots, 150 macros), with and without the shield: it
    replaces some, and the handlers collide in fewer macros."""
    actions = np.random.default_rng(0).choice([FORWARD, FORWARD, FORWARD, LEFT, RIGHT], size=(150, 8))
    counts, replaced = {}, 0
    for shield in (False, True):
        sim = BatchedSimulator("dynamic", num_envs=8, seed=4, body="fast", handler=True, handler_shield=shield)
        sim.reset()
        counts[shield] = 0
        for act in actions:
            counts[shield] += int(sim.step(act)["handler_collision"].sum())
            replaced += int(sim.shielded.sum()) if shield else 0
    assert replaced > 0
    assert counts[True] < counts[False], counts


def test_the_shield_needs_the_handler_and_the_batched_world():
    with pytest.raises(ValueError, match="'handler_shield' needs handler=on"):
        HandlerConfig(handler_shield=True)
    with pytest.raises(ConfigError, match="handler_shield"):
        PPOConfig(handler_shield=True)
    with pytest.raises(ValueError, match="'shield_horizon' must be"):
        HandlerConfig(handler=True, handler_shield=True, shield_horizon=1)
    with pytest.raises(ValueError, match="batched simulator"):
        ge.load("simple", handler=True, handler_shield=True)
