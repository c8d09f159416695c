"""The behaviour-cloning policy: an MLP (or CNN) from observations to actions.

``Discrete`` actions: logits, trained by cross-entropy; ``predict`` takes the argmax
(``deterministic=True``) or samples the softmax. ``Box`` actions: a ``tanh`` output in the scaled
space ``[-1, 1]`` (``squash_output=True``), trained by mean squared error; ``predict`` returns it in
the env's units. ``sign_dims`` names ``Box`` dimensions the env reads only by sign (BinGrasp's grip
and terminate commands): those are trained as binary classification (logistic loss on whether the
label is above 0 in the env's units) and predicted as the bound on that side (``low`` or ``high``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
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

from dgql_sb3.qtopt.encoders import PixelEncoder, has_image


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
        sign_dims: ``Box`` action dimensions read by sign, learnt by classification (default none).
    """

    _sign_mask: th.Tensor  # buffers (register_buffer): typed for the checker
    _sign_threshold: th.Tensor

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
        sign_dims: list[int] | None = None,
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
        self.sign_dims = sorted(set(sign_dims or []))
        if self.sign_dims and (self.discrete or min(self.sign_dims) < 0 or max(self.sign_dims) >= out_dim):
            raise ValueError(
                f"sign_dims must be dimensions of a Box action space (0..{out_dim - 1}), got {sign_dims}"
                + (" for a Discrete one" if self.discrete else "")
            )
        # The tanh squashing is applied in forward (not a layer), so that the sign dimensions can use
        # the raw outputs as logits; the parameters are those of the plain squashed MLP.
        layers = create_mlp(self.features_extractor.features_dim, out_dim, net_arch, activation_fn)
        self.action_net = nn.Sequential(*layers)
        sign_mask = th.zeros(out_dim, dtype=th.bool)
        sign_mask[self.sign_dims] = True
        self.register_buffer("_sign_mask", sign_mask, persistent=False)
        threshold = th.zeros(out_dim)
        if isinstance(action_space, spaces.Box) and self.sign_dims:
            low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
            # 0 in the env's units, in the scaled space [-1, 1] the buffer stores actions in.
            threshold = th.as_tensor(np.where(high > low, 2.0 * (0.0 - low) / np.maximum(high - low, 1e-12) - 1.0, 0.0),
                                     dtype=th.float32)  # fmt: skip
        self.register_buffer("_sign_threshold", threshold, persistent=False)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def raw_outputs(self, obs: PyTorchObs) -> th.Tensor:
        """The network's outputs before squashing: logits (``Discrete`` and the sign dimensions)."""
        return self.action_net(self.extract_features(obs, self.features_extractor))

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Logits ``(B, n)`` (``Discrete``) or scaled actions ``(B, A)`` in ``[-1, 1]`` (``Box``)."""
        out = self.raw_outputs(obs)
        if self.discrete:
            return out
        action = th.tanh(out)
        if self.sign_dims:
            action = th.where(self._sign_mask, th.where(out > 0, 1.0, -1.0), action)
        return action

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        out = self(observation)
        if not self.discrete:
            return out
        if deterministic:
            return out.argmax(dim=1)
        return th.distributions.Categorical(logits=out).sample()

    def bc_loss(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """Cross-entropy (``Discrete``) or mean squared error in the scaled space (``Box``).

        With ``sign_dims``, those dimensions' squared errors are replaced by the logistic loss of
        the sign; the loss is the mean over all dimensions, so it reads as the plain MSE without them.
        """
        out = self.raw_outputs(obs)
        if self.discrete:
            return F.cross_entropy(out, actions.long().reshape(-1))
        per_element = (th.tanh(out) - actions) ** 2
        if self.sign_dims:
            above = (actions > self._sign_threshold).float()
            logistic = F.binary_cross_entropy_with_logits(out, above, reduction="none")
            per_element = th.where(self._sign_mask, logistic, per_element)
        return per_element.mean()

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
                sign_dims=self.sign_dims,
            )
        )
        return data


MlpPolicy = BCPolicy


class CnnPolicy(BCPolicy):
    """:class:`BCPolicy` with QT-Opt's :class:`~dgql_sb3.qtopt.encoders.PixelEncoder`, for image observations
    (``features_extractor_class=NatureCNN`` gives SB3's Atari encoder instead)."""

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
        sign_dims: list[int] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs, sign_dims,
        )  # fmt: skip


class MultiInputPolicy(BCPolicy):
    """:class:`BCPolicy` for ``Dict`` observations: a ``PixelEncoder`` when one entry is an image (the
    other entries are concatenated to its features, as QT-Opt's), else SB3's ``CombinedExtractor``."""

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
        sign_dims: list[int] | None = None,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = PixelEncoder if has_image(observation_space) else CombinedExtractor
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs, sign_dims,
        )  # fmt: skip
