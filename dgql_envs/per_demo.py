"""Per-demo stages (RFCL-style reverse curricula, one per demo): the state and its rules, pure.

The paper's curriculum has one global stage ``L``: every demo is replayed for ``floor(T_i * L / K)``
actions and the stage moves ``L -> L - 1`` when success at ``L`` passes a threshold. Per-demo
stages (Tao et al., "Reverse Forward Curriculum Learning", ICLR 2024, github.com/StoneT2000/rfcl)
give every demo ``i`` a stage ``L_i`` of its own, with the same arithmetic
(:func:`dgql_envs.replay.replay_length`) and the same ``K``:

- **moving back**: after ``successes`` (RFCL's ``m``) consecutive successful training episodes
  that started at exactly ``L_i``, the demo moves ``delta`` stages back
  (:func:`per_demo_step_back`), then on to the first stage whose start differs from the old one
  (with ``K`` = longest demo + 1, a shorter demo has stages that replay the same number of
  actions; repeating a start teaches nothing new). A failure resets the count.
- **sampling**: a reset draws demo ``i`` with probability proportional to its work left,
  ``L_i / (K - 1)`` (RFCL's ``t_i / T_i``); a demo at stage 0 (its true start, nothing left to
  move) gets ``done_weight`` instead, so it is drawn rarely but not never (RFCL: ``1e-6``)
  (:func:`demo_sampling_weights`).

:class:`PerDemoStages` holds the state (stages, success streaks, which demos are solved: ``m``
successes in a row at stage 0) and its JSON-able ``state_dict``. :class:`~dgql_sb3.CurriculumCallback`
(``per_demo=True``) owns one and pushes the stages and weights to the envs
(:meth:`dgql_envs.wrappers.DemoReplayCurriculum.set_demo_stages`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dgql_envs.replay import finite_number, positive_int, replay_length, validate_stage

#: RFCL's weight of a demo at stage 0 is 1e-6; ours is a share of a demo at its top stage (weight 1).
DEFAULT_DONE_WEIGHT = 0.01


def validate_per_demo_settings(successes: int, delta: int, done_weight: float) -> tuple[int, int, float]:
    """Return ``(successes, delta, done_weight)`` checked; raise ``ValueError`` naming the valid range.

    >>> validate_per_demo_settings(3, 1, 0.01)
    (3, 1, 0.01)
    >>> validate_per_demo_settings(3, 1, 0.0)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: per_demo_done_weight must be in (0, 1] ..., got 0.0
    """
    successes = positive_int("per_demo_successes (RFCL's m, consecutive successes to move back)", successes)
    delta = positive_int("per_demo_delta (stages moved back at a time)", delta)
    weight = finite_number("per_demo_done_weight", done_weight, low=0.0, high=1.0)
    if weight <= 0:
        raise ValueError(
            "per_demo_done_weight must be in (0, 1] (the weight of a demo at stage 0 against 1 for a demo at "
            f"its top stage), got {done_weight!r}"
        )
    return successes, delta, weight


def per_demo_step_back(demo_length: int, stage: int, num_stages: int, delta: int = 1) -> int:
    """The stage a demo moves to from ``stage``: ``delta`` back, then on to the first new start.

    A stage whose replay length equals the old one's would start the episode at the same demo step,
    so it is skipped (only short demos under ``K`` = longest demo + 1 have such stages); a stage
    that replays nothing is the true start, so the demo goes to stage 0.

    >>> per_demo_step_back(19, 19, 20), per_demo_step_back(19, 1, 20, delta=3), per_demo_step_back(19, 0, 20)
    (18, 0, 0)
    >>> [replay_length(5, s, 10) for s in range(10)]  # a 5-step demo under K = 10 repeats its starts
    [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    >>> per_demo_step_back(5, 9, 10), per_demo_step_back(5, 7, 10), per_demo_step_back(5, 3, 10)
    (7, 5, 0)
    """
    stage = validate_stage(stage, num_stages)
    delta = positive_int("delta", delta)
    old_start = replay_length(demo_length, stage, num_stages)
    new = max(stage - delta, 0)
    while new > 0 and replay_length(demo_length, new, num_stages) == old_start:
        new -= 1
    if replay_length(demo_length, new, num_stages) == 0:
        new = 0  # every stage that replays nothing is the demo's true start: stage 0, done
    return new


def demo_sampling_weights(stages: Sequence[int] | np.ndarray, num_stages: int, done_weight: float) -> np.ndarray:
    """Probabilities of drawing each demo: its work left ``L_i / (K - 1)``, or ``done_weight`` at stage 0.

    With every demo at stage 0 (or ``K = 1``) the draw is uniform.

    >>> demo_sampling_weights([4, 2, 0], num_stages=5, done_weight=0.01).round(4)
    array([0.6623, 0.3311, 0.0066])
    >>> demo_sampling_weights([0, 0], num_stages=5, done_weight=0.01)
    array([0.5, 0.5])
    """
    stages = np.asarray(stages, dtype=np.int64)
    if stages.ndim != 1 or len(stages) == 0:
        raise ValueError(f"stages must be a non-empty 1-D sequence of per-demo stages, got shape {stages.shape}")
    if np.any(stages < 0) or np.any(stages >= num_stages):
        raise ValueError(f"per-demo stages must be in [0, {num_stages - 1}], got {stages.tolist()}")
    left = stages / max(num_stages - 1, 1)
    weights = np.where(stages > 0, left, float(done_weight))
    return weights / weights.sum()


class PerDemoStages:
    """The per-demo curriculum state: one stage and one success streak per demo (see the module doc).

    Args:
        demo_lengths: the number of actions of every demo (their order is the demo set's).
        num_stages: ``K``, shared by all demos.
        start_stage: every demo's first stage (the curriculum's start; ``None``: ``K - 1``).
        successes: ``m``, consecutive successes at a demo's stage that move it back.
        delta: stages moved back at a time.
        done_weight: sampling weight of a demo at stage 0 (see :func:`demo_sampling_weights`).

    Example:
        >>> state = PerDemoStages([3, 5], num_stages=6, successes=2)
        >>> state.stages.tolist()
        [5, 5]
        >>> state.record(0, 5, True), state.record(0, 5, True)  # the second success in a row moves demo 0
        (False, True)
        >>> state.stages.tolist(), state.streaks.tolist()
        ([3, 5], [0, 0])
    """

    def __init__(
        self,
        demo_lengths: Sequence[int] | np.ndarray,
        num_stages: int,
        start_stage: int | None = None,
        successes: int = 3,
        delta: int = 1,
        done_weight: float = DEFAULT_DONE_WEIGHT,
    ) -> None:
        self.successes, self.delta, self.done_weight = validate_per_demo_settings(successes, delta, done_weight)
        validate_stage(0, num_stages)  # rejects a bad num_stages with a clear message
        self.num_stages = int(num_stages)
        self.demo_lengths = np.asarray(demo_lengths, dtype=np.int64)
        if self.demo_lengths.ndim != 1 or len(self.demo_lengths) == 0 or np.any(self.demo_lengths < 0):
            raise ValueError(f"demo_lengths must be a non-empty list of lengths >= 0, got {demo_lengths!r}")
        start = self.num_stages - 1 if start_stage is None else validate_stage(start_stage, self.num_stages)
        self.stages = np.full(len(self.demo_lengths), start, dtype=np.int64)
        self.streaks = np.zeros(len(self.demo_lengths), dtype=np.int64)
        self.solved = np.zeros(len(self.demo_lengths), dtype=bool)

    def __len__(self) -> int:
        return len(self.demo_lengths)

    def record(self, demo_index: int, start_stage: int, success: bool) -> bool:
        """Count one finished training episode of ``demo_index`` that started at ``start_stage``.

        Only an episode that started at the demo's current stage counts (one under way when the demo
        moved, or started at the demo's start after a replay fallback, does not).

        Returns:
            Whether the demo moved back (its new stage is ``self.stages[demo_index]``).
        """
        if not 0 <= demo_index < len(self):
            raise ValueError(f"demo_index {demo_index} is out of range for {len(self)} demos")
        if start_stage != self.stages[demo_index]:
            return False
        if not success:
            self.streaks[demo_index] = 0
            return False
        self.streaks[demo_index] += 1
        if self.streaks[demo_index] < self.successes:
            return False
        self.streaks[demo_index] = 0
        stage = int(self.stages[demo_index])
        if stage == 0:
            self.solved[demo_index] = True
            return False
        self.stages[demo_index] = per_demo_step_back(
            int(self.demo_lengths[demo_index]), stage, self.num_stages, self.delta
        )
        return True

    def weights(self) -> np.ndarray:
        """The probabilities with which a reset draws each demo now."""
        return demo_sampling_weights(self.stages, self.num_stages, self.done_weight)

    def summary(self) -> dict[str, float]:
        """Scalars for the log: mean and max stage, the shares of demos at stage 0 and solved."""
        return {
            "per_demo_stage_mean": float(np.mean(self.stages)),
            "per_demo_stage_max": int(np.max(self.stages)),
            "demos_at_start": float(np.mean(self.stages == 0)),
            "demos_solved": float(np.mean(self.solved)),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume, as plain JSON-able lists and numbers."""
        return {
            "num_stages": self.num_stages,
            "demo_lengths": self.demo_lengths.tolist(),
            "stages": self.stages.tolist(),
            "streaks": self.streaks.tolist(),
            "solved": self.solved.tolist(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume from :meth:`state_dict`; raises ``ValueError`` if it belongs to other demos or another ``K``."""
        lengths = [int(n) for n in state["demo_lengths"]]
        if int(state["num_stages"]) != self.num_stages or lengths != self.demo_lengths.tolist():
            raise ValueError(
                f"the saved per-demo stages belong to {len(lengths)} demos of lengths {lengths[:5]}... with "
                f"num_stages={state['num_stages']}, the envs have {len(self)} demos of lengths "
                f"{self.demo_lengths.tolist()[:5]}... with num_stages={self.num_stages}: resume with the same demo set"
            )
        stages = np.asarray(state["stages"], dtype=np.int64)
        if stages.shape != self.stages.shape or np.any(stages < 0) or np.any(stages >= self.num_stages):
            raise ValueError(f"saved per-demo stages must be {len(self)} stages in [0, {self.num_stages - 1}]")
        self.stages = stages
        self.streaks = np.asarray(state["streaks"], dtype=np.int64).reshape(self.stages.shape)
        self.solved = np.asarray(state["solved"], dtype=bool).reshape(self.stages.shape)


def is_probability_vector(weights: Sequence[float] | np.ndarray, size: int) -> bool:
    """Whether ``weights`` are ``size`` finite numbers >= 0 with a positive sum."""
    array = np.asarray(weights, dtype=np.float64)
    return (
        array.shape == (size,)
        and bool(np.all(np.isfinite(array)))
        and bool(np.all(array >= 0))
        and math.isfinite(float(array.sum()))
        and float(array.sum()) > 0
    )
