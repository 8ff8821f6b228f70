"""Collector / replay factories on a tiny mock env, every logger backend on disk, and the episode recorder on
hand-made batches with known answers. No physics; wandb runs offline in a temp folder (no account, no network)."""

from __future__ import annotations

import csv
import dataclasses
import enum
import importlib.util
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector, RandomPolicy
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from guidedog.collectors import make_collector, make_replay_buffer
from guidedog.envs.events import EVENT_KEYS
from guidedog.envs.transforms import EpisodeStatistics
from guidedog.logging import (
    COLUMN_TYPES,
    COLUMNS,
    EpisodeRecorder,
    RecordsError,
    as_columns,
    log_metrics,
    make_logger,
    read_columns,
    read_records,
    spl,
    to_jsonable,
)

EVENTS = ("collision", "fell", "reached_goal", "timed_out", "diverged")  # the world's event keys: see the first test
STATS = ("return", "steps", "collisions", "fell", "reached_goal", "timed_out", "path_length", "min_clearance")


# ---------------------------------------------------------------------------------------------------- mock env
class MockEnv(EnvBase):
    """Two sub-envs walking +x 0.5 m per "forward" (action 0); sub-env i's episode lasts 3 + i steps, sub-env 0
    ends at the goal, sub-env 1 by timeout. Carries the keys EpisodeStatistics reads (module level: picklable
    for the worker processes)."""

    def __init__(self, num_envs: int = 2):
        super().__init__(batch_size=torch.Size([num_envs]))
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 3)),
            gps=Unbounded(shape=(*bs, 2)),
            lidar=Unbounded(shape=(*bs, 4)),
            **{k: Categorical(2, shape=(*bs, 1), dtype=torch.bool) for k in EVENTS},
            shape=bs,
        )
        self.action_spec = Categorical(4, shape=bs)
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.length = 3 + torch.arange(num_envs)
        self.t = torch.zeros(num_envs, dtype=torch.int64)
        self.x = torch.zeros(num_envs)

    def _observe(self, **events) -> TensorDict:
        bs = self.batch_size
        return TensorDict(
            observation=torch.stack([self.x, self.t.float(), torch.ones_like(self.x)], -1),
            gps=torch.stack([self.x, torch.zeros_like(self.x)], -1),
            lidar=torch.full((*bs, 4), 1.5),
            **{k: events.get(k, torch.zeros(bs, dtype=torch.bool))[..., None] for k in EVENTS},
            batch_size=bs,
        )

    def _reset(self, tensordict=None, **kwargs):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask.reshape(self.batch_size)
        self.t = torch.where(mask, 0, self.t)
        self.x = torch.where(mask, 0.0, self.x)
        out = self._observe()
        out["done"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict):
        action = tensordict["action"].reshape(self.batch_size)
        self.x = self.x + 0.5 * (action == 0)
        self.t = self.t + 1
        done = self.t >= self.length
        goal = done & (torch.arange(len(done)) == 0)
        out = self._observe(collision=action == 1, reached_goal=goal, timed_out=done & ~goal)
        out["reward"] = torch.where(goal, 10.0, -1.0)[..., None]
        out["done"] = done[..., None]
        out["terminated"] = done[..., None]
        return out

    def _set_seed(self, seed):
        return seed


def random_policy(env: EnvBase) -> RandomPolicy:
    return RandomPolicy(env.action_spec)


# ---------------------------------------------------------------------------------------------------- collectors
def test_mock_env_emits_the_worlds_event_keys():
    assert EVENTS == EVENT_KEYS  # what EpisodeStatistics reads by default, so the end-to-end test below is real


def test_single_collector_frames_per_batch_and_total():
    env = MockEnv()
    collector = make_collector(MockEnv, random_policy(env), frames_per_batch=8, total_frames=24)
    try:
        assert isinstance(collector, Collector)
        shapes = [tuple(batch.batch_size) for batch in collector]
        assert shapes == [(2, 4)] * 3  # [N, T], time last
        assert collector.split_trajs is False
    finally:
        collector.shutdown()


