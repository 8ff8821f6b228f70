"""Transforms on hand-made TensorDicts with known answers, plus a tiny corridor EnvBase for the TorchRL wiring
(``check_env_specs``, partial resets through ``rollout``). No physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from guidedog.envs.events import EVENT_KEYS, ThesisReward
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS, observation_scales, pack_observation
from guidedog.envs.layout import Layout
from guidedog.envs.transforms import (
    ClearanceReward,
    EpisodeStatistics,
    FlatObservation,
    GridDiscretisation,
    GuideDogReward,
    ProgressReward,
)

EVENTS = EVENT_KEYS
assert EVENTS == ("collision", "fell", "reached_goal", "timed_out", "diverged")


@pytest.fixture(scope="module")
def layout() -> Layout:
    return Layout.builtin("simple")


def _events(batch, **flags) -> dict[str, torch.Tensor]:
    out = {}
    for key in EVENTS:
        value = flags.get(key, False)
        out[key] = torch.as_tensor(value, dtype=torch.bool).expand(*batch, 1).clone()
    return out


# ---------------------------------------------------------------------------------------------------- grid
def test_grid_known_cells_bins_and_states():
    grid = GridDiscretisation()
    angle = torch.tensor([math.pi / 2, 0.0, -math.pi / 2, math.pi])
    td = TensorDict(
        gps=torch.tensor([[-4.75, 4.75], [4.9, -4.9], [30.0, -30.0], [0.1, 0.1]]),
        heading=torch.stack([torch.cos(angle), torch.sin(angle)], -1),
        batch_size=[4],
    )
    grid._call(td)
    assert td["cell"].dtype == torch.int64 and td["state"].dtype == torch.int64
    assert td["cell"].tolist() == [[0, 0], [19, 19], [19, 19], [9, 10]]
    assert td["heading_bin"].tolist() == [[2], [0], [6], [4]]
    assert td["heading_bin"].shape == (4, 1) and td["state"].shape == (4,)
    assert td["state"].tolist() == [2, 3192, 3198, (9 * 20 + 10) * 8 + 4]
    assert grid.num_states == 20 * 20 * 8


def test_grid_matches_layout_world_to_cell(layout):
    grid = GridDiscretisation.from_layout(layout, heading_bins=4)
    assert grid.shape == layout.shape and grid.cell_size == layout.cell_size
    xy = torch.empty(500, 2).uniform_(-6.0, 6.0, generator=torch.Generator().manual_seed(0))
    expected = layout.world_to_cell(xy.double().numpy())
    np.testing.assert_array_equal(grid.cell(xy).numpy(), expected)
    fine = GridDiscretisation.from_layout(layout, heading_bins=4, subdivisions=2)
    assert fine.shape == (2 * layout.shape[0], 2 * layout.shape[1]) and fine.num_states == 4 * grid.num_states
    np.testing.assert_array_equal(fine.cell(xy).numpy() // 2, expected)  # each maze cell splits into 2 x 2
    with pytest.raises(ValueError, match="subdivisions"):
        GridDiscretisation.from_layout(layout, subdivisions=0)


def test_grid_heading_bins_counter_clockwise_and_centred():
    grid = GridDiscretisation(heading_bins=8)
    width = 2 * math.pi / 8
    yaw = torch.tensor([k * width + off for k in range(-8, 9) for off in (-0.49 * width, 0.0, 0.49 * width)])
    expected = torch.tensor([k % 8 for k in range(-8, 9) for _ in range(3)])
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    assert grid.heading_bin(heading)[:, 0].tolist() == expected.tolist()
    assert grid.heading_bin(yaw[:, None])[:, 0].tolist() == expected.tolist()  # (..., 1) = yaw in radians


def test_grid_unbatched_nan_and_decode():
    grid = GridDiscretisation(shape=(4, 6), cell_size=1.0, heading_bins=4)
    td = TensorDict(gps=torch.tensor([-2.5, 1.5]), heading=torch.tensor([0.0, -1.0]), batch_size=[])
    grid._call(td)
    assert td["cell"].tolist() == [0, 0] and td["heading_bin"].tolist() == [3] and td["state"].shape == ()
    assert td["state"].item() == 3
    bad = TensorDict(gps=torch.tensor([[math.nan, 0.2]]), heading=torch.tensor([[math.nan, math.nan]]), batch_size=[1])
    state = grid._call(bad)["state"]
    assert 0 <= state.item() < grid.num_states
    states = torch.arange(grid.num_states)
    cell, heading_bin = grid.decode(states)
    assert torch.equal(grid.encode(cell, heading_bin), states)


def test_grid_obstacle_bit_reads_the_front_arc_of_the_lidar():
    grid = GridDiscretisation(shape=(4, 6), cell_size=1.0, heading_bins=4, obstacle_range=0.5,
                              obstacle_arc=math.radians(30))
    plain = GridDiscretisation(shape=(4, 6), cell_size=1.0, heading_bins=4)
    assert grid.num_states == 2 * plain.num_states and grid.in_keys[-1] == "lidar"
    lidar = torch.full((5, 36), 4.0)  # beam 0 straight ahead, 10 degrees apart, counter-clockwise
    lidar[1, 3] = 0.3  # 30 degrees left: inside the arc
    lidar[2, 33] = 0.3  # 30 degrees right: inside
    lidar[3, 4] = 0.1  # 40 degrees left: outside
    lidar[4, 0] = 0.6  # ahead but beyond obstacle_range
    td = TensorDict(gps=torch.tensor([[-2.5, 1.5]]).expand(5, 2), heading=torch.tensor([[1.0, 0.0]]).expand(5, 2),
                    lidar=lidar, batch_size=[5])
    grid._call(td)
    assert td["obstacle_ahead"][:, 0].tolist() == [False, True, True, False, False]
    base = plain._call(td.clone())["state"]
    assert torch.equal(td["state"], base * 2 + td["obstacle_ahead"][:, 0].long())
    states = torch.arange(grid.num_states)
    cell, heading_bin = grid.decode(states)
    assert torch.equal(grid.encode(cell, heading_bin, (states % 2).bool()[:, None]), states)
    spec = grid.transform_observation_spec(Composite(gps=Unbounded(shape=(5, 2)), heading=Unbounded(shape=(5, 2)),
                                                     lidar=Unbounded(shape=(5, 36)), shape=(5,)))
    assert spec["state"].space.n == grid.num_states and spec["obstacle_ahead"].dtype == torch.bool
    with pytest.raises(KeyError, match="lidar"):
        grid._call(TensorDict(gps=torch.zeros(1, 2), heading=torch.ones(1, 2), batch_size=[1]))
    with pytest.raises(ValueError, match="obstacle_range"):
        GridDiscretisation(obstacle_range=-1.0)


def test_grid_missing_key_and_bad_arguments():
    grid = GridDiscretisation()
    with pytest.raises(KeyError, match="heading"):
        grid._call(TensorDict(gps=torch.zeros(3, 2), batch_size=[3]))
    with pytest.raises(ValueError, match="heading_bins"):
        GridDiscretisation(heading_bins=0)
    with pytest.raises(KeyError, match="gps"):
        grid.transform_observation_spec(Composite(heading=Unbounded(shape=(3, 2)), shape=(3,)))


def test_grid_observation_spec():
    grid = GridDiscretisation(shape=(20, 20), heading_bins=8)
    spec = Composite(gps=Unbounded(shape=(5, 2)), heading=Unbounded(shape=(5, 2)), shape=(5,))
    spec = grid.transform_observation_spec(spec)
    assert isinstance(spec["state"], Categorical) and spec["state"].space.n == 3200
    assert spec["state"].shape == (5,) and spec["state"].dtype == torch.int64
    assert spec["heading_bin"].space.n == 8 and spec["heading_bin"].shape == (5, 1)
    assert spec["cell"].shape == (5, 2) and spec["cell"].dtype == torch.int64
    assert spec["cell"].is_in(torch.tensor([[19, 19]] * 5)) and not spec["cell"].is_in(torch.tensor([[20, 0]] * 5))


# ---------------------------------------------------------------------------------------------------- observation
def _world_values(n: int, seed: int) -> dict[str, np.ndarray]:
    """Keys shaped as the world emits them (float64, bool events), with random values."""
    rng = np.random.default_rng(seed)
    values = {"gps": rng.uniform(-5, 5, (n, 2)), "goal_vector": rng.uniform(-10, 10, (n, 2)),
              "lidar": rng.uniform(0, 4, (n, 36)), "velocity": rng.normal(0, 0.3, (n, 3)),
              "gyro": rng.normal(0, 2, (n, 3)), "upright": rng.uniform(0.5, 1, (n, 1)),
              "collision": rng.random((n, 1)) < 0.3, "geodesic_distance": rng.uniform(0, 20, (n, 1))}
    yaw = rng.uniform(-np.pi, np.pi, n)
    values["heading"] = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    values["lidar"][:3, :5] = 4.0  # the range cap
    return values


def _old_flat_observation(values: dict[str, np.ndarray], max_range: float = 4.0) -> np.ndarray:
    """The flat vector exactly as BatchedSimulator.flat_observation packed it before the keys were split out."""
    layout = (("gps", 1 / 5.0), ("heading", 1.0), ("goal_vector", 1 / 10.0), ("lidar", None), ("velocity", 1 / 0.5),
              ("gyro", 1 / 5.0), ("upright", 1.0), ("collision", 1.0))
    parts = [values[k] / max_range if scale is None else values[k] * scale for k, scale in layout]
    return np.concatenate(parts, axis=-1, dtype=np.float32)


def test_flat_observation_is_bit_identical_to_the_old_packing():
    values = _world_values(300, seed=2)
    expected = _old_flat_observation(values)
    td = TensorDict({k: torch.from_numpy(v) for k, v in values.items()}, batch_size=[300])
    out = FlatObservation()._call(td)["observation"]
    assert out.dtype == torch.float32 and out.shape == (300, 50)
    np.testing.assert_array_equal(out.numpy().view(np.uint32), expected.view(np.uint32))  # every bit
    np.testing.assert_array_equal(pack_observation(values, DEFAULT_OBSERVATION_KEYS,
                                                   [observation_scales()[k] for k in DEFAULT_OBSERVATION_KEYS]),
                                  expected)


def test_flat_observation_keys_scales_and_errors():
    td = TensorDict(gps=torch.tensor([[1.0, -2.0]], dtype=torch.float64), collision=torch.tensor([[True]]),
                    lidar=torch.tensor([[4.0, 2.0]], dtype=torch.float64), batch_size=[1])
    out = FlatObservation(["collision", "gps"], scales={"gps": 2.0}, out_key="flat")._call(td.clone())
    assert out["flat"].tolist() == [[1.0, 2.0, -4.0]] and "observation" not in out.keys()
    assert FlatObservation(["lidar"], lidar_range=8.0)._call(td.clone())["observation"].tolist() == [[0.5, 0.25]]
    with pytest.raises(ValueError, match="no scale for observation key.*'sonar'"):
        FlatObservation(["gps", "sonar"])
    with pytest.raises(ValueError, match="repeat"):
        FlatObservation(["gps", "gps"])
    with pytest.raises(KeyError, match="'heading'"):
        FlatObservation(["gps", "heading"])._call(td.clone())
    unbatched = TensorDict(gps=torch.tensor([5.0, 0.0]), batch_size=[])
    assert FlatObservation(["gps"]).forward(unbatched)["observation"].tolist() == [1.0, 0.0]


def test_flat_observation_spec():
    spec = Composite(gps=Unbounded(shape=(3, 2), dtype=torch.float64), collision=Categorical(2, shape=(3, 1),
                     dtype=torch.bool), lidar=Bounded(0.0, 4.0, shape=(3, 36), dtype=torch.float64), shape=(3,))
    out = FlatObservation(["gps", "lidar", "collision"]).transform_observation_spec(spec.clone())
    assert out["observation"].shape == (3, 39) and out["observation"].dtype == torch.float32
    with pytest.raises(KeyError, match="'heading'"):
        FlatObservation(["gps", "heading"]).transform_observation_spec(spec.clone())
    with pytest.raises(ValueError, match="lidar_range=4.0"):
        FlatObservation(["lidar"], lidar_range=6.0).transform_observation_spec(spec.clone())
    FlatObservation(["lidar"], scales={"lidar": 1 / 6.0}).transform_observation_spec(spec.clone())  # explicit: ok


# ---------------------------------------------------------------------------------------------------- rewards
def _random_reward_inputs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    geodesic = rng.uniform(0.0, 30.0, n)
    geodesic[:5] = [0.0, np.inf, np.nan, 40.0, 23.5]
    events = {k: rng.random(n) < 0.3 for k in ("collision", "fell", "reached_goal")}
    next_td = TensorDict(
        geodesic_distance=torch.tensor(geodesic[:, None], dtype=torch.float32),
        **{k: torch.tensor(v[:, None]) for k, v in events.items()},
        reward=torch.zeros(n, 1),
        batch_size=[n],
    )
    # ThesisReward sees the float32 distances the env would put in the TensorDict
    return next_td, events, next_td["geodesic_distance"][:, 0].double().numpy()


@pytest.mark.parametrize(
    "weights", [{}, {"collision": -7.0, "fall": -3.0, "goal": 42.0, "step_far": -2.0, "step_near": -0.5}],
)
def test_thesis_reward_equals_events_thesis_reward(weights):
    next_td, events, geodesic = _random_reward_inputs(400, seed=1)
    start = 23.5
    scheme = ThesisReward(**weights)
    expected = scheme(events, geodesic, start).astype(np.float32)
    transform = GuideDogReward(scheme, start_distance=start)
    assert transform.scheme is scheme  # one implementation: the transform calls the env's reward function
    out = transform._step(TensorDict(batch_size=[400]), next_td)
    assert out["reward"].dtype == torch.float32 and out["reward"].shape == (400, 1)
    np.testing.assert_array_equal(out["reward"][:, 0].numpy(), expected)
    # a float64 distance (the env's precision) is read at float32: the same rewards as the float32 keys
    wide = next_td.clone().set("geodesic_distance", next_td["geodesic_distance"].double())
    np.testing.assert_array_equal(transform._step(TensorDict(batch_size=[400]), wide)["reward"][:, 0].numpy(),
                                  expected)


def test_thesis_reward_weights_are_checked():
    with pytest.raises(ValueError, match="goal"):
        ThesisReward(goal=math.nan)
    with pytest.raises(TypeError, match="ThesisReward"):
        GuideDogReward({"goal": 1.0}, start_distance=1.0)


def test_thesis_reward_known_values_and_from_layout(layout):
    reward = GuideDogReward.from_layout(layout, ThesisReward(collision=-7.0))
    start = float(layout.geodesic_distance(layout.start_xy))
    assert reward.start_distance == start and reward.scheme.collision == -7.0 and reward.scheme.goal == 100.0
    td = TensorDict(geodesic_distance=torch.tensor([[0.0], [start / 2], [start], [2 * start]]),
                    **_events([4]), batch_size=[4])
    td["collision"][0] = True
    td["reached_goal"][1] = True
    td["fell"][3] = True
    out = reward._step(TensorDict(batch_size=[4]), td)["reward"][:, 0].tolist()
    assert out == pytest.approx([-1.0 - 7.0, -5.5 + 100.0, -10.0, -10.0 - 50.0])


def test_thesis_reward_unbatched_custom_out_key_and_missing_key():
    reward = GuideDogReward(start_distance=10.0, out_keys=["thesis_reward"])
    td = TensorDict(geodesic_distance=torch.tensor([5.0]), **_events([]), batch_size=[])
    assert td["collision"].shape == (1,)
    out = reward._step(TensorDict(batch_size=[]), td)
    assert out["thesis_reward"].shape == (1,) and out["thesis_reward"].item() == pytest.approx(-5.5)
    assert "reward" not in out.keys()
    spec = reward.transform_reward_spec(Composite(reward=Unbounded(shape=(1,)), shape=()))
    assert spec["thesis_reward"].shape == (1,)
    with pytest.raises(KeyError, match="reached_goal"):
        reward._step(TensorDict(batch_size=[]), td.exclude("reached_goal"))
    with pytest.raises(TypeError):
        GuideDogReward()  # start_distance has no silent default: it sets the whole penalty scale


def test_progress_reward_sign_and_values():
    reward = ProgressReward(k=2.0, step_cost=0.1)
    before = TensorDict(geodesic_distance=torch.tensor([[3.0], [3.0], [3.0]]), batch_size=[3])
    after = TensorDict(geodesic_distance=torch.tensor([[2.5], [3.5], [3.0]]), **_events([3]), batch_size=[3])
    out = reward._step(before, after)["reward"][:, 0]
    assert out[0] > 0 > out[1] and out.tolist() == pytest.approx([0.9, -1.1, -0.1])


def test_progress_reward_events_weights_and_terminal_potential():
    reward = ProgressReward(k=1.0, step_cost=0.0, collision=-2.0, fall=-4.0, goal=8.0)
    before = TensorDict(geodesic_distance=torch.tensor([[1.0], [1.0], [1.0], [math.inf]]), batch_size=[4])
    events = _events([4])
    events["collision"][0] = True
    events["fell"][1] = True
    events["reached_goal"][2] = True
    after = TensorDict(geodesic_distance=torch.tensor([[1.0], [1.0], [0.5], [2.0]]), **events, batch_size=[4])
    out = reward._step(before, after.clone())["reward"][:, 0]
    assert out.tolist() == pytest.approx([-2.0, -4.0, 8.5, 0.0])  # inf distance -> no progress, not nan
    exact = ProgressReward(k=1.0, step_cost=0.0, fall=-4.0, gamma=0.5, zero_terminal_potential=True)
    after["terminated"] = torch.tensor([[False], [True], [False], [False]])
    out = exact._step(before, after)["reward"][:, 0]
    assert out.tolist() == pytest.approx([1.0 - 0.5 - 1.0, 1.0 - 4.0, 1.0 - 0.25 + 10.0, 0.0])


def test_progress_reward_unbatched_and_missing_pre_step_distance():
    reward = ProgressReward()
    before = TensorDict(geodesic_distance=torch.tensor([2.0]), batch_size=[])
    after = TensorDict(geodesic_distance=torch.tensor([1.5]), **_events([]), batch_size=[])
    assert reward._step(before, after)["reward"].item() == pytest.approx(0.5 - 0.01)
    with pytest.raises(KeyError, match="pre-step"):
        reward._step(TensorDict(batch_size=[]), after)


def test_reward_forward_relabels_stored_transitions():
    reward = ProgressReward(k=1.0, step_cost=0.0)
    td = TensorDict(
        geodesic_distance=torch.tensor([[2.0], [2.0]]),
        next=TensorDict(geodesic_distance=torch.tensor([[1.0], [2.5]]), **_events([2]), reward=torch.zeros(2, 1),
                        batch_size=[2]),
        batch_size=[2],
    )
    assert reward(td)["next", "reward"][:, 0].tolist() == pytest.approx([1.0, -0.5])


def test_clearance_reward_prices_the_lidar_minimum_short_of_the_margin():
    term = ClearanceReward(weight=-4.0, margin=0.25)
    lidar = torch.tensor([[0.10, 3.0, 2.0], [0.30, 0.5, 4.0], [0.25, 1.0, 1.0]], dtype=torch.float64)
    after = TensorDict(lidar=lidar, reward=torch.full((3, 1), 0.5), batch_size=[3])
    out = term._step(TensorDict(batch_size=[3]), after)["reward"]
    assert out.dtype == torch.float32 and out[:, 0].tolist() == pytest.approx([0.5 - 4 * 0.15, 0.5, 0.5])
    with pytest.raises(KeyError, match="post-step scan"):
        term._step(TensorDict(batch_size=[3]), TensorDict(reward=torch.zeros(3, 1), batch_size=[3]))
    with pytest.raises(ValueError, match="margin must be >= 0"):
        ClearanceReward(-1.0, margin=-0.1)


def test_clearance_reward_config_keys_compose_after_the_scheme(layout):
    from guidedog.algorithms.common import reward_transform
    from guidedog.algorithms.ppo import PPOConfig
    from guidedog.config import apply_overrides

    assert isinstance(reward_transform(PPOConfig(), layout), ProgressReward)  # off: today's transform, alone
    cfg = apply_overrides(PPOConfig(), ["clearance_reward=-2", "clearance_margin=0.3"])
    composed = reward_transform(cfg, layout)
    assert isinstance(composed, Compose) and isinstance(composed[0], ProgressReward)
    assert (composed[1].weight, composed[1].margin) == (-2.0, 0.3)
    before = TensorDict(geodesic_distance=torch.tensor([[2.0]]), batch_size=[1])
    after = TensorDict(geodesic_distance=torch.tensor([[2.0]]), lidar=torch.tensor([[0.1, 1.0]]), **_events([1]),
                       batch_size=[1])
    assert composed._step(before, after)["reward"].item() == pytest.approx(-0.01 - 2 * 0.2)


# ---------------------------------------------------------------------------------------------------- statistics
def _obs(gps, lidar_min, **events):
    n = len(gps)
    lidar = torch.tensor(lidar_min, dtype=torch.float32)[:, None] + torch.tensor([0.0, 1.0, 2.0])
    flags = _events([n])
    flags.update({k: torch.tensor(v)[:, None] for k, v in events.items()})
    return dict(gps=torch.tensor(gps, dtype=torch.float32), lidar=lidar, **flags)


def test_episode_statistics_hand_made_sequence_with_partial_reset():
    stats = EpisodeStatistics()
    ep = "episode"
    td = stats._reset(None, TensorDict(**_obs([[0.0, 0.0], [1.0, 1.0]], [2.0, 3.0]), batch_size=[2]))
    assert td[ep, "steps"].tolist() == [[0.0], [0.0]] and td[ep, "min_clearance"].tolist() == [[2.0], [3.0]]

    def step(td, gps, lidar_min, reward, **events):
        nxt = TensorDict(**_obs(gps, lidar_min, **events), reward=torch.tensor(reward)[:, None], batch_size=[2])
        return stats._step(td, nxt)

    # step 1: robot 0 moves 3-4-5 = 5 m and bumps; robot 1 moves 1 m
    nxt = step(td, [[3.0, 4.0], [1.0, 2.0]], [1.5, 4.0], [-1.0, 2.0], collision=[True, False])
    td = nxt.clone()  # what step_mdp hands the next step
    # step 2: robot 0 reaches the goal, robot 1 bumps twice in a row (second bump below)
    nxt = step(td, [[3.0, 4.0], [1.0, 2.0]], [0.5, 0.25], [10.0, -1.0],
               collision=[False, True], reached_goal=[True, False])
    assert nxt[ep, "steps"].tolist() == [[2.0], [2.0]]
    assert nxt[ep, "return"].tolist() == [[9.0], [1.0]]
    assert nxt[ep, "collisions"].tolist() == [[1.0], [1.0]]
    assert nxt[ep, "reached_goal"].tolist() == [[1.0], [0.0]]
    assert nxt[ep, "path_length"].tolist() == [[5.0], [1.0]]
    assert nxt[ep, "min_clearance"].tolist() == [[0.5], [0.25]]
    # robot 0 is done: reset only it ("_reset" mask), with the full previous counters present
    td = nxt.clone()
    td["_reset"] = torch.tensor([[True], [False]])
    reset_obs = TensorDict(**_obs([[-4.0, -4.0], [1.0, 2.0]], [2.5, 0.25]), batch_size=[2])
    td = stats._reset(td, reset_obs)
    assert td[ep, "steps"].tolist() == [[0.0], [2.0]] and td[ep, "return"].tolist() == [[0.0], [1.0]]
    assert td[ep, "min_clearance"].tolist() == [[2.5], [0.25]] and td[ep, "reached_goal"].tolist() == [[0.0], [0.0]]
    nxt = step(td, [[-4.0, -4.0], [1.0, 2.0]], [2.0, 1.0], [0.5, -1.0], collision=[False, True],
                timed_out=[False, True])
    assert nxt[ep, "steps"].tolist() == [[1.0], [3.0]]
    assert nxt[ep, "return"].tolist() == [[0.5], [0.0]]
    assert nxt[ep, "collisions"].tolist() == [[0.0], [2.0]]
    assert nxt[ep, "timed_out"].tolist() == [[0.0], [1.0]]
    assert nxt[ep, "path_length"].tolist() == [[0.0], [1.0]]
    assert nxt[ep, "min_clearance"].tolist() == [[2.0], [0.25]]
    for name in EpisodeStatistics.STATS:
        assert nxt[ep, name].dtype == torch.float32 and nxt[ep, name].shape == (2, 1)


def test_episode_statistics_unbatched_and_missing_key():
    stats = EpisodeStatistics(prefix="ep")
    reset = TensorDict(gps=torch.zeros(2), lidar=torch.tensor([3.0, 1.0]), batch_size=[])
    td = stats._reset(TensorDict(batch_size=[]), reset)
    assert td["ep", "min_clearance"].tolist() == [1.0]
    nxt = TensorDict(gps=torch.tensor([0.3, 0.4]), lidar=torch.tensor([0.7, 2.0]), reward=torch.tensor([1.5]),
                     **_events([], fell=True), batch_size=[])
    out = stats._step(td, nxt)
    assert out["ep", "path_length"].item() == pytest.approx(0.5) and out["ep", "fell"].item() == 1.0
    assert out["ep", "min_clearance"].item() == pytest.approx(0.7) and out["ep", "return"].shape == (1,)
    with pytest.raises(KeyError, match="timed_out"):
        stats._step(td, nxt.exclude("timed_out"))


# ---------------------------------------------------------------------------------------------------- TorchRL wiring
class CorridorEnv(EnvBase):
    """A 1-D corridor from x = -2 to the goal at x = +2 (0.5 m per forward action); a wall at x = -2.5.

    Actions: 0 forward, 1 back, 2/3 wait. Provides the guide-dog keys the transforms read, nothing else.
    """

    GOAL, START, WALL, STEP = 2.0, -2.0, -2.5, 0.5

    def __init__(self, batch_size=(2,), max_steps: int = 10):
        super().__init__(batch_size=torch.Size(batch_size))
        bs = self.batch_size
        self.max_steps = max_steps
        self.observation_spec = Composite(
            gps=Unbounded(shape=(*bs, 2)),
            heading=Unbounded(shape=(*bs, 2)),
            lidar=Unbounded(shape=(*bs, 4)),
            geodesic_distance=Unbounded(shape=(*bs, 1)),
            **{k: Categorical(2, shape=(*bs, 1), dtype=torch.bool) for k in EVENTS},
            shape=bs,
        )
        self.action_spec = Categorical(4, shape=bs)
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.done_spec = Composite(
            {k: Categorical(2, shape=(*bs, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")},
            shape=bs,
        )
        self.x = torch.full(bs, self.START)
        self.steps = torch.zeros(bs, dtype=torch.int64)

    def _observe(self, **events) -> TensorDict:
        bs = self.batch_size
        d = (self.GOAL - self.x).clamp_min(0.0)
        return TensorDict(
            gps=torch.stack([self.x, torch.zeros_like(self.x)], -1),
            heading=torch.tensor([1.0, 0.0]).expand(*bs, 2).clone(),
            lidar=torch.stack([d + 0.1, *(torch.full_like(d, v) for v in (1.0, 2.0, 3.0))], -1),
            geodesic_distance=d[..., None],
            **{k: events.get(k, torch.zeros(bs, dtype=torch.bool))[..., None] for k in EVENTS},
            batch_size=bs,
        )

    def _reset(self, tensordict=None, **kwargs):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask.reshape(self.batch_size)
        self.x = torch.where(mask, torch.full_like(self.x, self.START), self.x)
        self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        out = self._observe()
        for key in ("done", "terminated", "truncated"):
            out[key] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict):
        action = tensordict["action"]
        dx = torch.where(action == 0, self.STEP, torch.where(action == 1, -self.STEP, 0.0))
        target = self.x + dx
        collision = target < self.WALL - 1e-6
        self.x = torch.where(collision, self.x, target)
        self.steps = self.steps + 1
        reached = self.x >= self.GOAL - 1e-6
        timed_out = (self.steps >= self.max_steps) & ~reached
        out = self._observe(collision=collision, reached_goal=reached, timed_out=timed_out)
        out["reward"] = torch.zeros(*self.batch_size, 1)
        out["terminated"] = reached[..., None]
        out["truncated"] = timed_out[..., None]
        out["done"] = (reached | timed_out)[..., None]
        return out

    def _set_seed(self, seed):
        return seed


def _stack(batch_size=(2,)):
    return TransformedEnv(
        CorridorEnv(batch_size),
        Compose(FlatObservation(["gps", "heading", "lidar", "collision"]), GridDiscretisation(shape=(10, 10),
                heading_bins=4), ProgressReward(), EpisodeStatistics()),
    )


@pytest.mark.parametrize("batch_size", [(3,), ()])
def test_check_env_specs_on_transformed_env(batch_size):
    env = _stack(batch_size)
    check_env_specs(env, seed=0)
    assert env.observation_spec["state"].space.n == 400
    assert ("episode", "min_clearance") in env.full_state_spec.keys(True, True)
    assert env.full_reward_spec["reward"].shape == (*batch_size, 1)
    assert env.observation_spec["observation"].shape == (*batch_size, 2 + 2 + 4 + 1)


def test_rollout_partial_reset_keeps_other_counters():
    env = _stack((2,))

    def policy(td):  # robot 0 walks to the goal (8 steps); robot 1 backs into the wall until the timeout (10)
        return td.set("action", torch.tensor([0, 1]))

    data = env.rollout(12, policy, break_when_any_done=False).permute(1, 0)  # rollout stacks time last: (T, N)
    nxt = data["next"]
    steps = nxt["episode", "steps"][:, :, 0]
    assert steps[:, 0].tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 1, 2, 3, 4]  # robot 0 reset after its 8th step only
    assert steps[:, 1].tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 1, 2]
    assert nxt["done"][7, 0] and nxt["episode", "reached_goal"][7, 0].item() == 1.0
    assert nxt["episode", "path_length"][7, 0].item() == pytest.approx(4.0)
    assert nxt["episode", "min_clearance"][7, 0].item() == pytest.approx(0.1)
    assert nxt["episode", "collisions"][7, 0].item() == 0.0
    assert nxt["episode", "return"][7, 0].item() == pytest.approx(nxt["reward"][:8, 0].sum().item())
    assert nxt["reward"][7, 0].item() == pytest.approx(0.5 - 0.01 + 10.0)
    assert nxt["done"][9, 1] and nxt["episode", "timed_out"][9, 1].item() == 1.0
    assert nxt["episode", "collisions"][9, 1].item() == 9.0 and nxt["episode", "path_length"][9, 1].item() == 0.5
    # the first step after robot 0's reset starts from the reset distance (4 m), not from the goal
    assert data["geodesic_distance"][8, 0].item() == pytest.approx(4.0)
    assert nxt["reward"][8, 0].item() == pytest.approx(0.5 - 0.01)
    assert nxt["state"].shape == (12, 2) and nxt["cell"][0, 0].tolist() == [5, 2]
