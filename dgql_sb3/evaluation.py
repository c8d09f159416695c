"""Greedy success from the true start, and the final evaluation every grasping job ends with.

One routine for every method and preset. During training, a job checks its policy on a few
held-out scenes (the suite's curves, 20 scenes from seed 1,000,000); those checks are too small to
carry a claim (one check's standard error is up to 0.11). When a job ends, :func:`final_evaluation`
runs its last policy greedily on :data:`FINAL_EVAL_SCENES` scenes from :data:`FINAL_EVAL_SEED_START`
on, a range that no demo set, curve check or tuning (validation scenes from 2,000,000) uses, and the
job stores :meth:`FinalEval.record` as ``"final_eval"``: the headline number of every table.

>>> FinalEval(scenes=200, first_seed=FINAL_EVAL_SEED_START, success=0.8, steps=9000).record()["stderr"]
0.0283
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

#: First scene seed of the final evaluations: above the curve checks (1,000,000 + 20) and the
#: tuning's validation scenes (2,000,000 + a few hundred), far above every demo's reset seed.
FINAL_EVAL_SEED_START = 3_000_000
#: Scenes per final evaluation: enough to tell 0.8 from 0.7 (standard error <= 0.035).
FINAL_EVAL_SCENES = 200
#: What a job file's ``"final_eval"`` holds.
FINAL_EVAL_KEYS = ("scenes", "first_seed", "success", "stderr", "steps")


class Predictor(Protocol):
    """Anything with SB3's ``predict`` (every algorithm of dgql and SB3)."""

    def predict(
        self, observation: Any, state: Any = ..., episode_start: Any = ..., deterministic: bool = ...
    ) -> tuple[Any, Any]: ...


class ObservationNormalizer(Protocol):
    def normalize_obs(self, obs: Any) -> Any: ...


@dataclass(frozen=True)
class FinalEval:
    """The result of a final evaluation: ``success`` over ``scenes`` scenes from seed ``first_seed`` on."""

    scenes: int
    first_seed: int
    success: float
    steps: int  # env steps it took (a measurement: not charged to any budget)

    @property
    def stderr(self) -> float:
        """The binomial standard error of ``success``."""
        return math.sqrt(self.success * (1.0 - self.success) / self.scenes)

    def record(self) -> dict[str, Any]:
        """The JSON record stored in a job file as ``"final_eval"``."""
        return {"scenes": self.scenes, "first_seed": self.first_seed, "success": round(self.success, 4),
                "stderr": round(self.stderr, 4), "steps": self.steps}  # fmt: skip

    @classmethod
    def from_record(cls, record: Any, where: str = "final_eval") -> FinalEval:
        """Read a record back, validated.

        Raises:
            ValueError: a key is missing or a value is out of range (``where`` names the record).
        """
        if not isinstance(record, dict) or any(key not in record for key in ("scenes", "first_seed", "success")):
            raise ValueError(f"{where}: a final evaluation needs scenes, first_seed and success; got {record!r}")
        scenes, first_seed, success = record["scenes"], record["first_seed"], record["success"]
        if not isinstance(scenes, int) or scenes < 1 or not isinstance(first_seed, int) or first_seed < 0:
            raise ValueError(f"{where}: scenes must be an integer >= 1 and first_seed >= 0; got {record!r}")
        if not isinstance(success, (int, float)) or not 0.0 <= success <= 1.0:
            raise ValueError(f"{where}: success must be in [0, 1]; got {success!r}")
        return cls(scenes, first_seed, float(success), int(record.get("steps", 0)))


