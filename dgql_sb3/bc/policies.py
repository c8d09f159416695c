"""The behaviour-cloning policy: an MLP (or CNN) from observations to actions.

``Discrete`` actions: logits, trained by cross-entropy; ``predict`` takes the argmax
(``deterministic=True``) or samples the softmax. ``Box`` actions: a ``tanh`` output in the scaled
space ``[-1, 1]`` (``squash_output=True``), trained by mean squared error; ``predict`` returns it in
the env's units.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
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
from torch.nn import functional as F


class BCPolicy(BasePolicy):
    """Observation -> action network for behaviour cloning.

    Args:
        observation_space: the observation space.
        action_space: ``Discrete`` or ``Box``.
        lr_schedule: learning rate schedule (its value at 1 is the initial rate).
        net_arch: hidden layers (default ``[256, 256]``, ``[]`` after a ``NatureCNN``).
        activation_fn: activation of the hidden layers.
        features_extractor_class: features extractor.
        features_extractor_kwargs: its kwargs.
        normalize_images: divide images by 255.
        optimizer_class: optimizer.
        optimizer_kwargs: its kwargs, learning rate excluded.
    """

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
    ) -> None:
        if not isinstance(action_space, (spaces.Discrete, spaces.Box)):
            raise ValueError(f"BC supports Discrete and Box action spaces, got {action_space}")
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
        self.discrete = isinstance(action_space, spaces.Discrete)
        self.features_extractor = self.make_features_extractor()
        out_dim = (
            int(action_space.n) if isinstance(action_space, spaces.Discrete) else get_action_dim(action_space)
        )
        layers = create_mlp(
            self.features_extractor.features_dim,
            out_dim,
            net_arch,
            activation_fn,
            squash_output=not self.discrete,
        )
        self.action_net = nn.Sequential(*layers)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Logits ``(B, n)`` (``Discrete``) or scaled actions ``(B, A)`` in ``[-1, 1]`` (``Box``)."""
        return self.action_net(self.extract_features(obs, self.features_extractor))

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        out = self(observation)
        if not self.discrete:
            return out
        if deterministic:
            return out.argmax(dim=1)
        return th.distributions.Categorical(logits=out).sample()

    def bc_loss(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """Cross-entropy (``Discrete``) or mean squared error in the scaled space (``Box``)."""
        out = self(obs)
        if self.discrete:
            return F.cross_entropy(out, actions.long().reshape(-1))
        return F.mse_loss(out, actions)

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
            )
        )
        return data


MlpPolicy = BCPolicy


class CnnPolicy(BCPolicy):
    """:class:`BCPolicy` with a ``NatureCNN`` features extractor, for image observations."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs,
        )  # fmt: skip


class MultiInputPolicy(BCPolicy):
    """:class:`BCPolicy` with a ``CombinedExtractor``, for ``Dict`` observations."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs,
        )  # fmt: skip
