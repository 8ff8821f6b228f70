"""Greedy evaluation from the fixed start: the numbers that say whether a policy navigates."""

from __future__ import annotations

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from guidedog.logging.records import shortest_route

EPISODE_KEYS = ("return", "steps", "collisions", "fell", "reached_goal", "timed_out", "path_length",
                "min_clearance", "start_distance")


def evaluate(env, policy, episodes: int, route_length: float, frames_hook=None) -> dict:
    """Run ``episodes`` greedy episodes (deterministic exploration) on ``env`` (a batched env whose reset
    distribution is the fixed start, with :class:`~guidedog.envs.EpisodeStatistics`).

    Sub-env ``i`` plays episodes ``i, i + N, ...``; each finished episode's statistics are kept. Returns
    success rate, collision-free success rate, SPL, mean and median steps (median over successes), collisions,
    falls and timeouts per episode, mean return. ``frames_hook(td)``, if given, sees every step's tensordict
    (e.g. to render a GIF).
    """
    n = env.batch_size[0]
    results: list[dict] = []
    started = np.zeros(n, dtype=np.int64) + 1  # episodes begun per sub-env
    quota = np.array([len(range(i, episodes, n)) for i in range(n)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        while len(results) < episodes:
            td = policy(td)
            stepped, td = env.step_and_maybe_reset(td)
            if frames_hook is not None:
                frames_hook(stepped)
            done = stepped["next", "done"].reshape(n).numpy()
            for i in np.flatnonzero(done):
                if started[i] <= quota[i]:
                    results.append({k: float(stepped["next", "episode", k][i].item()) for k in EPISODE_KEYS})
                started[i] += 1
    return summarise(results, route_length)


def summarise(results: list[dict], route_length: float) -> dict:
    """Aggregate per-episode statistics into the evaluation metrics."""
    if not results:
        return {"episodes": 0}
    arr = {k: np.array([r[k] for r in results]) for k in EPISODE_KEYS}
    success = arr["reached_goal"] > 0.5
    shortest = shortest_route(arr["start_distance"], route_length)
    spl = success * shortest / np.maximum(shortest, arr["path_length"])
    collision_free = success & (arr["collisions"] == 0)
    return {
        "episodes": len(results),
        "success_rate": float(success.mean()),
        "collision_free_success_rate": float(collision_free.mean()),
        "spl": float(spl.mean()),
        "return": float(arr["return"].mean()),
        "steps": float(arr["steps"].mean()),
        "median_steps_to_goal": float(np.median(arr["steps"][success])) if success.any() else float("nan"),
        "collisions": float(arr["collisions"].mean()),
        "fell": float(arr["fell"].mean()),
        "timed_out": float(arr["timed_out"].mean()),
        "min_clearance": float(arr["min_clearance"].mean()),
    }
