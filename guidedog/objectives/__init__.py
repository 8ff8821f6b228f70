"""Losses TorchRL lacks: tabular Q-learning and hybrid Q-learning (DQN and PPO use TorchRL's DQNLoss /
ClipPPOLoss directly)."""

from guidedog.objectives.hybrid_q import HybridQLoss
from guidedog.objectives.tabular_q import DUPLICATES, TabularQLoss, table_step

__all__ = ["DUPLICATES", "HybridQLoss", "TabularQLoss", "table_step"]
