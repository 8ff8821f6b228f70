"""TensorDict modules: the Q-table, the thesis's Q-network and actor-critic, its recurrent (LSTM) variant, and the
hybrid Q-table + residual, ready for TorchRL losses."""

from guidedog.modules.hybrid_q import BoundedResidual, HybridQ, SelectFeatures, distance_prior, make_residual
from guidedog.modules.networks import (
    AC_ACTOR_HIDDEN,
    AC_CRITIC_HIDDEN,
    AC_SHARED,
    DQN_HIDDEN,
    count_parameters,
    make_actor_critic,
    make_q_network,
    trunk_and_heads,
)
from guidedog.modules.qtable import QTable, QTableAverage
from guidedog.modules.recurrent import (
    LSTM_HIDDEN,
    RECURRENT_KEYS,
    lstm_of,
    make_recurrent_actor_critic,
    recurrent_transforms,
)

__all__ = ["AC_ACTOR_HIDDEN", "AC_CRITIC_HIDDEN", "AC_SHARED", "DQN_HIDDEN", "LSTM_HIDDEN", "RECURRENT_KEYS",
           "BoundedResidual", "HybridQ", "QTable", "QTableAverage", "SelectFeatures", "count_parameters",
           "distance_prior", "lstm_of", "make_actor_critic", "make_q_network", "make_recurrent_actor_critic",
           "make_residual", "recurrent_transforms", "trunk_and_heads"]
