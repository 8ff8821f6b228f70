"""Import a recipe or benchmark script as a module (they are files, not a package), for the tests that call
their functions: ``load_recipe("ppo_dynamic")``, ``load_benchmark("pedestrians")``."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(path: Path):
    """The module that running ``path`` would define, without running its ``__main__`` block."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_recipe(name: str):
    return load_script(ROOT / "recipes" / f"{name}.py")


def load_benchmark(name: str):
    return load_script(ROOT / "benchmarks" / f"{name}.py")
