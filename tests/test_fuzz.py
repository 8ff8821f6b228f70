"""Fuzzed inputs (issue 17, item 4): text maps, ``key=value`` command lines and checkpoint files.

Whatever the input, a layout loads or raises ``LayoutError``, a command line gives a config (or a run) or a
``ConfigError`` / one-line ``error: ...``, and a damaged checkpoint raises ``CheckpointError``: never another
exception, never a hang. Example counts are bounded and the examples derandomised, so the file is a quick, stable
part of the suite; ``GUIDEDOG_FUZZ_SCALE=20 GUIDEDOG_FUZZ_RANDOM=1`` runs twenty times as many fresh examples.
Every bug the fuzzing found is kept as an ``@example``.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import pickle
import re
import struct
import time
import typing
import zipfile
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from guidedog.algorithms import available, get_algorithm
from guidedog.cli import main
from guidedog.config import ConfigError, apply_overrides, parse_overrides
from guidedog.envs.flat import DEFAULT_OBSERVATION_KEYS
from guidedog.envs.layout import Layout, LayoutError, builtin_names, resolve_layout
from guidedog.errors import one_line_errors
from guidedog.training import train
from guidedog.training.checkpoint import FORMAT, CheckpointError, load_checkpoint
from guidedog.training.evaluation import load_run

SCALE = max(1, int(os.environ.get("GUIDEDOG_FUZZ_SCALE", "1")))
RANDOM = bool(os.environ.get("GUIDEDOG_FUZZ_RANDOM"))


def fuzz(examples: int, deadline: float | None = 2.0):
    """Bounded, derandomised hypothesis settings (no example database written into the checkout)."""
    return settings(
        max_examples=examples * SCALE,
        deadline=None if deadline is None else timedelta(seconds=deadline),
        derandomize=not RANDOM,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                               HealthCheck.data_too_large],
        print_blob=True,
    )


def one_line(message: str) -> bool:
    return bool(message.strip()) and "\n" not in message and "\r" not in message


# ====================================================================== layouts
MAP_CHARS = "#.SG"
BUILTIN_TEXT = {name: (Path(__file__).parent.parent / "guidedog" / "envs" / "maps" / f"{name}.txt").read_text()
                for name in builtin_names()}


@st.composite
def speeds(draw) -> str:
    number = st.one_of(
        st.floats(min_value=0.05, max_value=3.0).map(lambda v: f"{v:g}"),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.sampled_from(["0", "-1", "nan", "inf", "-inf", "1e400", "1_0", "", "fast", "1e-400", "infinity"]),
        st.text(max_size=4),
    )
    lo = draw(number)
    if draw(st.booleans()):
        return lo
    return f"{lo}-{draw(number)}"


@st.composite
def waypoints(draw, rows: int, cols: int) -> str:
    cell = st.tuples(st.integers(-2, max(rows, 1) + 1), st.integers(-2, max(cols, 1) + 1)).map(
        lambda rc: f"{rc[0]},{rc[1]}")
    junk = st.one_of(st.sampled_from(["1", "1,2,3", ",", "1,", ",1", "a,b", "1.5,2", "99999999999999999999999,1",
                                      "٣,٤", "1;2"]), st.text(max_size=5))
    tokens = draw(st.lists(st.one_of(cell, cell, cell, junk), max_size=8))
    return " ".join(tokens)


@st.composite
def pedestrian_lines(draw, rows: int, cols: int) -> str:
    head = draw(st.sampled_from(["pedestrian", "Pedestrian", "PEDESTRIAN", "pedestrians", "pedestrian:"]))
    sep = draw(st.sampled_from([": ", ":", " ", ": : ", "::"]))
    return f"{head} {draw(speeds())}{sep}{draw(waypoints(rows, cols))}"


@st.composite
def grids(draw) -> tuple[str, tuple[int, int] | None]:
    """A random grid of the map alphabet, its pedestrian lines, and the shape to parse it with (None: the default
    20 x 20). Half are clean (one start, one goal, pedestrians on free cells: most load), half are damaged (stray
    characters, ragged rows, no or two starts or goals, junk pedestrian lines)."""
    clean = draw(st.booleans())
    if draw(st.booleans()):
        rows, cols = 20, 20
    else:
        rows, cols = draw(st.integers(0, 24)), draw(st.integers(0, 24))
    p_wall = draw(st.sampled_from([0.0, 0.1, 0.2, 0.3] if clean else [0.0, 0.1, 0.3, 0.5]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    chars = np.where(rng.uniform(size=(rows, cols)) < p_wall, "#", ".").astype("<U1")
    if rows > 2 and cols > 2 and draw(st.booleans()):
        chars[0, :] = chars[-1, :] = chars[:, 0] = chars[:, -1] = "#"
    if rows * cols:
        for ch in "SG" if clean else draw(st.sampled_from(["SG", "SG", "", "S", "G", "SSG", "SGG"])):
            r, c = draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1))
            chars[r, c] = ch
        for _ in range(0 if clean else draw(st.integers(0, 2))):  # a few stray characters of any kind
            r, c = draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1))
            chars[r, c] = draw(st.characters())[:1] or "."
    lines = ["".join(row) for row in chars]
    if lines and not clean and draw(st.integers(0, 4)) == 0:  # a ragged row
        i = draw(st.integers(0, len(lines) - 1))
        lines[i] = lines[i][: draw(st.integers(0, cols))] + draw(st.text(alphabet=MAP_CHARS, max_size=3))
    free = np.argwhere(chars != "#")
    for _ in range(draw(st.integers(0, 3))):
        if clean and len(free):
            cells = free[rng.integers(len(free), size=draw(st.integers(2, 6)))]
            lo = draw(st.floats(0.1, 2.0))
            speed = f"{lo:g}" if draw(st.booleans()) else f"{lo:g}-{lo + draw(st.floats(0, 1)):g}"
            lines.append(f"pedestrian {speed}: " + " ".join(f"{r},{c}" for r, c in cells))
        else:
            lines.append(draw(pedestrian_lines(rows, cols)))
    newline = draw(st.sampled_from(["\n", "\n", "\r\n", "\r"]))
    text = newline.join(lines) + draw(st.sampled_from(["", "\n", "\n\n", "  \n"]))
    shape = None if (rows, cols) == (20, 20) and draw(st.booleans()) else (rows, cols)
    return text, shape


@st.composite
def mutated_builtin(draw) -> str:
    """A built-in map with a few characters replaced, inserted or deleted, or a line added or dropped."""
    text = BUILTIN_TEXT[draw(st.sampled_from(sorted(BUILTIN_TEXT)))]
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        action = draw(st.sampled_from(["replace", "insert", "delete", "line"]))
        piece = draw(st.one_of(st.sampled_from(list(MAP_CHARS + "\n ,:-0123456789")), st.characters()))
        if action == "replace":
            text = text[:i] + piece + text[i + 1:]
        elif action == "insert":
            text = text[:i] + piece + text[i:]
        elif action == "delete":
            text = text[:i] + text[i + 1:]
        else:
            lines = text.splitlines()
            j = draw(st.integers(0, len(lines)))
            if draw(st.booleans()) and j < len(lines):
                del lines[j]
            else:
                lines.insert(j, draw(pedestrian_lines(20, 20)))
            text = "\n".join(lines) + "\n"
    return text


def check_layout(layout: Layout, shape) -> None:
    """The invariants a loaded layout promises."""
    rows, cols = shape
    assert layout.shape == (rows, cols) and layout.walls.shape == (rows, cols) and layout.walls.dtype == bool
    assert layout.start != layout.goal
    for cell in (layout.start, layout.goal):
        assert 0 <= cell[0] < rows and 0 <= cell[1] < cols and not layout.walls[cell]
    dist = layout.distance_map
    assert dist[layout.goal] == 0 and np.isfinite(dist[layout.start])
    assert np.isinf(dist[layout.walls]).all()
    path = layout.shortest_path()
    assert path[0] == layout.start and path[-1] == layout.goal and len(path) - 1 == dist[layout.start]
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and not layout.walls[b] for a, b in zip(path, path[1:]))
    for ped in layout.pedestrians:
        assert len(ped.waypoints) >= 2
        for r, c in ped.waypoints:
            assert 0 <= r < rows and 0 <= c < cols and not layout.walls[r, c]
        lo, hi = ped.speed
        assert math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi
    again = Layout.from_text(layout.to_text(), shape=layout.shape)
    assert again.walls.tolist() == layout.walls.tolist() and (again.start, again.goal) == (layout.start, layout.goal)
    assert again.pedestrians == layout.pedestrians


def note_event(name: str) -> None:
    if currently_in_test_context():
        event(name)


def load_or_layout_error(text: str, shape=None) -> Layout | None:
    kwargs = {} if shape is None else {"shape": shape}
    try:
        layout = Layout.from_text(text, **kwargs)
    except LayoutError as e:
        assert one_line(str(e)), repr(str(e))
        note_event("LayoutError")
        return None
    check_layout(layout, shape or (20, 20))
    note_event("loaded")
    return layout


@fuzz(250)
@given(grids())
@example(("SG", (1, 2)))
@example((BUILTIN_TEXT["simple"] + "pedestrian inf: 1,1 1,2\n", None))  # found: infinite speed loaded (NaN walk)
@example((BUILTIN_TEXT["simple"] + "pedestrian 0.5-1e400: 1,1 1,2\n", None))
def test_random_grids_load_or_raise_layout_error(case):
    load_or_layout_error(*case)


@fuzz(150)
@given(mutated_builtin())
def test_mutated_builtin_maps_load_or_raise_layout_error(text):
    load_or_layout_error(text)


@fuzz(150)
@given(st.one_of(st.text(), st.text(alphabet=MAP_CHARS + "\n", max_size=500),
                 st.text(alphabet=MAP_CHARS + "\n\r\t pedestrian:,-.0123456789", max_size=300),
                 st.sampled_from(["", "\n", " ", "\x00", "\ufeff", "\u2028" * 20])))
def test_random_text_loads_or_raises_layout_error(text):
    load_or_layout_error(text)


HUGE_TEXTS = {  # each must be rejected (or loaded) in well under the deadline
    "one long line": lambda: "S.G" * 100_000,
    "a million newlines": lambda: "\n" * 1_000_000,
    "ten thousand rows": lambda: ("." * 20 + "\n") * 10_000,
    "a very wide map": lambda: ("." * 100_000 + "\n") * 20,
    "2000 pedestrian lines": lambda: BUILTIN_TEXT["simple"] + "pedestrian 1: 1,1 1,2\n" * 2000,
    "a 100k-waypoint route": lambda: BUILTIN_TEXT["simple"] + "pedestrian 1: " + "1,1 1,2 " * 50_000 + "\n",
}


@pytest.mark.parametrize("kind", sorted(HUGE_TEXTS))
def test_huge_text_is_handled_quickly(kind):
    text = HUGE_TEXTS[kind]()
    start = time.perf_counter()
    load_or_layout_error(text)
    assert time.perf_counter() - start < 10.0


@fuzz(120)
@given(st.one_of(st.binary(max_size=600), grids().map(lambda case: case[0].encode("utf-8")),
                 mutated_builtin().map(lambda text: text.encode("utf-8", "surrogatepass"))))
@example(b"\xff\xfe#")  # found: invalid UTF-8 raised UnicodeDecodeError
@example(BUILTIN_TEXT["simple"].encode("utf-16"))
def test_text_map_files_load_or_raise_layout_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("maps") / "fuzzed.txt"
    path.write_bytes(data)
    for entry in (str(path), path):  # layout=FILE on the command line is a str; from Python, a Path too
        try:
            layout = resolve_layout(entry)
        except LayoutError as e:
            assert one_line(str(e)), repr(str(e))
        else:
            check_layout(layout, (20, 20))
            assert layout.name == "fuzzed"


@fuzz(150)
@given(st.one_of(st.text(), st.text(min_size=250, max_size=5000), st.sampled_from(
    ["", ".", "..", "/", "simple ", " simple", "SIMPLE", "simple.txt", "/dev/null", "/proc/self/mem", "~", "\x00",
     "heldout_static_007", "heldout_dynamic_000", "heldout_static_999", "heldout_nope_001", "heldout_static_7",
     "heldout_static_007.txt", "heldout_static/heldout_static_007", "../maps/simple"])))
@example("a" * 5000)  # found: a name longer than the OS allows raised OSError (File name too long)
def test_layout_names_resolve_or_raise_layout_error(name):
    try:
        layout = resolve_layout(name)
    except LayoutError as e:
        assert one_line(str(e)), repr(str(e)[:200])
    else:
        check_layout(layout, (20, 20))


# ====================================================================== key=value command lines
ALGORITHMS = available()
CONFIG_CLASSES = {name: type(get_algorithm(name).default_config()) for name in ALGORITHMS}
FIELD_NAMES = sorted({f.name for cls in CONFIG_CLASSES.values() for f in dataclasses.fields(cls)})
NUMBERS = ["0", "1", "-1", "4", "64", "0.5", "1e-3", "1e3", "1_000", " 7 ", "+3", "-0", "0x10", "1.", ".5", "5e-1",
           "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e400", "-1e400", "1e309", "9" * 30, "9" * 400,
           "9" * 5000, "12345678901234567891", "2**31", "1/2", "١٢"]
WORDS = ["", " ", "true", "False", "yes", "off", "none", "null", "None", "csv", "tensorboard", "huber", "mse", "route",
         "free", "progress", "thesis", "joint", "local", "all", "table", "last", "simple", "dynamic", "lidar",
         "[]", "[", "]", "[]]", "[[1]]", "[1,2]", "(1,2)", "[1,,2]", "[a,b]", "[lidar,gps]", "[lidar,nope]", "(", ")",
         "[1,[2,3]]", "[,]", "[256,256]", "a=b", "==", "\x00", "\n", "é", "🐕", "\u2028", "'", '"', "\\", "%s", "{}"]


@st.composite
def override_values(draw) -> str:
    return draw(st.one_of(
        st.sampled_from(NUMBERS), st.sampled_from(WORDS),
        st.integers(-(10**25), 10**25).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.tuples(st.sampled_from(["[{}]", "({})", "{}", "[{}", "{}]"]),
                  st.lists(st.one_of(st.sampled_from(NUMBERS + WORDS), st.integers(-5, 300).map(str)), max_size=4)).map(
            lambda form_items: form_items[0].format(",".join(form_items[1]))),
        st.text(max_size=20),
    ))


@st.composite
def override_keys(draw) -> str:
    key = draw(st.one_of(st.sampled_from(FIELD_NAMES), st.sampled_from(FIELD_NAMES), st.sampled_from(FIELD_NAMES),
                         st.sampled_from(["", "-", "--", "seeds", "Seed", "hidden_", "lr ", " lr", "algo", "_"]),
                         st.text(max_size=12)))
    style = draw(st.sampled_from(["plain", "plain", "dashes", "double_dash"]))
    if style == "dashes":
        key = key.replace("_", "-")
    elif style == "double_dash":
        key = "--" + key
    return key


FIELDS = {f.name: (f, typing.get_type_hints(cls)[f.name]) for cls in CONFIG_CLASSES.values()
          for f in dataclasses.fields(cls)}


@st.composite
def typed_values(draw, key: str) -> str:
    """A value of the field's own type (often one it accepts), so the happy path is fuzzed too."""
    f, tp = FIELDS[key]
    if f.metadata.get("choices"):
        return draw(st.sampled_from([str(c) for c in f.metadata["choices"]]))
    if tp is bool:
        return draw(st.sampled_from(["true", "false", "1", "0", "yes", "no", "on", "off", "True", "FALSE"]))
    if tp is int:
        return draw(st.one_of(st.integers(-3, 10**6).map(str), st.sampled_from(["1e3", "1_000", "2.0", " 5 "])))
    if tp is float:
        return draw(st.one_of(st.floats(-10, 10).map(repr), st.sampled_from(["inf", "-inf", "1e-3", "0", "1"])))
    if typing.get_origin(tp) is tuple and typing.get_args(tp)[0] is int:
        items = draw(st.lists(st.integers(-2, 300), max_size=3))
        return draw(st.sampled_from(["[{}]", "({})", "{}"])).format(",".join(map(str, items)))
    if typing.get_origin(tp) is tuple:
        keys = draw(st.lists(st.sampled_from([*DEFAULT_OBSERVATION_KEYS, "nope"]), max_size=6))
        return "[" + ",".join(keys) + "]"
    return draw(st.one_of(st.sampled_from(WORDS), st.text(max_size=10)))


