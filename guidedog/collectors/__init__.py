"""Collector and replay-buffer factories: TorchRL's classes with the defaults this project relies on.

Everything returned is a plain TorchRL object (``Collector``, ``MultiSyncCollector``, ``TensorDictReplayBuffer``),
so it composes with the rest of TorchRL.
"""

from guidedog.collectors.factories import make_collector, make_replay_buffer

__all__ = ["make_collector", "make_replay_buffer"]
