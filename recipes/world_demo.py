"""Demo of the world: the scripted route follower walks a maze; writes a trajectory picture and a summary.

    python recipes/world_demo.py [--layout simple|dynamic|PATH] [--seed 0] [--run-dir runs/world_demo]
"""

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import guidedog.envs as ge  # noqa: E402
from guidedog.envs.draw import draw_layout  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--layout", default="simple")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--run-dir", default="runs/world_demo")
args = parser.parse_args()

env = ge.load(args.layout, seed=args.seed)
follower = ge.RouteFollower(env.task.layout)
ts, path, collisions, t0 = env.reset(), [], 0, time.time()
with tqdm(total=env.task.event_config.time_limit, desc=f"walking {env.task.layout.name}", unit="macro") as bar:
    while not ts.last():
        obs = ts.observation
        path.append(obs["gps"].copy())
        ts = env.step(follower(obs["gps"][None], np.array([np.arctan2(obs["heading"][1], obs["heading"][0])]))[0])
        collisions += int(ts.observation["collision"][0])
        bar.update(1)
        bar.set_postfix(collisions=collisions, to_goal=f"{np.linalg.norm(ts.observation['goal_vector']):.2f} m")
path.append(ts.observation["gps"].copy())

run = Path(args.run_dir)
run.mkdir(parents=True, exist_ok=True)
ax = draw_layout(env.task.layout, trajectories=[np.array(path)])
ax.figure.savefig(run / "trajectory.png", dpi=120, bbox_inches="tight")
summary = {
    "layout": env.task.layout.name, "seed": args.seed, "macro_steps": len(path) - 1,
    "sim_seconds": round((len(path) - 1) * env.task.world.gait.macro_duration, 1), "collisions": collisions,
    **{k: bool(ts.observation[k][0]) for k in ("reached_goal", "fell", "timed_out")},
    "wall_seconds": round(time.time() - t0, 2),
}
(run / "summary.json").write_text(json.dumps(summary, indent=2))
print(json.dumps(summary, indent=2))
print(f"trajectory picture: {run / 'trajectory.png'}")
