"""TensorDict modules: the Q-table, the thesis's Q-network and actor-critic, and the hybrid Q-table + residual,
ready for TorchRL losses."""

from guidedog.modules.hybrid_q import BoundedResidual, HybridQ, SelectFeatures, distance_prior, make_residual
from guidedog.modules.networks import (
    AC_ACTOR_HIDDEN,
    AC_CRITIC_HIDDEN,
    AC_SHARED,
    DQN_HIDDEN,
    count_parameters,
    make_actor_critic,
    make_q_network,
)
from guidedog.modules.qtable import QTable

__all__ = ["AC_ACTOR_HIDDEN", "AC_CRITIC_HIDDEN", "AC_SHARED", "DQN_HIDDEN", "BoundedResidual", "HybridQ", "QTable",
           "SelectFeatures", "count_parameters", "distance_prior", "make_actor_critic", "make_q_network",
           "make_residual"]
