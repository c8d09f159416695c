"""Conservative Q-learning (Kumar et al. 2020) on top of DQN (``Discrete``) and QT-Opt (``Box``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule
from stable_baselines3.dqn import DQN
from stable_baselines3.dqn.policies import CnnPolicy as DQNCnnPolicy
from stable_baselines3.dqn.policies import DQNPolicy
from stable_baselines3.dqn.policies import MlpPolicy as DQNMlpPolicy
from stable_baselines3.dqn.policies import MultiInputPolicy as DQNMultiInputPolicy
from torch.nn import functional as F

from dgql_envs.replay import finite_number
from dgql_envs.wrappers import DemoSource
from dgql_sb3.buffers import DemoLearnerMixin, demo_mix_buffer
from dgql_sb3.qtopt import QTOpt, QTOptPolicy


def _check_alpha(cql_alpha: float) -> None:
    finite_number("cql_alpha (0 is plain Q-learning)", cql_alpha, low=0.0)


def _check_q_bounds(q_bounds: Sequence[float] | None) -> tuple[float, float] | None:
    if q_bounds is None:
        return None
    if isinstance(q_bounds, (str, bytes)) or not isinstance(q_bounds, Sequence) or len(q_bounds) != 2:
        raise ValueError(f"q_bounds must be None or [low, high] (the range of returns), got {q_bounds!r}")
    low = finite_number("q_bounds[0] (the lowest return)", q_bounds[0])
    high = finite_number("q_bounds[1] (the highest return)", q_bounds[1])
    if not low < high:
        raise ValueError(f"q_bounds must have low < high, got {q_bounds!r}")
    return (low, high)


class CQLDQN(DemoLearnerMixin, DQN):
    """DQN plus the CQL(H) penalty ``alpha E_s[logsumexp_a Q(s, a) - Q(s, a_data)]``; demos and online data.

    Paper: https://arxiv.org/abs/2006.04779 (eq. 4). The penalty lowers the Q-values of actions
    that the data does not take relative to those it does. Demos (``demos=...``) are replayed
    into the replay buffer before learning (or, with
    :class:`~dgql_sb3.buffers.DemoMixReplayBuffer`, into its demo part); :meth:`pretrain` trains
    offline on them first. All other arguments are DQN's.

    Args:
        policy: DQN policy (``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"``).
        env: the env (or its id); ``Discrete`` actions.
        demos: demo set (or path) added to the replay buffer; ``None``: none.
        cql_alpha: weight of the conservative penalty (0 is plain DQN).
        demo_env_id: env to replay the demos in (``None``: the set's id).
        demo_env_kwargs: its kwargs (``None``: the set's recorded kwargs).
        demo_ratio: fraction of each batch drawn from the demos (a
            :class:`~dgql_sb3.buffers.DemoMixReplayBuffer`); ``None``: demos among the online data.
        others: as :class:`stable_baselines3.DQN`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": DQNMlpPolicy,
        "CnnPolicy": DQNCnnPolicy,
        "MultiInputPolicy": DQNMultiInputPolicy,
    }

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        demos: DemoSource | None = None,
        cql_alpha: float = 1.0,
        demo_env_id: str | None = None,
        demo_env_kwargs: dict[str, Any] | None = None,
        demo_ratio: float | None = None,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        _check_alpha(cql_alpha)
        self.demos = demos
        self.cql_alpha = float(cql_alpha)
        self.demo_env_id = demo_env_id
        self.demo_env_kwargs = demo_env_kwargs
        self.demo_ratio = demo_ratio
        buffer_class, buffer_kwargs = demo_mix_buffer(demo_ratio, replay_buffer_class, replay_buffer_kwargs)
        super().__init__(
            policy, env, learning_rate, buffer_size, learning_starts, batch_size, tau, gamma, train_freq,
            gradient_steps, buffer_class, buffer_kwargs, optimize_memory_usage, n_steps,
            target_update_interval, exploration_fraction, exploration_initial_eps, exploration_final_eps,
            max_grad_norm, stats_window_size, tensorboard_log, policy_kwargs, verbose, seed, device,
            _init_setup_model,
        )  # fmt: skip

    def _setup_model(self) -> None:
        super()._setup_model()
        self._demos_added = False

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses, td_losses, penalties = [], [], []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = data.discounts if data.discounts is not None else self.gamma
            with th.no_grad():
                next_q = self.q_net_target(data.next_observations).max(dim=1).values.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * discounts * next_q
            all_q = self.q_net(data.observations)
            current_q = th.gather(all_q, dim=1, index=data.actions.long())
            td_loss = F.smooth_l1_loss(current_q, target_q)
            # CQL(H): soft maximum over all actions pushed down, the data action pushed up.
            penalty = (th.logsumexp(all_q, dim=1) - current_q.squeeze(1)).mean()
            loss = td_loss + self.cql_alpha * penalty
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            losses.append(loss.item())
            td_losses.append(td_loss.item())
            penalties.append(penalty.item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))
        self.logger.record("train/td_loss", float(np.mean(td_losses)))
        self.logger.record("train/cql_penalty", float(np.mean(penalties)))


class CQLQTOpt(QTOpt):
    """QT-Opt with the CQL(H) penalty for ``Box`` actions, on demos plus online data.

    The logsumexp over actions is estimated with ``cql_samples`` uniform actions per state
    (CQL paper, appendix F, without the policy samples: QT-Opt has no actor), per head:
    ``alpha * E_s[logsumexp_i Q(s, a_i) - log N - Q(s, a_data)]``. The constant log-volume of the
    action box is left out (it does not change the gradient). The sampled actions reuse the
    state features computed for the TD loss. With ``cql_greedy``, the CEM-greedy action at each
    state joins the uniform ones (QT-Opt's stand-in for CQL's policy samples): the TD target
    maximizes with CEM, so the actions it picks are the ones the penalty must reach, and uniform
    samples in the action box seldom land near them. With ``q_bounds = [low, high]`` (the range the returns
    can take: ``[0, 1]`` for a 0/1 success reward), the TD target is clipped to it, and the penalty
    pushes a sampled action's value down no further than ``low`` (Cal-QL's calibration, arXiv:2303.05479,
    with the trivial reference value ``low``): without it, the uniform penalty drives most of the action
    box far below any return and the data actions above them, and the bootstrapped targets can grow
    without bound (docs/grasping/probes/q_landscape.txt). Mind the floor's side effect: floored samples
    no longer balance the push-up of the data action, which then sits ``alpha / 2`` above its target at every
    step and, bootstrapped, near ``high + alpha / 2`` along the demos (measured on BinGrasp at
    ``cql_alpha=1``: the greedy value 1.5 for ``[0, 1]``, docs/results.md 2.3); keep ``cql_alpha`` well
    below the reward's scale with it.
    All other arguments are :class:`~dgql_sb3.qtopt.QTOpt`'s.

    Args:
        policy: QT-Opt policy (``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"``).
        env: the env (or its id); ``Box`` actions.
        demos: demo set (or path) added to the replay buffer; ``None``: none (with ``demo_ratio`` on a
            curriculum env: its demos, as :class:`~dgql_sb3.qtopt.QTOpt`).
        cql_alpha: weight of the conservative penalty (0 is plain QT-Opt).
        cql_samples: uniform actions per state for the logsumexp.
        cql_greedy: also the CEM-greedy action of the online critic at each state (one more sample,
            one CEM search per gradient step).
        q_bounds: ``[low, high]`` the returns lie in, or ``None`` (default: unbounded, plain CQL):
            TD targets are clipped to it, sampled values below ``low`` leave the penalty.
        q_floor: with ``q_bounds``, floor the penalty's sampled values at ``low`` (default); ``False``
            clips the TD targets only, so plain CQL's penalty with bounded targets.
        demo_env_id: env to replay the demos in (``None``: the set's id).
        demo_env_kwargs: its kwargs (``None``: the set's recorded kwargs).
        demo_ratio: fraction of each batch drawn from the demos (a
            :class:`~dgql_sb3.buffers.DemoMixReplayBuffer`, as RLPD); ``None``: demos among the online data.
        others: as :class:`dgql_sb3.qtopt.QTOpt` (``learning_rate`` ... ``device``).
    """

    def __init__(
        self,
        policy: str | type[QTOptPolicy],
        env: GymEnv | str,
        demos: DemoSource | None = None,
        cql_alpha: float = 1.0,
        cql_samples: int = 10,
        cql_greedy: bool = False,
        q_bounds: Sequence[float] | None = None,
        q_floor: bool = True,
        demo_env_id: str | None = None,
        demo_env_kwargs: dict[str, Any] | None = None,
        demo_ratio: float | None = None,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 1,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 0.5,
        exploration_final_eps: float = 0.1,
        exploration_mode: str = "uniform",
        loss: str = "mse",
        max_grad_norm: float = 10.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        _check_alpha(cql_alpha)
        if cql_samples < 1:
            raise ValueError(f"cql_samples must be >= 1, got {cql_samples}")
        self.cql_alpha = float(cql_alpha)
        self.cql_samples = int(cql_samples)
        if not isinstance(cql_greedy, bool):
            raise TypeError(f"cql_greedy must be True or False, got {cql_greedy!r}")
        self.cql_greedy = cql_greedy
        self.q_bounds = _check_q_bounds(q_bounds)
        if not isinstance(q_floor, bool):
            raise TypeError(f"q_floor must be True or False, got {q_floor!r}")
        self.q_floor = q_floor
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            exploration_mode=exploration_mode,
            loss=loss,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            demos=demos,
            demo_env_id=demo_env_id,
            demo_env_kwargs=demo_env_kwargs,
            demo_ratio=demo_ratio,
            _init_setup_model=_init_setup_model,
        )

    def td_target(self, data: ReplayBufferSamples) -> th.Tensor:
        target = super().td_target(data)
        if self.q_bounds is None:
            return target
        return target.clamp(self.q_bounds[0], self.q_bounds[1])

    def extra_loss(
        self, data: ReplayBufferSamples, features: th.Tensor, current_q: th.Tensor
    ) -> tuple[th.Tensor, dict[str, float]]:
        if self.cql_alpha == 0.0:  # plain QT-Opt on the demos and online data: no penalty to estimate
            return th.zeros((), device=features.device), {}
        batch = features.shape[0]
        sampled = th.rand((batch, self.cql_samples, self.q_net.action_dim), device=features.device) * 2 - 1
        if self.cql_greedy:
            with th.no_grad():
                greedy, _, _ = self.policy.greedy_actions(self.q_net, features.detach())
            sampled = th.cat([sampled, greedy[:, None, :].to(sampled.dtype)], dim=1)
        sampled_q = self.q_net.q_from_parts(self.q_net.state_parts(features), sampled)  # (n_critics, B, N)
        if self.q_bounds is not None and self.q_floor:
            sampled_q = sampled_q.clamp(min=self.q_bounds[0])  # values at the floor get no push down
        soft_max = th.logsumexp(sampled_q, dim=2) - math.log(sampled.shape[1])
        penalty = (soft_max - current_q).mean(dim=1).sum()
        return self.cql_alpha * penalty, {"cql_penalty": penalty.item()}
