"""The Q-table as an SB3 policy, so that ``predict``, ``save``/``load`` and ``QErrorCallback`` work unchanged."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from torch import nn


class QTable(nn.Module):
    """``Q[s, a]`` for every state and action, held in a float64 buffer (saved in the state dict).

    Calling it on a batch of state indices returns their rows, like a Q-network on observations.

    Args:
        n_states: number of states (the ``Discrete`` observation space's ``n``).
        n_actions: number of actions.
        initial_value: every entry's value before learning (0 is standard; above the largest
            return it is "optimism in the face of uncertainty").
    """

    table: th.Tensor

    def __init__(self, n_states: int, n_actions: int, initial_value: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("table", th.full((n_states, n_actions), float(initial_value), dtype=th.float64))

    def forward(self, states: th.Tensor) -> th.Tensor:
        return self.table[states.long().reshape(-1)]


class TabularPolicy(BasePolicy):
    """Greedy policy of a :class:`QTable`; ties go to the lowest action index (deterministic).

    Exploration (epsilon-greedy with random tie-breaking) is the algorithm's, as in SB3's DQN.

    Args:
        observation_space: a ``Discrete`` space.
        action_space: a ``Discrete`` space.
        initial_value: see :class:`QTable`.
    """

    def __init__(
        self, observation_space: spaces.Space[Any], action_space: spaces.Space[Any], initial_value: float = 0.0
    ) -> None:
        if not isinstance(observation_space, spaces.Discrete) or not isinstance(action_space, spaces.Discrete):
            raise TypeError(
                "tabular Q-learning needs Discrete observations and actions (gridworlds, FrozenLake, "
                f"CliffWalking), got {observation_space} and {action_space}"
            )
        super().__init__(observation_space, action_space)
        self.initial_value = float(initial_value)
        self.q_net = QTable(int(observation_space.n), int(action_space.n), initial_value)

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:  # type: ignore[override]
        return self.q_net(observation).argmax(dim=1)

    def forward(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self._predict(observation, deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "initial_value": self.initial_value,
        }
