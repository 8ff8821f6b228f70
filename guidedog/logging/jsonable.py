"""One JSON sanitiser for everything a run or a study writes (summary.json, statistics.json, loggers' configs).

Why: ``json.dumps`` writes NaN and infinities as the non-standard tokens ``NaN`` / ``Infinity`` (which strict
parsers, JavaScript and ``jq`` reject), and refuses numpy scalars, arrays, paths and dataclasses. Metrics are
full of those (a success rate before any episode ended is NaN; statistics come back as ``np.float64``).
:func:`to_jsonable` turns such a value into plain JSON types so that ``json.dumps(..., allow_nan=False)``
always works and every reader sees the same thing: an undefined number is ``null``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

__all__ = ["to_jsonable"]


def to_jsonable(value: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """``value`` as strict JSON types (dict with str keys, list, str, int, float, bool, None), recursively.

    - float NaN / ±inf (Python or numpy) -> ``None``; other floats stay floats;
    - numpy scalars -> Python ``bool`` / ``int`` / ``float``; numpy arrays and tensors (anything with
      ``tolist()``) -> nested lists;
    - tuples, lists, sets -> lists (sets sorted when their items sort, so the output is reproducible);
    - mappings -> dicts with ``str(key)`` keys; dataclass instances -> their fields as a dict;
    - ``os.PathLike`` -> ``str``; enums -> their value.

    Anything else goes to ``default`` (``str`` turns it into its text); without ``default`` it is a
    ``TypeError`` naming the type, as ``json.dumps`` would raise, so the output is always valid JSON.
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value, default)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.generic):  # numpy scalars: .item() gives the Python bool / int / float / str
        return to_jsonable(value.item(), default)
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v, default) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable({f.name: getattr(value, f.name) for f in dataclasses.fields(value)}, default)
    if isinstance(value, list | tuple):
        return [to_jsonable(v, default) for v in value]
    if isinstance(value, set | frozenset):
        try:
            items = sorted(value)
        except TypeError:
            items = list(value)
        return [to_jsonable(v, default) for v in items]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    tolist = getattr(value, "tolist", None)  # numpy arrays, torch tensors: nested lists of Python numbers
    if callable(tolist):
        return to_jsonable(tolist(), default)
    if default is not None:
        return to_jsonable(default(value))
    raise TypeError(f"to_jsonable: a value of type {type(value).__name__!r} has no JSON form (pass default=str to "
                    "keep its text)")