def test_single_collector_accepts_an_env_instance_and_passes_kwargs():
    env = MockEnv()
    collector = make_collector(env, None, frames_per_batch=6, total_frames=6, max_frames_per_traj=2, seed=3)
    try:
        batch = next(iter(collector))
        assert batch.batch_size == torch.Size([2, 3])
        # max_frames_per_traj=2 truncates every episode after 2 steps, before the env's own end (3, 4)
        assert batch["next", "done"][:, 1].all()
    finally:
        collector.shutdown()


def test_multi_sync_collector_two_workers():
    collector = make_collector(MockEnv, random_policy(MockEnv()), frames_per_batch=8, total_frames=16, num_workers=2)
    try:
        assert isinstance(collector, MultiSyncCollector)
        batches = list(collector)
        assert len(batches) == 2 and all(b.batch_size == torch.Size([2, 2, 2]) for b in batches)  # [workers, N, T]
        # every worker steps its own env copy: steps 1-2, then 3-4; sub-env 0 ends after 3 steps, sub-env 1 after 4
        assert not batches[0]["next", "done"].any()
        ends = torch.tensor([[True, False], [False, True]])
        assert all(torch.equal(batches[1]["next", "done"][w, ..., 0], ends) for w in range(2))
        assert batches[1]["next", "observation"][0, :, :, 1].tolist() == [[3.0, 1.0], [3.0, 4.0]]  # t after reset
    finally:
        collector.shutdown()


def test_multi_worker_collector_rejects_env_instances():
    with pytest.raises(TypeError, match="picklable callable"):
        make_collector(MockEnv(), None, frames_per_batch=4, num_workers=2)
    with pytest.raises(ValueError, match="num_workers"):
        make_collector([MockEnv, MockEnv], None, frames_per_batch=4, num_workers=3)


# ---------------------------------------------------------------------------------------------------- replay
def test_replay_buffer_extend_and_sample_shapes():
    rb = make_replay_buffer(size=10, batch_size=4)
    batch = TensorDict(
        observation=torch.randn(2, 4, 3),
        action=torch.randint(4, (2, 4)),
        next=TensorDict(reward=torch.randn(2, 4, 1), batch_size=(2, 4)),
        batch_size=(2, 4),
    )
    rb.extend(batch.reshape(-1))
    assert len(rb) == 8
    sample = rb.sample()
    assert sample.batch_size == torch.Size([4])
    assert sample["observation"].shape == (4, 3) and sample["next", "reward"].shape == (4, 1)
    rb.extend(batch.reshape(-1))  # 16 transitions into 10 slots: the oldest are overwritten
    assert len(rb) == 10
    prefetching = make_replay_buffer(size=10, batch_size=3, prefetch=2)
    prefetching.extend(batch.reshape(-1))
    assert [prefetching.sample().batch_size for _ in range(3)] == [torch.Size([3])] * 3


# ---------------------------------------------------------------------------------------------------- loggers
CONFIG = {"lr": 3e-4, "algorithm": "ppo", "net": {"hidden": [256, 256], "shared": True}, "device": None}


def test_unknown_logger_kind_names_the_valid_kinds(tmp_path):
    with pytest.raises(ValueError, match="csv, tensorboard, wandb"):
        make_logger("mlflow", tmp_path)


def test_missing_backend_package_says_what_to_install(tmp_path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ImportError, match="pip install wandb"):
        make_logger("wandb", tmp_path)


def test_dataclass_config_is_flattened_for_csv(tmp_path):
    @dataclasses.dataclass
    class Config:
        lr: float = 1e-3
        layout: str = "simple"
        run_dir: Path = Path("runs/x")

    make_logger("csv", tmp_path, config=Config())
    text = (tmp_path / "run" / "texts" / "hparams0.txt").read_text()
    assert text.splitlines() == ["layout: simple", "lr: 0.001", "run_dir: runs/x"]


