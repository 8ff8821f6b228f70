"""Recipes end to end on tiny budgets, resume, config errors, the registry and checkpoints."""

import json

import pytest
import torch
from run_checks import StopAt, assert_same_modules, rows, timeless_rows  # tests/run_checks.py
from scripts import load_recipe  # tests/scripts.py

from guidedog.algorithms import Algorithm, available, get_algorithm, register
from guidedog.algorithms.registry import _REGISTRY
from guidedog.config import ConfigError, apply_overrides, help_text, parse_cli
from guidedog.training import Hook, train, train_from_cli
from guidedog.training.checkpoint import CheckpointError, load_checkpoint
from guidedog.training.hooks.evaluation import EvaluationHook
from guidedog.training.run_folder import RunFolder, RunFolderError

TINY = ["num_envs=4", "time_limit=25", "eval_episodes=2", "progress=false", "media=false"]
PER_ALGO = {"q": ["total_frames=200"], "dqn": ["total_frames=256", "frames_per_batch=32", "learning_starts=64",
                                               "batch_size=32", "replay_size=1000"],
            "ppo": ["total_frames=256", "frames_per_batch=128", "minibatch_size=64", "epochs=1"]}



PER_ALGO["hybrid_q"] = PER_ALGO["q"]


@pytest.mark.parametrize("name, extra", [("q_dynamic", ()), ("q_dynamic", ("consistent=true",)),
                                         ("q_dynamic", ("action_gap=0.5",)), ("q_dynamic", ("n_steps=2",)),
                                         ("dqn_dynamic", ()), ("ppo_dynamic", ()), ("ppo_dynamic", ("frame_stack=2",)),
                                         ("hybrid_q_dynamic", ())])
def test_recipe_composes_the_same_run_as_train(name, extra, tmp_path):
    """Each recipe spells out the composition (world, transforms, modules, loss, trainer): it must be the run
    the registered algorithm trains, bit for bit, or the two have drifted apart (also with the options a recipe
    passes on to its parts: tabular Q's operators and n-step targets)."""
    recipe = load_recipe(name)
    algo = name.removesuffix("_dynamic")
    args = [*TINY, *PER_ALGO[algo], "curriculum_start=0.9", "curriculum_end=0.5", "curriculum_frames=100", *extra]
    trainer = recipe.main([*args, f"run_dir={tmp_path / 'recipe'}"])
    summary = train_from_cli(get_algorithm(algo).default_config(layout="dynamic"),
                             [*args, f"run_dir={tmp_path / 'train'}"])
    assert trainer.frames == summary["frames"] >= int(PER_ALGO[algo][0].split("=")[1])
    for item in ("config.json", "episodes.csv", "evaluations.csv", "summary.json", "checkpoints/last.pt",
                 "checkpoints/best.pt", "plots/reward.png"):
        assert (tmp_path / "recipe" / item).exists(), item
    saved = json.loads((tmp_path / "recipe" / "config.json").read_text())
    assert saved["layout"] == "dynamic" and saved["algorithm"] == algo
    recipe_rows, train_rows = rows(tmp_path / "recipe" / "episodes.csv"), rows(tmp_path / "train" / "episodes.csv")
    assert recipe_rows and recipe_rows == train_rows
    assert len({row["start_distance"] for row in recipe_rows}) > 1  # curriculum on: starts vary
    assert_same_modules(tmp_path / "recipe", tmp_path / "train")  # the same updates too


def test_run_writes_media(tmp_path):
    summary = train("q", layout="simple", total_frames=100, num_envs=4, time_limit=15, eval_episodes=1,
                    progress=False, run_dir=str(tmp_path))
    assert (tmp_path / "trajectory.png").stat().st_size > 1000
    assert (tmp_path / "greedy.gif").stat().st_size > 1000
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "greedy.gif", index=None)
    # the top-down camera sees the whole arena: floor and walls everywhere, no black void
    assert (frames.max(axis=-1) < 20).mean() < 0.05
    assert summary["greedy_episode"]["steps"] <= 15


class CrashAfter(Hook):
    """Raises in the batch after the first checkpoint, once its records are written: a crash that leaves
    episodes.csv rows the checkpoint never saw."""

    name = "crash"

    def __init__(self):
        self.armed = False

    def on_update(self, trainer):
        if self.armed:
            raise KeyboardInterrupt("simulated crash")
        self.armed = "evaluation" in trainer.state


