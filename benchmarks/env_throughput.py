"""Throughput of the batched TorchRL env against the raw physics limit and a one-env gymnasium loop.

    python benchmarks/env_throughput.py [--layout dynamic] [--seconds 4] [--sizes 1 4 16 64]
        [--mazes N] [--bodies 64 256 --fast-sizes 256 512 1024]

For each num_envs it prints, measured in the same run: macro-steps/s and physics-steps/s of ``make_env`` with
the flat observation every algorithm reads (``FlatObservation``; random actions through ``env.step``), the raw
limit (the same compiled world and control tables stepped by
``mujoco.batch.Batch.rollout`` with no Python per macro beyond the call), the ratio, the speed-up over the
gymnasium adapter stepped one env at a time (as a Stable-Baselines3 user would), memory per env, and where
the time of one batched step goes (physics rollout, forward + LiDAR rays, events/observation maths, TorchRL and
the flat-observation transform). ``--bodies``: the quadruped against the fast body at the same num_envs, in
one run, and the fast body alone at ``--fast-sizes`` (issue 14's targets: >= 30x, and >= 20,000 macro-steps/s at
its best num_envs).
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import TransformedEnv

import guidedog.envs as ge
from guidedog.envs import BASIC_MACROS, FlatObservation, make_env


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def timed(fn, seconds: float) -> tuple[int, float]:
    """Call fn until ``seconds`` elapse (after one warm-up call); returns (calls, elapsed)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n, time.perf_counter() - t0


def bench_raw(sim, seconds: float) -> float:
    """Macro-steps/s of the bare physics: one rollout per macro of random macros' control tables."""
    rng = np.random.default_rng(0)
    n, t_steps = sim.num_envs, sim.steps_per_macro
    controls = np.zeros((8, n, t_steps, sim.model.nu))
    sim.reset()
    qpos = sim.batch.bind("qpos")[:, sim.index.robot_qpos]
    for k in range(8):
        actions = rng.integers(0, BASIC_MACROS, size=n)
        controls[k][:, :, sim.index.robot_ctrl] = sim.body.macro(actions, qpos, actions, np.zeros((n, 3)),
                                                                 np.zeros(n, dtype=bool))[0]
    state = {"k": 0}

    def macro():
        sim.batch.rollout(t_steps, control=controls[state["k"] % 8], record=("sensordata",))
        state["k"] += 1

    calls, elapsed = timed(macro, seconds)
    return calls * n / elapsed


def bench_env(env, seconds: float) -> float:
    n = env.batch_size[0]
    td = env.reset()
    gen = torch.Generator().manual_seed(0)

    def step():
        nonlocal td
        td["action"] = torch.randint(0, BASIC_MACROS, (n,), generator=gen)
        _, td = env.step_and_maybe_reset(td)

    calls, elapsed = timed(step, seconds)
    return calls * n / elapsed


def breakdown(env, seconds: float) -> dict[str, float]:
    """Milliseconds per batched macro-step in each part of ``env.step``, timed inside the same calls."""
    sim = env.base_env.sim
    n = sim.num_envs
    td = env.reset()
    sim.timings.clear()
    sim.profile = True
    gen = torch.Generator().manual_seed(1)
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        td["action"] = torch.randint(0, BASIC_MACROS, (n,), generator=gen)
        env.step(td)
        calls += 1
    total = time.perf_counter() - t0
    sim.profile = False
    out = {k: 1e3 * v / calls for k, v in sim.timings.items()}
    out["events + observation maths"] = 1e3 * sim.timings["step"] / calls - sum(
        out[k] for k in ("physics rollout", "forward", "lidar rays"))
    out["TorchRL + FlatObservation"] = 1e3 * (total - sim.timings["step"]) / calls
    out["total"] = 1e3 * total / calls
    out.pop("step")
    return out


def bench_gym(layout: str, seconds: float) -> float:
    env = gym.make(f"GuideDog/{layout.capitalize()}-v0") if layout in ("simple", "dynamic") else None
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        _, _, term, trunc, _ = env.step(int(rng.integers(0, BASIC_MACROS)))
        if term or trunc:
            env.reset()

    calls, elapsed = timed(step, seconds)
    return calls / elapsed


