"""AWAC: advantage-weighted actor-critic, offline pre-training on demos then online fine-tuning."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F

from dgql_envs.replay import finite_number
from dgql_envs.wrappers import DemoSource
from dgql_sb3.awac.policies import (
    AWACActor,
    AWACPolicy,
    CnnPolicy,
    DiscreteQNetwork,
    MlpPolicy,
    MultiInputPolicy,
)
from dgql_sb3.buffers import DemoLearnerMixin, demo_mix_buffer, frame_once_buffer_class
from dgql_sb3.qtopt.encoders import ShiftAugmentationMixin
from dgql_sb3.qtopt.policies import ContinuousQNetwork

SelfAWAC = TypeVar("SelfAWAC", bound="AWAC")


class AWAC(ShiftAugmentationMixin, DemoLearnerMixin, OffPolicyAlgorithm):
    """Advantage-weighted actor-critic (Nair et al. 2020), for ``Discrete`` and ``Box`` actions.

    Paper: https://arxiv.org/abs/2006.09359 (Algorithm 1). The critic is trained by TD with the
    policy's expected target value ``r + gamma (1 - d) E_{a'~pi}[min_i Q'_i(s', a')]``; the actor by
    weighted maximum likelihood of the buffer actions, weight ``exp(A(s, a) / awac_lambda)``
    (clipped at ``max_weight``) with ``A(s, a) = min_i Q_i(s, a) - E_{a'~pi}[min_i Q_i(s, a')]``.
    Expectations are exact for ``Discrete`` actions and use ``n_action_samples`` samples for ``Box``.
    AW-Opt (paper ref. [8]) builds on this actor-critic.

    Demos (``demos=...``) go into the replay buffer before learning; the first ``learn`` starts
    with ``offline_steps`` gradient steps on them (offline pre-training), then fine-tunes online
    on demos plus new data. :meth:`pretrain` runs offline steps explicitly.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or an :class:`AWACPolicy` subclass.
        env: the env (or its id).
        demos: demo set (or path) added to the replay buffer; ``None``: none.
        offline_steps: gradient steps on the demos at the start of the first ``learn``.
        awac_lambda: temperature of the advantage weights.
        max_weight: clip of the advantage weights.
        n_action_samples: policy samples per state for expectations over ``Box`` actions.
        learning_rate: learning rate of actor and critic.
        buffer_size: replay buffer capacity.
        learning_starts: env steps of uniform random actions before learning (0: the offline policy acts).
        batch_size: minibatch size.
        tau: Polyak coefficient of the target critic.
        gamma: discount factor.
        train_freq: update every this many steps (or ``(n, "episode")``).
        gradient_steps: gradient steps per update.
        replay_buffer_class: replay buffer class (e.g. :class:`~dgql_sb3.buffers.DemoMixReplayBuffer`).
        replay_buffer_kwargs: its kwargs.
        demo_env_id: env to replay the demos in (``None``: the set's id).
        demo_env_kwargs: its kwargs (``None``: the set's recorded kwargs).
        demo_ratio: fraction of each batch drawn from the demos (a
            :class:`~dgql_sb3.buffers.DemoMixReplayBuffer`); ``None``: demos among the online data.
        augmentation_pad: image observations only: DrQ's random shifts by up to this many pixels on
            ``s`` and ``s'`` in every gradient step (offline ones too), as QT-Opt's
            (:func:`~dgql_sb3.qtopt.encoders.shifted_samples`); 0 (default) turns it off.
        stats_window_size: episodes averaged in the rollout logs.
        tensorboard_log: tensorboard folder (``None``: none).
        policy_kwargs: kwargs of the policy (``net_arch``, ``n_critics``, ...).
        verbose: 0 silent, 1 info, 2 debug.
        seed: random seed.
        device: torch device.
        _init_setup_model: build the networks now.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: AWACPolicy
    actor: AWACActor
    critic: ContinuousQNetwork | DiscreteQNetwork
    critic_target: ContinuousQNetwork | DiscreteQNetwork

    def __init__(
        self,
        policy: str | type[AWACPolicy],
        env: GymEnv | str,
        demos: DemoSource | None = None,
        offline_steps: int = 0,
        awac_lambda: float = 1.0,
        max_weight: float = 100.0,
        n_action_samples: int = 4,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 0,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        demo_env_id: str | None = None,
        demo_env_kwargs: dict[str, Any] | None = None,
        demo_ratio: float | None = None,
        augmentation_pad: int = 0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        for name, value in (("awac_lambda", awac_lambda), ("max_weight", max_weight)):
            if finite_number(name, value) <= 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if n_action_samples < 1 or offline_steps < 0:
            raise ValueError(
                f"need n_action_samples >= 1 and offline_steps >= 0, got {n_action_samples}, {offline_steps}"
            )
        self.demo_ratio = demo_ratio
        buffer_class, buffer_kwargs = demo_mix_buffer(demo_ratio, replay_buffer_class, replay_buffer_kwargs)
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            replay_buffer_class=buffer_class,
            replay_buffer_kwargs=buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Discrete, spaces.Box),
            support_multi_env=True,
        )
        self.demos = demos
        self.demo_env_id = demo_env_id
        self.demo_env_kwargs = demo_env_kwargs
        self.offline_steps = offline_steps
        self.awac_lambda = float(awac_lambda)
        self.max_weight = float(max_weight)
        self.n_action_samples = n_action_samples
        self._init_augmentation(augmentation_pad, env)
        self.offline_done = False
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        # image observations: a buffer that keeps each frame once (a demo-mix one with demo_ratio)
        self.replay_buffer_class = frame_once_buffer_class(
            self.replay_buffer_class, self.observation_space, self.optimize_memory_usage
        )
        super()._setup_model()
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self._setup_augmentation()
        self._demos_added = False

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)
        if self.offline_steps > 0 and not self.offline_done:
            if self.demos is None and self.replay_buffer is not None and self.replay_buffer.size() == 0:
                raise ValueError(
                    "offline_steps > 0 needs demos=... (or a filled replay buffer) to pre-train on"
                )
            self.train(self.offline_steps, self.batch_size)
            self.offline_done = True
        return result

    def _expected_min_q(
        self,
        critic: ContinuousQNetwork | DiscreteQNetwork,
        obs: PyTorchObs,
        dist: th.distributions.Distribution,
    ) -> th.Tensor:
        """``E_{a~pi}[min_i Q_i(s, a)]``, shape ``(B,)``: exact for ``Discrete``, sampled for ``Box``."""
        if isinstance(critic, DiscreteQNetwork):
            assert isinstance(dist, th.distributions.Categorical)
            return (dist.probs * critic.q_all(obs).min(dim=0).values).sum(dim=1)
        actions = dist.sample((self.n_action_samples,)).clamp(-1.0, 1.0).transpose(0, 1)  # (B, K, A)
        parts = critic.state_parts(critic.features(obs))
        return critic.q_from_parts(parts, actions).min(dim=0).values.mean(dim=1)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        critic_losses, actor_losses, advantages, weights_mean = [], [], [], []
        for _ in range(gradient_steps):
            data = self._sample_replay(batch_size)
            discounts = data.discounts if data.discounts is not None else self.gamma
            with th.no_grad():
                next_value = self._expected_min_q(
                    self.critic_target,
                    data.next_observations,
                    self.actor.distribution(data.next_observations),
                )
                target_q = data.rewards.squeeze(1) + (1 - data.dones.squeeze(1)) * discounts * next_value
            current_q = self.critic(data.observations, data.actions)  # (n_critics, B)
            critic_loss = (
                F.mse_loss(current_q, target_q.expand_as(current_q), reduction="none").mean(dim=1).sum()
            )
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            dist = self.actor.distribution(data.observations)
            with th.no_grad():
                # Advantage of the buffer action over the current policy, under the updated critic.
                q_data = self.critic(data.observations, data.actions).min(dim=0).values
                advantage = q_data - self._expected_min_q(self.critic, data.observations, dist)
                weights = th.exp(advantage / self.awac_lambda).clamp(max=self.max_weight)
            actor_loss = -(weights * self.actor.log_prob(dist, data.actions)).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            critic_losses.append(critic_loss.item())
            actor_losses.append(actor_loss.item())
            advantages.append(advantage.mean().item())
            weights_mean.append(weights.mean().item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", float(np.mean(critic_losses)))
        self.logger.record("train/actor_loss", float(np.mean(actor_losses)))
        self.logger.record("train/advantage_mean", float(np.mean(advantages)))
        self.logger.record("train/weight_mean", float(np.mean(weights_mean)))

    def learn(
        self: SelfAWAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "AWAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfAWAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "critic", "critic_target", "augment"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer"], []