def test_resume_continues_the_saved_run_and_cuts_records_back(tmp_path):
    run_dir = tmp_path / "run"
    args = dict(layout="simple", num_envs=4, time_limit=10, train_time_limit=4, eval_episodes=1, progress=False,
                media=False, total_frames=512, frames_per_batch=32, learning_starts=64, batch_size=32,
                replay_size=1000, eval_every=64, lr=1e-3, run_dir=str(run_dir))
    with pytest.raises(KeyboardInterrupt):
        train("dqn", hooks=[CrashAfter()], **args)
    state = load_checkpoint(run_dir)
    crashed = rows(run_dir / "episodes.csv")
    assert int(crashed[-1]["episode"]) > state["counters"]["episodes"]  # rows the checkpoint never saw
    # another process cannot train in a locked folder; the crashed process released it
    with pytest.raises(RunFolderError, match="already holds a run"):
        train("dqn", **args)
    with pytest.raises(ConfigError, match="lr=0.0005 differs from the saved run's 0.001"):
        train("dqn", resume=str(run_dir), lr=5e-4, progress=False)

    seen = {}

    class Inspect(Hook):
        def on_start(self, trainer):
            seen["frames"] = trainer.frames
            seen["weights"] = {k: v.clone() for k, v in trainer.modules["loss"].state_dict().items()}
            seen["adam_steps"] = [s["step"].item() for s in trainer.optimizers["optimizer"].state.values()]
            seen["num_envs"] = trainer.env.batch_size[0]

    # only budget keys on the command line: everything else comes from the saved config.json
    summary = train("dqn", resume=str(run_dir), total_frames=640, progress=False, hooks=[Inspect()])
    assert seen["frames"] == state["counters"]["frames"] and seen["num_envs"] == 4
    for k, v in state["modules"]["loss"].items():
        assert torch.equal(seen["weights"][k], v), k
    assert seen["adam_steps"] and seen["adam_steps"] == [s["step"].item() for s in
                                                          state["optimizers"]["optimizer"]["state"].values()]
    assert summary["frames"] == 640
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["total_frames"] == 512 and saved["lr"] == 1e-3  # config.json is never rewritten
    records = rows(run_dir / "episodes.csv")
    assert [int(r["episode"]) for r in records] == list(range(1, len(records) + 1))
    frames = [int(r["frames"]) for r in records]
    assert frames == sorted(frames) and frames[-1] > state["counters"]["frames"]
    aside = rows(run_dir / "episodes.after_checkpoint.csv")
    assert [r["episode"] for r in aside] == [r["episode"] for r in crashed[state["counters"]["episodes"]:]]
    evaluations = [int(r["frames"]) for r in rows(run_dir / "evaluations.csv")]
    assert evaluations == sorted(set(evaluations))


def test_a_locked_run_folder_refuses_a_second_trainer(tmp_path):
    first = RunFolder(tmp_path)
    first.lock()
    with pytest.raises(RunFolderError, match=r"locked: another process \(pid \d+\) is training in it"):
        RunFolder(tmp_path).lock()
    first.unlock()
    RunFolder(tmp_path).lock()  # free again


class StopAtSuccess(Hook):
    """A user's hook: a custom metric and early stopping, no library edits."""

    name = "stop_at"

    def __init__(self, episodes):
        self.episodes, self.calls = episodes, 0

    def on_update(self, trainer):
        self.calls += 1
        trainer.metrics["custom/batches"] = self.calls
        if trainer.episodes >= self.episodes:
            trainer.stop(f"{trainer.episodes} episodes")


def test_a_user_hook_adds_a_metric_and_stops_training(tmp_path):
    hook = StopAtSuccess(episodes=6)
    summary = train("q", layout="simple", total_frames=10_000, num_envs=4, time_limit=8, eval_episodes=1,
                    progress=False, media=False, run_dir=str(tmp_path), hooks=[hook])
    assert summary["stop_reason"].endswith("episodes") and 6 <= summary["episodes"] < 10
    assert summary["frames"] == hook.calls * 4 < 10_000
    logged = (tmp_path / "metrics" / "scalars" / "custom" / "batches.csv").read_text().splitlines()
    assert len(logged) == hook.calls
    assert "stop_at" in load_checkpoint(tmp_path)["hooks"]


