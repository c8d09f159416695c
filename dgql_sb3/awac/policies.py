"""Policies of AWAC: a stochastic actor and twin critics, for ``Discrete`` and ``Box`` actions.

``Discrete``: a categorical actor (logits) and critics ``Q(s, .)`` over all actions.
``Box``: a Gaussian actor in the scaled action space ``[-1, 1]`` (mean ``tanh(mlp(s))``, a learned
state-independent log-std; samples clipped to the box, ``squash_output=True`` so ``predict`` returns
env units) and the state-action critics of QT-Opt (:class:`~dgql_sb3.qtopt.policies.ContinuousQNetwork`).
Actor and critic have their own features extractors.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
    create_mlp,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from dgql_sb3.qtopt.encoders import PixelEncoder, has_image
from dgql_sb3.qtopt.policies import ContinuousQNetwork

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0


class AWACActor(BaseModel):
    """``pi(a | s)``: categorical over ``Discrete`` actions, clipped Gaussian over scaled ``Box`` actions.

    Args:
        observation_space: the observation space.
        action_space: ``Discrete`` or ``Box``.
        net_arch: hidden layers.
        features_extractor: the actor's features extractor.
        features_dim: its output size.
        activation_fn: activation of the hidden layers.
        normalize_images: divide images by 255.
        log_std_init: initial log-std of the Gaussian (``Box`` only).
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        log_std_init: float = -0.5,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        self.discrete = isinstance(action_space, spaces.Discrete)
        out_dim = (
            int(action_space.n) if isinstance(action_space, spaces.Discrete) else get_action_dim(action_space)
        )
        self.net = nn.Sequential(
            *create_mlp(features_dim, out_dim, net_arch, activation_fn, squash_output=not self.discrete)
        )
        self.log_std = None if self.discrete else nn.Parameter(th.full((out_dim,), float(log_std_init)))

    def distribution(self, obs: PyTorchObs) -> th.distributions.Distribution:
        """The action distribution at ``obs`` (a batch)."""
        out = self.net(self.extract_features(obs, self.features_extractor))
        if self.discrete:
            return th.distributions.Categorical(logits=out)
        assert self.log_std is not None
        std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp().expand_as(out)
        return th.distributions.Independent(th.distributions.Normal(out, std), 1)

    def log_prob(self, dist: th.distributions.Distribution, actions: th.Tensor) -> th.Tensor:
        """``log pi(a | s)`` of buffer actions (``(B, 1)`` indices or ``(B, A)`` scaled), shape ``(B,)``."""
        if self.discrete:
            return dist.log_prob(actions.long().reshape(-1))
        return dist.log_prob(actions)

    def act(self, obs: PyTorchObs, deterministic: bool) -> th.Tensor:
        """The mode (``deterministic``) or a sample; ``Box`` samples are clipped to ``[-1, 1]``."""
        dist = self.distribution(obs)
        if self.discrete:
            assert isinstance(dist, th.distributions.Categorical)
            return dist.probs.argmax(dim=1) if deterministic else dist.sample()
        action = dist.mean if deterministic else dist.sample()
        return action.clamp(-1.0, 1.0)


