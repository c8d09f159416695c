"""Demonstrations into Stable-Baselines3 replay buffers.

A demo set stores actions, rewards and reset seeds, not always observations (and never the
observations of another renderer or image size). :func:`demo_transitions` therefore replays every
demo with zero noise through the real env (the set's id and kwargs, or others given) to
regenerate the observations and rewards, and checks that the replay reproduces the recorded
rewards and success. :func:`add_demos_to_buffer` writes the transitions into an SB3 replay buffer,
either among the online data or, with :class:`DemoMixReplayBuffer`, into a separate demo buffer
sampled at a fixed ratio (RLPD, Ball et al. 2023, https://arxiv.org/abs/2302.02948).

Conventions of the buffers (those of SB3's off-policy algorithms): ``Box`` actions are stored
scaled to ``[-1, 1]``; image observations are stored in the buffer's layout (channel-first when the
algorithm's env is wrapped in ``VecTransposeImage``); the last step of a demo that did not end the
episode is stored as a time-out (``done`` with ``TimeLimit.truncated``), so targets bootstrap
there and n-step returns stop at the demo's end.

:class:`DemoLearnerMixin` gives an algorithm a ``demos`` argument and :meth:`~DemoLearnerMixin.pretrain`
(offline gradient steps on the buffer); BC, CQL and AWAC use it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize

import dgql_envs  # noqa: F401  (registers the DGQL ids the demos were recorded on)
from dgql_envs.demos import DemoMismatchError, DemoSet, load_demos
from dgql_envs.replay import finite_number
from dgql_envs.shipped import resolve_demo_path
from dgql_envs.wrappers import DemoSource, PrefixStep, observation_at, reset_to_start
from dgql_sb3 import demo_cache
from dgql_sb3.pixel_buffer import PixelReplayBuffer


@dataclass(frozen=True)
class DemoTransitions:
    """All transitions of a demo set, replayed through the env, in order.

    Attributes:
        observations: ``(M, *obs_shape)`` observation before each action, as the env emits it; for a
            ``Dict`` observation space (e.g. ``proprioception=True``), a dict of such arrays, one per key.
        actions: ``(M, *action_shape)`` the demo actions, in the env's units.
        rewards: ``(M,)`` rewards of the replay.
        next_observations: ``(M, *obs_shape)`` observation after each action (a dict, like ``observations``).
        terminated: ``(M,)`` the env ended the episode at this step.
        demo_end: ``(M,)`` last step of its demo.
        demo_index: ``(M,)`` index of the demo each transition comes from.
    """

    observations: np.ndarray | dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray | dict[str, np.ndarray]
    terminated: np.ndarray
    demo_end: np.ndarray
    demo_index: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


def demo_transitions(
    demos: DemoSource,
    env_id: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    reward_tolerance: float = 1e-6,
) -> DemoTransitions:
    """Replay every demo with zero noise through the env and return its transitions.

    Each demo starts where :func:`dgql_envs.wrappers.reset_to_start` puts it (the replay wrapper's
    own code: ``env.reset(seed=demo.reset_seed)``, then ``restore_state`` of its exact initial state
    where the env supports it), exactly as it was recorded; the env's time limit is lifted for the replay.

    Args:
        demos: a demo set or the path of one (relative paths: :func:`dgql_envs.shipped.resolve_demo_path`).
        env_id: the env to replay in; ``None`` uses the set's ``env_id``. Another id with the same
            dynamics gives the demos in its observations (e.g. demos recorded on
            ``DGQL/BinGrasp-v0`` replayed in ``DGQL/BinGraspState-v0``).
        env_kwargs: kwargs for ``gym.make``; ``None`` uses the set's recorded ``env_kwargs`` when
            ``env_id`` is ``None`` and the id's defaults otherwise.
        reward_tolerance: largest allowed difference between recorded and replayed rewards.

    With a cache folder set (``DGQL_DEMO_CACHE``, or :func:`dgql_sb3.demo_cache.transitions_cache`), a replay
    that passed its checks is stored there and the same replay later is loaded instead (:mod:`dgql_sb3.demo_cache`).

    Raises:
        DemoMismatchError: the replay does not reproduce a demo: different rewards, a different
            success, or an episode that ends before the demo does.
    """
    demo_set: DemoSet = load_demos(resolve_demo_path(demos))
    if env_id is None:
        env_id, kwargs = demo_set.env_id, dict(demo_set.env_kwargs if env_kwargs is None else env_kwargs)
    else:
        kwargs = dict(env_kwargs or {})
    folder = demo_cache.cache_folder()
    if folder is None:
        return _replayed(demo_set, env_id, kwargs, reward_tolerance)
    key = demo_cache.cache_key(demo_set, env_id, kwargs, reward_tolerance)
    cached = demo_cache.load_cached(folder, key)
    if cached is not None:
        return DemoTransitions(**cached)
    transitions = _replayed(demo_set, env_id, kwargs, reward_tolerance)
    demo_cache.store(folder, key, {name: getattr(transitions, name) for name in demo_cache.FIELDS})
    return transitions


def _replayed(demo_set: DemoSet, env_id: str, kwargs: dict[str, Any], reward_tolerance: float) -> DemoTransitions:
    """:func:`demo_transitions` without the cache: every demo through ``env_id(**kwargs)``, checked."""
    spec = dataclasses.replace(gym.spec(env_id), max_episode_steps=None)
    env = gym.make(spec, **kwargs)
    demo_set.check_compatible(None, env.action_space, dynamics_version=getattr(env.unwrapped, "dynamics_version", None))
    columns: dict[str, list[Any]] = {
        name: [] for name in ("obs", "act", "rew", "next", "term", "end", "index")
    }
    try:
        for index, demo in enumerate(demo_set):
            observed = reset_to_start(env, demo.reset_seed, demo.initial_state)
            obs, info = observation_at(env, observed)
            terminated = truncated = False
            rewards = []
            for step, action in enumerate(demo.actions):
                if terminated or truncated:
                    raise DemoMismatchError(
                        f"demo {index} has {len(demo)} actions but replaying it in {env_id!r} ended after "
                        f"{step}: "
                        "the demo was recorded with other dynamics (env kwargs) or another version"
                    )
                next_obs, reward, terminated, truncated, info = env.step(action)
                columns["obs"].append(obs)
                columns["act"].append(action)
                columns["next"].append(next_obs)
                columns["term"].append(terminated)
                columns["end"].append(step == len(demo) - 1)
                columns["index"].append(index)
                rewards.append(float(reward))
                obs = next_obs
            if np.max(np.abs(np.asarray(rewards) - demo.rewards)) > reward_tolerance:
                raise DemoMismatchError(
                    f"replaying demo {index} in {env_id!r} gave rewards that differ from the recorded ones "
                    f"(sum {sum(rewards):.4g} vs {demo.rewards.sum():.4g}); the env is not the one recorded"
                )
            replayed_success = bool(info.get("is_success", terminated))
            if replayed_success != bool(demo.success):
                raise DemoMismatchError(
                    f"demo {index} is recorded as success={demo.success} but its replay in {env_id!r} "
                    f"gives success={replayed_success}"
                )
            columns["rew"].extend(rewards)
    finally:
        env.close()
    return DemoTransitions(
        observations=_stacked(columns["obs"]),
        actions=np.asarray(columns["act"]),
        rewards=np.asarray(columns["rew"], dtype=np.float32),
        next_observations=_stacked(columns["next"]),
        terminated=np.asarray(columns["term"], dtype=bool),
        demo_end=np.asarray(columns["end"], dtype=bool),
        demo_index=np.asarray(columns["index"], dtype=np.int64),
    )


def _stacked(observations: list[Any]) -> np.ndarray | dict[str, np.ndarray]:
    """A list of observations as one array, or as one array per key for ``Dict`` observations."""
    if observations and isinstance(observations[0], dict):
        return {key: np.asarray([obs[key] for obs in observations]) for key in observations[0]}
    return np.asarray(observations)


def _to_buffer_layout(
    observations: np.ndarray | dict[str, np.ndarray], buffer: ReplayBuffer
) -> np.ndarray | dict[str, np.ndarray]:
    """Observations in the buffer's layout: channel-last images become channel-first if it expects so."""
    if isinstance(observations, dict) or isinstance(buffer.obs_shape, dict):
        shapes = buffer.obs_shape
        if not isinstance(observations, dict) or not isinstance(shapes, dict) or set(observations) != set(shapes):
            keys = sorted(observations) if isinstance(observations, dict) else "one array"
            raise ValueError(
                f"demo observations have keys {keys} but the replay buffer stores "
                f"{sorted(shapes) if isinstance(shapes, dict) else 'one array'}; the demos come from an env "
                "with another observation space"
            )
        return {key: _array_to_layout(value, tuple(shapes[key]), buffer) for key, value in observations.items()}
    return _array_to_layout(observations, tuple(buffer.obs_shape), buffer)


