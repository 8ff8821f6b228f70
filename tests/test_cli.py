"""The `guidedog` command and the recipes: user errors are one line, eval and render of a trained run work."""

import json
import os
import subprocess
import sys

import pytest
from scripts import ROOT, load_benchmark  # tests/scripts.py

from guidedog.cli import main
from guidedog.training import train
from guidedog.training.run_folder import RunFolder

TINY = dict(layout="simple", num_envs=4, time_limit=12, eval_episodes=1, progress=False, media=False)


@pytest.fixture(scope="module")
def q_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("q_run")
    train("q", total_frames=64, run_dir=str(folder), **TINY)
    return folder


def test_user_errors_are_one_line_through_a_subprocess(q_run, tmp_path):
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_text((q_run / "config.json").read_text())
    (corrupt / "checkpoints").mkdir()
    (corrupt / "checkpoints" / "last.pt").write_bytes(b"\x00not a checkpoint")
    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / "config.json").write_text((q_run / "config.json").read_text())
    holder = RunFolder(locked)
    holder.lock()
    recipe = [sys.executable, str(ROOT / "recipes" / "ppo_dynamic.py")]
    cli = [sys.executable, "-m", "guidedog.cli"]
    cases = {
        "num_envs": (recipe + ["num_envs=0"], "config key 'num_envs': must be >= 1, got 0"),
        "logger": (recipe + ["logger=foo"], "config key 'logger': expected one of csv | tensorboard | wandb"),
        "frames": (cli + ["train", "dqn", "total_frames=-5"], "config key 'total_frames': must be >= 1, got -5"),
        "key": (cli + ["train", "q", "totl_frames=5"], "unknown config key 'totl_frames'; did you mean total_frames"),
        "algorithm": (cli + ["train", "dqm"], "unknown algorithm 'dqm'; did you mean dqn"),
        "layout": (recipe + ["layout=nowhere", f"run_dir={tmp_path / 'x'}"], "nowhere"),
        "checkpoint": (cli + ["eval", str(corrupt)], "is corrupt or not a checkpoint"),
        "not a run": (cli + ["eval", str(tmp_path / "missing")], "is not a run folder"),
        "occupied": (cli + ["train", "q", f"run_dir={q_run}"], "already holds a run: pass resume="),
        "locked": (cli + ["train", "q", f"resume={locked}"], "is locked: another process"),
        "resume key": (cli + ["train", "q", f"resume={q_run}", "alpha=0.5"], "alpha=0.5 differs from the saved run"),
    }
    env = {k: v for k, v in os.environ.items() if k != "GUIDEDOG_DEBUG"}
    procs = {name: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                    cwd=tmp_path) for name, (cmd, _) in cases.items()}
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=240)
            lines = [line for line in err.strip().splitlines() if line.strip()]
            assert proc.returncode == 1, (name, out, err)
            assert "Traceback" not in err, (name, err)
            assert lines[-1].startswith("error: ") and cases[name][1] in lines[-1], (name, err)
    finally:
        holder.unlock()
    assert json.loads((q_run / "config.json").read_text())["total_frames"] == 64  # never rewritten


def test_eval_of_a_run_on_a_layout_it_never_saw(q_run, capsys):
    main(["eval", str(q_run), "layout=dynamic", "episodes=3", "seed=5"])
    printed = capsys.readouterr().out
    assert "evaluated on            dynamic" in printed and "collision-free success" in printed
    result = json.loads((q_run / "eval" / "dynamic_last_s5.json").read_text())
    assert result["trained_on"] == "simple" and result["layout"] == "dynamic" and result["episodes"] == 3
    assert result["frames"] == 64 and result["steps"] <= 12
    with pytest.raises(SystemExit, match="checkpoint must be 'last', 'best' or 'frames_<N>' .a snapshot., got 'first'"):
        main(["eval", str(q_run), "checkpoint=first"])