def test_config_overrides_and_errors():
    cfg = get_algorithm("dqn").default_config()
    new = apply_overrides(cfg, ["total_frames=1e4", "hidden=[32,16]", "double_dqn=false", "lr=0.001"])
    assert new.total_frames == 10_000 and new.hidden == (32, 16) and new.double_dqn is False and new.lr == 1e-3
    with pytest.raises(ConfigError, match="unknown config key 'totl_frames'; did you mean total_frames"):
        apply_overrides(cfg, ["totl_frames=5"])
    with pytest.raises(ConfigError, match="'num_envs': expected int, got 'many'"):
        apply_overrides(cfg, ["num_envs=many"])
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_overrides(cfg, ["total_frames"])
    assert "eval_every" in help_text(cfg) and "replay_size" in help_text(cfg)
    with pytest.raises(SystemExit):
        parse_cli(cfg, ["--help"])
    with pytest.raises(SystemExit, match="unknown config key"):
        parse_cli(cfg, ["nope=1"])


@pytest.fixture
def registry_snapshot():
    """Plug-ins a test registers leave the global registry when it ends."""
    before = dict(_REGISTRY)
    yield
    _REGISTRY.clear()
    _REGISTRY.update(before)


def test_registry_and_plugins(registry_snapshot, tmp_path):
    assert {"q", "dqn", "ppo"} <= set(available())
    with pytest.raises(KeyError, match="unknown algorithm 'dqm'; did you mean dqn"):
        get_algorithm("dqm")
    dqn = get_algorithm("dqn")
    plugin = Algorithm("dqn_plugin_test", dqn.config_cls, dqn.build, dqn.transforms, "off_policy")
    register(plugin)
    assert get_algorithm("dqn_plugin_test") is plugin
    with pytest.raises(ValueError, match="already registered"):
        register(Algorithm("dqn_plugin_test", dqn.config_cls, dqn.build, dqn.transforms, "off_policy"))
    with pytest.raises(ValueError, match="family"):
        Algorithm("x", dqn.config_cls, dqn.build, dqn.transforms, "evolutionary")
    assert train(plugin, layout="simple", total_frames=64, frames_per_batch=32, learning_starts=32, batch_size=16,
                 num_envs=4, time_limit=8, eval_episodes=1, progress=False, media=False,
                 run_dir=str(tmp_path))["algorithm"] == "dqn_plugin_test"


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad, modules={}, optimizers={}, expect={})
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", modules={}, optimizers={}, expect={})
    train("q", layout="simple", total_frames=40, num_envs=4, time_limit=10, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path / "q"))
    with pytest.raises(CheckpointError, match="algorithm='q', not 'dqn'"):
        load_checkpoint(tmp_path / "q", modules={}, optimizers={}, expect={"algorithm": "dqn"})


def test_episode_budget_stops_the_run(tmp_path):
    summary = train("q", layout="simple", total_frames=100_000, max_episodes=3, num_envs=4, time_limit=10,
                    eval_episodes=1, progress=False, media=False, run_dir=str(tmp_path))
    assert 3 <= summary["episodes"] < 3 + 4  # stops in the batch that finished the third episode
    assert summary["frames"] < 100_000


def test_train_time_limit_shortens_training_episodes_only(tmp_path):
    summary = train("q", layout="simple", total_frames=64, num_envs=4, time_limit=10, train_time_limit=4,
                    eval_episodes=1, progress=False, media=False, run_dir=str(tmp_path))
    steps = {int(r["steps"]) for r in rows(tmp_path / "episodes.csv")}
    assert steps == {4}  # 16 steps per env: four 4-step training episodes each
    assert summary["final_greedy_eval"]["steps"] == 10  # evaluation keeps the full time_limit
    with pytest.raises(ValueError, match="train_time_limit"):
        train("q", layout="simple", total_frames=8, num_envs=4, train_time_limit=-1, progress=False, media=False,
              run_dir=str(tmp_path / "bad"))


def test_tabular_q_with_replay_updates_online_and_from_replay(tmp_path, monkeypatch):
    from guidedog.objectives import TabularQLoss

    sizes = []
    original = TabularQLoss.forward

    def counting(self, td):
        sizes.append(td.numel())
        return original(self, td)

    monkeypatch.setattr(TabularQLoss, "forward", counting)
    train("q", layout="simple", total_frames=40, num_envs=2, time_limit=10, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path / "online"), replay_size=0)
    assert sizes == [2] * 20  # one update per collected batch of 2 transitions
    sizes.clear()
    train("q", layout="simple", total_frames=40, num_envs=2, time_limit=10, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path / "replay"), replay_size=100, batch_size=8, updates_per_batch=3)
    assert sizes == [2, 8, 8, 8] * 20  # the fresh batch, then 3 replayed minibatches


