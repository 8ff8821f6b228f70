"""Arcs (``arcs=True``): two more macros that turn while they walk, on both bodies, and a world without them
unchanged."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # dm_control probes a GL backend on import

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.envs import BASIC_MACROS, GaitConfig, Macro, control_tables, make_env  # noqa: E402
from guidedog.envs.bodies import FastBodyDriver  # noqa: E402
from guidedog.envs.fast_body import FastMotion  # noqa: E402
from guidedog.training import train  # noqa: E402
from guidedog.training.evaluation import load_run  # noqa: E402

OPEN = ge.Layout.from_text("\n".join(["#" * 14] + ["#" + "." * 12 + "#"] * 5 + ["#" + "." * 5 + "S" + "." * 5 + "G#"]
                                     + ["#" + "." * 12 + "#"] * 5 + ["#" * 14]), shape=(13, 14), name="open")


def test_arc_tables_are_forward_plus_a_turn_sweep_and_leave_the_four_macros_alone():
    basic, arcs = control_tables(GaitConfig()), control_tables(GaitConfig(arcs=True))
    assert basic.shape[0] == GaitConfig().num_macros == BASIC_MACROS == 4 and arcs.shape[0] == 6
    assert GaitConfig().macros == tuple(Macro)[:4] and GaitConfig(arcs=True).macros == tuple(Macro)
    np.testing.assert_array_equal(arcs[:4], basic)  # the thesis's macros are the same controls with arcs on
    yaw = arcs[..., 0::3]
    sweep = yaw[Macro.TURN_RIGHT] / GaitConfig().turn_yaw  # the turns' rotational sweep per unit amplitude
    arc_yaw = GaitConfig().arc_yaw
    np.testing.assert_allclose(yaw[Macro.ARC_LEFT], yaw[Macro.FORWARD] - arc_yaw * sweep, atol=1e-12)
    np.testing.assert_allclose(yaw[Macro.ARC_RIGHT], yaw[Macro.FORWARD] + arc_yaw * sweep, atol=1e-12)
    np.testing.assert_array_equal(arcs[Macro.ARC_LEFT, :, 1::3], arcs[Macro.FORWARD, :, 1::3])  # same lift wave
    with pytest.raises(ValueError, match="forward_yaw \\+ arc_yaw"):
        GaitConfig(arcs=True, arc_yaw=0.9)


@pytest.mark.parametrize("body", ["quadruped", "fast"])
def test_an_arc_turns_toward_its_side_while_it_walks(body):
    sim = ge.BatchedSimulator(OPEN, num_envs=2, seed=0, body=body, arcs=True)
    obs = sim.reset()
    yaw0, xy0 = np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0]), obs["gps"].copy()
    for _ in range(4):
        obs = sim.step(np.array([Macro.ARC_LEFT, Macro.ARC_RIGHT]))
    turned = np.degrees(np.angle(np.exp(1j * (np.arctan2(obs["heading"][:, 1], obs["heading"][:, 0]) - yaw0))))
    walked = np.linalg.norm(obs["gps"] - xy0, axis=1)
    assert (turned[0] > 30) and (turned[1] < -30)  # ~13.8 degrees a macro after the first
    assert np.abs(turned).max() < 70  # less than an on-the-spot turn's 4 x 27.5
    assert (walked > 0.15).all()  # ~7-8 cm a macro: it walks as it turns
    assert not obs["collision"].any()


def test_the_action_spaces_grow_and_a_world_without_arcs_refuses_one():
    assert make_env("simple", num_envs=2, seed=0, arcs=True).action_spec.n == 6
    assert make_env("simple", num_envs=2, seed=0).action_spec.n == 4
    assert ge.load("simple", seed=0, arcs=True).action_spec().num_values == 6
    with pytest.raises(ValueError, match=r"macro indices in \[0, 4\)"):
        ge.BatchedSimulator("simple", num_envs=1, seed=0).step(np.array([Macro.ARC_LEFT]))


def test_the_fast_body_has_a_fitted_six_macro_model():
    motion = FastMotion.fitted(arcs=True)
    assert motion.num_macros == 6 and FastMotion().num_macros == 4
    np.testing.assert_array_less(0.05, motion.mean[Macro.FORWARD, [Macro.ARC_LEFT, Macro.ARC_RIGHT], 0])
    left, right = motion.mean[Macro.ARC_LEFT, [Macro.ARC_LEFT, Macro.ARC_RIGHT], 2]
    assert np.radians(10) < left < np.radians(18) and -np.radians(18) < right < -np.radians(4)
    with pytest.raises(ValueError, match="motion model has 4 macros, the gait 6"):
        FastBodyDriver(GaitConfig(arcs=True), FastMotion())


def test_n1_batched_matches_its_dm_control_task_with_arcs():
    sim = ge.BatchedSimulator("dynamic", num_envs=1, seed=3, body="fast", arcs=True)
    env = ge.load("dynamic", seed=3, body="fast", arcs=True)
    obs, ts = sim.reset(), env.reset()
    for action in np.random.default_rng(0).integers(0, 6, size=30):
        obs, ts = sim.step(np.array([action])), env.step(int(action))
        np.testing.assert_array_equal(obs["gps"][0], ts.observation["gps"])
        np.testing.assert_array_equal(obs["lidar"][0], ts.observation["lidar"])


@pytest.mark.parametrize("algo", ["q", "dqn", "ppo", "hybrid_q"])
def test_every_algorithm_trains_and_evaluates_with_arcs(algo, tmp_path):
    tiny = {"q": dict(total_frames=200), "hybrid_q": dict(total_frames=200),
            "dqn": dict(total_frames=256, frames_per_batch=32, learning_starts=64, batch_size=32, replay_size=1000),
            "ppo": dict(total_frames=256, frames_per_batch=128, minibatch_size=64, epochs=1)}[algo]
    summary = train(algo, layout="simple", arcs=True, body="fast", num_envs=4, time_limit=25, eval_episodes=1,
                    progress=False, media=False, run_dir=str(tmp_path), **tiny)
    assert summary["frames"] >= tiny["total_frames"]
    run = load_run(tmp_path)  # the final policy on the quadruped (eval_body), with arcs
    assert run.cfg.arcs and run.env.action_spec.n == 6
    with torch.no_grad():
        values = run.parts.policy(run.env.reset())
    assert 0 <= int(values["action"].max()) < 6
    assert values["logits" if algo == "ppo" else "action_value"].shape[-1] == 6
