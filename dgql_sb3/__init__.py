"""dgql_sb3: Stable-Baselines3 pieces for Demonstration-Guided Q-Learning.

The curriculum callback (:class:`CurriculumCallback`) steps the stage of envs made with
``demos=...`` (see :mod:`dgql_envs.wrappers`); :class:`QErrorCallback` measures value propagation
on the gridworlds against their exact Q*.
"""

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

__all__ = [
    "CurriculumCallback",
    "CurriculumRecord",
    "QErrorCallback",
    "SuccessEvalCallback",
    "evaluate_success",
    "make_eval_env_like",
    "q_error",
    "q_values",
]
