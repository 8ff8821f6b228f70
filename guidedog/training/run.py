"""A training run: its folder, envs, logger, episode records, progress bar, evaluation and checkpoints.

Both loops (:mod:`~guidedog.training.off_policy`, :mod:`~guidedog.training.on_policy`) drive a :class:`Run`;
everything a run writes goes to its folder: ``config.json``, ``episodes.csv`` (one row per finished
training episode, flushed as it ends), ``metrics`` (the logger's), ``evaluations.csv``, ``checkpoints/``
(``last.pt``, ``best.pt`` by greedy success), ``plots/``, ``greedy.gif``, ``trajectory.png`` and
``summary.json``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import Compose, TransformedEnv

from guidedog.algorithms.common import curriculum_probability
from guidedog.config import save_config, to_dict
from guidedog.envs import Layout, make_env, resolve_layout
from guidedog.training.checkpoint import load_checkpoint, save_checkpoint
from guidedog.training.evaluation import evaluate

EVAL_SEED_OFFSET = 10_000  # evaluation pedestrians never share streams with training envs


def build_env(cfg, algorithm, layout: Layout, num_envs: int, seed: int, curriculum: bool,
              training: bool = False) -> TransformedEnv:
    """The batched env with the algorithm's transforms; ``curriculum`` enables curriculum starts (training only) and
    ``training`` applies ``train_time_limit`` (evaluation episodes always get the full ``time_limit``)."""
    cells = {"route": "route", "free": "band"}  # "band" with the default band: every reachable free cell
    if cfg.curriculum_cells not in cells:
        raise ValueError(f"curriculum_cells must be 'route' or 'free', got {cfg.curriculum_cells!r}")
    reset = {"mode": cells[cfg.curriculum_cells], "probability": curriculum_probability(cfg, 0)} if curriculum else None
    time_limit = cfg.train_time_limit if training and cfg.train_time_limit > 0 else cfg.time_limit
    base = make_env(layout, num_envs=num_envs, seed=seed, time_limit=time_limit, reset=reset)
    return TransformedEnv(base, Compose(*algorithm.transforms(cfg, layout)))


class Run:
    """Shared machinery of one training run (see the module docstring for what it writes)."""

    def __init__(self, cfg, algorithm):
        from guidedog.logging import EpisodeRecorder, make_logger

        self.cfg, self.algorithm = cfg, algorithm
        if cfg.num_envs < 1 or cfg.total_frames < 1 or cfg.eval_episodes < 1:
            raise ValueError("num_envs, total_frames and eval_episodes must be positive")
        if cfg.train_time_limit < 0:
            raise ValueError(f"train_time_limit must be >= 0 (0: time_limit), got {cfg.train_time_limit}")
        self.layout = resolve_layout(cfg.layout)
        self.resume_from = Path(cfg.resume) if cfg.resume else None
        default_dir = Path("runs") / f"{cfg.algorithm}_{self.layout.name}_s{cfg.seed}"
        if cfg.run_dir:
            self.dir = Path(cfg.run_dir)
        elif self.resume_from is not None:
            self.dir = self.resume_from if self.resume_from.is_dir() else self.resume_from.parent.parent
        else:
            self.dir = default_dir
        if self.resume_from is None and (self.dir / "episodes.csv").exists():
            raise FileExistsError(
                f"run folder {str(self.dir)!r} already holds a run: pass resume={self.dir} to continue it or "
                f"run_dir=... for a new one (nothing was overwritten)"
            )
        self.dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, self.dir / "config.json")
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(1)
        self.route_length = self.layout.shortest_path_length()
        self.curriculum = cfg.curriculum_start > 0 or cfg.curriculum_end > 0
        self.env = build_env(cfg, algorithm, self.layout, cfg.num_envs, cfg.seed, self.curriculum, training=True)
        self.eval_env = build_env(cfg, algorithm, self.layout, min(cfg.eval_episodes, 16),
                                  cfg.seed + EVAL_SEED_OFFSET, curriculum=False)
        self.logger = make_logger(cfg.logger, self.dir, exp_name="metrics", config=to_dict(cfg))
        self.recorder = EpisodeRecorder(self.dir / "episodes.csv", cfg.algorithm, self.layout.name, cfg.seed,
                                        self.route_length)
        self.frames = 0
        self.best = {"success_rate": -1.0, "return": -math.inf}
        self.next_eval = cfg.eval_every if cfg.eval_every > 0 else cfg.total_frames
        self.recent = deque(maxlen=100)
        self.started = time.time()
        self.evaluations: list[dict] = []
        self.eval_seconds = 0.0  # time spent in greedy evaluation (benchmarks subtract it)
        self._bar = None

    # ------------------------------------------------------------------ resume / checkpoints
    def meta(self) -> dict:
        return {"algorithm": self.cfg.algorithm, "layout": self.layout.name}

    def restore(self, parts) -> None:
        if self.resume_from is None:
            return
        counters = load_checkpoint(self.resume_from, modules=parts.modules,
                                   optimizers={"optimizer": getattr(parts, "optimizer", None)}, expect=self.meta())
        self.frames = int(counters["frames"])
        self.best = counters["best"]
        self.next_eval = int(counters["next_eval"])
        print(f"resumed {self.dir} at {self.frames} frames")

    def checkpoint(self, parts, name: str = "last.pt") -> None:
        save_checkpoint(self.dir / "checkpoints" / name, modules=parts.modules,
                        optimizers={"optimizer": getattr(parts, "optimizer", None)},
                        counters={"frames": self.frames, "best": self.best, "next_eval": self.next_eval},
                        meta=self.meta())

    # ------------------------------------------------------------------ per batch
    @property
    def remaining_frames(self) -> int:
        return max(self.cfg.total_frames - self.frames, 0)

    @property
    def done(self) -> bool:
        """The frame budget is spent, or the episode budget (``max_episodes``) is."""
        episodes_spent = self.cfg.max_episodes > 0 and self.recorder.episodes >= self.cfg.max_episodes
        return self.remaining_frames == 0 or episodes_spent

    def start(self, parts, init_random_frames: int = 0):
        """Restore from ``resume`` if asked, then the collector for the frames still to go (None when done)."""
        from guidedog.collectors import make_collector

        self.restore(parts)
        if self.done:
            return None
        fpb = parts.frames_per_batch
        if fpb % self.cfg.num_envs:
            raise ValueError(f"frames_per_batch ({fpb}) must be a multiple of num_envs ({self.cfg.num_envs})")
        whole_batches = -(-self.remaining_frames // fpb) * fpb  # TorchRL collects whole batches anyway
        return make_collector(self.env, parts.policy, frames_per_batch=fpb, total_frames=whole_batches,
                              init_random_frames=init_random_frames)

    def progress(self):
        from tqdm import tqdm

        self._bar = tqdm(total=self.cfg.total_frames, initial=self.frames, unit="frame", dynamic_ncols=True,
                         disable=not self.cfg.progress, desc=f"{self.cfg.algorithm} {self.layout.name}")
        return self._bar

    def after_collect(self, batch, schedule: dict) -> list[dict]:
        """Count frames, record finished episodes, anneal the curriculum; returns the new episode rows."""
        n = batch.numel()
        self.frames += n
        rows = self.recorder.add_batch(batch, self.frames, epsilon=schedule.get("epsilon"),
                                       lr=schedule.get("lr"), entropy=schedule.get("entropy"))
        self.recent.extend(rows)
        if self.curriculum:
            self.env.base_env.reset_distribution.probability = curriculum_probability(self.cfg, self.frames)
        if self._bar is not None:
            self._bar.update(n)
            if self.recent:
                self._bar.set_postfix(episodes=self.recorder.episodes,
                                      success=f"{np.mean([r['reached_goal'] for r in self.recent]):.0%}",
                                      ret=f"{np.mean([r['return'] for r in self.recent]):.1f}")
        return rows

    def after_update(self, parts, metrics: dict, schedule: dict) -> None:
        """Log one metrics dict, evaluate and checkpoint when due."""
        from guidedog.logging import log_metrics

        if self.recent:
            metrics["train/success_rate_100"] = float(np.mean([r["reached_goal"] for r in self.recent]))
            metrics["train/return_100"] = float(np.mean([r["return"] for r in self.recent]))
        metrics.update({f"train/{k}": v for k, v in schedule.items() if v is not None})
        metrics["train/episodes"] = self.recorder.episodes
        metrics["train/frames_per_second"] = self.frames / max(time.time() - self.started, 1e-9)
        if self.curriculum:
            metrics["train/curriculum_probability"] = self.env.base_env.reset_distribution.probability
        if self.frames >= self.next_eval or self.done:
            metrics.update({f"eval/{k}": v for k, v in self.evaluate(parts).items()})
            self.next_eval = self.frames + (self.cfg.eval_every if self.cfg.eval_every > 0 else self.remaining_frames)
            self.checkpoint(parts)
        log_metrics(self.logger, metrics, self.frames)

    def evaluate(self, parts) -> dict:
        t0 = time.time()
        result = evaluate(self.eval_env, parts.greedy, self.cfg.eval_episodes, self.route_length)
        self.eval_seconds += time.time() - t0
        result["frames"] = self.frames
        result["wall_seconds"] = round(time.time() - self.started, 1)
        self.evaluations.append(result)
        self._append_evaluation(result)
        key = (result["success_rate"], result["return"])
        if key > (self.best["success_rate"], self.best["return"]):
            self.best = {"success_rate": result["success_rate"], "return": result["return"], "frames": self.frames}
            self.checkpoint(parts, "best.pt")
        if self._bar is not None:
            self._bar.write(f"[eval @ {self.frames} frames] success {result['success_rate']:.0%}, "
                            f"SPL {result['spl']:.2f}, steps {result['steps']:.0f}, "
                            f"collisions {result['collisions']:.1f}, return {result['return']:.1f}")
        return result

    def _append_evaluation(self, result: dict) -> None:
        path = self.dir / "evaluations.csv"
        new = not path.exists()
        with path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(result))
            if new:
                writer.writeheader()
            writer.writerow(result)

    # ------------------------------------------------------------------ end
    def finish(self, parts) -> dict:
        """Final checkpoint, plots, media and the summary (printed and saved)."""
        if self._bar is not None:
            self._bar.close()
        self.checkpoint(parts)
        from guidedog.training.report import write_run_outputs

        final = self.evaluations[-1] if self.evaluations else self.evaluate(parts)
        summary = {
            "algorithm": self.cfg.algorithm, "layout": self.layout.name, "seed": self.cfg.seed,
            "frames": self.frames, "episodes": self.recorder.episodes,
            "wall_seconds": round(time.time() - self.started, 1),
            "final_greedy_eval": final, "best_greedy_eval": self.best, "run_dir": str(self.dir),
        }
        summary.update(write_run_outputs(self, parts))
        (self.dir / "summary.json").write_text(json.dumps(strict_json(summary), indent=2) + "\n")
        self.recorder.close()
        self.logger_close()
        print(format_summary(summary))
        return summary

    def logger_close(self) -> None:
        close = getattr(self.logger, "close", None) or getattr(getattr(self.logger, "experiment", None), "finish",
                                                               None)
        if callable(close):
            try:
                close()
            except Exception:  # noqa: BLE001 - a logger failing to close must not lose the summary
                pass


def strict_json(value):
    """NaN and infinities as null (strict JSON), numpy scalars as floats."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def format_summary(summary: dict) -> str:
    e = summary["final_greedy_eval"]
    lines = [
        f"\n{summary['algorithm']} on {summary['layout']} (seed {summary['seed']}): {summary['frames']} frames, "
        f"{summary['episodes']} training episodes, {summary['wall_seconds']:.0f} s",
        f"greedy policy from the fixed start over {e.get('episodes', 0)} episodes: "
        f"success {e.get('success_rate', float('nan')):.0%}, SPL {e.get('spl', float('nan')):.2f}, "
        f"median steps to goal {e.get('median_steps_to_goal', float('nan')):.0f}, "
        f"collisions/episode {e.get('collisions', float('nan')):.2f}, falls/episode {e.get('falls', float('nan')):.2f}",
        f"best greedy success {summary['best_greedy_eval'].get('success_rate', float('nan')):.0%} "
        f"(checkpoints/best.pt); run folder: {summary['run_dir']}",
    ]
    return "\n".join(lines)