@st.composite
def command_lines(draw) -> list[str]:
    argv = []
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.integers(0, 19))
        if kind == 0:  # not key=value at all
            argv.append(draw(st.sampled_from(["", "=", "=1", "seed", "--seed", "-x", "==1", "seed:1", "seed = 1"])))
        elif kind <= 14:
            key = draw(st.sampled_from(sorted(FIELDS)))
            argv.append(f"{key}={draw(typed_values(key))}")
        else:
            argv.append(f"{draw(override_keys())}={draw(override_values())}")
    return argv


def check_config(cfg, cls) -> None:
    """A config apply_overrides returns: its class, every value of its field's type, and it validates again."""
    assert type(cfg) is cls
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        value, tp = getattr(cfg, f.name), hints[f.name]
        origin = typing.get_origin(tp)
        if origin is tuple:
            inner = typing.get_args(tp)[0]
            assert isinstance(value, tuple) and all(type(v) is inner for v in value), (f.name, value)
        else:
            assert type(value) is tp or (tp is float and type(value) is int), (f.name, value)
        if tp is float:
            assert not math.isnan(value), (f.name, value)
    dataclasses.replace(cfg)  # validates again (choices, minimum, the config's own checks)
    assert apply_overrides(cfg, {}) == cfg


@fuzz(400)
@given(st.sampled_from(ALGORITHMS), command_lines())
@example("ppo", ["seed=inf"])  # found: OverflowError (int of an infinite float)
@example("q", ["num_envs=1e400"])
@example("dqn", ["total_frames=" + "9" * 5000])  # found: OverflowError (more digits than int() takes)
@example("q", ["seed=12345678901234567891"])  # found: read through a float, silently 12345678901234567168
@example("ppo", ["lr=nan"])  # found: NaN accepted for a float (passes every minimum check)
@example("dqn", ["hidden=[inf]"])
def test_command_lines_give_a_config_or_config_error(algorithm, argv):
    defaults = get_algorithm(algorithm).default_config()
    try:
        cfg = apply_overrides(defaults, argv)
    except ConfigError as e:
        assert one_line(str(e)), repr(str(e))
        event("ConfigError")
        return
    event("config")
    check_config(cfg, type(defaults))
    seed = parse_overrides(argv).get("seed", "").strip()
    if re.fullmatch(r"[+-]?[0-9][0-9_]*", seed):  # an integer is read exactly, however long
        assert cfg.seed == int(seed.replace("_", ""))


