"""Fuzzed inputs (issue 17, item 4): text maps, ``key=value`` command lines and checkpoint files.

Whatever the input, a layout loads or raises ``LayoutError``, a command line gives a config (or a run) or a
``ConfigError`` / one-line ``error: ...``, and a damaged checkpoint raises ``CheckpointError``: never another
exception, never a hang. Example counts are bounded and the examples derandomised, so the file is a quick, stable
part of the suite; ``GUIDEDOG_FUZZ_SCALE=20 GUIDEDOG_FUZZ_RANDOM=1`` runs twenty times as many fresh examples.
Every bug the fuzzing found is kept as an ``@example``.
"""

from __future__ import annotations

import math
import os
from datetime import timedelta
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from guidedog.envs.layout import Layout, LayoutError, builtin_names, resolve_layout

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


def load_or_layout_error(text: str, shape=None) -> Layout | None:
    kwargs = {} if shape is None else {"shape": shape}
    try:
        layout = Layout.from_text(text, **kwargs)
    except LayoutError as e:
        assert one_line(str(e)), repr(str(e))
        event("LayoutError")
        return None
    check_layout(layout, shape or (20, 20))
    event("loaded")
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


@fuzz(5, deadline=10.0)
@given(st.integers(1, 5).map(lambda n: ".".join(["S", "G"]) * (10 ** n)))
def test_huge_text_is_rejected_quickly(text):
    load_or_layout_error(text)
    load_or_layout_error((("#" * 20 + "\n") * 20 + "pedestrian 1: 1,1 1,2\n") * 2000)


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
    ["", ".", "..", "/", "simple ", " simple", "SIMPLE", "simple.txt", "/dev/null", "/proc/self/mem", "~", "\x00"])))
@example("a" * 5000)  # found: a name longer than the OS allows raised OSError (File name too long)
def test_layout_names_resolve_or_raise_layout_error(name):
    try:
        layout = resolve_layout(name)
    except LayoutError as e:
        assert one_line(str(e)), repr(str(e)[:200])
    else:
        check_layout(layout, (20, 20))
