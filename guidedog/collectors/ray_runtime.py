"""Starting (or joining) Ray for ``collector=ray`` and the study's ``backend=ray``, imported only by them.

Why not just ``ray.init(num_cpus=...)``: on a machine where ``ray start`` is already running (a one-node cluster,
or a cluster node), Ray refuses ``num_cpus`` for a cluster it joins; a Ray started here joins that cluster. Ray's
usage statistics (sent to Ray's servers by default) are off unless ``RAY_USAGE_STATS_ENABLED=1`` is set.
"""

from __future__ import annotations

import os
import warnings

from guidedog.errors import require_ray

QUIET = {"include_dashboard": False, "log_to_driver": False, "logging_level": "warning"}


def init_ray(feature: str, num_cpus: int | None = None, address: str = "") -> bool:
    """Ray initialised in this process; True if this call did it (False: it already was). ``address``: ''
    starts Ray here with ``num_cpus`` CPUs (or joins ``RAY_ADDRESS``, or the Ray that ``ray start`` runs on this
    machine); else ``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``. ``feature`` names what needs Ray in the
    one-line error when it is not installed."""
    ray = require_ray(feature)
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report to Ray's servers unless asked for
    address = address or os.environ.get("RAY_ADDRESS", "")
    with warnings.catch_warnings():  # Ray's tip about GPU env vars in a future version: noise on CPU runs
        warnings.filterwarnings("ignore", message="Tip: In future versions of Ray", category=FutureWarning)
        if address:
            ray.init(address=address, **QUIET)
            return True
        try:
            ray.init(num_cpus=num_cpus, **QUIET)
        except ValueError as e:  # a Ray started by `ray start` runs here: join it as it is
            if "existing cluster" not in str(e):
                raise
            ray.init(**QUIET)
    return True


__all__ = ["init_ray"]