# ---------------------------------------------------------------------- end to end: guidedog train ALGO ...
E2E_FIXED = ["total_frames=64", "num_envs=4", "time_limit=8", "eval_episodes=1", "progress=false", "media=false"]
E2E_SMALL_BATCHES = {"ppo": ["frames_per_batch=64", "minibatch_size=32"],
                     "dqn": ["frames_per_batch=64", "learning_starts=64", "batch_size=16", "replay_size=256"],
                     "q": ["replay_size=256", "batch_size=16"], "hybrid_q": ["replay_size=256", "batch_size=16"]}
E2E_KEYS = sorted(set(FIELDS) - {"num_workers", "logger", "run_dir", "total_frames", "num_envs", "time_limit",
                                 "eval_episodes", "progress", "media", "frames_per_batch", "replay_size"})
E2E_JUNK = ["", "x", "nan", "1e400", "[1]", "[", "none", "🐕", "-1", "0", "1.5", "9" * 30, "a\nb", "[lidar,nope]"]


@st.composite
def e2e_values(draw, key: str) -> str:
    """Small values (the run stays tiny), often of the field's type, sometimes junk."""
    f, tp = FIELDS[key]
    if draw(st.integers(0, 7)) == 0:
        return draw(st.sampled_from(E2E_JUNK))
    if key == "algorithm":
        return draw(st.sampled_from([*ALGORITHMS, "nope"]))
    if key in ("resume", "layout"):
        return draw(st.sampled_from(["simple", "dynamic", "x", "/nonexistent", "", "simple.txt"]))
    if f.metadata.get("choices") or tp is bool or tp is str:
        return draw(typed_values(key))
    if tp is int:
        return str(draw(st.sampled_from([0, 1, 2, 3, 4, 8, -1])))
    if tp is float:
        return draw(st.sampled_from(["0", "0.05", "0.5", "1", "2", "1e-3", "-1"]))
    if typing.get_args(tp)[0] is int:
        return "[" + ",".join(str(draw(st.integers(1, 8))) for _ in range(draw(st.integers(0, 2)))) + "]"
    return draw(typed_values(key))