def _array_to_layout(observations: np.ndarray, shape: tuple[int, ...], buffer: ReplayBuffer) -> np.ndarray:
    if isinstance(buffer.observation_space, spaces.Discrete):
        return observations.reshape(len(observations), *shape)
    if observations.shape[1:] == shape:
        return observations
    if observations.ndim == 4 and (observations.shape[3], *observations.shape[1:3]) == shape:
        return np.transpose(observations, (0, 3, 1, 2))
    raise ValueError(
        f"demo observations have shape {observations.shape[1:]} but the replay buffer stores {shape}; "
        "the demos come from an env with another observation space"
    )


def _to_buffer_actions(actions: np.ndarray, action_space: spaces.Space) -> np.ndarray:
    """Actions as SB3's off-policy algorithms store them: ``Box`` scaled to ``[-1, 1]``."""
    if isinstance(action_space, spaces.Box):
        low, high = action_space.low, action_space.high
        return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)
    return actions


def add_transitions(buffer: ReplayBuffer, transitions: DemoTransitions) -> int:
    """Write demo transitions into an SB3 ``ReplayBuffer`` (or subclass); return how many were written.

    A buffer with ``n_envs > 1`` is filled ``n_envs`` transitions per row; a last, partial row is
    padded with transitions from the start of the set (a few demo transitions appear twice).

    ``Dict`` observations (e.g. ``proprioception=True``) go into a ``DictReplayBuffer`` or a
    :class:`~dgql_sb3.pixel_buffer.PixelReplayBuffer` made for the same ``Dict`` space.

    Raises:
        ValueError: a buffer with ``optimize_memory_usage`` (it derives the next observation from
            the next row, which demo rows do not follow), or observations that do not fit the buffer.
    """
    if buffer.optimize_memory_usage:
        raise ValueError(
            "demos cannot go into a replay buffer with optimize_memory_usage=True; use "
            "DemoMixReplayBuffer (its demo part is a plain buffer) or optimize_memory_usage=False"
        )
    count = len(transitions)
    if count == 0:
        return 0
    obs = _to_buffer_layout(transitions.observations, buffer)
    next_obs = _to_buffer_layout(transitions.next_observations, buffer)
    actions = _to_buffer_actions(transitions.actions, buffer.action_space)
    n_envs = buffer.n_envs
    rows = -(-count // n_envs)
    order = np.arange(rows * n_envs) % count
    for row in range(rows):
        idx = order[row * n_envs : (row + 1) * n_envs]
        timeouts = transitions.demo_end[idx] & ~transitions.terminated[idx]
        buffer.add(  # a DictReplayBuffer's add takes the dicts (SB3 types it as the base class's)
            {key: value[idx] for key, value in obs.items()} if isinstance(obs, dict) else obs[idx],  # type: ignore[arg-type]
            {key: value[idx] for key, value in next_obs.items()} if isinstance(next_obs, dict) else next_obs[idx],  # type: ignore[arg-type]
            actions[idx],
            transitions.rewards[idx],
            transitions.terminated[idx] | transitions.demo_end[idx],
            [{"TimeLimit.truncated": bool(t)} for t in timeouts],
        )
    return count


def prefix_transitions(prefixes: list[list[PrefixStep]], action_space: spaces.Space) -> DemoTransitions:
    """A curriculum's recorded prefixes (:meth:`~dgql_envs.wrappers.CurriculumStages.pop_prefix_transitions`)
    as transitions.

    None of a prefix's steps ended the episode; its last one is marked ``demo_end`` (stored as a
    time-out by :func:`add_transitions`, so its target bootstraps from where the learner took over).
    ``Box`` actions are clipped to the space, as the env clips what it executes.
    """
    steps = [step for prefix in prefixes for step in prefix]
    ends = [index == len(prefix) - 1 for prefix in prefixes for index in range(len(prefix))]
    actions = np.asarray([step[1] for step in steps])
    if isinstance(action_space, spaces.Box):
        actions = np.clip(actions.reshape(len(steps), *action_space.shape), action_space.low, action_space.high)
    return DemoTransitions(
        observations=_stacked([step[0] for step in steps]),
        actions=actions,
        rewards=np.asarray([step[2] for step in steps], dtype=np.float32),
        next_observations=_stacked([step[3] for step in steps]),
        terminated=np.zeros(len(steps), dtype=bool),
        demo_end=np.asarray(ends, dtype=bool),
        demo_index=np.asarray([i for i, prefix in enumerate(prefixes) for _ in prefix], dtype=np.int64),
    )


class _DemoMix:
    """The demo part and the mixed sampling of :class:`DemoMixReplayBuffer` and :class:`PixelDemoMixReplayBuffer`."""

    demo_ratio: float
    demo_buffer: ReplayBuffer | None
    #: The class of the demo part (a plain SB3 buffer, or a frame-once one for images).
    demo_part_class: type[ReplayBuffer] = ReplayBuffer

    def __init__(self, *args: Any, demo_ratio: float = 0.5, **kwargs: Any) -> None:
        demo_ratio = finite_number("demo_ratio", demo_ratio, low=0.0, high=1.0)
        super().__init__(*args, **kwargs)  # the buffer's own arguments (SB3's, or the pixel buffer's)
        self.demo_ratio = float(demo_ratio)
        self.demo_buffer = None

    def add_demos(self, transitions: DemoTransitions) -> int:
        """Put ``transitions`` in the demo part (replacing earlier demos); return how many."""
        online: ReplayBuffer = self  # type: ignore[assignment]
        self.demo_buffer = self.demo_part_class(
            max(len(transitions), 1) + 1,
            online.observation_space,
            online.action_space,
            device=online.device,
            n_envs=1,
            handle_timeout_termination=online.handle_timeout_termination,
        )
        return add_transitions(self.demo_buffer, transitions)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> Any:
        online: ReplayBuffer = super()  # type: ignore[assignment]
        demo_size = 0 if self.demo_buffer is None else self.demo_buffer.size()
        if demo_size == 0:
            return online.sample(batch_size, env=env)
        assert self.demo_buffer is not None
        n_demo = batch_size if self.size() == 0 else int(round(batch_size * self.demo_ratio))  # type: ignore[attr-defined]
        if n_demo == 0:
            return online.sample(batch_size, env=env)
        demo = self.demo_buffer.sample(n_demo, env=env)
        if n_demo == batch_size:
            return demo
        return _concatenated(online.sample(batch_size - n_demo, env=env), demo)


def _concatenated(first: Any, second: Any) -> Any:
    """Two batches of 1-step samples as one (``Dict`` observations key by key)."""

    def cat(a: Any, b: Any) -> Any:
        return {key: th.cat([a[key], b[key]]) for key in a} if isinstance(a, dict) else th.cat([a, b])

    # Both parts are plain 1-step buffers (no n-step discounts), so the first five fields are all there is.
    return type(first)(*(cat(a, b) for a, b in zip(first[:5], second[:5], strict=True)))


class DemoMixReplayBuffer(_DemoMix, ReplayBuffer):
    """A replay buffer with a separate demo buffer; each batch holds a fixed fraction of demo transitions.

    As in RLPD: ``round(batch_size * demo_ratio)`` samples come from the demos, the rest from the
    online data (all from the demos while there is no online data yet). Pass it as
    ``replay_buffer_class=DemoMixReplayBuffer, replay_buffer_kwargs={"demo_ratio": 0.5}``; the
    demo part is sized to the demos when they are added (:meth:`add_demos`). For image
    observations the algorithms of dgql build :class:`PixelDemoMixReplayBuffer` instead
    (:func:`frame_once_buffer_class`).

    Args:
        buffer_size: capacity of the online part.
        observation_space: the observation space.
        action_space: the action space.
        device: torch device of the samples.
        n_envs: number of envs adding online data.
        optimize_memory_usage: for the online part only.
        handle_timeout_termination: see SB3's ``ReplayBuffer``.
        demo_ratio: fraction of each batch drawn from the demos, in ``[0, 1]``.
    """


class PixelDemoMixReplayBuffer(_DemoMix, PixelReplayBuffer):
    """:class:`DemoMixReplayBuffer` for camera frames: both parts store about one ``uint8`` frame a transition.

    The online part is a :class:`~dgql_sb3.pixel_buffer.PixelReplayBuffer` (refused before allocating
    when a full one would not fit in memory), and so is the demo part: a 200,000-transition buffer
    of 64 px RGB frames takes ~2.5 GB instead of SB3's ~4.9 GB. Samples are the same transitions
    :class:`DemoMixReplayBuffer` gives (``uint8`` frames, channel-first), also for ``Dict``
    observations with one image entry (``proprioception=True``).

    Args:
        buffer_size: capacity of the online part.
        observation_space: an image ``Box`` (``uint8``), or a ``Dict`` with exactly one image entry.
        action_space: the action space.
        device: torch device of the samples.
        n_envs: number of envs adding online data.
        optimize_memory_usage: must be False (see :class:`~dgql_sb3.pixel_buffer.PixelReplayBuffer`).
        handle_timeout_termination: see SB3's ``ReplayBuffer``.
        store_terminal_frames: see :class:`~dgql_sb3.pixel_buffer.PixelReplayBuffer`.
        demo_ratio: fraction of each batch drawn from the demos, in ``[0, 1]``.
    """

    demo_part_class = PixelReplayBuffer


def frame_once_buffer_class(
    buffer_class: type[ReplayBuffer] | None, observation_space: spaces.Space, optimize_memory_usage: bool = False
) -> type[ReplayBuffer] | None:
    """The replay buffer class an off-policy algorithm builds: for images, one that stores each frame once.

    With image observations (or a ``Dict`` with an image) ``None`` (SB3's choice) becomes
    :class:`~dgql_sb3.pixel_buffer.PixelReplayBuffer` and :class:`DemoMixReplayBuffer` becomes
    :class:`PixelDemoMixReplayBuffer`; state observations, ``optimize_memory_usage=True`` (SB3's own
    one-frame layout) and any other class keep ``buffer_class``. QT-Opt (and CQL-QT-Opt) and AWAC
    call it when they build their buffer.
    """
    from dgql_sb3.qtopt.encoders import has_image  # here: the qtopt package imports this module

    if optimize_memory_usage or not has_image(observation_space):
        return buffer_class
    if buffer_class is None:
        return PixelReplayBuffer
    if buffer_class is DemoMixReplayBuffer:
        return PixelDemoMixReplayBuffer
    return buffer_class


def add_demos_to_buffer(
    buffer: ReplayBuffer,
    demos: DemoSource | DemoTransitions,
    env_id: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> int:
    """Replay ``demos`` (see :func:`demo_transitions`) and add them to ``buffer``; return how many.

    A :class:`DemoMixReplayBuffer` (or :class:`PixelDemoMixReplayBuffer`) receives them in its demo part, any
    other buffer among its data.
    """
    transitions = demos if isinstance(demos, DemoTransitions) else demo_transitions(demos, env_id, env_kwargs)
    if isinstance(buffer, _DemoMix):
        return buffer.add_demos(transitions)
    return add_transitions(buffer, transitions)


SelfDemoLearner = TypeVar("SelfDemoLearner", bound="DemoLearnerMixin")


def demo_mix_buffer(
    demo_ratio: float | None,
    replay_buffer_class: type[ReplayBuffer] | None,
    replay_buffer_kwargs: dict[str, Any] | None,
) -> tuple[type[ReplayBuffer] | None, dict[str, Any] | None]:
    """The replay buffer class and kwargs of an algorithm's ``demo_ratio`` argument.

    ``None`` keeps the given buffer; a ratio in ``[0, 1]`` gives a :class:`DemoMixReplayBuffer` that
    draws that fraction of every batch from the demos (a YAML then says ``demo_ratio: 0.5`` instead
    of naming a buffer class).

    Raises:
        ValueError: a ratio with another ``replay_buffer_class``, or a ratio given twice.
    """
    if demo_ratio is None:
        return replay_buffer_class, replay_buffer_kwargs
    ratio = finite_number("demo_ratio", demo_ratio, low=0.0, high=1.0)
    if replay_buffer_class not in (None, DemoMixReplayBuffer, PixelDemoMixReplayBuffer):
        assert replay_buffer_class is not None
        raise ValueError(
            f"demo_ratio={demo_ratio} uses a DemoMixReplayBuffer (or PixelDemoMixReplayBuffer); it cannot go "
            f"with replay_buffer_class={replay_buffer_class.__name__}"
        )
    if replay_buffer_kwargs and "demo_ratio" in replay_buffer_kwargs:
        raise ValueError("demo_ratio is given both as an argument and in replay_buffer_kwargs; give it once")
    return replay_buffer_class or DemoMixReplayBuffer, {**(replay_buffer_kwargs or {}), "demo_ratio": ratio}


class DemoLearnerMixin:
    """Demos for an off-policy algorithm: added to its replay buffer once, before learning or pretraining.

    The algorithm sets ``self.demos`` (a demo set, a path, or ``None``) and, optionally,
    ``self.demo_env_id``/``self.demo_env_kwargs`` (where to replay them; ``None``: the set's own).
    After ``load`` the demos are added again at the next ``learn``/``pretrain`` (a fresh buffer).
    """

    demos: DemoSource | DemoTransitions | None
    demo_env_id: str | None = None
    demo_env_kwargs: dict[str, Any] | None = None
    replay_buffer: ReplayBuffer | None
    num_demo_transitions: int = 0
    _demos_added: bool = False

    def _demo_source(self) -> tuple[DemoSource | DemoTransitions | None, str | None, dict[str, Any] | None]:
        """The demos to add and where to replay them: ``self.demos``, ``self.demo_env_id``, ``self.demo_env_kwargs``."""
        return self.demos, self.demo_env_id, self.demo_env_kwargs

    def _add_demos_once(self) -> None:
        if self._demos_added:
            return
        demos, env_id, env_kwargs = self._demo_source()
        if demos is None:
            return
        assert self.replay_buffer is not None
        transitions = (
            demos if isinstance(demos, DemoTransitions) else demo_transitions(demos, env_id, env_kwargs)
        )  # fmt: skip
        self._count_in_normalizer(transitions)
        self.num_demo_transitions = add_demos_to_buffer(self.replay_buffer, transitions)
        self._demos_added = True

    def _count_in_normalizer(self, transitions: DemoTransitions) -> None:
        """Behind a training VecNormalize, the demos' observations count in its statistics.

        Before any gradient step on them: offline pre-training would otherwise see raw inputs
        "normalized" by statistics of one reset observation (or of none).
        """
        vec_normalize = getattr(self, "_vec_normalize_env", None)
        if vec_normalize is not None and vec_normalize.training and vec_normalize.norm_obs:
            if not isinstance(transitions.observations, np.ndarray):
                raise TypeError("VecNormalize statistics from demos need array observations (not dicts)")
            vec_normalize.obs_rms.update(np.concatenate([transitions.observations, transitions.next_observations]))

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        self._add_demos_once()
        return result

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_demos_added"]  # type: ignore[misc]

    def pretrain(
        self: SelfDemoLearner, gradient_steps: int, batch_size: int | None = None
    ) -> SelfDemoLearner:
        """Offline training: ``gradient_steps`` updates on the replay buffer (before online data: the demos).

        Records under ``train/`` like online training (into a silent logger if ``learn`` has not set one).
        A learning-rate *schedule* (rl_zoo3's ``lin_X``, any callable) runs over these updates: SB3's
        progress remaining goes from 1 to ``1 / gradient_steps``, one update at a time (a constant rate:
        all updates in one ``train`` call, as before).
        """
        if gradient_steps < 1:
            raise ValueError(f"gradient_steps must be >= 1, got {gradient_steps}")
        if self._demo_source()[0] is None and (self.replay_buffer is None or self.replay_buffer.size() == 0):
            raise ValueError(
                "pretrain needs demos=... (or a filled replay buffer): there is nothing to learn from"
            )
        self._add_demos_once()
        if getattr(self, "_logger", None) is None:
            # Not set_logger: that would stop a later learn() from setting up its own logger.
            self._logger = Logger(folder=None, output_formats=[])
        size = batch_size if batch_size is not None else self.batch_size  # type: ignore[attr-defined]
        if not callable(self.learning_rate):  # type: ignore[attr-defined]
            self.train(gradient_steps=gradient_steps, batch_size=size)  # type: ignore[attr-defined]
            return self
        for done in range(gradient_steps):
            self._current_progress_remaining = 1.0 - done / gradient_steps
            self.train(gradient_steps=1, batch_size=size)  # type: ignore[attr-defined]
        return self