def bench_mazes(num_envs: int, seconds: float, rounds: int = 3, fixed_mazes: int = 8) -> None:
    """A stream of mazes against fixed mazes, in one run, static and with 2 pedestrians, 100-macro episodes (so
    resets happen). Fixed: each of the stream's first ``fixed_mazes`` mazes compiled alone (merged wall boxes),
    the mean of their rates, since a maze's walls change what its physics costs (a single maze would be luck);
    the pool: the same mazes as a list on the wall pool, each sub-env on one of them for good; the stream: a new
    maze every episode. They alternate for ``rounds`` rounds, so a slow spell of this noisy VM does not fall on
    one of them; beside each wall-clock rate, the CPU time per macro-step (all threads), which contention
    disturbs less. Then what switching one sub-env to a new maze costs: the world's fields (walls placed, their
    bounding volumes refitted, pedestrians), the maze's route, distance map and route-hint points, and generating
    it."""
    from guidedog.envs import mazes
    from guidedog.envs.simulator import BatchedSimulator
    from guidedog.envs.world import switch_pool

    def world(**kw):
        env = TransformedEnv(make_env(num_envs=num_envs, seed=0, time_limit=100, **kw), FlatObservation())
        env.reset()
        return env

    print(f"\nmazes, num_envs={num_envs}, 100-macro episodes: macro-steps/s and CPU us per macro-step, means of "
          f"{rounds} alternating rounds (target: a stream >= 90% of fixed mazes)")
    for label, knobs in (("static", {}), ("2 pedestrians", {"pedestrians": 2})):
        first = list(itertools.islice(mazes.stream(seed=0, **knobs), fixed_mazes))
        envs = {**{f"fixed {k}": world(layout=m) for k, m in enumerate(first)},
                "pool": world(layouts=first, layout_every=2**62),
                "stream": world(layouts=mazes.stream(seed=0, **knobs))}
        rate, cpu, physics = ({k: [] for k in envs} for _ in range(3))
        for _ in range(rounds):
            for k, env in envs.items():
                sim = env.base_env.sim
                sim.timings.clear()
                sim.profile = True
                c0 = time.process_time()
                rate[k].append(bench_env(env, seconds))
                sim.profile = False
                steps = rate[k][-1] * seconds + num_envs  # macro-steps stepped, bench_env's warm-up call included
                cpu[k].append((time.process_time() - c0) / steps)
                physics[k].append((sim.timings["physics rollout"] + sim.timings["settle physics"]) / steps)
        mean = {k: (float(np.mean(rate[k])), 1e6 * float(np.mean(cpu[k])), 1e6 * float(np.mean(physics[k])))
                for k in envs}
        fixed = [float(np.mean([mean[k][j] for k in envs if k.startswith("fixed")])) for j in range(3)]
        print(f"  {label:<14} fixed mazes {fixed[0]:6.0f}/s {fixed[1]:5.0f} us", end="")
        for k in ("pool", "stream"):
            print(f"; {k} {mean[k][0]:6.0f}/s ({mean[k][0] / fixed[0]:.0%}) {mean[k][1]:5.0f} us "
                  f"({fixed[1] / mean[k][1]:.0%})", end="")
        # a maze's walls change its physics' cost; what the stream adds is the rest of a macro-step (wall clock)
        rest = {k: 1e6 / v[0] - v[2] for k, v in [("fixed", fixed), *((k, mean[k]) for k in ("pool", "stream"))]}
        same = (fixed[2] + rest["fixed"]) / (fixed[2] + rest["stream"])
        print(f"\n  {'':<14} all but physics per macro-step: fixed {rest['fixed']:.0f} us, pool {rest['pool']:.0f}, "
              f"stream {rest['stream']:.0f}; physics: fixed {fixed[2]:.0f} us, pool {mean['pool'][2]:.0f}, stream "
              f"{mean['stream'][2]:.0f}; at the fixed mazes' physics the stream runs at {same:.0%}", flush=True)
    sim = BatchedSimulator(num_envs=num_envs, seed=0, layouts=mazes.stream(seed=0, pedestrians=2))
    sim.reset()
    count = 200
    t0 = time.perf_counter()
    drawn = [sim.mazes.draw(sim.rngs[0]) for _ in range(3 * count)]
    generate = (time.perf_counter() - t0) / len(drawn)

    def per_switch(fn, batch) -> float:
        t0 = time.perf_counter()
        for k, maze in enumerate(batch):
            fn(k % num_envs, maze)
        return (time.perf_counter() - t0) / len(batch)

    fields = sim._pool_fields
    walls = per_switch(lambda i, m: switch_pool({f: v[i] for f, v in fields.items()}, sim.index, m,
                                                sim.routes.active[i]), drawn[:count])
    route = per_switch(lambda i, m: sim._set_episode(i, sim._episode_layout(m, m.goal)), drawn[count:2 * count])
    whole = per_switch(sim._switch, drawn[2 * count:])
    print(f"  switching one sub-env to a new maze (2 pedestrians): {whole * 1e3:.2f} ms (target <= 1 ms): its walls "
          f"and bounding volumes {walls * 1e3:.2f} ms, its route, distance map and hint points {route * 1e3:.2f} ms; "
          f"generating a maze {generate * 1e3:.2f} ms", flush=True)