@st.composite
def e2e_command_lines(draw) -> tuple[str, list[str]]:
    algorithm = draw(st.sampled_from(ALGORITHMS))
    argv = []
    for _ in range(draw(st.integers(1, 3))):
        if draw(st.integers(0, 19)) == 0:
            argv.append(draw(st.sampled_from(["seed", "=1", "seeds=1", "--seed=1", "-x", "--help"])))
        else:
            key = draw(st.sampled_from(E2E_KEYS))
            argv.append(f"{key}={draw(e2e_values(key))}")
    return algorithm, argv


def known_bug(algorithm: str, argv: list[str]) -> str | None:
    """Inputs that still crash in a layer these fuzz tests do not own (pinned below as xfail cases)."""
    try:
        cfg = apply_overrides(get_algorithm(algorithm).default_config(), argv + E2E_FIXED)
    except ConfigError:
        return None
    if getattr(cfg, "eps_init", 1.0) < getattr(cfg, "eps_end", 0.0):
        return "eps_init < eps_end"
    if "\n" in cfg.resume or "\r" in cfg.resume:
        return "resume with a line break"
    return None


def run_cli(algorithm: str, argv: list[str], run_dir: Path):
    """``guidedog train``: None when the run finished, else the SystemExit code."""
    try:
        main(["train", algorithm, *argv, *E2E_SMALL_BATCHES[algorithm], *E2E_FIXED, f"run_dir={run_dir}"])
    except SystemExit as e:
        return e.code
    return None


