"""CQL-style baselines: the conservative penalty on DQN (Discrete) and QT-Opt (Box)."""

from dgql_sb3.cql.cql import CQLDQN, CQLQTOpt

__all__ = ["CQLDQN", "CQLQTOpt"]