@pytest.mark.parametrize("cells", ["route", "free"])
def test_curriculum_cells_choose_where_curriculum_starts_lie(cells):
    import numpy as np

    from guidedog.envs import resolve_layout
    from guidedog.training.run import build_env

    algo = get_algorithm("ppo")
    cfg = algo.config_cls(layout="simple", curriculum_start=1.0, curriculum_end=1.0, curriculum_cells=cells)
    layout = resolve_layout("simple")
    env = build_env(cfg, algo, layout, 24, 0, curriculum=True)
    starts = env.reset()["gps"].numpy()
    route = layout.centred(layout.shortest_path())
    off_route = np.linalg.norm(starts[:, None] - route[None], axis=-1).min(-1) > 0.4
    assert off_route.any() == (cells == "free")  # free: side passages too; route: only the A* route's cells
    env.close()
    cfg.curriculum_cells = "anywhere"
    with pytest.raises(ValueError, match="curriculum_cells"):
        build_env(cfg, algo, layout, 1, 0, curriculum=True)


def test_the_curriculum_reaches_collector_worker_processes(tmp_path):
    """Annealed from 1 to 0 under a MultiSyncCollector with 2 workers: early episodes start anywhere, late ones
    only at the fixed start, so the probability reached the env copies inside the worker processes."""
    summary = train("q", layout="simple", num_envs=2, num_workers=2, total_frames=256, time_limit=8,
                    train_time_limit=2, curriculum_start=1.0, curriculum_end=0.0, curriculum_frames=64,
                    curriculum_cells="free", eval_episodes=1, progress=False, media=False, run_dir=str(tmp_path))
    records = rows(tmp_path / "episodes.csv")
    assert summary["frames"] == 256 and len(records) == 128
    fixed = float(records[-1]["start_distance"])
    early = {float(r["start_distance"]) for r in records if int(r["frames"]) <= 16}
    late = {float(r["start_distance"]) for r in records if int(r["frames"]) > 96}
    assert len(early) > 3 and late == {fixed}


# batches and minibatches small enough for a 256-frame run to update several times
TINY_LEARNERS = {"dqn": dict(frames_per_batch=32, learning_starts=64, batch_size=32, replay_size=1000),
                 "ppo": dict(frames_per_batch=64, minibatch_size=32, epochs=1)}


@pytest.mark.parametrize("algo", ["q", "dqn", "ppo", "hybrid_q"])
def test_a_run_stopped_halfway_and_resumed_equals_the_unbroken_run(algo, tmp_path):
    """Bit for bit: the checkpoint holds modules, optimisers, replay, every RNG, every sub-env's physics,
    pedestrians and streams, the collector's carried tensordict, schedules and counters."""
    common = dict(layout="dynamic", num_envs=4, time_limit=20, train_time_limit=10, eval_episodes=2, progress=False,
                  media=False, total_frames=256, eval_every=128, curriculum_start=0.9, curriculum_end=0.1,
                  curriculum_frames=256, **TINY_LEARNERS.get(algo, {}))
    train(algo, run_dir=str(tmp_path / "whole"), **common)
    train(algo, run_dir=str(tmp_path / "split"), hooks=[StopAt(128)], **common)
    assert load_checkpoint(tmp_path / "split")["counters"]["frames"] == 128
    train(algo, resume=str(tmp_path / "split"), progress=False)
    for name in ("episodes.csv", "evaluations.csv"):
        assert timeless_rows(tmp_path / "whole" / name) == timeless_rows(tmp_path / "split" / name), name
    assert_same_modules(tmp_path / "whole", tmp_path / "split")


@pytest.mark.parametrize("algo", ["ppo", "dqn"])
def test_periodic_evaluations_leave_training_unchanged(algo, tmp_path):
    """Evaluations walk their own env from their own seed: how often they run changes nothing the run learns, so a
    recipe may evaluate less often to save wall time without retraining to know it."""
    common = dict(layout="dynamic", num_envs=4, time_limit=20, train_time_limit=10, eval_episodes=2, progress=False,
                  media=False, total_frames=256, **TINY_LEARNERS[algo])
    train(algo, run_dir=str(tmp_path / "often"), eval_every=64, **common)
    train(algo, run_dir=str(tmp_path / "end"), eval_every=0, **common)
    assert len(rows(tmp_path / "often" / "evaluations.csv")) > len(rows(tmp_path / "end" / "evaluations.csv"))
    often = timeless_rows(tmp_path / "often" / "episodes.csv")
    assert often and often == timeless_rows(tmp_path / "end" / "episodes.csv")
    assert_same_modules(tmp_path / "often", tmp_path / "end")