@fuzz(12, deadline=None)
@given(e2e_command_lines())
@example(("q", ["seed=inf"]))  # found: OverflowError traceback (now a ConfigError, exit 1)
@example(("dqn", ["hidden=[4]", "lr=0.5", "double_dqn=off"]))
def test_command_lines_train_or_exit_with_one_line_error(tmp_path_factory, case):
    algorithm, argv = case
    assume(known_bug(algorithm, argv) is None)
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    code = run_cli(algorithm, argv, run_dir)
    if code is None:
        assert (run_dir / "summary.json").is_file() and (run_dir / "checkpoints" / "last.pt").is_file()
        event("trained")
    elif code == 0:
        assert any(a in ("-h", "--help", "help") for a in argv)
        event("help")
    else:
        assert isinstance(code, str) and code.startswith("error: ") and one_line(code), repr(code)
        event("error: ...")


FOUND_BUGS = [  # found by the fuzzing outside layout/config/checkpoint, since fixed: each must stay a one-line error
    ("q", ["eps_init=0"], "algorithms/q.py: eps_init < eps_end, torchrl RuntimeError 'eps should decrease'"),
    ("dqn", ["eps_end=2"], "algorithms/dqn.py: eps_init < eps_end, torchrl RuntimeError"),
    ("hybrid_q", ["eps_init=0"], "algorithms/hybrid_q.py: eps_init < eps_end, torchrl RuntimeError"),
    ("dqn", ["hidden=[8,-1]"], "algorithms/dqn.py: a negative hidden size, torch RuntimeError"),
    ("ppo", ["shared=[-1]"], "algorithms/ppo.py: a negative layer size, torch RuntimeError"),
    ("dqn", ["lr=1e300"], "algorithms/dqn.py: lr beyond float32, Adam RuntimeError 'cannot be converted'"),
    # these two crashed (NaN policy, Categorical RuntimeError) until non-finite losses skipped the update (fa2eb4e)
    ("ppo", ["gamma=inf"], "algorithms/ppo.py: non-finite gamma, NaN policy, Categorical RuntimeError"),
    ("ppo", ["gae_lambda=-inf"], "algorithms/ppo.py: non-finite gae_lambda, NaN policy, RuntimeError"),
    ("q", ["resume=a\nb"], "training/run.py, run_folder.py: the message embeds the raw value: two lines"),
    ("q", ["algorithm=dqn"], "training/run.py: trained q but recorded dqn as the run's algorithm"),
    ("q", ["seed=" + "9" * 40], "config.py: a seed beyond 64 bits overflowed inside numpy"),
]