def bench_bodies(layout: str, sizes: list[int], fast_sizes: list[int], seconds: float) -> None:
    """The quadruped and the fast body through the same TorchRL env (random macros, FlatObservation), in one run:
    at each of ``sizes`` both, alternating (quadruped, fast, quadruped, fast: the mean of two of each, so a slow
    spell of this noisy VM does not fall on one body only), then the fast body alone at ``fast_sizes``."""

    def rate(body, n):
        env = TransformedEnv(make_env(layout, num_envs=n, seed=0, body=body), FlatObservation())
        try:
            return bench_env(env, seconds)
        finally:
            env.close()

    print(f"\nbodies on {layout}: macro-steps/s through make_env (mean of 2 alternating measurements each)")
    for n in sizes:
        quad, fast = [], []
        for _ in range(2):
            quad.append(rate("quadruped", n))
            fast.append(rate("fast", n))
        q, f = np.mean(quad), np.mean(fast)
        print(f"  num_envs={n:<5} quadruped {q:8.0f}  fast {f:8.0f}  fast/quadruped {f / q:6.1f}x (target >= 30x)",
              flush=True)
    best = 0.0
    for n in fast_sizes:
        f = rate("fast", n)
        best = max(best, f)
        print(f"  num_envs={n:<5} fast {f:8.0f}", flush=True)
    print(f"  the fast body's best: {best:.0f} macro-steps/s (target >= 20,000)")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="dynamic")
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--mazes", type=int, default=0, help="also a maze per sub-env at this num_envs (0: skip)")
    parser.add_argument("--bodies", type=int, nargs="*", default=[],
                        help="only compare the quadruped and the fast body at these num_envs")
    parser.add_argument("--fast-sizes", type=int, nargs="*", default=[256, 512, 1024])
    args = parser.parse_args()
    if args.bodies:
        torch.set_num_threads(1)
        bench_bodies(args.layout, args.bodies, args.fast_sizes, args.seconds)
        return
    torch.set_num_threads(1)
    print(f"layout={args.layout}  cores={os.cpu_count()}  {args.seconds:.0f} s per measurement")
    gym_rate = bench_gym(args.layout, args.seconds)
    steps_per_macro = ge.GaitConfig().steps_per_macro
    print(f"gymnasium adapter, one env in a Python loop: {gym_rate:8.0f} macro-steps/s "
          f"({gym_rate * steps_per_macro:,.0f} physics steps/s)\n")
    header = (f"{'num_envs':>8} {'env macro/s':>12} {'physics/s':>11} {'raw macro/s':>12} {'env/raw':>8} "
              f"{'vs gym':>7} {'MB/env':>7}")
    print(header)
    print("-" * len(header))
    rows = []
    for n in args.sizes:
        before = rss_mb()
        env = TransformedEnv(make_env(args.layout, num_envs=n, seed=0), FlatObservation())
        env.reset()
        mem = (rss_mb() - before) / n
        env_rate = bench_env(env, args.seconds)
        raw_rate = bench_raw(env.base_env.sim, args.seconds)
        rows.append((n, env))
        print(f"{n:>8} {env_rate:>12.0f} {env_rate * steps_per_macro:>11,.0f} {raw_rate:>12.0f} "
              f"{env_rate / raw_rate:>7.0%} {env_rate / gym_rate:>6.2f}x {mem:>7.2f}", flush=True)
    print("\nwhere the time of one batched step goes (ms per env.step call):")
    for n, env in rows:
        parts = breakdown(env, args.seconds)
        total = parts["total"]
        shown = ["physics rollout", "forward", "lidar rays", "events + observation maths", "TorchRL + FlatObservation"]
        print(f"  num_envs={n:<3} total {total:7.2f} ms: "
              + ", ".join(f"{k} {parts[k]:.2f} ({parts[k] / total:.0%})" for k in shown))
    print("\ntargets at num_envs >= 16: env/raw >= 90%, env vs one-env gym loop >= 1.6x")
    if args.mazes:
        bench_mazes(args.mazes, args.seconds)


if __name__ == "__main__":
    main()
