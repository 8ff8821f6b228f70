"""Collector and replay-buffer factories: TorchRL's classes with the defaults this project relies on.

Everything returned is a plain TorchRL object (``Collector``, ``MultiSyncCollector``, ``TensorDictReplayBuffer``),
so it composes with the rest of TorchRL.
"""

import warnings

# TorchRL 0.15 announces, at import, deprecations inside its own collectors: noise to our users. Its import
# also puts a 'once' filter for its own DeprecationWarnings at the front of the list, ahead of any filter we set
# before it, so import it here under our filter and keep the filters it added.
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=r"Creating \w*WeightUpdater", category=DeprecationWarning)
    _before = list(warnings.filters)
    import torchrl.collectors  # noqa: F401

    _added = [f for f in warnings.filters if f not in _before]
warnings.filters[:0] = _added
getattr(warnings, "_filters_mutated", lambda: None)()  # drop cached decisions made under the old list
del _before, _added

from guidedog.collectors.factories import make_collector, make_replay_buffer  # noqa: E402

__all__ = ["make_collector", "make_replay_buffer"]
