"""QT-Opt (Kalashnikov et al. 2018): continuous-action Q-learning with a CEM argmax."""

from dgql_sb3.qtopt.policies import CnnPolicy, ContinuousQNetwork, MlpPolicy, MultiInputPolicy, QTOptPolicy
from dgql_sb3.qtopt.qtopt import QTOpt

__all__ = ["CnnPolicy", "ContinuousQNetwork", "MlpPolicy", "MultiInputPolicy", "QTOpt", "QTOptPolicy"]
