"""dgql_sb3: Stable-Baselines3 pieces for Demonstration-Guided Q-Learning.

- :class:`CurriculumCallback` steps the stage of envs made with ``demos=...`` (see
  :mod:`dgql_envs.wrappers`) or with a guide policy (:mod:`dgql_envs.guide`);
  :class:`QErrorCallback` measures value propagation on the gridworlds against their exact Q*.
- Algorithms, one folder each in SB3's shape: :class:`QTOpt` (CEM Q-learning for ``Box`` actions,
  the paper's Q-learning for BinGrasp), :class:`BC`, :class:`CQLDQN` / :class:`CQLQTOpt`,
  :class:`AWAC`, and tabular :class:`QLearning` (the paper's "standard Q-learning" on the
  gridworlds). ``python -m dgql_sb3.zoo train ...`` adds them to rl_zoo3.
- :mod:`dgql_sb3.buffers`: demonstrations into replay buffers.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names below are imported on first use (PEP 562): ``import dgql_sb3`` stays cheap
    from dgql_sb3.awac import AWAC
    from dgql_sb3.bc import BC
    from dgql_sb3.buffers import DemoMixReplayBuffer, add_demos_to_buffer, demo_transitions
    from dgql_sb3.callbacks import (
        CurriculumCallback,
        CurriculumRecord,
        QErrorCallback,
        SuccessEvalCallback,
        evaluate_success,
        make_eval_env_like,
        q_error,
        q_values,
    )
    from dgql_sb3.cql import CQLDQN, CQLQTOpt
    from dgql_sb3.qlearning import QLearning
    from dgql_sb3.qtopt import QTOpt

#: Where each public name lives. ``import dgql_sb3`` imports none of them (no torch, no SB3), so a
#: process that needs one submodule (a worker of :mod:`dgql_sb3.experiments.pool`, the tabular
#: Q-learning loop) does not pay for the rest; ``dgql_sb3.QTOpt`` imports its module when first read.
_WHERE = {
    "AWAC": "awac", "BC": "bc", "DemoMixReplayBuffer": "buffers", "add_demos_to_buffer": "buffers",
    "demo_transitions": "buffers", "CurriculumCallback": "callbacks", "CurriculumRecord": "callbacks",
    "QErrorCallback": "callbacks", "SuccessEvalCallback": "callbacks", "evaluate_success": "callbacks",
    "make_eval_env_like": "callbacks", "q_error": "callbacks", "q_values": "callbacks", "CQLDQN": "cql",
    "CQLQTOpt": "cql", "QLearning": "qlearning", "QTOpt": "qtopt",
}  # fmt: skip


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'dgql_sb3' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"dgql_sb3.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])


__all__ = [
    "AWAC",
    "BC",
    "CQLDQN",
    "CQLQTOpt",
    "CurriculumCallback",
    "CurriculumRecord",
    "DemoMixReplayBuffer",
    "QErrorCallback",
    "QLearning",
    "QTOpt",
    "SuccessEvalCallback",
    "add_demos_to_buffer",
    "demo_transitions",
    "evaluate_success",
    "make_eval_env_like",
    "q_error",
    "q_values",
]
