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
