"""The wrapper that turns any replayable env into a DGQL curriculum env: noisy partial replay on reset.

Every ``reset()`` (paper, Algorithm 1, lines 5-12):

1. picks a demo uniformly at random from the wrapper's own generator (seeded by ``reset(seed=...)``);
2. puts the env at that demo's start: ``env.reset(seed=demo.reset_seed)``, then, if the demo has an
   exact ``initial_state`` and the env can restore one, ``env.unwrapped.restore_state(state)``;
3. reseeds the env's own generator from the wrapper's, so the env's intrinsic noise (slippery
   floors, sensor noise) differs between episodes that share a demo;
4. replays the demo's first ``floor(T * L / K)`` actions, each perturbed by ``replay_noise``
   (see :func:`dgql_envs.replay.noisy_action`), and returns the observation reached.

The replayed steps happen inside ``reset()``: a ``TimeLimit`` placed outside this wrapper (as
``gym.make`` does for the registered ids, and :func:`make_replay_env` does for any id) does not
count them, so they do not eat into the exploration budget. They are counted in
``total_replay_steps`` and in ``info["replay_steps"]`` so that results can report them.

**When a noisy replay ends the episode early** (the noise walks into the goal, a hole or a time
limit of the inner env): the replay is discarded and tried again from the same demo's start with
fresh noise, up to ``max_replay_attempts`` times. If every attempt ends early, the episode starts
from the demo's initial state (stage 0 for this episode) and ``info["replay_fallback"]`` is True.
Steps of discarded attempts count as replay steps.

**Optional env protocol** (methods of ``env.unwrapped``; an env without them still works):

- ``restore_state(state: np.ndarray) -> None``: set the exact simulator state after the seeded reset.
- ``replay_step(action) -> tuple[bool, bool]``: advance the dynamics without building an
  observation (no rendering); returns ``(terminated, truncated)``.
- ``observe() -> tuple[obs, info]``: the observation of the current state, used after
  ``restore_state``/``replay_step``.
- ``reset_scene(seed, options) -> None``: what ``reset(seed=...)`` does, without building an
  observation (used only when this wrapper sits directly on the env). With it, a reset renders
  exactly one frame: the one returned.

**Start-state reuse** (opt-in, ``start_pool_size > 0``; see :mod:`dgql_envs.start_pool`): the exact
states that noisy replays reached at the current stage are kept (``capture_state()``), and once
``start_pool_size`` are pooled a reset restores a uniformly drawn one (``restore_state()``) with
probability ``1 - fresh_replay_share`` instead of replaying. Restored starts replay no step; they
are counted in ``total_restored_starts``. A stage change empties the pool. It needs an env with
``capture_state``/``restore_state`` (the gridworlds and BinGrasp) and is refused otherwise.

Info keys added to ``reset()``'s info: ``curriculum_stage`` (int), ``demo_index`` (int),
``replay_steps`` (int, this reset, failed attempts included), ``replay_attempts`` (int),
``replay_fallback`` (bool), ``restored_start`` (bool, the start came from the pool).
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from collections.abc import Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import seeding

from dgql_envs.demos import Demo, DemoSet, load_demos
from dgql_envs.replay import (
    default_num_stages,
    finite_number,
    noisy_action,
    positive_int,
    replay_length,
    validate_stage,
)
from dgql_envs.shipped import resolve_demo_path
from dgql_envs.shipped import shipped_demos as shipped_demo_path
from dgql_envs.start_pool import StartPool, validate_pool_settings

DemoSource = DemoSet | str | os.PathLike[str]


class CurriculumStages(gym.Wrapper[Any, Any, Any, Any]):
    """The stage interface every curriculum wrapper shares, which :class:`~dgql_sb3.CurriculumCallback` drives.

    Subclasses set ``num_stages``, ``_stage`` and ``total_replay_steps`` and do their work in ``reset()``.
    """

    num_stages: int
    _stage: int
    total_replay_steps: int
    #: Resets that restored a pooled start instead of replaying (0 where there is no start reuse).
    total_restored_starts: int = 0

    @property
    def spec(self) -> EnvSpec | None:  # type: ignore[override]
        """The inner env's spec: for the registered ids the wrapper is part of the entry point, and a
        wrapper holding live objects (a guide policy) cannot be part of a rebuildable spec."""
        return self.env.spec

    @property
    def curriculum_stage(self) -> int:
        """The current stage ``L`` (0 = true start, ``num_stages - 1`` = closest to the goal)."""
        return self._stage

    def set_curriculum_stage(self, stage: int) -> None:
        """Set the stage used from the next reset on; raises ``ValueError`` outside ``[0, K - 1]``."""
        self._stage = validate_stage(stage, self.num_stages)


class DemoReplayCurriculum(CurriculumStages):
    """Noisy partial replay of demonstrations at every reset, at a settable curriculum stage.

    Args:
        env: the env to wrap; it must not have a ``TimeLimit`` inside (put one outside).
        demos: a :class:`~dgql_envs.demos.DemoSet` or the path of a demo file (a relative path is
            resolved by :func:`dgql_envs.shipped.resolve_demo_path`: working folder, then shipped sets).
        curriculum_stage: stage ``L`` in ``[0, K - 1]``; ``None`` starts at ``K - 1`` (the paper's start).
        num_stages: ``K``; ``None`` means one more than the longest demo (paper A.1.1).
        replay_noise: Discrete actions: chance of a random action; Box actions: Gaussian std.
        max_replay_attempts: replays tried before falling back to the demo start (see module doc).
        env_id: the id the env was made from, checked against the demo set's (``None`` skips).
        env_kwargs: the env's constructor kwargs, checked against the set's recorded ones.
        ignored_kwargs: constructor kwargs that do not change dynamics (skipped in that check).
        start_pool_size: opt-in start-state reuse: replay end states kept per stage (0 = off, the paper).
        fresh_replay_share: with a full pool, the chance that a reset replays afresh instead of restoring.

    Example:
        >>> import gymnasium as gym, dgql_envs
        >>> env = gym.make("DGQL/LineGrid-v0", demos="demos/linegrid.npz", curriculum_stage=5)
        >>> obs, info = env.reset(seed=0)
        >>> info["curriculum_stage"], info["replay_steps"]
        (5, 4)
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        demos: DemoSource,
        curriculum_stage: int | None = None,
        num_stages: int | None = None,
        replay_noise: float = 0.0,
        max_replay_attempts: int = 10,
        env_id: str | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        ignored_kwargs: Sequence[str] = ("render_mode",),
        start_pool_size: int = 0,
        fresh_replay_share: float = 0.25,
    ) -> None:
        super().__init__(env)
        replay_noise = finite_number("replay_noise", replay_noise, low=0.0)
        if isinstance(env.action_space, gym.spaces.Discrete) and replay_noise > 1:
            raise ValueError(f"for Discrete actions replay_noise is a probability in [0, 1], got {replay_noise}")
        if max_replay_attempts < 1:
            raise ValueError(f"max_replay_attempts must be >= 1, got {max_replay_attempts}")
        self.demos = load_demos(resolve_demo_path(demos))
        self.demos.check_compatible(env_id, env.action_space, env_kwargs, ignored_kwargs)
        self.num_stages = default_num_stages(self.demos.lengths) if num_stages is None else num_stages
        validate_stage(0, self.num_stages)  # rejects a bad num_stages with a clear message
        self._stage = validate_stage(
            self.num_stages - 1 if curriculum_stage is None else curriculum_stage, self.num_stages
        )
        self.replay_noise = float(replay_noise)
        self.max_replay_attempts = int(max_replay_attempts)
        self.total_replay_steps = 0
        self._rng, _ = seeding.np_random()
        base = env.unwrapped
        self._restore_state = getattr(base, "restore_state", None)
        self._replay_step = getattr(base, "replay_step", None)
        self._observe = getattr(base, "observe", None)
        # Only straight around the base env may the wrapper call it past the wrappers in between.
        self._reset_scene = getattr(base, "reset_scene", None) if env is base else None
        if (self._restore_state or self._replay_step or self._reset_scene) and self._observe is None:
            raise TypeError(
                f"{type(base).__name__} defines restore_state/replay_step/reset_scene but no observe(); "
                "the wrapper needs observe() to read the state reached"
            )
        start_pool_size, fresh_replay_share = validate_pool_settings(start_pool_size, fresh_replay_share)
        self._capture_state = getattr(base, "capture_state", None)
        self.start_pool: StartPool | None = None
        if start_pool_size > 0:
            if self._capture_state is None or self._restore_state is None or self._observe is None:
                raise TypeError(
                    f"start_pool_size={start_pool_size} needs an env that can capture and restore its exact state "
                    f"(capture_state, restore_state and observe on env.unwrapped); {type(base).__name__} lacks "
                    "them: use start_pool_size=0 (one fresh replay per reset)"
                )
            self.start_pool = StartPool(start_pool_size, fresh_replay_share)
        self.total_restored_starts = 0

    def set_curriculum_stage(self, stage: int) -> None:
        """Set the stage used from the next reset on (a new stage empties the start pool)."""
        stage = validate_stage(stage, self.num_stages)
        if stage != self._stage and self.start_pool is not None:
            self.start_pool.clear()
        self._stage = stage

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng, _ = seeding.np_random(seed)
        if self.start_pool is not None and not self.start_pool.wants_fresh_replay(self._rng):
            return self._restore_pooled_start()
        index = int(self._rng.integers(len(self.demos)))
        demo = self.demos[index]
        steps = replay_length(len(demo), self._stage, self.num_stages)
        replay_steps = attempts = 0
        while attempts < self.max_replay_attempts:
            attempts += 1
            observed = self._reset_to_start(demo, options)
            ended = False
            for action in demo.actions[:steps]:
                replay_steps += 1
                noisy = noisy_action(action, self.action_space, self.replay_noise, self._rng)
                ended, observed = self._replay_one(noisy)
                if ended:
                    break
            if not ended:
                break
        fallback = ended
        if fallback:
            observed = self._reset_to_start(demo, options)
        if observed is None:  # the state was reached without building its observation: build it once
            assert self._observe is not None
            observed = self._observe()
        obs, info = observed[0], dict(observed[1])
        self.total_replay_steps += replay_steps
        if self.start_pool is not None and not fallback and steps > 0:
            assert self._capture_state is not None
            self.start_pool.add(self._capture_state(), index)
        info.update(
            curriculum_stage=self._stage,
            demo_index=index,
            replay_steps=replay_steps,
            replay_attempts=attempts,
            replay_fallback=fallback,
            restored_start=False,
        )
        return obs, info

    def _restore_pooled_start(self) -> tuple[Any, dict[str, Any]]:
        """Start the episode from a pooled replay end state: no replay, one observation built."""
        assert self.start_pool is not None and self._restore_state is not None and self._observe is not None
        start = self.start_pool.draw(self._rng)
        self._restore_state(start.state)
        self.env.unwrapped.np_random = np.random.default_rng(self._rng.integers(2**63))
        obs, info = self._observe()
        self.total_restored_starts += 1
        info = dict(info)
        info.update(
            curriculum_stage=self._stage,
            demo_index=start.demo_index,
            replay_steps=0,
            replay_attempts=0,
            replay_fallback=False,
            restored_start=True,
        )
        return obs, info

    def _reset_to_start(self, demo: Demo, options: dict[str, Any] | None) -> tuple[Any, dict[str, Any]] | None:
        """Put the env at the demo's start; its (obs, info), or None where none was built."""
        observed: tuple[Any, dict[str, Any]] | None
        if self._reset_scene is not None:
            self._reset_scene(seed=demo.reset_seed, options=options)
            observed = None
        else:
            observed = self.env.reset(seed=demo.reset_seed, options=options)
        if demo.initial_state is not None and self._restore_state is not None:
            self._restore_state(demo.initial_state)
            observed = None
        # The seed above rebuilt the demo's scene; the rest of the episode gets fresh env noise.
        self.env.unwrapped.np_random = np.random.default_rng(self._rng.integers(2**63))
        return observed

    def _replay_one(self, action: Any) -> tuple[bool, tuple[Any, dict[str, Any]] | None]:
        if self._replay_step is not None:
            terminated, truncated = self._replay_step(action)
            return bool(terminated or truncated), None
        obs, _reward, terminated, truncated, info = self.env.step(action)
        return bool(terminated or truncated), (obs, info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        return self.env.step(action)


def effective_kwargs(env_cls: type, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The constructor kwargs ``env_cls(**kwargs)`` ends up with, defaults filled in."""
    bound = inspect.signature(env_cls).bind(**kwargs)
    bound.apply_defaults()
    return {k: v for k, v in bound.arguments.items() if k != "self"}


def make_curriculum_env(
    env_cls: type[gym.Env[Any, Any]],
    env_id: str,
    demos: DemoSource | None = None,
    shipped_demos: str | None = None,
    curriculum_stage: int | None = None,
    num_stages: int | None = None,
    replay_noise: float = 0.0,
    max_replay_attempts: int = 10,
    start_pool_size: int = 0,
    fresh_replay_share: float = 0.25,
    **env_kwargs: Any,
) -> gym.Env[Any, Any]:
    """Entry point of the registered ids: ``env_cls(**env_kwargs)``, wrapped when there are demos.

    ``demos`` (a set or a path) wins over ``shipped_demos`` (the name of a shipped set, the default
    of the ``...Replay-v0`` ids). ``env_kwargs`` are forwarded to ``env_cls`` only. Without demos the
    curriculum kwargs must stay at their defaults (there is nothing to replay).
    """
    if demos is None and shipped_demos is not None:
        demos = shipped_demo_path(shipped_demos)
    env = env_cls(**env_kwargs)
    if demos is None:
        if curriculum_stage is not None or num_stages is not None:
            raise ValueError(
                f"{env_id}: curriculum_stage/num_stages need demos=...; pass a demo file or DemoSet"
            )
        return env
    ignored = ("render_mode", *getattr(env_cls, "DEMO_IGNORED_KWARGS", ()))
    return DemoReplayCurriculum(
        env,
        demos,
        curriculum_stage=curriculum_stage,
        num_stages=num_stages,
        replay_noise=replay_noise,
        max_replay_attempts=max_replay_attempts,
        env_id=env_id,
        env_kwargs=effective_kwargs(env_cls, env_kwargs),
        ignored_kwargs=ignored,
        start_pool_size=start_pool_size,
        fresh_replay_share=fresh_replay_share,
    )


def make_replay_env(
    env_id: str,
    demos: DemoSource,
    curriculum_stage: int | None = None,
    num_stages: int | None = None,
    replay_noise: float = 0.0,
    max_episode_steps: int | None = None,
    start_pool_size: int = 0,
    fresh_replay_share: float = 0.25,
    **env_kwargs: Any,
) -> gym.Env[Any, Any]:
    """Any registered Gymnasium id (e.g. ``"FrozenLake-v1"``) with noisy partial demo replay.

    The id's own ``TimeLimit`` is moved outside the replay wrapper so that replayed steps do not
    count against it. ``env_kwargs`` go to ``gym.make``. Demos must come from the same id and
    kwargs, and the env's ``reset(seed=...)`` must reproduce a demo's start.
    """
    spec = gym.spec(env_id)
    limit = spec.max_episode_steps
    if max_episode_steps is not None:
        limit = positive_int("max_episode_steps", max_episode_steps)
    inner = gym.make(dataclasses.replace(spec, max_episode_steps=None), **env_kwargs)
    env: gym.Env[Any, Any] = DemoReplayCurriculum(
        inner,
        demos,
        curriculum_stage=curriculum_stage,
        num_stages=num_stages,
        replay_noise=replay_noise,
        env_id=spec.id,
        env_kwargs={**spec.kwargs, **env_kwargs},
        start_pool_size=start_pool_size,
        fresh_replay_share=fresh_replay_share,
    )
    if limit is not None:
        env = gym.wrappers.TimeLimit(env, max_episode_steps=limit)
    return env


class SuccessFromReturn(gym.Wrapper[Any, Any, Any, Any]):
    """Add ``info["is_success"]`` (episode return so far >= ``min_return``) to an env that lacks it.

    The curriculum callback reads success from ``info["is_success"]``; most Gymnasium envs (e.g.
    FrozenLake, whose return is 1 exactly when the goal is reached) do not set it.

    Example:
        >>> env = SuccessFromReturn(gym.make("FrozenLake-v1"), min_return=1.0)
        >>> env.reset(seed=0)[1]["is_success"]
        False
    """

    def __init__(self, env: gym.Env[Any, Any], min_return: float) -> None:
        super().__init__(env)
        self.min_return = finite_number("min_return", min_return)
        self._return = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._return = 0.0
        return obs, {**info, "is_success": False}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._return += float(reward)
        return obs, reward, terminated, truncated, {**info, "is_success": self._return >= self.min_return}