@pytest.mark.parametrize("algorithm, argv, reason", FOUND_BUGS, ids=[" ".join(c[1]) for c in FOUND_BUGS])
def test_bugs_the_fuzzing_found_stay_fixed(tmp_path, algorithm, argv, reason):
    code = run_cli(algorithm, argv, tmp_path / "run")
    assert code is None or (isinstance(code, str) and code.startswith("error: ") and one_line(code)), (reason, code)


# ====================================================================== checkpoints
TINY = dict(total_frames=64, num_envs=4, time_limit=8, eval_episodes=1, progress=False, media=False)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Real checkpoints of tiny q and dqn runs, and the modules of each algorithm to load them into."""
    root = tmp_path_factory.mktemp("checkpoints")
    train("q", run_dir=str(root / "q"), **TINY)
    train("dqn", run_dir=str(root / "dqn"), frames_per_batch=64, learning_starts=64, batch_size=16, replay_size=256,
          **TINY)
    runs = {name: load_run(root / name) for name in ("q", "dqn")}
    for run in runs.values():
        run.env.close()
    path = root / "q" / "checkpoints" / "last.pt"
    return {"path": path, "bytes": path.read_bytes(), "original": torch.load(path, map_location="cpu",
                                                                            weights_only=False),
            "modules": {name: run.parts.modules for name, run in runs.items()}, "root": root}


def same(a, b) -> bool:
    """Deep equality of loaded checkpoint states (tensors, arrays, tensordicts, containers; NaN equals NaN)."""
    if torch.is_tensor(a) or torch.is_tensor(b):
        if not (torch.is_tensor(a) and torch.is_tensor(b) and a.dtype == b.dtype and a.shape == b.shape):
            return False
        return torch.equal(a, b) or (a.is_floating_point() and torch.allclose(a, b, rtol=0, atol=0, equal_nan=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype):
            return False
        return np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    if hasattr(a, "keys") and hasattr(b, "keys"):
        ka, kb = set(a.keys()), set(b.keys())
        return ka == kb and all(same(a[k], b[k]) for k in ka)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if type(a).__eq__ is object.__eq__:  # compared by identity (a generator, ...): compare what it holds
        return pickle.dumps(a) == pickle.dumps(b)
    return bool(a == b)


def load_q(path: Path, checkpoints) -> dict:
    return load_checkpoint(path, modules=checkpoints["modules"]["q"], expect={"algorithm": "q"})


def assert_checkpoint_error(path: Path, checkpoints) -> None:
    with pytest.raises(CheckpointError) as info:
        load_q(path, checkpoints)
    assert one_line(str(info.value)), repr(str(info.value))


def test_the_real_checkpoint_loads(checkpoints):
    assert same(load_q(checkpoints["path"], checkpoints), checkpoints["original"])


def saved(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


@st.composite
def loadable_junk(draw) -> bytes:
    """A readable torch.save archive whose content is not a (whole) guidedog checkpoint."""
    good = {"format": FORMAT, "meta": {"algorithm": "q", "layout": "simple"}, "counters": {"frames": 64, "episodes": 8},
            "modules": {"qtable": {"table": torch.zeros(2)}, "explore": {}}, "optimizers": {}, "updater": {},
            "hooks": {}, "rng": {}}
    junk = st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=5), st.lists(st.integers(), max_size=3),
                     st.just(torch.tensor([float("nan")])), st.just({"table": "x"}), st.just({}), st.just(-1))
    state = draw(st.one_of(junk, st.just(good)))
    if state is good:
        state = {k: dict(v) if isinstance(v, dict) else v for k, v in good.items()}
        for _ in range(draw(st.integers(1, 3))):
            where = draw(st.sampled_from(["top", "meta", "counters", "modules", "qtable", "optimizers"]))
            key = draw(st.sampled_from(sorted(good) + ["frames", "episodes", "algorithm", "qtable", "table", "x"]))
            target = state if where == "top" else state.get(where)
            if where == "qtable":
                target = state.get("modules", {}).get("qtable") if isinstance(state.get("modules"), dict) else None
            if not isinstance(target, dict):
                continue
            if draw(st.booleans()):
                target.pop(key, None)
            else:
                target[key] = draw(junk)
    return saved(state)


@fuzz(60)
@given(st.one_of(st.binary(max_size=4096), st.binary(max_size=512).map(lambda b: b"PK\x03\x04" + b),
                 st.binary(max_size=512).map(lambda b: b"\x80\x02" + b), loadable_junk()))
@example(b"")
@example(b"PK\x05\x06" + b"\x00" * 18)  # an empty zip archive
@example(pickle.dumps({"format": FORMAT}))  # a pickle, not a torch archive
@example(saved({"format": FORMAT}))  # found: KeyError 'meta'
@example(saved({"format": FORMAT, "meta": []}))  # found: AttributeError ('list' object has no attribute 'get')
@example(saved({"format": FORMAT, "meta": {"algorithm": "q"}}))  # found: KeyError 'modules'
@example(saved({"format": FORMAT, "meta": {"algorithm": "q"}, "modules": {"qtable": "x", "explore": {}},
                "optimizers": {}}))  # found: TypeError (Expected state_dict to be dict-like)
def test_random_bytes_are_a_checkpoint_error(tmp_path_factory, checkpoints, data):
    path = tmp_path_factory.mktemp("random") / "last.pt"
    path.write_bytes(data)
    assert_checkpoint_error(path, checkpoints)


@fuzz(60)
@given(st.data())
def test_truncated_checkpoints_are_a_checkpoint_error(tmp_path_factory, checkpoints, data):
    original = checkpoints["bytes"]
    cut = data.draw(st.one_of(st.integers(0, len(original) - 1), st.integers(len(original) - 200, len(original) - 1),
                              st.integers(0, 200)))
    path = tmp_path_factory.mktemp("truncated") / "last.pt"
    path.write_bytes(original[:cut])
    assert_checkpoint_error(path, checkpoints)


@fuzz(80)
@given(st.data())
def test_bit_flipped_checkpoints_are_a_checkpoint_error_or_unchanged(tmp_path_factory, checkpoints, data):
    """A flipped bit is found (CRC, zip structure, pickle) or lay where nothing reads it (zip padding, a header's
    time stamp): the file then loads exactly as the original. Never a wrong number, never another exception."""
    damaged = bytearray(checkpoints["bytes"])
    n = len(damaged)
    region = data.draw(st.sampled_from(["anywhere", "head", "tail"]))
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw({"anywhere": st.integers(0, n - 1), "head": st.integers(0, 4095),
                       "tail": st.integers(n - 4096, n - 1)}[region])
        damaged[i] ^= 1 << data.draw(st.integers(0, 7))
    path = tmp_path_factory.mktemp("flipped") / "last.pt"
    path.write_bytes(bytes(damaged))
    try:
        state = load_q(path, checkpoints)
    except CheckpointError as e:
        assert one_line(str(e)), repr(str(e))
        event("CheckpointError")
    else:
        assert same(state, checkpoints["original"])
        event("harmless flip, loaded unchanged")


def test_a_flipped_bit_in_a_tensor_is_found(tmp_path, checkpoints):
    """Found: torch.load reads no CRC, so a flipped bit in the Q-table loaded silently as a wrong value."""
    data = bytearray(checkpoints["bytes"])
    with zipfile.ZipFile(checkpoints["path"]) as archive:
        info = next(i for i in archive.infolist() if "/data/" in i.filename and i.file_size > 64)
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26: info.header_offset + 30])
    data[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0x40
    (tmp_path / "last.pt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="fails its CRC check"):
        load_q(tmp_path / "last.pt", checkpoints)


def test_a_checkpoint_that_does_not_fit_is_a_one_line_error(tmp_path, checkpoints):
    """Found: torch's load_state_dict message spans lines ('Error(s) in loading state_dict ...:\n\tsize mismatch')."""
    state = dict(checkpoints["original"], modules=dict(checkpoints["original"]["modules"]))
    state["modules"]["qtable"] = {"table": torch.zeros(3, 4)}
    (tmp_path / "last.pt").write_bytes(saved(state))
    with pytest.raises(CheckpointError, match="does not fit this model") as info:
        load_q(tmp_path / "last.pt", checkpoints)
    assert one_line(str(info.value)), repr(str(info.value))


def test_other_algorithms_checkpoints_are_a_checkpoint_error(checkpoints):
    root, modules = checkpoints["root"], checkpoints["modules"]
    for ours, theirs in (("q", "dqn"), ("dqn", "q")):
        for name in ("last", "best"):
            path = root / theirs / "checkpoints" / f"{name}.pt"
            with pytest.raises(CheckpointError, match=f"algorithm='{theirs}', not '{ours}'"):
                load_checkpoint(path, modules=modules[ours], expect={"algorithm": ours})
            with pytest.raises(CheckpointError, match="lacks modules|does not fit") as info:
                load_checkpoint(path, modules=modules[ours])  # no expect: the modules do not fit either
            assert one_line(str(info.value))
    with pytest.raises(SystemExit, match="^error: checkpoint .*algorithm='q', not 'dqn'"), one_line_errors():
        load_checkpoint(root / "q", expect={"algorithm": "dqn"})
