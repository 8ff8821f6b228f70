"""Errors caused by user input end a command with one line, ``error: ...``, and a non-zero exit.

Every such error in guidedog is a ``ValueError`` (``ConfigError``, ``LayoutError``, ``CheckpointError``,
``RunFolderError``, ``RecordsError``, an unknown algorithm, a bad value an algorithm rejects). Set
``GUIDEDOG_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import os
from contextlib import contextmanager


@contextmanager
def one_line_errors():
    try:
        yield
    except ValueError as e:
        if os.environ.get("GUIDEDOG_DEBUG"):
            raise
        message = e.args[0] if isinstance(e, KeyError) and e.args else e
        one_line = " ".join(str(message).split())  # a value with a line break in it stays on one line
        raise SystemExit(f"error: {one_line}") from None


class MissingDependency(ValueError):
    """An optional package that a chosen feature needs is not installed (the message names the extra)."""


def require_ray(feature: str):
    """The ``ray`` module for ``feature`` (e.g. ``"collector=ray"``), imported only now; a one-line
    :class:`MissingDependency` naming the extra if it is missing, or if a local file named ``ray.py`` shadows
    the package (TorchRL issue #2524)."""
    try:
        import ray
    except ImportError:
        raise MissingDependency(f"{feature} needs Ray, which is not installed: pip install -e .[ray]") from None
    if not (hasattr(ray, "init") and hasattr(ray, "remote")):
        where = getattr(ray, "__file__", None) or "a module on the path"
        raise MissingDependency(f"{feature}: {where} shadows the ray package; rename that file (or install Ray: "
                                "pip install -e .[ray])")
    return ray