def final_eval_seeds(
    scenes: int = FINAL_EVAL_SCENES, first_seed: int = FINAL_EVAL_SEED_START, demo_seeds: Iterable[int] = ()
) -> list[int]:
    """The scene seeds of a final evaluation, checked disjoint from ``demo_seeds``.

    >>> final_eval_seeds(3, 10)
    [10, 11, 12]

    Raises:
        ValueError: ``scenes`` < 1, ``first_seed`` < 0, or a seed is a demo's scene.
    """
    if scenes < 1:
        raise ValueError(f"a final evaluation needs at least one scene, got scenes={scenes}")
    if first_seed < 0:
        raise ValueError(f"first_seed must be >= 0, got {first_seed}")
    seeds = list(range(first_seed, first_seed + scenes))
    shared = sorted(set(demo_seeds).intersection(seeds))
    if shared:
        raise ValueError(f"final-evaluation scene seeds {shared[:5]} are demo scenes: pick another first_seed")
    return seeds


def episode_successes(
    model: Predictor, env: Any, seeds: Iterable[int], normalizer: ObservationNormalizer | None = None
) -> tuple[list[bool], int]:
    """Run ``model`` greedily for one episode per scene seed; the per-episode success and the env steps.

    ``env`` is a plain Gymnasium env from the true start (no replay). ``normalizer`` (a
    ``VecNormalize``) normalizes what the model sees, with its statistics frozen; by default the
    model's own (``model.get_vec_normalize_env()``), if any. An episode counts as a success when its
    last ``info["is_success"]`` is true.
    """
    if normalizer is None:
        get_vec_normalize = getattr(model, "get_vec_normalize_env", None)
        normalizer = get_vec_normalize() if get_vec_normalize is not None else None
    successes, steps = [], 0
    for seed in seeds:
        obs, info = env.reset(seed=int(seed))
        done = False
        while not done:
            seen = obs if normalizer is None else normalizer.normalize_obs(obs)
            action, _ = model.predict(seen, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
        successes.append(bool(info.get("is_success", False)))
    return successes, steps


def true_start_success(model: Predictor, env: Any, seeds: list[int]) -> tuple[float, int]:
    """Greedy success from the true start on the given scenes (a curve check), and the env steps it took."""
    successes, steps = episode_successes(model, env, seeds)
    return float(np.mean(successes)), steps


def final_evaluation(
    model: Predictor, env: Any, scenes: int = FINAL_EVAL_SCENES, first_seed: int = FINAL_EVAL_SEED_START,
    normalizer: ObservationNormalizer | None = None, demo_seeds: Iterable[int] = (),
) -> FinalEval:  # fmt: skip
    """A policy's final evaluation: greedy, from the true start, on ``scenes`` held-out scenes.

    Args:
        model: anything with SB3's ``predict`` (every algorithm of dgql and SB3).
        env: a plain env of the task (e.g. ``gym.make("DGQL/BinGraspState-v0", object_centric=True)``).
        scenes: how many scenes (seeds ``first_seed``, ``first_seed + 1``, ...).
        first_seed: the first scene seed.
        normalizer: the ``VecNormalize`` the model trained behind, if it is not attached to the model
            (a model loaded from a file); by default the model's own.
        demo_seeds: scene seeds the policy learnt from; the evaluation refuses to use any of them.
    """
    seeds = final_eval_seeds(scenes, first_seed, demo_seeds)
    successes, steps = episode_successes(model, env, seeds, normalizer)
    return FinalEval(scenes=len(seeds), first_seed=first_seed, success=float(np.mean(successes)), steps=steps)


def mean_over_seeds(evaluations: list[FinalEval]) -> tuple[float, float, float]:
    """Mean success over seeds, its spread (population std over seeds) and its standard error from the scenes.

    The standard error is that of the mean of the seeds' binomial estimates (scene sampling only);
    the spread over seeds is the training's variability. Both belong beside a headline number.

    >>> mean_over_seeds([FinalEval(200, 0, 0.7, 1), FinalEval(200, 0, 0.8, 1)])
    (0.75, 0.05, 0.0215)

    Raises:
        ValueError: no evaluations.
    """
    if not evaluations:
        raise ValueError("mean_over_seeds needs at least one final evaluation")
    successes = [e.success for e in evaluations]
    stderr = math.sqrt(sum(e.stderr**2 for e in evaluations)) / len(evaluations)
    return round(float(np.mean(successes)), 4), round(float(np.std(successes)), 4), round(stderr, 4)
