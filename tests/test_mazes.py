"""Generated mazes: valid, reproducible, held out from training, exported and walked in the world."""

import csv
import hashlib
import os
import subprocess
import sys

import labmaze
import numpy as np
import pytest

from guidedog.cli import main
from guidedog.envs import mazes
from guidedog.envs.layout import Layout, LayoutError, resolve_layout

# labmaze's C++ draws through std:: distributions and shuffles, which libstdc++ (Linux wheels) and libc++ implement
# differently; its own golden test holds one answer per library. Pins below are libstdc++'s.
LIBSTDCXX = str(labmaze.RandomMaze(height=7, width=9, random_seed=12345).entity_layer) == (
    "*********\n*********\n*********\n***   ***\n***   ***\n***   ***\n*********\n")
needs_libstdcxx = pytest.mark.skipif(not LIBSTDCXX, reason="labmaze uses libc++ here: its mazes differ by design")

PINNED = [  # seed, knobs, name, sha256(text)[:16]
    (0, {}, "gen_s0", "84f6fc2390e338ae"),
    (1, {"pedestrians": 3}, "gen_s1_8e682c", "73e73a3c3095b3f6"),
    (7, {"dead_ends": "open"}, "gen_s7_584056", "b87c208b3bdc0307"),
    (12345, {"corridor_width": 3, "size": (16, 20)}, "gen_s12345_eb4e6a", "457a250acb1f9b06"),
    (2**40, {"dead_ends": "fill", "extra_connections": 0.3}, "gen_s1099511627776_5c477f", "e4d3259514cf7090"),
]

KNOB_SETS = [  # (knobs, seeds): 200 default / dynamic seeds and a few of every other knob
    ({}, range(0, 100)),
    ({"pedestrians": 3}, range(100, 200)),
    ({"pedestrians": 5, "pedestrian_speed": (0.6, 0.9)}, range(200, 220)),
    ({"dead_ends": "open", "extra_connections": 0.3}, range(300, 320)),
    ({"dead_ends": "fill", "max_rooms": 4}, range(400, 420)),
    ({"corridor_width": 3, "min_distance": 8.0}, range(500, 520)),
    ({"size": (13, 17), "max_rooms": 1, "min_distance": 3.0, "pedestrians": 1}, range(600, 620)),
    ({"max_rooms": 0, "pedestrians": 2}, range(700, 720)),
]


def digest(layout: Layout) -> str:
    return hashlib.sha256(layout.to_text().encode()).hexdigest()[:16]


def narrow_cells(walls: np.ndarray, width: int) -> np.ndarray:
    """Free cells in no all-free width x width square (a brute force of mazes.narrowest_corridor's test)."""
    free = ~walls
    covered = np.zeros_like(free)
    rows, cols = free.shape
    for r in range(rows - width + 1):
        for c in range(cols - width + 1):
            if free[r : r + width, c : c + width].all():
                covered[r : r + width, c : c + width] = True
    return np.argwhere(free & ~covered)


def loop_points(layout: Layout, waypoints) -> np.ndarray:
    """Points every 5 cm along a pedestrian's closed loop (world metres)."""
    pts = layout.cell_to_world(np.array(list(waypoints) + [waypoints[0]], dtype=float))
    return np.concatenate([a + np.linspace(0, 1, 40)[:, None] * (b - a) for a, b in zip(pts, pts[1:])])


def check(layout: Layout, knobs: dict) -> None:
    k = mazes.MazeKnobs(**knobs)
    again = Layout.from_text(layout.to_text(), name=layout.name)
    assert again.to_text() == layout.to_text() and np.array_equal(again.walls, layout.walls)
    walls = layout.walls
    assert layout.shape == (20, 20) and layout.cell_size == 0.5
    assert walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()
    r0, c0 = (20 - k.size[0]) // 2, (20 - k.size[1]) // 2
    inside = np.zeros_like(walls)
    inside[r0 + 1 : r0 + k.size[0] - 1, c0 + 1 : c0 + k.size[1] - 1] = True
    assert not (~walls & ~inside).any(), "free cells stay inside the maze's extent"
    assert len(narrow_cells(walls, k.corridor_width)) == 0, "corridors at least corridor_width cells wide"
    assert mazes.narrowest_corridor(walls) >= k.corridor_width
    geodesic = layout.distance_map[layout.start] * layout.cell_size
    assert np.isfinite(geodesic) and geodesic >= k.min_distance, "the goal is reachable and far enough"
    assert layout.shortest_path_length() == geodesic
    route = {tuple(c) for c in layout.shortest_path()}
    assert len(layout.pedestrians) == k.pedestrians
    seen: set = set()
    for ped in layout.pedestrians:
        lo, hi = ped.speed
        assert k.pedestrian_speed[0] <= lo <= hi <= k.pedestrian_speed[1]
        pts = loop_points(layout, ped.waypoints)
        cells = {tuple(c) for c in layout.world_to_cell(pts)}
        assert not any(walls[c] for c in cells), "pedestrian loops stay out of walls"
        for a, b in zip(ped.waypoints, ped.waypoints[1:] + ped.waypoints[:1]):
            assert a[0] == b[0] or a[1] == b[1], "loops run along rows and columns"
        assert cells & route, "every loop crosses the route"
        assert layout.goal not in cells and not cells & seen, "loops leave the goal free and share no cell"
        assert np.linalg.norm(pts - layout.start_xy, axis=-1).min() >= mazes.START_CLEARANCE - 1e-9
        seen |= cells


