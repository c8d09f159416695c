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
