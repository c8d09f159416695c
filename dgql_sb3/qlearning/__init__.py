"""Tabular Q-learning (Watkins and Dayan 1992): the paper's "standard Q-learning" on Discrete-observation envs."""

from dgql_sb3.qlearning.policies import QTable, TabularPolicy
from dgql_sb3.qlearning.qlearning import QLearning

__all__ = ["QLearning", "QTable", "TabularPolicy"]
