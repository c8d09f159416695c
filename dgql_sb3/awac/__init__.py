"""AWAC (Nair et al. 2020): advantage-weighted actor-critic, Discrete and Box actions."""

from dgql_sb3.awac.awac import AWAC
from dgql_sb3.awac.policies import (
    AWACActor,
    AWACPolicy,
    CnnPolicy,
    DiscreteQNetwork,
    MlpPolicy,
    MultiInputPolicy,
)

__all__ = [
    "AWAC",
    "AWACActor",
    "AWACPolicy",
    "CnnPolicy",
    "DiscreteQNetwork",
    "MlpPolicy",
    "MultiInputPolicy",
]