class DiscreteQNetwork(BaseModel):
    """``n_critics`` heads ``Q_i(s, .)`` over all ``Discrete`` actions on one features extractor.

    Args:
        observation_space: the observation space.
        action_space: a ``Discrete`` space.
        net_arch: hidden layers of each head.
        features_extractor: the features extractor.
        features_dim: its output size.
        activation_fn: activation of the heads.
        normalize_images: divide images by 255.
        n_critics: number of heads.
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        self.n_critics = n_critics
        self.heads = nn.ModuleList(
            nn.Sequential(*create_mlp(features_dim, int(action_space.n), net_arch, activation_fn))
            for _ in range(n_critics)
        )

    def q_all(self, obs: PyTorchObs) -> th.Tensor:
        """``Q_i(s, a)`` for every head and action: ``(n_critics, B, n_actions)``."""
        features = self.extract_features(obs, self.features_extractor)
        return th.stack([head(features) for head in self.heads])

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """``Q_i(s, a)`` of buffer actions ``(B, 1)``: ``(n_critics, B)``."""
        q = self.q_all(obs)
        index = actions.long().reshape(1, -1, 1).expand(q.shape[0], -1, 1)
        return q.gather(2, index).squeeze(2)


class AWACPolicy(BasePolicy):
    """Actor, critic and target critic of AWAC.

    Args:
        observation_space: the observation space.
        action_space: ``Discrete`` or ``Box``.
        lr_schedule: learning rate schedule (its value at 1 is the initial rate).
        net_arch: hidden layers of actor and critic heads (default ``[256, 256]``, ``[]`` after a CNN).
        activation_fn: activation of the hidden layers.
        features_extractor_class: features extractor (one for the actor, one for the critic).
        features_extractor_kwargs: its kwargs.
        normalize_images: divide images by 255.
        optimizer_class: optimizer of actor and critic.
        optimizer_kwargs: its kwargs, learning rate excluded.
        n_critics: critic heads (targets use their minimum).
        log_std_init: initial log-std of the Gaussian actor (``Box`` only).
    """

    actor: AWACActor
    critic: ContinuousQNetwork | DiscreteQNetwork
    critic_target: ContinuousQNetwork | DiscreteQNetwork

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        log_std_init: float = -0.5,
    ) -> None:
        if not isinstance(action_space, (spaces.Discrete, spaces.Box)):
            raise ValueError(f"AWAC supports Discrete and Box action spaces, got {action_space}")
        if n_critics < 1:
            raise ValueError(f"n_critics must be >= 1, got {n_critics}")
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=isinstance(action_space, spaces.Box),
        )
        if net_arch is None:
            net_arch = [] if features_extractor_class == NatureCNN else [256, 256]
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.n_critics = n_critics
        self.log_std_init = log_std_init
        self.discrete = isinstance(action_space, spaces.Discrete)
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        extractor = self.make_features_extractor()
        self.actor = AWACActor(
            self.observation_space, self.action_space, self.net_arch, extractor, extractor.features_dim,
            self.activation_fn, self.normalize_images, self.log_std_init,
        ).to(self.device)  # fmt: skip
        self.critic = self.make_critic()
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)
        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def make_critic(self) -> ContinuousQNetwork | DiscreteQNetwork:
        """A fresh critic with its own features extractor."""
        extractor = self.make_features_extractor()
        cls = DiscreteQNetwork if self.discrete else ContinuousQNetwork
        return cls(
            self.observation_space, self.action_space, self.net_arch, extractor, extractor.features_dim,  # type: ignore[arg-type]
            self.activation_fn, self.normalize_images, self.n_critics,
        ).to(self.device)  # fmt: skip

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor.act(observation, deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
                n_critics=self.n_critics,
                log_std_init=self.log_std_init,
            )
        )
        return data


MlpPolicy = AWACPolicy


class CnnPolicy(AWACPolicy):
    """:class:`AWACPolicy` with QT-Opt's :class:`~dgql_sb3.qtopt.encoders.PixelEncoder` (one for the actor, one
    for the critic), for image observations (``features_extractor_class=NatureCNN``: SB3's Atari encoder)."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = PixelEncoder,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        log_std_init: float = -0.5,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs, n_critics,
            log_std_init,
        )  # fmt: skip


class MultiInputPolicy(AWACPolicy):
    """:class:`AWACPolicy` for ``Dict`` observations: ``PixelEncoder``s when one entry is an image (the
    other entries are concatenated to its features, as QT-Opt's), else SB3's ``CombinedExtractor``s."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        log_std_init: float = -0.5,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = PixelEncoder if has_image(observation_space) else CombinedExtractor
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs, n_critics,
            log_std_init,
        )  # fmt: skip