def test_csv_logger_writes_metrics_and_config(tmp_path):
    logger = make_logger("csv", tmp_path, exp_name="exp", config=CONFIG)
    logged = log_metrics(logger, {"train/return": 1.5, "nan": math.nan, "text": "x", "none": None}, step=10)
    assert logged == {"train/return": 1.5}
    log_metrics(logger, {"train/return": torch.tensor(2.5), "success": np.float32(0.25), "flag": True}, step=20)
    with open(tmp_path / "exp" / "scalars" / "train" / "return.csv") as f:
        assert [line.strip() for line in f] == ["10,1.5", "20,2.5"]
    assert (tmp_path / "exp" / "scalars" / "success.csv").read_text().strip() == "20,0.25"
    assert (tmp_path / "exp" / "scalars" / "flag.csv").read_text().strip() == "20,1.0"
    assert not (tmp_path / "exp" / "scalars" / "nan.csv").exists()
    hparams = (tmp_path / "exp" / "texts" / "hparams0.txt").read_text()
    assert "lr: 0.0003" in hparams and "net.hidden: [256, 256]" in hparams and "net.shared: True" in hparams


def test_tensorboard_logger_writes_an_event_file(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # optional: skipped above

    logger = make_logger("tensorboard", tmp_path, exp_name="exp", config=CONFIG)
    log_metrics(logger, {"train/return": 1.5, "train/steps": 7}, step=3)
    logger.experiment.flush()
    events = sorted((tmp_path / "exp").glob("events.out.tfevents.*"))
    assert events, list(tmp_path.rglob("*"))
    acc = EventAccumulator(str(tmp_path / "exp"))
    acc.Reload()
    scalars = acc.Scalars("train/return")
    assert [(s.step, s.value) for s in scalars] == [(3, 1.5)]
    assert list((tmp_path / "exp").glob("*/events.out.tfevents.*"))  # the hparams run
    logger.experiment.close()


def test_wandb_logger_offline_under_run_dir(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    for name in ("WANDB_API_KEY", "WANDB_MODE", "WANDB_BASE_URL", "WANDB_ENTITY", "WANDB_PROJECT", "WANDB_RUN_ID"):
        monkeypatch.delenv(name, raising=False)
    home = tmp_path / "home"
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "elsewhere"))  # the run_dir argument must win
    for name in ("WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR", "WANDB_ARTIFACT_DIR"):
        monkeypatch.setenv(name, str(home / name.lower()))
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_DISABLE_GIT", "true")
    run_dir = tmp_path / "run"
    logger = make_logger("wandb", run_dir, exp_name="exp", config=CONFIG, log_env_packages=False)
    try:
        assert "WANDB_MODE" not in os.environ  # TorchRL's process-wide "dryrun" was put back
        assert logger.experiment.settings.mode in ("offline", "dryrun")
        assert logger.experiment.config["lr"] == pytest.approx(3e-4)
        assert logger.experiment.config["net"]["hidden"] == [256, 256]
        log_metrics(logger, {"train/return": 1.5, "skip": math.inf}, step=5)
    finally:
        logger.experiment.finish()
    runs = list((run_dir / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb")), list(run_dir.rglob("*"))
    assert not (tmp_path / "elsewhere").exists()


# ---------------------------------------------------------------------------------------------------- records
def _batch(done: torch.Tensor, **stats) -> TensorDict:
    """A collector-like batch of shape ``done.shape`` with ("next", "episode", name) = stats[name]."""
    shape = done.shape
    episode = {name: torch.as_tensor(stats.get(name, 0.0), dtype=torch.float32).expand(shape).clone()[..., None]
               for name in STATS}  # fmt: skip
    nxt = TensorDict(done=done[..., None], episode=TensorDict(episode, batch_size=shape), batch_size=shape)
    return TensorDict(next=nxt, batch_size=shape)


def test_spl_values():
    assert spl(1, 10.0, 10.0) == 1.0
    assert spl(1, 20.0, 10.0) == 0.5
    assert spl(1, 5.0, 10.0) == 1.0  # a path shorter than the route (cell centres vs. the body) caps at 1
    assert spl(0, 10.0, 10.0) == 0.0
    assert math.isnan(spl(1, 10.0, math.nan)) and math.isnan(spl(1, 10.0, 0.0))


def test_recorder_extracts_episodes_in_time_order(tmp_path):
    path = tmp_path / "episodes.csv"
    done = torch.zeros(2, 4, dtype=torch.bool)  # [N, T]
    done[1, 1] = done[0, 2] = done[1, 3] = True
    t = torch.arange(4.0).expand(2, 4)
    n = torch.arange(2.0)[:, None].expand(2, 4)
    td = _batch(
        done, **{"return": 10 * n + t, "steps": t + 1, "reached_goal": (n == 0).float(), "path_length": 2.0 + 2 * n,
                 "min_clearance": 0.1, "collisions": n, "timed_out": (n == 1).float()},
    )  # fmt: skip
    with EpisodeRecorder(path, "ppo", "simple", 7, route_length=4.0) as rec:
        rows = rec.add_batch(td, frames=8, lr=3e-4, entropy=torch.tensor(0.5))
        assert [(r["episode"], r["return"]) for r in rows] == [(1, 11.0), (2, 2.0), (3, 13.0)]
        assert [r["steps"] for r in rows] == [2, 3, 4]
        assert rows[1]["spl"] == 1.0 and rows[0]["spl"] == 0.0  # env 0 reached the goal in 2 m < 4 m route
        assert rows[0]["timed_out"] == 1 and rows[0]["collisions"] == 1
        assert rows[0]["min_clearance"] == 0.1  # float32 0.1 recorded as 0.1
        assert math.isnan(rows[0]["epsilon"]) and rows[0]["lr"] == 3e-4 and rows[0]["entropy"] == 0.5
        assert all(r["algorithm"] == "ppo" and r["layout"] == "simple" and r["seed"] == 7 for r in rows)
        assert all(r["frames"] == 8 for r in rows) and list(rows[0]) == list(COLUMNS)
        back = read_records(path)  # flushed: readable while the recorder is still open
        assert len(back) == 3
        for got, want in zip(back, rows):
            assert got.keys() == want.keys()
            for key in want:
                assert got[key] == want[key] or (math.isnan(got[key]) and math.isnan(want[key])), key
        assert rec.add_batch(_batch(torch.zeros(2, 4, dtype=torch.bool)), frames=16) == []


def test_recorder_any_batch_shape_and_collector_mask(tmp_path):
    rec = EpisodeRecorder(tmp_path / "e.csv", "dqn", "dynamic", 0, route_length=5.0)
    flat = torch.tensor([False, True, True])
    assert [r["return"] for r in rec.add_batch(_batch(flat, **{"return": torch.tensor([1.0, 2.0, 3.0])}), 3)] == [
        2.0,
        3.0,
    ]
    done = torch.zeros(2, 2, 3, dtype=torch.bool)  # [workers, N, T]
    done[1, 0, 0] = done[0, 1, 2] = done[0, 0, 2] = True
    ret = torch.arange(12.0).reshape(2, 2, 3)
    td = _batch(done, **{"return": ret})
    td["collector", "mask"] = torch.ones(2, 2, 3, dtype=torch.bool)
    td["collector", "mask"][0, 1, 2] = False  # a padded / preempted frame is not an episode end
    assert [r["return"] for r in rec.add_batch(td, 15)] == [6.0, 2.0]  # t = 0 first, then t = 2
    assert rec.episodes == 4
    with pytest.raises(KeyError, match="EpisodeStatistics"):
        rec.add_batch(TensorDict(next=TensorDict(done=flat[:, None], batch_size=[3]), batch_size=[3]), 3)
    rec.close()


def test_recorder_resume_continues_numbering_and_never_truncates(tmp_path):
    path = tmp_path / "episodes.csv"
    with EpisodeRecorder(path, "q", "simple", 1, route_length=4.0) as rec:
        rec.add_batch(_batch(torch.tensor([True, True])), frames=2, epsilon=0.9)
    with EpisodeRecorder(path, "q", "simple", 1, route_length=4.0) as rec:
        assert rec.episodes == 2
        rows = rec.add_batch(_batch(torch.tensor([True, False])), frames=4, epsilon=0.8)
        assert rows[0]["episode"] == 3
        rec.add_episode({"return": 5.0, "steps": 9, "reached_goal": 1, "path_length": 4.0}, frames=5)
    back = read_records(path)
    assert [r["episode"] for r in back] == [1, 2, 3, 4]
    assert [r["epsilon"] for r in back[:3]] == [0.9, 0.9, 0.8] and math.isnan(back[3]["epsilon"])
    assert back[3]["spl"] == 1.0 and math.isnan(back[3]["min_clearance"])
    assert sum(1 for line in path.read_text().splitlines() if line.startswith("algorithm")) == 1
    cols = as_columns(back)
    assert cols["episode"].tolist() == [1.0, 2.0, 3.0, 4.0] and cols["layout"].tolist() == ["simple"] * 4


def test_recorder_survives_a_row_cut_short(tmp_path):
    path = tmp_path / "episodes.csv"
    with EpisodeRecorder(path, "q", "simple", 1, route_length=4.0) as rec:
        rec.add_batch(_batch(torch.tensor([True])), frames=1)
    with open(path, "a") as f:
        f.write("q,simple,1,2,2,-3.")  # the process died mid-row
    with EpisodeRecorder(path, "q", "simple", 1, route_length=4.0) as rec:
        assert rec.add_batch(_batch(torch.tensor([True])), frames=3)[0]["episode"] == 2
    with pytest.warns(UserWarning, match="malformed"):
        back = read_records(path)
    assert [r["episode"] for r in back] == [1, 2]


def test_recorder_header_mismatch_raises(tmp_path):
    path = tmp_path / "old.csv"
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([["algorithm", "episode", "return"], ["q", "1", "2.0"]])
    before = path.read_text()
    with pytest.raises(RecordsError, match="columns"):
        EpisodeRecorder(path, "q", "simple", 0, route_length=4.0)
    assert path.read_text() == before


def test_collector_batches_feed_the_recorder(tmp_path):
    """End to end: the mock env + EpisodeStatistics through the collector factory into the recorder."""
    env = TransformedEnv(MockEnv(), EpisodeStatistics())
    forward = lambda td: td.set("action", torch.zeros(td.batch_size, dtype=torch.int64))  # noqa: E731
    collector = make_collector(env, forward, frames_per_batch=16, total_frames=16)
    rec = EpisodeRecorder(tmp_path / "e.csv", "mock", "corridor", 0, route_length=1.0)
    try:
        rows = rec.add_batch(next(iter(collector)), frames=16)
    finally:
        collector.shutdown()
        rec.close()
    # T = 8 steps per sub-env: env 0 (3-step episodes) ends 2, env 1 (4-step) ends 2
    assert sorted((r["steps"], r["reached_goal"], r["timed_out"]) for r in rows) == [(3, 1, 0)] * 2 + [(4, 0, 1)] * 2
    goal = [r for r in rows if r["reached_goal"]]
    assert all(r["path_length"] == 1.5 and r["spl"] == pytest.approx(1.0 / 1.5) for r in goal)
    assert all(r["return"] == 8.0 for r in goal) and all(r["min_clearance"] == 1.5 for r in rows)


def test_read_columns_types_each_column_once(tmp_path):
    path = tmp_path / "episodes.csv"
    with EpisodeRecorder(path, "ppo", "simple", 3, route_length=4.0) as rec:
        rec.add_episode({"return": 1.5, "steps": 9, "reached_goal": 1, "path_length": 4.0}, frames=9, lr=1e-3)
        rec.add_episode({"return": -2.0, "steps": 4, "fell": 1}, frames=13)
    cols = read_columns(path)
    assert list(cols) == list(COLUMNS)
    for name, column in cols.items():  # str columns str, numbers float64 (NaN fits), as COLUMN_TYPES says
        assert column.dtype.kind == ("U" if COLUMN_TYPES[name] is str else "f"), name
    assert cols["layout"].tolist() == ["simple"] * 2 and cols["steps"].tolist() == [9.0, 4.0]
    assert math.isnan(cols["fell"][0]) and cols["fell"][1] == 1.0  # not given: empty, not 0
    assert cols["lr"][0] == 1e-3 and math.isnan(cols["lr"][1]) and cols["spl"].tolist()[0] == 1.0
    rows = read_records(path)  # the same read as rows: int columns int, empty cells NaN
    assert rows[0]["steps"] == 9 and type(rows[0]["steps"]) is int and type(rows[0]["seed"]) is int
    assert math.isnan(rows[0]["fell"]) and type(rows[1]["fell"]) is int and rows[1]["return"] == -2.0
    for name in COLUMNS:  # rows and columns agree cell by cell
        for row, cell in zip(rows, cols[name].tolist()):
            assert row[name] == cell or (math.isnan(row[name]) and math.isnan(cell)), name
    np.testing.assert_equal(as_columns(rows), cols)


def test_read_columns_keeps_unknown_columns_and_rejects_non_numbers(tmp_path):
    path = tmp_path / "newer.csv"
    path.write_text("algorithm,episode,return,note\nq,1,2.5,first\nq,2,,second\n")
    cols = read_columns(path)
    assert cols["note"].tolist() == ["first", "second"] and cols["episode"].tolist() == [1.0, 2.0]
    assert math.isnan(cols["return"][1])
    assert [r["note"] for r in read_records(path)] == ["first", "second"]
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert read_records(empty) == [] and all(len(v) == 0 for v in read_columns(empty).values())
    bad = tmp_path / "bad.csv"
    bad.write_text("algorithm,episode,return\nq,1,lots\n")
    with pytest.raises(RecordsError, match="'return'"):
        read_columns(bad)


def test_to_jsonable_makes_strict_json():
    class Kind(enum.Enum):
        A = "a"

    @dataclasses.dataclass
    class Point:
        x: float
        where: Path

    value = {"nan": math.nan, "inf": -math.inf, "f32": np.float32(0.5), "i64": np.int64(3), "b": np.bool_(True),
             "arr": np.array([[1.0, np.nan]]), "t": torch.tensor([2, 3]), "tuple": (1, (2.0, None)), 7: "int key",
             "path": Path("runs/x"), "kind": Kind.A, "point": Point(math.nan, Path("p")), "set": {3, 1, 2}}
    out = to_jsonable(value)
    assert out == {"nan": None, "inf": None, "f32": 0.5, "i64": 3, "b": True, "arr": [[1.0, None]], "t": [2, 3],
                   "tuple": [1, [2.0, None]], "7": "int key", "path": "runs/x", "kind": "a",
                   "point": {"x": None, "where": "p"}, "set": [1, 2, 3]}
    assert type(out["i64"]) is int and type(out["b"]) is bool and type(out["f32"]) is float
    assert json.loads(json.dumps(out, allow_nan=False)) == out
    with pytest.raises(TypeError, match="type 'object'"):
        to_jsonable({"x": object()})
    assert to_jsonable({"x": object}, default=lambda v: v.__name__) == {"x": "object"}