@pytest.mark.parametrize("knobs,seeds", KNOB_SETS, ids=[str(k or "defaults") for k, _ in KNOB_SETS])
def test_generated_layouts_are_valid(knobs, seeds):
    for seed in seeds:
        check(mazes.generate(seed, **knobs), knobs)


def test_narrowest_corridor_matches_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(200):
        walls = rng.uniform(size=(int(rng.integers(3, 12)), int(rng.integers(3, 12)))) < rng.uniform(0, 0.3)
        width = mazes.narrowest_corridor(walls)
        if (~walls).any():
            assert width >= 1 and len(narrow_cells(walls, width)) == 0
            assert width == 8 or len(narrow_cells(walls, width + 1)) > 0
        else:
            assert width == 0


def test_same_seed_same_layout_and_names_tell_knobs_apart():
    assert mazes.generate(42).to_text() == mazes.generate(42).to_text()
    assert mazes.generate(42).to_text() != mazes.generate(43).to_text()
    assert mazes.generate(42).name == "gen_s42" and mazes.generate(42, retries=50).name == "gen_s42"
    assert mazes.generate(42, size=20).name == "gen_s42"  # the default, spelt as an int
    assert mazes.generate(42, pedestrians=2).name != mazes.generate(42, pedestrians=3).name
    assert mazes.generate(42, name="mine").name == "mine"
    loops = mazes.generate(42, extra_connections=np.float64(0.3), min_distance=np.int64(6))
    assert loops.name == mazes.generate(42, extra_connections=0.3).name  # numpy scalars name the same maze


@needs_libstdcxx
@pytest.mark.parametrize("seed,knobs,name,sha", PINNED, ids=[p[2] for p in PINNED])
def test_pinned_layouts(seed, knobs, name, sha):
    layout = mazes.generate(seed, **knobs)
    assert (layout.name, digest(layout)) == (name, sha)


def test_same_layouts_in_a_fresh_interpreter_with_another_hash_seed():
    code = ("from guidedog.envs import mazes; import hashlib; "
            f"print(' '.join(hashlib.sha256(mazes.generate(s, **k).to_text().encode()).hexdigest()[:16] "
            f"for s, k in {[(s, k) for s, k, _, _ in PINNED]!r}))")
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                         check=True)
    assert out.stdout.split() == [digest(mazes.generate(s, **k)) for s, k, _, _ in PINNED]