def test_an_evaluation_with_another_episode_count_keeps_the_one_written_before(q_run):
    from guidedog.training.evaluation import written_evaluation

    folder = q_run / "eval"
    main(["eval", str(q_run), "layout=dynamic", "episodes=3", "seed=6"])
    main(["eval", str(q_run), "layout=dynamic", "episodes=2", "seed=6"])  # not over the 3 episodes: beside them
    assert json.loads((folder / "dynamic_last_s6.json").read_text())["episodes"] == 2
    assert json.loads((folder / "dynamic_last_s6_e3.json").read_text())["episodes"] == 3
    assert written_evaluation(q_run, "dynamic", "last", "quadruped", 3)["episodes"] == 3
    assert written_evaluation(q_run, "dynamic", "last", "quadruped", 2)["episodes"] == 2
    main(["eval", str(q_run), "layout=dynamic", "episodes=2", "seed=6"])  # the same measurement again: replaced
    assert sorted(p.name for p in folder.glob("dynamic_last_s6*.json")) == ["dynamic_last_s6.json",
                                                                           "dynamic_last_s6_e3.json"]


def test_snapshots_keep_each_evaluated_policy_for_a_learning_curve_measured_later(tmp_path, capsys):
    run = tmp_path / "snap"
    train("ppo", total_frames=192, run_dir=str(run), snapshots=True, eval_every=64, body="fast", eval_body="fast",
          frames_per_batch=64, minibatch_size=32, **TINY)
    kept = sorted(p.name for p in (run / "checkpoints").glob("frames_*.pt"))
    assert kept == ["frames_128.pt", "frames_192.pt", "frames_64.pt"]
    main(["eval", str(run), "checkpoint=frames_128", "episodes=1", "layout=heldout_static"])
    assert "frames_128 (128 frames)" in capsys.readouterr().out
    assert (run / "eval" / "heldout_static_fast_frames_128_s20000.json").is_file()
    with pytest.raises(SystemExit, match="frames_100"):  # no such snapshot: a one-line error that names it
        main(["eval", str(run), "checkpoint=frames_100", "episodes=1"])
    # the held-out figures from them: a curve over the snapshots and last.pt, and a grid of greedy paths
    figures = load_benchmark("heldout_figures")
    figures.main([str(run), "--set", "heldout_static", "--mazes", "2", "--body", "fast", "--curve",
                  "--curve-mazes", "1", "--out", str(tmp_path / "fig")])
    assert (tmp_path / "fig" / "heldout_trajectories.png").stat().st_size > 0
    assert (tmp_path / "fig" / "heldout_curve.png").stat().st_size > 0
    curve_lines = [line for line in capsys.readouterr().out.splitlines() if " frames: success " in line]
    assert [line.split()[0] for line in curve_lines] == ["frames_64", "frames_128", "frames_192", "last"]
    # what was written is read back (matching set, checkpoint, body and episodes), not measured again
    from guidedog.training.evaluation import written_evaluation

    assert written_evaluation(run, "heldout_static", "frames_128", "fast", 1)["frames"] == 128
    assert written_evaluation(run, "heldout_static", "frames_128", "fast", 2) is None
    assert written_evaluation(run, "heldout_static", "frames_128", "quadruped", 1) is None
    snapshot = run / "checkpoints" / "frames_128.pt"  # a checkpoint written after the evaluation: stale
    os.utime(snapshot, (snapshot.stat().st_atime, snapshot.stat().st_mtime + 3600))
    assert written_evaluation(run, "heldout_static", "frames_128", "fast", 1) is None
    plain = tmp_path / "plain"  # off by default: last.pt and best.pt only
    train("ppo", total_frames=64, run_dir=str(plain), eval_every=64, frames_per_batch=64, minibatch_size=32, **TINY)
    assert not list((plain / "checkpoints").glob("frames_*.pt"))