def test_world_options_of_the_config_reach_the_training_and_evaluation_envs(tmp_path):
    seen = {}

    class Look(Hook):
        def on_start(self, trainer):
            seen["train"] = trainer.env.base_env.sim.crowd.pedestrian_avoidance
            seen["eval"] = trainer.hook_named("evaluation").env.base_env.sim.crowd.pedestrian_avoidance

    train("q", layout="dynamic", total_frames=16, num_envs=4, time_limit=8, eval_episodes=1, progress=False,
          media=False, run_dir=str(tmp_path), pedestrian_avoidance="sidestep", hooks=[Look()])
    assert seen == {"train": "sidestep", "eval": "sidestep"}
    with pytest.raises(ConfigError, match="expected one of stop | sidestep"):
        train("q", pedestrian_avoidance="dodge")


def test_a_config_saved_before_a_key_existed_loads_as_that_run_trained(tmp_path):
    """Keys newer than a run take their ``legacy`` value (what the run did), not today's default: PPO's end_on
    default is [collision] and eval_body's quadruped, but a run saved before either existed trained with no end_on
    and evaluated on its own body. A newer key without a legacy value (n_steps) takes its default."""
    from guidedog.config import config_json, load_config

    ppo = get_algorithm("ppo").config_cls
    saved = json.loads(config_json(ppo(layout="simple", body="fast")))
    del saved["end_on"], saved["eval_body"], saved["seed"]
    path = tmp_path / "config.json"
    path.write_text(json.dumps(saved))
    old = load_config(ppo, path)
    assert old.end_on == () and old.eval_body == "same" and old.body == "fast" and old.seed == ppo().seed
    assert ppo().end_on == ("collision",) and ppo().eval_body == "quadruped"  # what a new run gets
    q = get_algorithm("q").config_cls
    saved = json.loads(config_json(q()))
    del saved["n_steps"]
    path.write_text(json.dumps(saved))
    assert load_config(q, path).n_steps == 1


class ThreadSpy(Hook):
    """Torch's thread count where the env collects (after each batch) and inside the updater's update."""

    name = "thread_spy"

    def __init__(self):
        self.collecting, self.updating = set(), set()

    def on_batch(self, trainer, batch):
        self.collecting.add(torch.get_num_threads())


@pytest.mark.parametrize("update_threads, expected", [(0, {1}), (2, {2})])
def test_update_threads_hold_for_the_gradient_steps_only(update_threads, expected, tmp_path, monkeypatch):
    from guidedog.training.updaters import OnPolicyUpdater

    spy, update = ThreadSpy(), OnPolicyUpdater.update

    def spied(self, batch, frames):
        spy.updating.add(torch.get_num_threads())
        return update(self, batch, frames)

    monkeypatch.setattr(OnPolicyUpdater, "update", spied)
    before = torch.get_num_threads()
    train("ppo", layout="simple", run_dir=str(tmp_path), num_envs=2, time_limit=10, eval_every=0, progress=False,
          media=False, total_frames=128, frames_per_batch=64, minibatch_size=32, epochs=1, torch_threads=1,
          update_threads=update_threads, hooks=[spy])
    assert spy.collecting == {1} and spy.updating == expected
    assert torch.get_num_threads() == before  # restored after the run


def test_a_resumed_evaluations_csv_keeps_its_columns(tmp_path):
    """A run saved before a measure was added resumes under code that reports it: the new row is written under
    the file's own header (the new measure left out, a dropped one blank), so every column stays aligned."""
    path = tmp_path / "evaluations.csv"
    path.write_text("success_rate,return,frames\n1.0,20.0,100\n")
    hook = EvaluationHook(None, None, episodes=1, every=0, route_length=1.0, path=path)
    hook._append({"success_rate": 0.5, "handler_arrival_rate": 0.25, "frames": 200})
    assert rows(path) == [{"success_rate": "1.0", "return": "20.0", "frames": "100"},
                          {"success_rate": "0.5", "return": "", "frames": "200"}]
    fresh = tmp_path / "fresh.csv"
    EvaluationHook(None, None, 1, 0, 1.0, fresh)._append({"success_rate": 0.5, "handler_arrival_rate": 0.25})
    assert rows(fresh) == [{"success_rate": "0.5", "handler_arrival_rate": "0.25"}]
