"""Behaviour cloning on demonstrations, usable for evaluation and as a guide policy."""

from dgql_sb3.bc.bc import BC, with_expert_labels
from dgql_sb3.bc.policies import BCPolicy, CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["BC", "BCPolicy", "CnnPolicy", "MlpPolicy", "MultiInputPolicy", "with_expert_labels"]