def test_render_writes_a_video(q_run, tmp_path):
    out = tmp_path / "episode.gif"
    main(["render", str(q_run), f"out={out}", "size=64"])
    import imageio.v3 as iio

    frames = iio.imread(out, index=None)
    assert frames.shape[1:3] == (64, 64) and 2 <= len(frames) <= 13  # reset frame + at most 12 steps


def test_eval_on_a_held_out_set_plays_one_episode_per_maze(q_run, capsys):
    main(["eval", str(q_run), "layout=heldout_static", "episodes=2", "seed=7", "body=fast"])
    printed = capsys.readouterr().out
    assert "evaluated on            heldout_static (fast)" in printed
    result = json.loads((q_run / "eval" / "heldout_static_fast_last_s7.json").read_text())
    assert result["episodes"] == 2 and result["body"] == "fast"
    assert [row["layout"] for row in result["mazes"]] == ["heldout_static_000", "heldout_static_001"]
    assert all(row["start_distance"] > 0 for row in result["mazes"])  # each from its own start to its own goal


@pytest.mark.parametrize("handler", [None, True])
def test_a_held_out_set_in_batched_worlds_plays_each_mazes_own_episode(tmp_path_factory, handler):
    """evaluate_set plays the mazes a chunk at a time as the sub-envs of one world (3 mazes, 2 a world): each
    maze's episode is the one a world of that maze alone, seeded seed + k, plays, pedestrians (and handler) on.
    The policy is an untrained PPO's, which reads the LiDAR: its path depends on where the pedestrians walk."""
    from guidedog.envs import mazes
    from guidedog.training.evaluation import evaluate_episodes, evaluate_set, load_run

    run = tmp_path_factory.mktemp("ppo_run")
    train("ppo", total_frames=64, run_dir=str(run), frames_per_batch=64, minibatch_size=32, eval_every=0,
          **{**TINY, "time_limit": 30})
    batched = evaluate_set(run, "heldout_dynamic", mazes_count=3, seed=11, body="fast", handler=handler,
                           num_envs=2)
    for k, maze in enumerate(mazes.heldout("heldout_dynamic")[:3]):
        alone = load_run(run, "last", maze, 11 + k, 1, "fast", handler)
        try:
            (episode,) = evaluate_episodes(alone.env, alone.parts.greedy, 1)
        finally:
            alone.env.close()
        assert batched["mazes"][k] == {"layout": maze.name, **episode}
    assert batched["episodes"] == 3 and batched["seed"] == 11


def test_contacts_on_a_held_out_set_counts_what_eval_counts_and_says_what_was_touched(tmp_path, capsys):
    """benchmarks/contacts.py --layout heldout_dynamic plays the episodes `guidedog eval` plays on the set's mazes
    (the same seeds, one maze a sub-env): its collision macros per episode are eval's per-maze collisions, and
    every one of them is a wall or a pedestrian. A 64-frame table's greedy macro is FORWARD nearly everywhere: it
    walks into walls."""
    from guidedog.training.evaluation import evaluate_set

    run = tmp_path / "q"
    train("q", total_frames=64, run_dir=str(run), **{**TINY, "time_limit": 60})
    result = evaluate_set(run, "heldout_dynamic", mazes_count=4, body="fast")
    load_benchmark("contacts").main([str(run), "--layout", "heldout_dynamic", "--episodes", "4", "--body", "fast",
                                     "--detail"])
    printed = capsys.readouterr().out
    counts = json.loads(printed.split("collision macros per episode: ")[1].splitlines()[0])
    assert counts == [row["collisions"] for row in result["mazes"]] and sum(counts) > 0
    walls = json.loads(printed.split("wall contact macros: ")[1].split("per episode ")[1].splitlines()[0])
    crowd = json.loads(printed.split("pedestrian contact macros: ")[1].split("per episode ")[1].splitlines()[0])
    assert all(max(w, c) <= n <= w + c for w, c, n in zip(walls, crowd, counts, strict=True))
    assert printed.count("\nepisode ") == sum(counts) and " touched walls" in printed
