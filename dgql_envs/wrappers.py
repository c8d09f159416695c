"""The wrapper that turns any replayable env into a DGQL curriculum env: noisy partial replay on reset.

:class:`CurriculumStages` is the base of every curriculum wrapper (this one and the guide's in
:mod:`dgql_envs.guide`): its ``reset()`` owns the loop below (a template method), and a subclass
supplies only where an episode starts and how its prefix runs. :class:`ReplaySettings` holds the
replay settings; :func:`reset_to_start` is the one "go to the demo's start" (also used by the demo
buffers and the Minari export).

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

**Per-demo stages** (opt-in, RFCL-style; set by :class:`~dgql_sb3.CurriculumCallback` with
``per_demo=True`` through :meth:`DemoReplayCurriculum.set_demo_stages`, see :mod:`dgql_envs.per_demo`):
every demo has its own stage and demos are drawn by weights; ``reset()``'s ``curriculum_stage`` is the
drawn demo's stage, and ``reset()`` and every ``step()`` add ``demo_stage`` (int, the stage the
episode started at, 0 after a fallback) and ``step()`` adds ``demo_index``.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import seeding

from dgql_envs.demos import DemoSet, load_demos
from dgql_envs.per_demo import is_probability_vector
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

#: What a curriculum wrapper returns from reaching a state: its ``(obs, info)``, or ``None`` where
#: the state was reached without building an observation (restored, replayed without rendering).
Observed = tuple[Any, dict[str, Any]] | None
#: One recorded prefix step: ``(observation, action, reward, next_observation)``.
PrefixStep = tuple[Any, Any, float, Any]


def _copied(value: Any) -> Any:
    """A copy that later steps of the env cannot change (an array, or a dict of them)."""
    if isinstance(value, dict):
        return {key: np.array(item, copy=True) for key, item in value.items()}
    return np.array(value, copy=True)


@dataclass(frozen=True)
class ReplaySettings:
    """The settings of a demo-replay curriculum, validated once and carried through the factories.

    ``gym.make("DGQL/LineGridReplay-v0", replay_noise=0.1)`` and :func:`make_curriculum_env` take
    them as keyword arguments; :class:`DemoReplayCurriculum` and :func:`make_replay_env` take one
    ``ReplaySettings``.

    Attributes:
        curriculum_stage: stage ``L`` in ``[0, K - 1]``; ``None`` starts at ``K - 1`` (the paper's start).
        num_stages: ``K``; ``None`` means one more than the longest demo (paper A.1.1).
        replay_noise: Discrete actions: chance of a random action (in ``[0, 1]``); Box actions:
            Gaussian std. Finite and >= 0.
        max_replay_attempts: replays tried before falling back to the demo start (see module doc).
        start_pool_size: opt-in start-state reuse: replay end states kept per stage (0 = off, the paper).
        fresh_replay_share: with a full pool, the chance that a reset replays afresh instead of restoring.
    """

    curriculum_stage: int | None = None
    num_stages: int | None = None
    replay_noise: float = 0.0
    max_replay_attempts: int = 10
    start_pool_size: int = 0
    fresh_replay_share: float = 0.25

    def __post_init__(self) -> None:
        if self.num_stages is not None:
            validate_stage(0, self.num_stages)  # rejects a bad num_stages with a clear message
        if self.curriculum_stage is not None and (
            isinstance(self.curriculum_stage, bool) or not isinstance(self.curriculum_stage, (int, np.integer))
        ):
            raise TypeError(f"curriculum_stage must be an integer or None, got {self.curriculum_stage!r}")
        pool_size, share = validate_pool_settings(self.start_pool_size, self.fresh_replay_share)
        object.__setattr__(self, "replay_noise", finite_number("replay_noise", self.replay_noise, low=0.0))
        object.__setattr__(self, "max_replay_attempts", positive_int("max_replay_attempts", self.max_replay_attempts))
        object.__setattr__(self, "start_pool_size", pool_size)
        object.__setattr__(self, "fresh_replay_share", share)


def reset_to_start(
    env: gym.Env[Any, Any],
    seed: int,
    initial_state: np.ndarray | None = None,
    options: dict[str, Any] | None = None,
    scene_only: bool = False,
) -> Observed:
    """Put ``env`` at an episode start: ``reset(seed=seed)``, then ``restore_state(initial_state)`` if given.

    The one "go to the demo's start" of dgql: the replay wrapper, the guide wrapper, the demo
    buffers and the Minari export all use it. The env's own generator is left as the seed made it,
    so a zero-noise replay reproduces a recorded demo exactly (:class:`DemoReplayCurriculum` then
    reseeds it for fresh env noise per episode).

    Args:
        env: the env (no curriculum wrapper), with the optional protocol of the module doc.
        seed: the reset seed that rebuilds the start's scene.
        initial_state: exact simulator state to restore after the reset (``env.unwrapped.restore_state``;
            ignored by an env without it).
        options: reset options.
        scene_only: use ``env.unwrapped.reset_scene`` where there is one: the same reset without
            building an observation (only valid when nothing wraps the base env).

    Returns:
        The ``(obs, info)`` of the start, or ``None`` where none was built (build it with ``observe()``).
    """
    base = env.unwrapped
    reset_scene = getattr(base, "reset_scene", None) if scene_only else None
    restore = getattr(base, "restore_state", None)
    observed: Observed
    if reset_scene is not None:
        reset_scene(seed=seed, options=options)
        observed = None
    else:
        observed = env.reset(seed=seed, options=options)
    if initial_state is not None and restore is not None:
        restore(initial_state)
        observed = None
    return observed


def observation_at(env: gym.Env[Any, Any], observed: Observed) -> tuple[Any, dict[str, Any]]:
    """``observed``, or where the state was reached without one, ``env.unwrapped.observe()``."""
    if observed is not None:
        return observed
    observe = getattr(env.unwrapped, "observe", None)
    if observe is None:
        raise TypeError(
            f"{type(env.unwrapped).__name__} restores states but has no observe() to read the state reached"
        )
    return observe()  # type: ignore[no-any-return]


class CurriculumStages(gym.Wrapper[Any, Any, Any, Any]):
    """The base of every curriculum wrapper: the stage interface and the reset loop (a template method).

    :meth:`reset` owns what every curriculum shares (paper, Algorithm 1, lines 5-12): seeding,
    going to the episode's start, running the prefix, retrying a prefix that ends the episode, the
    fallback to the start, the step counters and the info keys. A subclass supplies what is its own:

    - :meth:`_choose_episode`: where this episode starts and how long its prefix is;
    - :meth:`_run_prefix`: run ``steps`` prefix actions (a noisy demo replay, a guide rollout);
    - optionally :meth:`_retry_steps`, :meth:`_episode_info`, :meth:`_reuse_start`, :meth:`_start_reached`.

    Subclasses set ``num_stages``, ``_stage``, ``max_attempts`` and ``_reseed_env_at_start`` in
    ``__init__`` and call :meth:`_init_loop`. :class:`~dgql_sb3.CurriculumCallback` drives the stage.

    Info keys of every ``reset()``: ``curriculum_stage`` (int), ``replay_steps`` (int, prefix steps
    this reset, failed attempts included), ``replay_attempts`` (int), ``replay_fallback`` (bool),
    plus the subclass's own.
    """

    num_stages: int
    _stage: int
    total_replay_steps: int
    #: Resets that restored a pooled start instead of replaying (0 where there is no start reuse).
    total_restored_starts: int = 0
    #: Prefix attempts per reset before the fallback to the start.
    max_attempts: int
    #: Whether the env's generator is reseeded from the wrapper's after reaching the start.
    _reseed_env_at_start: bool
    #: Whether the start may be reached with ``reset_scene`` (no observation built).
    _scene_only: bool = False

    def _init_loop(self) -> None:
        """Set up what the reset loop needs: counters, the generator and the env's protocol methods."""
        self.total_replay_steps = 0
        self._rng, _ = seeding.np_random()
        base = self.env.unwrapped
        self._observe = getattr(base, "observe", None)
        self._replay_step = getattr(base, "replay_step", None)
        self._recording = False
        self._attempt: list[PrefixStep] = []
        self._recorded: list[list[PrefixStep]] = []

    def record_prefix_transitions(self, on: bool = True) -> None:
        """From the next reset on, keep (or with ``on=False`` stop keeping and drop) each prefix's transitions.

        ``dgql_sb3.CurriculumCallback(store_prefix=True)`` switches it on in the training envs and
        moves the prefixes into the model's replay buffer; nothing else empties the list, so a user
        who switches it on must call :meth:`pop_prefix_transitions`. A prefix step of a replay-protocol
        env builds its observation (an image id renders a frame per replayed step).
        """
        self._recording = bool(on)
        if not self._recording:
            self._attempt, self._recorded = [], []

    def pop_prefix_transitions(self) -> list[list[PrefixStep]]:
        """The prefixes recorded since the last call, oldest first, and forget them.

        Each prefix is a list of ``(observation, action, reward, next_observation)`` in step order,
        ``action`` as executed (a replay's noisy one); the last one's ``next_observation`` is the
        observation ``reset()`` returned (where the learner takes over). Only the attempt that led to
        the returned state is kept, never a discarded one, so no step of a prefix ended the episode:
        its reward is 0 through the replay protocol (the DGQL envs pay their sparse reward at the
        episode's end only) and the env's own otherwise. A reset without prefix steps (stage 0, a
        fallback, a restored pooled start) adds none.
        """
        recorded, self._recorded = self._recorded, []
        return recorded

    def _record(self, observation: Any, action: Any, reward: float, next_observation: Any) -> None:
        """Keep one prefix step of the current attempt, where recording is on."""
        if self._recording:
            self._attempt.append((_copied(observation), _copied(action), reward, _copied(next_observation)))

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

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng, _ = seeding.np_random(seed)
        reused = self._reuse_start()
        if reused is not None:
            return reused
        start_seed, start_state, target = self._choose_episode()
        steps, replay_steps, ended, attempt = target, 0, False, 0
        observed: Observed = None
        while attempt < self.max_attempts:
            attempt += 1
            self._attempt = []
            observed = self._go_to_start(start_seed, start_state, options)
            ended, taken, observed = self._run_prefix(steps, observed)
            replay_steps += taken
            if not ended:
                break
            steps = self._retry_steps(steps, taken)
        if self._recording and not ended and self._attempt:  # the attempt that led to the returned state
            self._recorded.append(self._attempt)
        self._attempt = []
        if ended:  # every attempt ended the episode: start from the start itself
            observed = self._go_to_start(start_seed, start_state, options)
            steps = 0
        if observed is None:  # the state was reached without building its observation: build it once
            assert self._observe is not None
            observed = self._observe()
        obs, info = observed[0], dict(observed[1])
        self.total_replay_steps += replay_steps
        self._start_reached(steps, ended)
        info.update(
            curriculum_stage=self._stage,
            replay_steps=replay_steps,
            replay_attempts=attempt,
            replay_fallback=ended,
        )
        info.update(self._episode_info(steps, target))  # a subclass may override a key (per-demo stages)
        return obs, info

    def _go_to_start(self, seed: int, state: np.ndarray | None, options: dict[str, Any] | None) -> Observed:
        observed = reset_to_start(self.env, seed, state, options, scene_only=self._scene_only)
        if self._reseed_env_at_start:
            # The seed above rebuilt the start's scene; the rest of the episode gets fresh env noise.
            self.env.unwrapped.np_random = np.random.default_rng(self._rng.integers(2**63))
        return observed

    def _choose_episode(self) -> tuple[int, np.ndarray | None, int]:
        """This episode's start (reset seed, exact state or ``None``) and prefix length; draws from ``self._rng``."""
        raise NotImplementedError

    def _run_prefix(self, steps: int, observed: Observed) -> tuple[bool, int, Observed]:
        """Run up to ``steps`` prefix actions from the start reached (``observed``).

        Returns:
            Whether the episode ended, the number of steps taken (the ending one included) and the
            state reached as :data:`Observed`.
        """
        raise NotImplementedError

    def _retry_steps(self, steps: int, taken: int) -> int:
        """Prefix length of the next attempt after one that ended the episode at step ``taken``."""
        return steps

    def _episode_info(self, steps: int, target: int) -> dict[str, Any]:
        """The subclass's own info keys for a reset whose prefix ran ``steps`` of ``target`` steps."""
        return {}

    def _reuse_start(self) -> tuple[Any, dict[str, Any]] | None:
        """A start reused without running a prefix, or ``None`` (the default: always run one)."""
        return None

    def _start_reached(self, steps: int, fallback: bool) -> None:
        """Called once the episode's start is reached, after the attempts."""

    def _prefix_step(self, action: Any, need_obs: bool) -> tuple[bool, Observed, float]:
        """One prefix action: ``replay_step`` where the env has it (no observation built unless
        ``need_obs``; reward 0.0, as the replay protocol's envs pay their sparse reward when the episode
        ends), else ``step`` (its reward). Returns whether the episode ended, the state reached, the reward."""
        if self._replay_step is not None and self._observe is not None:
            terminated, truncated = self._replay_step(action)
            return bool(terminated or truncated), self._observe() if need_obs else None, 0.0
        obs, reward, terminated, truncated, info = self.env.step(action)
        return bool(terminated or truncated), (obs, info), float(reward)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        return self.env.step(action)


class DemoReplayCurriculum(CurriculumStages):
    """Noisy partial replay of demonstrations at every reset, at a settable curriculum stage.

    Args:
        env: the env to wrap; it must not have a ``TimeLimit`` inside (put one outside).
        demos: a :class:`~dgql_envs.demos.DemoSet` or the path of a demo file (a relative path is
            resolved by :func:`dgql_envs.shipped.resolve_demo_path`: working folder, then shipped sets).
        settings: stage, number of stages, noise, attempts and start reuse (:class:`ReplaySettings`).
        env_id: the id the env was made from, checked against the demo set's (``None`` skips).
        env_kwargs: the env's constructor kwargs, checked against the set's recorded ones.
        ignored_kwargs: constructor kwargs that do not change dynamics (skipped in that check).

    ``demos``, ``demo_env_id`` and ``demo_env_kwargs`` (the last two: ``env_id`` and ``env_kwargs``) say
    which demos this env replays and where they replay exactly in its observation, without the
    curriculum: :class:`~dgql_sb3.qtopt.QTOpt` with ``demo_ratio`` and no ``demos`` reads them.

    Example:
        >>> import gymnasium as gym, dgql_envs
        >>> env = gym.make("DGQL/LineGrid-v0", demos="demos/linegrid.npz", curriculum_stage=5)
        >>> obs, info = env.reset(seed=0)
        >>> info["curriculum_stage"], info["replay_steps"]
        (5, 4)
        >>> wrapper = DemoReplayCurriculum(gym.make("DGQL/LineGrid-v0").unwrapped, "demos/linegrid.npz",
        ...                                ReplaySettings(curriculum_stage=19, replay_noise=0.1))
        >>> wrapper.reset(seed=0)[1]["replay_steps"]
        18
    """

    _reseed_env_at_start = True

    def __init__(
        self,
        env: gym.Env[Any, Any],
        demos: DemoSource,
        settings: ReplaySettings | None = None,
        env_id: str | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        ignored_kwargs: Sequence[str] = ("render_mode",),
    ) -> None:
        super().__init__(env)
        settings = ReplaySettings() if settings is None else settings
        if not isinstance(settings, ReplaySettings):
            raise TypeError(f"settings must be a ReplaySettings, got {type(settings).__name__}")
        if isinstance(env.action_space, gym.spaces.Discrete) and settings.replay_noise > 1:
            raise ValueError(
                f"for Discrete actions replay_noise is a probability in [0, 1], got {settings.replay_noise}"
            )
        self.settings = settings
        self.demos = load_demos(resolve_demo_path(demos))
        # Where the demos replay exactly in this env's observation (no curriculum): a learner that also
        # keeps the demos' transitions (QT-Opt's demo_ratio) replays them there.
        self.demo_env_id = env_id
        self.demo_env_kwargs = None if env_kwargs is None else dict(env_kwargs)
        self.demos.check_compatible(
            env_id, env.action_space, env_kwargs, ignored_kwargs, getattr(env.unwrapped, "dynamics_version", None)
        )
        self.num_stages = default_num_stages(self.demos.lengths) if settings.num_stages is None else settings.num_stages
        validate_stage(0, self.num_stages)
        stage = self.num_stages - 1 if settings.curriculum_stage is None else settings.curriculum_stage
        self._stage = validate_stage(stage, self.num_stages)
        self.replay_noise = settings.replay_noise
        self.max_replay_attempts = self.max_attempts = settings.max_replay_attempts
        self._init_loop()
        base = env.unwrapped
        self._restore_state = getattr(base, "restore_state", None)
        # Only straight around the base env may the wrapper call it past the wrappers in between.
        self._scene_only = env is base and getattr(base, "reset_scene", None) is not None
        if (self._restore_state or self._replay_step or self._scene_only) and self._observe is None:
            raise TypeError(
                f"{type(base).__name__} defines restore_state/replay_step/reset_scene but no observe(); "
                "the wrapper needs observe() to read the state reached"
            )
        self._capture_state = getattr(base, "capture_state", None)
        self.start_pool: StartPool | None = None
        if settings.start_pool_size > 0:
            if self._capture_state is None or self._restore_state is None or self._observe is None:
                raise TypeError(
                    f"start_pool_size={settings.start_pool_size} needs an env that can capture and restore its "
                    f"exact state (capture_state, restore_state and observe on env.unwrapped); "
                    f"{type(base).__name__} lacks them: use start_pool_size=0 (one fresh replay per reset)"
                )
            self.start_pool = StartPool(settings.start_pool_size, settings.fresh_replay_share)
        self.total_restored_starts = 0
        self._demo_index = 0
        # Per-demo stages (off: None): one stage per demo and the probabilities of drawing each demo.
        self._demo_stages: np.ndarray | None = None
        self._demo_weights: np.ndarray | None = None
        self._episode_stage = self._stage  # the stage this episode started at (0 after a fallback)

    def set_curriculum_stage(self, stage: int) -> None:
        """Set the stage used from the next reset on (a new stage empties the start pool)."""
        stage = validate_stage(stage, self.num_stages)
        if stage != self._stage and self.start_pool is not None:
            self.start_pool.clear()
        self._stage = stage

    @property
    def demo_lengths(self) -> list[int]:
        """The number of actions of every demo, in the demo set's order."""
        return [int(n) for n in self.demos.lengths]

    @property
    def demo_stages(self) -> list[int] | None:
        """The per-demo stages in use, or ``None`` (one global stage, the paper's curriculum)."""
        return None if self._demo_stages is None else self._demo_stages.tolist()

    def set_demo_stages(self, stages: Sequence[int] | None, weights: Sequence[float] | None = None) -> None:
        """Use per-demo stages from the next reset on (see :mod:`dgql_envs.per_demo`); ``None`` turns them off.

        While they are on, a reset draws demo ``i`` with probability ``weights[i]`` (uniform when
        ``None``) and replays it for ``replay_length(T_i, stages[i], K)`` actions; ``reset()``'s
        ``curriculum_stage`` is that demo's stage, and every step's info carries ``demo_index`` and
        ``demo_stage`` (the stage the episode started at, 0 after a replay fallback), so that whoever
        decides the stages (:class:`~dgql_sb3.CurriculumCallback` with ``per_demo=True``) can tell at
        an episode's end where it started. The global stage is kept and used again once they are off.

        Raises:
            ValueError: a stage out of ``[0, K - 1]``, not one stage (or weight) per demo, weights that
                are not >= 0 with a positive sum, or a wrapper with start reuse (``start_pool_size > 0``).
        """
        if stages is None:
            self._demo_stages = self._demo_weights = None
            return
        if self.start_pool is not None:
            raise ValueError(
                "per-demo stages do not combine with start reuse (the pool holds one stage's starts): "
                "make the env with start_pool_size=0"
            )
        checked = np.array([validate_stage(int(stage), self.num_stages) for stage in stages], dtype=np.int64)
        if len(checked) != len(self.demos):
            raise ValueError(f"set_demo_stages needs one stage per demo ({len(self.demos)}), got {len(checked)}")
        if weights is None:
            probabilities = np.full(len(checked), 1.0 / len(checked))
        else:
            if not is_probability_vector(weights, len(checked)):
                raise ValueError(
                    f"weights must be {len(checked)} finite numbers >= 0 with a positive sum, got {list(weights)!r}"
                )
            probabilities = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
        self._demo_stages, self._demo_weights = checked, probabilities

    def _choose_episode(self) -> tuple[int, np.ndarray | None, int]:
        if self._demo_stages is None:
            self._demo_index = int(self._rng.integers(len(self.demos)))
            self._episode_stage = self._stage
        else:
            self._demo_index = int(self._rng.choice(len(self.demos), p=self._demo_weights))
            self._episode_stage = int(self._demo_stages[self._demo_index])
        demo = self.demos[self._demo_index]
        return demo.reset_seed, demo.initial_state, replay_length(len(demo), self._episode_stage, self.num_stages)

    def _run_prefix(self, steps: int, observed: Observed) -> tuple[bool, int, Observed]:
        ended, taken = False, 0
        record = self._recording  # then every replayed step builds its observation
        before = observation_at(self.env, observed)[0] if record and steps > 0 else None
        for action in self.demos[self._demo_index].actions[:steps]:
            taken += 1
            noisy = noisy_action(action, self.action_space, self.replay_noise, self._rng)
            ended, observed, reward = self._prefix_step(noisy, need_obs=record)
            if record:
                assert observed is not None
                self._record(before, noisy, reward, observed[0])
                before = observed[0]
            if ended:
                break
        return ended, taken, observed

    def _episode_info(self, steps: int, target: int) -> dict[str, Any]:
        info: dict[str, Any] = {"demo_index": self._demo_index, "restored_start": False}
        if self._demo_stages is not None:
            info.update(curriculum_stage=int(self._demo_stages[self._demo_index]), demo_stage=self._episode_stage)
        return info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._demo_stages is not None:  # where the episode started, for the per-demo decision at its end
            info = {**info, "demo_index": self._demo_index, "demo_stage": self._episode_stage}
        return obs, reward, terminated, truncated, info

    def _reuse_start(self) -> tuple[Any, dict[str, Any]] | None:
        if self.start_pool is None or self.start_pool.wants_fresh_replay(self._rng):
            return None
        return self._restore_pooled_start()

    def _start_reached(self, steps: int, fallback: bool) -> None:
        if fallback:
            self._episode_stage = 0
        if self.start_pool is not None and not fallback and steps > 0:
            assert self._capture_state is not None
            self.start_pool.add(self._capture_state(), self._demo_index)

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


def effective_kwargs(env_cls: type, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The constructor kwargs ``env_cls(**kwargs)`` ends up with, defaults filled in."""
    bound = inspect.signature(env_cls).bind(**kwargs)
    bound.apply_defaults()
    return {k: v for k, v in bound.arguments.items() if k != "self"}


def _env_class(env_cls: type[gym.Env[Any, Any]] | str) -> type[gym.Env[Any, Any]]:
    """``env_cls`` itself, or the class a ``"module:Class"`` string names (imported now, not at registration)."""
    if not isinstance(env_cls, str):
        return env_cls
    module_name, _, class_name = env_cls.partition(":")
    if not class_name:
        raise ValueError(f"env_cls must be a class or 'module:Class', got {env_cls!r}")
    return getattr(importlib.import_module(module_name), class_name)  # type: ignore[no-any-return]


#: The kwargs of the registered ids that belong to the curriculum (the rest go to the env itself).
CURRICULUM_KWARGS = ("demos", "shipped_demos", "curriculum_stage", "num_stages", "replay_noise",
                     "max_replay_attempts", "start_pool_size", "fresh_replay_share",
                     # the guide's (dgql_envs.guide.make_guide_env)
                     "guide_horizon", "horizon_episodes")  # fmt: skip


def make_curriculum_env(
    env_cls: type[gym.Env[Any, Any]] | str,
    demo_env_id: str,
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

    Registered as ``"dgql_envs.wrappers:make_curriculum_env"`` with ``env_cls`` as a ``"module:Class"``
    string, so that specs serialise and robosuite is imported only when a BinGrasp id is made.

    Args:
        env_cls: the env class, or ``"module:Class"``.
        demo_env_id: the id demo sets for this env are recorded under (checked on load).
        demos: a demo set or path; wins over ``shipped_demos``.
        shipped_demos: the name of a shipped set (the default of the ``...Replay-v0`` ids).
        curriculum_stage, num_stages, replay_noise, max_replay_attempts, start_pool_size,
            fresh_replay_share: the fields of :class:`ReplaySettings`.
        **env_kwargs: forwarded to ``env_cls`` only.

    Without demos the curriculum settings must stay at their defaults (there is nothing to replay).
    """
    settings = ReplaySettings(
        curriculum_stage, num_stages, replay_noise, max_replay_attempts, start_pool_size, fresh_replay_share
    )
    if demos is None and shipped_demos is not None:
        demos = shipped_demo_path(shipped_demos)
    env_class = _env_class(env_cls)
    env = env_class(**env_kwargs)
    if demos is None:
        if settings != ReplaySettings():
            changed = [f.name for f in dataclasses.fields(settings) if getattr(settings, f.name) != f.default]
            raise ValueError(
                f"{demo_env_id}: {', '.join(changed)} need demos=...; pass a demo file or DemoSet"
            )
        return env
    ignored = ("render_mode", *getattr(env_class, "DEMO_IGNORED_KWARGS", ()))
    return DemoReplayCurriculum(
        env,
        demos,
        settings,
        env_id=demo_env_id,
        env_kwargs=effective_kwargs(env_class, env_kwargs),
        ignored_kwargs=ignored,
    )


def curriculum_on_id(
    env_id: str,
    wrap: Callable[[gym.Env[Any, Any]], CurriculumStages],
    max_episode_steps: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> gym.Env[Any, Any]:
    """``gym.make(env_id, **env_kwargs)`` with a curriculum wrapper inside and the id's ``TimeLimit`` outside.

    The prefix steps happen inside ``reset()``, so a ``TimeLimit`` outside the wrapper does not
    count them. :func:`make_replay_env` and :func:`dgql_envs.guide.make_guide_env` use it.

    Args:
        env_id: any registered id.
        wrap: builds the curriculum wrapper around the env made without its time limit.
        max_episode_steps: the time limit outside; ``None``: the id's own.
        env_kwargs: forwarded to ``gym.make``.
    """
    spec = gym.spec(env_id)
    limit = spec.max_episode_steps
    if max_episode_steps is not None:
        limit = positive_int("max_episode_steps", max_episode_steps)
    env: gym.Env[Any, Any] = wrap(gym.make(dataclasses.replace(spec, max_episode_steps=None), **(env_kwargs or {})))
    if limit is not None:
        env = gym.wrappers.TimeLimit(env, max_episode_steps=limit)
    return env


def make_replay_env(
    env_id: str,
    demos: DemoSource,
    settings: ReplaySettings | None = None,
    max_episode_steps: int | None = None,
    **env_kwargs: Any,
) -> gym.Env[Any, Any]:
    """Any registered Gymnasium id (e.g. ``"FrozenLake-v1"``) with noisy partial demo replay.

    The id's own ``TimeLimit`` is moved outside the replay wrapper so that replayed steps do not
    count against it. ``settings`` (a :class:`ReplaySettings`) are the curriculum's; ``env_kwargs``
    go to ``gym.make``. Demos must come from the same id and kwargs, and the env's
    ``reset(seed=...)`` must reproduce a demo's start.

    Example:
        >>> env = make_replay_env("DGQL/LineGrid-v0", "demos/linegrid.npz", ReplaySettings(curriculum_stage=0))
        >>> env.reset(seed=0)[1]["replay_steps"]
        0
    """
    spec = gym.spec(env_id)

    def wrap(inner: gym.Env[Any, Any]) -> CurriculumStages:
        return DemoReplayCurriculum(
            inner, demos, settings, env_id=spec.id, env_kwargs={**spec.kwargs, **env_kwargs}
        )

    return curriculum_on_id(env_id, wrap, max_episode_steps, env_kwargs)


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