@pytest.mark.parametrize("knobs,match", [
    ({"corridor_width": 1}, "corridor_width must be an int >= 2"),
    ({"corridor_width": 9}, "corridor_width=9 is too wide"),
    ({"size": 6}, r"size \(6, 6\) must be at least 7 cells"),
    ({"size": 21}, "at most the grid"),
    ({"size": (10, 10, 10)}, "size must be an int or"),
    ({"room_min_size": 2}, "3 <= room_min_size <= room_max_size"),
    ({"room_min_size": 5, "room_max_size": 3}, "3 <= room_min_size <= room_max_size"),
    ({"room_max_size": 13}, "does not fit 6 lanes"),
    ({"dead_ends": "maybe"}, "dead_ends must be one of keep | fill | open"),
    ({"dead_ends": "fill", "max_rooms": 1}, "needs max_rooms >= 2"),
    ({"extra_connections": 1.5}, "extra_connections must be a probability"),
    ({"pedestrians": -1}, "pedestrians must be an int >= 0"),
    ({"pedestrian_speed": (1.2, 0.5)}, "pedestrian_speed must be"),
    ({"pedestrian_speed": (0.5, float("inf"))}, "pedestrian_speed must be"),
    ({"min_distance": -1}, "min_distance must be >= 0"),
    ({"retries": 0}, "retries must be an int >= 1"),
    ({"rooms": 3}, r"unknown maze knob\(s\) \['rooms'\]"),
    ({"min_distance": 100.0}, "no start and goal 100 m apart .* the farthest found was"),
    ({"pedestrians": 40}, "could not place 40 pedestrian loops"),
])
def test_bad_knobs_are_one_line_layout_errors(knobs, match):
    with pytest.raises(LayoutError, match=match) as info:
        mazes.generate(0, **knobs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("seed", [-1, 2**63, 1.5, "7", True])
def test_bad_seeds_are_layout_errors(seed):
    with pytest.raises(LayoutError, match="seed must be an int"):
        mazes.generate(seed)
    with pytest.raises(LayoutError, match="seed must be an int"):
        mazes.stream(seed)


def test_dead_end_knobs_at_labmaze_level():
    rng = np.random.RandomState(0)
    counts = {"keep": 0, "open": 0, "fill": 0}
    for seed in range(30):
        grid = np.asarray(labmaze.RandomMaze(height=13, width=13, max_rooms=3, room_min_size=3, room_max_size=5,
                                             simplify=False, random_seed=seed).entity_layer) != "*"
        opened = mazes.open_dead_ends(grid, rng)
        assert (opened | ~grid).all() and (opened[::2, ::2] == grid[::2, ::2]).all(), "only wall lines open"
        filled = np.asarray(labmaze.RandomMaze(height=13, width=13, max_rooms=3, room_min_size=3,
                                               room_max_size=5, simplify=True, random_seed=seed).entity_layer) != "*"
        counts["keep"] += len(mazes.dead_ends(grid))
        counts["open"] += len(mazes.dead_ends(opened))
        counts["fill"] += len(mazes.dead_ends(filled))
    assert counts["keep"] > 30 and counts["open"] == 0 and counts["fill"] == 0


def test_stream_is_endless_seeded_and_draws_training_seeds():
    first = [layout.to_text() for _, layout in zip(range(5), mazes.stream(0))]
    assert first == [layout.to_text() for _, layout in zip(range(5), mazes.stream(0))]
    assert first != [layout.to_text() for _, layout in zip(range(5), mazes.stream(1))]
    seeds = [s for _, s in zip(range(5), mazes.stream_seeds(0))]
    assert [layout.name for _, layout in zip(range(5), mazes.stream(0))] == [f"gen_s{s}" for s in seeds]
    many = [s for _, s in zip(range(20_000), mazes.stream_seeds(3))]
    assert all(s in mazes.TRAINING_SEEDS for s in many) and len(set(many)) == len(many)
    dynamic = next(mazes.stream(0, pedestrians=2))
    assert len(dynamic.pedestrians) == 2 and dynamic.name == mazes.default_name(seeds[0], mazes.MazeKnobs(
        pedestrians=2))
    with pytest.raises(LayoutError, match="unknown maze knob"):
        mazes.stream(0, people=2)  # bad knobs fail when the stream is made, not at its first layout


@pytest.mark.parametrize("name,people", [("heldout_static", 0), ("heldout_dynamic", 3)])
def test_heldout_sets(name, people):
    layouts = mazes.heldout(name)
    assert len(layouts) == 100 and len({layout.to_text() for layout in layouts}) == 100
    assert [layout.name for layout in layouts] == [f"{name}_{i:03d}" for i in range(100)]
    for layout in layouts:
        check(layout, mazes.HELDOUT_SETS[name].knobs)
        assert len(layout.pedestrians) == people
    assert resolve_layout(f"{name}_007").to_text() == layouts[7].to_text()
    assert resolve_layout(f"{name}_007").name == f"{name}_007"
    with pytest.raises(LayoutError, match="unknown layout"):
        resolve_layout(f"{name}_100")
    layouts[0] = None  # a copy: the cached set stays whole
    assert mazes.heldout(name)[0] is not None


@needs_libstdcxx
@pytest.mark.parametrize("name", list(mazes.HELDOUT_SETS))
def test_stored_heldout_maps_are_what_their_seeds_generate(name):
    stored = [layout.to_text() for layout in mazes.heldout(name)]
    assert stored == [layout.to_text() for layout in mazes.generate_heldout(name)]


def test_heldout_sets_never_meet_the_training_stream(monkeypatch):
    # structure: training seeds lie below HELDOUT_FIRST_SEED, held-out ones above, and labmaze gets even seeds
    # for the first, odd seeds for the second
    assert all(s.first_seed >= mazes.HELDOUT_FIRST_SEED for s in mazes.HELDOUT_SETS.values())
    assert mazes.TRAINING_SEEDS.stop <= mazes.HELDOUT_FIRST_SEED
    lab_seeds = []
    real = labmaze.RandomMaze
    monkeypatch.setattr(mazes.labmaze, "RandomMaze", lambda **kw: lab_seeds.append(kw["random_seed"]) or real(**kw))
    for _, seed in zip(range(50), mazes.stream_seeds(0)):
        mazes.generate(seed, min_distance=20.0)  # demanding: many seeds need several labmaze mazes
    training = set(lab_seeds)
    lab_seeds.clear()
    for s in mazes.HELDOUT_SETS.values():
        for seed in s.seeds[:50]:
            mazes.generate(seed, min_distance=20.0, **s.knobs)
    assert len(training) > 60 and len(lab_seeds) > 120
    assert all(v % 2 == 0 for v in training) and all(v % 2 == 1 for v in lab_seeds)
    monkeypatch.undo()
    # and checked: no held-out wall grid (so no held-out maze, with or without people) is a training maze
    held = {layout.walls.tobytes() for name in mazes.HELDOUT_SETS for layout in mazes.heldout(name)}
    for seed in (0, 1):
        for _, layout in zip(range(1500), mazes.stream(seed)):
            assert layout.walls.tobytes() not in held, layout.name


def test_export_round_trips(tmp_path):
    items = mazes.layouts_of("stream", 3, seed=5, pedestrians=2) + mazes.layouts_of("heldout_dynamic", 2)
    paths = mazes.export(items, tmp_path / "out", pictures=True)
    assert [p.name for p in paths] == [f"{layout.name}.txt" for _, layout in items]
    for path, (_, layout) in zip(paths, items):
        for loaded in (resolve_layout(str(path)), resolve_layout(path), Layout.from_file(path)):
            assert loaded.to_text() == layout.to_text() and loaded.name == layout.name
            assert np.array_equal(loaded.walls, layout.walls) and loaded.pedestrians == layout.pedestrians
        assert path.with_suffix(".png").stat().st_size > 1000
    with open(tmp_path / "out" / "index.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["seed"]), r["name"], int(r["pedestrians"])) for r in rows] == [
        (seed, layout.name, len(layout.pedestrians)) for seed, layout in items]
    with pytest.raises(LayoutError, match="already exist"):
        mazes.export(items, tmp_path / "out")
    mazes.export(items[:1], tmp_path / "out", overwrite=True)
    with pytest.raises(LayoutError, match="fixed knobs"):
        mazes.layouts_of("heldout_static", 3, pedestrians=2)
    with pytest.raises(LayoutError, match="endless"):
        mazes.layouts_of("stream")


def test_mazes_command(tmp_path, capsys):
    main(["mazes", "export", "set=stream", "count=2", "seed=4", "dead_ends=open", f"out={tmp_path / 'a'}"])
    seeds = [s for _, s in zip(range(2), mazes.stream_seeds(4))]
    for seed in seeds:
        layout = mazes.generate(seed, dead_ends="open")
        assert resolve_layout(str(tmp_path / "a" / f"{layout.name}.txt")).to_text() == layout.to_text()
    main(["mazes", "export", "count=3", f"out={tmp_path / 'b'}"])
    assert sorted(p.name for p in (tmp_path / "b").glob("*.txt")) == [f"heldout_static_00{i}.txt" for i in range(3)]
    main(["mazes", "show", "seed=3", "count=2", "pedestrians=2", f"out={tmp_path / 'grid.png'}"])
    assert (tmp_path / "grid.png").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "2 text maps of stream" in out and "gen_s3_" in out
    for argv, match in [
        (["bogus"], "usage: guidedog mazes export|show"),
        (["export", "set=heldout_dynamic", "pedestrians=2"], "fixed knobs"),
        (["export", "set=stream"], "endless"),
        (["export", "set=training"], "config key 'set'"),
        (["export", "count=2", f"out={tmp_path / 'b'}"], "already exist"),
        (["show", "out=maze.gif"], "out must end in .png"),
        (["show", "min_distance=99"], "no start and goal 99 m apart"),
    ]:
        with pytest.raises(SystemExit, match=f"^error: .*{match}"):
            main(["mazes", *argv])


def test_generated_layout_runs_in_the_world():
    import torch

    from guidedog.envs import make_env

    env = make_env(mazes.generate(3, pedestrians=2), num_envs=2, seed=0)
    try:
        td = env.reset()
        assert not td["collision"].any(), "the start leaves the robot clear of walls"
        for _ in range(4):
            td = env.rand_step(td)
            assert torch.isfinite(td["next", "lidar"]).all()
            td = td["next"]
        assert td["lidar"].shape == (2, 36)
    finally:
        env.close()
