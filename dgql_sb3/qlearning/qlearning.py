"""Tabular Q-learning in SB3's algorithm shape: ``learn(total_timesteps, callback=...)``, ``predict``, ``save``."""

from __future__ import annotations

import sys
import time
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import ConstantSchedule, LinearSchedule, safe_mean

from dgql_sb3.qlearning.policies import TabularPolicy

SelfQLearning = TypeVar("SelfQLearning", bound="QLearning")


class QLearning(BaseAlgorithm):
    """Watkins' tabular Q-learning (Watkins and Dayan 1992; paper ref. [16]), one update per env step.

    For every transition ``(s, a, r, s')`` of every env, right after the step:
    ``Q[s, a] += alpha * (r + gamma * max_a' Q[s', a'] - Q[s, a])``, with no bootstrap when the
    episode terminated and a bootstrap from the last observation when it was truncated (time
    limit). No replay buffer, no target table: the update the paper's "standard Q-learning" names.

    Behaviour is epsilon-greedy: with probability ``exploration_rate`` a uniformly random action,
    otherwise a greedy one with ties broken uniformly at random (with an all-equal initial table,
    exploration is then a random walk rather than "always action 0"). ``exploration_rate`` decays
    linearly from ``exploration_initial_eps`` to ``exploration_final_eps`` over the first
    ``exploration_fraction`` of ``learn``'s ``total_timesteps``, as in SB3's DQN; equal initial
    and final values give a constant epsilon. ``predict(deterministic=True)`` is greedy with ties
    to the lowest action. All randomness comes from generators seeded by ``seed``.

    The table is ``policy.q_net`` (alias ``q_net``), a :class:`~dgql_sb3.qlearning.QTable` in the
    policy's state dict, so it is saved with the model and :class:`~dgql_sb3.QErrorCallback` reads
    it like a Q-network; :attr:`q_table` is a NumPy view of it. Logged: ``train/learning_rate``,
    ``train/td_error`` (mean |TD error| since the last dump), ``rollout/exploration_rate``.

    Args:
        policy: ``"TabularPolicy"`` or a :class:`TabularPolicy` subclass.
        env: the env (or its id); observations and actions must be ``Discrete``.
        learning_rate: the step size alpha in (0, 1], a float or a schedule of the progress remaining.
        gamma: discount factor in [0, 1).
        initial_value: every ``Q[s, a]`` before learning (0: standard; >= the largest return: optimistic).
        exploration_fraction: fraction of ``total_timesteps`` over which epsilon decays.
        exploration_initial_eps: epsilon at the start.
        exploration_final_eps: epsilon at the end of the decay and after it.
        stats_window_size: episodes averaged in the rollout logs.
        tensorboard_log: tensorboard folder (``None``: none).
        policy_kwargs: extra kwargs of the policy (none are needed).
        verbose: 0 silent, 1 info.
        seed: random seed.
        device: only ``"cpu"`` or ``"auto"`` (a table update is faster on the CPU; ``"auto"`` means CPU).
        _init_setup_model: build the table now.

    Example:
        >>> import gymnasium as gym, dgql_envs
        >>> model = QLearning("TabularPolicy", gym.make("DGQL/LineGrid-v0", length=4), learning_rate=0.5, seed=0)
        >>> model.q_table.shape
        (18, 4)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy

    def __init__(
        self,
        policy: str | type[TabularPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 0.5,
        gamma: float = 0.99,
        initial_value: float = 0.0,
        exploration_fraction: float = 0.0,
        exploration_initial_eps: float = 0.1,
        exploration_final_eps: float = 0.1,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if str(device) not in ("auto", "cpu"):
            raise ValueError(f"tabular Q-learning runs on the CPU; device must be 'cpu' or 'auto', got {device!r}")
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        for name, eps in (("exploration_initial_eps", exploration_initial_eps),
                          ("exploration_final_eps", exploration_final_eps),
                          ("exploration_fraction", exploration_fraction)):  # fmt: skip
            if not 0 <= eps <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {eps}")
        if not callable(learning_rate) and not 0 < learning_rate <= 1:
            raise ValueError(f"learning_rate (the step size alpha) must be in (0, 1], got {learning_rate}")
        super().__init__(
            policy,
            env,
            learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device="cpu",
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(spaces.Discrete,),
        )
        self.gamma = gamma
        self.initial_value = initial_value
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_rate = exploration_initial_eps
        self._td_errors: list[float] = []
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        if not isinstance(self.observation_space, spaces.Discrete):
            raise TypeError(
                f"tabular Q-learning needs a Discrete observation space (one state index), got {self.observation_space}"
            )
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self._rng = np.random.default_rng(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, initial_value=self.initial_value, **self.policy_kwargs
        )
        self.q_net = self.policy.q_net
        self.exploration_schedule: Schedule = (
            LinearSchedule(self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction)
            if self.exploration_fraction > 0
            else ConstantSchedule(self.exploration_final_eps)
        )

    @property
    def q_table(self) -> np.ndarray:
        """The Q-table, ``(n_states, n_actions)``, as a NumPy view (writes change the model)."""
        return self.q_net.table.numpy()

    def _explore(self, states: np.ndarray) -> np.ndarray:
        """Epsilon-greedy actions for a batch of state indices, greedy ties broken at random."""
        rows = self.q_table[states]
        best = rows == rows.max(axis=1, keepdims=True)
        # A uniform pick among the maximal entries: the largest random key wins among them.
        greedy = np.argmax(np.where(best, self._rng.random(rows.shape), -1.0), axis=1)
        random = self._rng.integers(rows.shape[1], size=len(states))
        return np.where(self._rng.random(len(states)) < self.exploration_rate, random, greedy)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy actions (``deterministic=True``) or epsilon-greedy ones at the current ``exploration_rate``."""
        states = np.asarray(observation, dtype=np.int64)
        flat = states.reshape(-1)
        n_states = self.q_table.shape[0]
        if flat.size and (flat.min() < 0 or flat.max() >= n_states):
            raise ValueError(f"observations must be state indices in [0, {n_states - 1}], got {observation!r}")
        # Greedy: the policy's rule (lowest index among ties), read from the table without torch.
        actions = self.q_table[flat].argmax(axis=1) if deterministic else self._explore(flat)
        return (actions if states.ndim else actions[0]), state

    def _update(
        self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_states: np.ndarray,
        dones: np.ndarray, infos: list[dict[str, Any]],
    ) -> None:  # fmt: skip
        alpha = self.lr_schedule(self._current_progress_remaining)
        table = self.q_table
        for i in range(len(states)):
            next_state = next_states[i]
            bootstrap = True
            if dones[i]:
                bootstrap = bool(infos[i].get("TimeLimit.truncated", False))
                next_state = infos[i].get("terminal_observation", next_state)
            target = float(rewards[i]) + (self.gamma * table[int(next_state)].max() if bootstrap else 0.0)
            td_error = target - table[states[i], actions[i]]
            table[states[i], actions[i]] += alpha * td_error
            self._td_errors.append(abs(float(td_error)))

    def learn(
        self: SelfQLearning,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 100,
        tb_log_name: str = "QLearning",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfQLearning:
        """Run epsilon-greedy Q-learning for ``total_timesteps`` env steps; logs every ``log_interval`` episodes."""
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None and self._last_obs is not None
        env = self.env
        callback.on_rollout_start()
        while self.num_timesteps < total_timesteps:
            self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
            states = np.asarray(self._last_obs, dtype=np.int64).reshape(-1)
            actions = self._explore(states)
            new_obs, rewards, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                break
            self._update_info_buffer(infos, dones)
            self._update(states, actions, rewards, np.asarray(new_obs).reshape(-1), dones, infos)
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            finished = int(np.sum(dones))
            for _ in range(finished):
                self._episode_num += 1
                if log_interval is not None and self._episode_num % log_interval == 0:
                    self.dump_logs()
        callback.on_rollout_end()
        callback.on_training_end()
        return self

    def dump_logs(self) -> None:
        """Write the rollout, time and train logs."""
        assert self.ep_info_buffer is not None and self.ep_success_buffer is not None
        elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if len(self.ep_info_buffer) > 0 and len(self.ep_info_buffer[0]) > 0:
            self.logger.record("rollout/ep_rew_mean", safe_mean([info["r"] for info in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([info["l"] for info in self.ep_info_buffer]))
        if len(self.ep_success_buffer) > 0:
            self.logger.record("rollout/success_rate", safe_mean(self.ep_success_buffer))
        self.logger.record("rollout/exploration_rate", self.exploration_rate)
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))
        if self._td_errors:
            self.logger.record("train/td_error", float(np.mean(self._td_errors)))
            self._td_errors = []
        self.logger.dump(step=self.num_timesteps)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "q_net", "_td_errors"]
