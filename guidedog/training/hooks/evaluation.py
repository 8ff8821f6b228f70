"""Periodic greedy evaluation from the fixed start, appended to ``evaluations.csv``; tracks the best one."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

from guidedog.training.evaluation import evaluate
from guidedog.training.trainer import Hook, Trainer


class EvaluationHook(Hook):
    """Every ``every`` frames (0: only at the end) and when training ends, ``episodes`` greedy episodes of
    ``policy`` on ``env``. Puts the result in ``trainer.state["evaluation"]`` (and ``"improved"`` when it beats
    the best so far by success, then return) and ``eval/...`` metrics."""

    name = "evaluation"

    def __init__(self, env, policy, episodes: int, every: int, route_length: float, path: str | Path | None):
        self.env, self.policy, self.episodes, self.every = env, policy, episodes, every
        self.route_length = route_length
        self.path = Path(path) if path is not None else None
        self.best = {"success_rate": -1.0, "return": -math.inf}
        self.next_eval: int | None = None
        self.evaluations: list[dict] = []
        self.seconds = 0.0  # time spent evaluating (benchmarks subtract it)
        self.started = time.time()

    def on_start(self, trainer: Trainer) -> None:
        if self.next_eval is None:
            self.next_eval = self.every if self.every > 0 else trainer.total_frames

    def on_update(self, trainer: Trainer) -> None:
        if trainer.frames >= self.next_eval or trainer.done:
            self.run(trainer)
            self.next_eval = trainer.frames + (self.every if self.every > 0 else trainer.remaining_frames)

    def run(self, trainer: Trainer) -> dict:
        t0 = time.time()
        result = evaluate(self.env, self.policy, self.episodes, self.route_length)
        self.seconds += time.time() - t0
        result["frames"] = trainer.frames
        result["wall_seconds"] = round(time.time() - self.started, 1)
        self.evaluations.append(result)
        self._append(result)
        trainer.state["evaluation"] = result
        trainer.metrics.update({f"eval/{k}": v for k, v in result.items()})
        if (result["success_rate"], result["return"]) > (self.best["success_rate"], self.best["return"]):
            self.best = {"success_rate": result["success_rate"], "return": result["return"], "frames": trainer.frames}
            trainer.state["improved"] = True
        return result

    def _append(self, result: dict) -> None:
        if self.path is None:
            return
        new = not self.path.exists() or self.path.stat().st_size == 0
        # a resumed run keeps the file's columns (a measure added since is left out, one removed left blank)
        fields = list(result)
        if not new:
            with self.path.open(newline="") as f:
                fields = next(csv.reader(f), fields)
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(result)

    def state_dict(self) -> dict:
        base = getattr(self.env, "base_env", self.env)  # its random streams decide the next evaluation's episodes
        return {"best": self.best, "next_eval": self.next_eval, "evaluations": self.evaluations,
                "env": base.get_state() if hasattr(base, "get_state") else None}

    def load_state_dict(self, state: dict) -> None:
        self.best = state.get("best", self.best)
        self.next_eval = state.get("next_eval")
        self.evaluations = list(state.get("evaluations", []))
        if state.get("env") is not None:
            getattr(self.env, "base_env", self.env).set_state(state["env"])
