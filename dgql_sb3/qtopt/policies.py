"""Policies of QT-Opt: critics ``Q(s, a)`` over ``Box`` actions whose greedy action is found by CEM.

A critic is a features extractor (shared by its ``n_critics`` heads) and heads that take
``[features, action]``. The first layer of a head is split into a state part and an action part,
``W [f; a] = W_f f + W_a a``, so that evaluating many actions of one state (CEM) computes the
features, and the state part of the first layer, once per state: images go through the CNN once,
only the actions go through the head ``num_samples`` times.

Actions inside the policy are scaled to ``[-1, 1]`` (``squash_output=True``); ``predict`` returns
them in the env's units, as for SB3's SAC/TD3.

``CnnPolicy`` (and ``MultiInputPolicy`` for an image with vectors beside it) use
:class:`~dgql_sb3.qtopt.encoders.PixelEncoder`, a conv encoder sized for 64 px images on a CPU;
``features_extractor_class=NatureCNN`` gives SB3's Atari encoder instead.
"""

from __future__ import annotations

from collections.abc import Sequence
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
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from dgql_sb3.cem import (
    DEFAULT_NUM_ELITES,
    DEFAULT_NUM_ITERATIONS,
    DEFAULT_NUM_SAMPLES,
    cem_maximize,
    validate_cem_settings,
)
from dgql_sb3.qtopt.encoders import PixelEncoder, has_image


class StateActionHead(nn.Module):
    """An MLP ``Q([f; a])`` whose first layer is split so the state part is computed once per state.

    Args:
        features_dim: size of the state features ``f``.
        action_dim: size of the action ``a``.
        net_arch: hidden layer sizes; ``[]`` gives a linear head.
        activation_fn: activation after each hidden layer.
    """

    def __init__(
        self, features_dim: int, action_dim: int, net_arch: list[int], activation_fn: type[nn.Module]
    ) -> None:
        super().__init__()
        first = net_arch[0] if net_arch else 1
        self.state_layer = nn.Linear(features_dim, first)
        self.action_layer = nn.Linear(action_dim, first, bias=False)
        layers: list[nn.Module] = []
        if net_arch:
            layers.append(activation_fn())
            for size_in, size_out in zip(net_arch[:-1], net_arch[1:], strict=True):
                layers += [nn.Linear(size_in, size_out), activation_fn()]
            layers.append(nn.Linear(net_arch[-1], 1))
        self.rest = nn.Sequential(*layers)

    def state_part(self, features: th.Tensor) -> th.Tensor:
        """``W_f f + b`` for features ``(B, F)``: the part of the first layer that ignores the action."""
        return self.state_layer(features)

    def from_state_part(self, state_part: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q values from a precomputed state part ``(B, H)`` and actions ``(B, A)`` or ``(B, N, A)``.

        Returns ``(B,)`` or ``(B, N)``.
        """
        if actions.dim() == 3:
            state_part = state_part[:, None, :]
        return self.rest(state_part + self.action_layer(actions)).squeeze(-1)


class ContinuousQNetwork(BaseModel):
    """``n_critics`` Q-functions ``Q_i(s, a)`` on one features extractor (its features computed once).

    Args:
        observation_space: the observation space.
        action_space: the ``Box`` action space (actions enter scaled to ``[-1, 1]``).
        net_arch: hidden layers of each head.
        features_extractor: the features extractor (CNN for images, flatten otherwise).
        features_dim: its output size.
        activation_fn: activation of the heads.
        normalize_images: divide images by 255.
        n_critics: number of heads (2 for clipped double Q).
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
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
        self.action_dim = get_action_dim(action_space)
        self.n_critics = n_critics
        self.heads: list[StateActionHead] = nn.ModuleList(  # type: ignore[assignment]
            StateActionHead(features_dim, self.action_dim, net_arch, activation_fn) for _ in range(n_critics)
        )

    def features(self, obs: PyTorchObs) -> th.Tensor:
        """State features ``(B, F)`` (preprocessing included)."""
        if self.normalize_images and isinstance(self.features_extractor, PixelEncoder):
            # It takes the uint8 frames and scales its first layer's weights instead (one pass fewer).
            return self.features_extractor(obs)
        return self.extract_features(obs, self.features_extractor)

    def state_parts(self, features: th.Tensor) -> list[th.Tensor]:
        """Per head, the action-independent part of its first layer, ``(B, H)``."""
        return [head.state_part(features) for head in self.heads]

    def q_from_parts(
        self, parts: list[th.Tensor], actions: th.Tensor, critics: int | None = None
    ) -> th.Tensor:
        """Q values ``(n, B)`` or ``(n, B, N)`` of the first ``critics`` heads (all when ``None``)."""
        count = self.n_critics if critics is None else critics
        return th.stack([self.heads[i].from_state_part(parts[i], actions) for i in range(count)])

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """All heads' ``Q(s, a)`` for actions ``(B, A)``: shape ``(n_critics, B)``."""
        return self.q_from_parts(self.state_parts(self.features(obs)), actions)


def refuse_flattened_images(features_extractor_class: type[BaseFeaturesExtractor] | None,
                            observation_space: spaces.Space) -> None:  # fmt: skip
    """Raise ``ValueError`` when an MLP policy (``FlattenExtractor``) is given image observations."""
    if features_extractor_class is FlattenExtractor and has_image(observation_space):
        raise ValueError(
            f"MlpPolicy would flatten the image observations {observation_space} into an MLP's input; use "
            "CnnPolicy for image ids (e.g. DGQL/BinGrasp-v0) and MlpPolicy for state ids (DGQL/BinGraspState-v0)"
        )


class QTOptPolicy(BasePolicy):
    """Critic and target critic of QT-Opt; the policy is ``argmax_a Q_1(s, a)`` by CEM.

    Args:
        observation_space: the observation space.
        action_space: a ``Box`` action space.
        lr_schedule: learning rate schedule (its value at 1 is the initial rate).
        net_arch: hidden layers of each Q head (default ``[256, 256]``; ``[256]`` after a
            :class:`~dgql_sb3.qtopt.encoders.PixelEncoder`; ``[]`` after a ``NatureCNN`` means one linear
            layer on the CNN features and the action).
        activation_fn: activation of the heads.
        features_extractor_class: features extractor (``FlattenExtractor``, ``NatureCNN``, ...).
        features_extractor_kwargs: its kwargs.
        normalize_images: divide images by 255.
        optimizer_class: optimizer of the critic.
        optimizer_kwargs: its kwargs, learning rate excluded.
        n_critics: Q heads; the TD target is the minimum over the target heads (clipped double Q).
        cem_samples: CEM samples per iteration (paper: 64).
        cem_elites: CEM elites (paper: 6).
        cem_iterations: CEM iterations (paper: 2).
        cem_seed: seed of the generator used for deterministic predictions, so that
            ``predict(obs, deterministic=True)`` is a function of the weights and ``obs`` only.
        greedy_cem: ``(samples, elites, iterations)`` of the CEM behind greedy actions only
            (``predict(obs, deterministic=True)``: curriculum and true-start checks, final
            evaluations, deployment); exploration steps and the TD target's argmax keep the three
            settings above. ``None`` (default): the same as those. A more thorough greedy search costs
            per env step, not per gradient step (docs/results/figure5_guide.md, finding 26).
    """

    q_net: ContinuousQNetwork
    q_net_target: ContinuousQNetwork
    action_space: spaces.Box

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        cem_samples: int = DEFAULT_NUM_SAMPLES,
        cem_elites: int = DEFAULT_NUM_ELITES,
        cem_iterations: int = DEFAULT_NUM_ITERATIONS,
        cem_seed: int = 0,
        greedy_cem: Sequence[int] | None = None,
    ) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"QT-Opt needs a Box action space, got {action_space}; use DQN for Discrete actions"
            )
        if n_critics < 1:
            raise ValueError(f"n_critics must be >= 1, got {n_critics}")
        validate_cem_settings(cem_samples, cem_elites, cem_iterations)
        refuse_flattened_images(features_extractor_class, observation_space)
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=True,
        )
        if net_arch is None:
            if features_extractor_class == NatureCNN:
                net_arch = []
            elif features_extractor_class == PixelEncoder:
                net_arch = [256]
            else:
                net_arch = [256, 256]
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.n_critics = n_critics
        self.cem_samples = cem_samples
        self.cem_elites = cem_elites
        self.cem_iterations = cem_iterations
        self.cem_seed = cem_seed
        self.greedy_cem = greedy_cem
        self._build(lr_schedule)

    @property
    def greedy_cem(self) -> tuple[int, int, int] | None:
        """The CEM ``(samples, elites, iterations)`` of greedy actions; ``None``: the training CEM's."""
        return self._greedy_cem

    @greedy_cem.setter
    def greedy_cem(self, setting: Sequence[int] | None) -> None:
        if setting is not None:
            if isinstance(setting, (str, bytes)) or len(setting) != 3:
                raise ValueError(f"greedy_cem must be (samples, elites, iterations) or None, got {setting!r}")
            validate_cem_settings(*setting)
            setting = (int(setting[0]), int(setting[1]), int(setting[2]))
        self._greedy_cem = setting

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self.make_q_net()
        self.q_net_target = self.make_q_net()
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.set_training_mode(False)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.q_net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def make_q_net(self) -> ContinuousQNetwork:
        """A fresh critic with its own features extractor."""
        features_extractor = self.make_features_extractor()
        return ContinuousQNetwork(
            self.observation_space,
            self.action_space,
            net_arch=self.net_arch,
            features_extractor=features_extractor,
            features_dim=features_extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            n_critics=self.n_critics,
        ).to(self.device)

    def greedy_actions(
        self, q_net: ContinuousQNetwork, features: th.Tensor, generator: th.Generator | None = None,
        cem: tuple[int, int, int] | None = None,
    ) -> tuple[th.Tensor, th.Tensor, list[th.Tensor]]:  # fmt: skip
        """CEM argmax of the first head of ``q_net`` for features ``(B, F)``.

        ``cem``: ``(samples, elites, iterations)``, by default the training CEM's (``cem_samples``, ...).
        Returns the scaled actions ``(B, A)``, the first head's value there ``(B,)``, and the heads'
        state parts (for evaluating other heads at the same actions without recomputing them).
        """
        samples, elites, iterations = cem or (self.cem_samples, self.cem_elites, self.cem_iterations)
        parts = q_net.state_parts(features)
        first = q_net.heads[0]
        result = cem_maximize(
            lambda actions: first.from_state_part(parts[0], actions),
            batch_size=features.shape[0],
            action_dim=q_net.action_dim,
            num_samples=samples,
            num_elites=elites,
            num_iterations=iterations,
            generator=generator,
            device=features.device,
            dtype=features.dtype,
        )
        return result.actions, result.values, parts

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        generator, cem = None, None
        if deterministic:
            generator, cem = th.Generator(device=self.device).manual_seed(self.cem_seed), self.greedy_cem
        actions, _, _ = self.greedy_actions(self.q_net, self.q_net.features(observation), generator, cem)
        return actions

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.set_training_mode(mode)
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
                cem_samples=self.cem_samples,
                cem_elites=self.cem_elites,
                cem_iterations=self.cem_iterations,
                cem_seed=self.cem_seed,
                greedy_cem=self.greedy_cem,
            )
        )
        return data


MlpPolicy = QTOptPolicy


class CnnPolicy(QTOptPolicy):
    """:class:`QTOptPolicy` with a :class:`~dgql_sb3.qtopt.encoders.PixelEncoder`, for image observations."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = PixelEncoder,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        cem_samples: int = DEFAULT_NUM_SAMPLES,
        cem_elites: int = DEFAULT_NUM_ELITES,
        cem_iterations: int = DEFAULT_NUM_ITERATIONS,
        cem_seed: int = 0,
        greedy_cem: Sequence[int] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs, n_critics,
            cem_samples, cem_elites, cem_iterations, cem_seed, greedy_cem,
        )  # fmt: skip


class MultiInputPolicy(QTOptPolicy):
    """:class:`QTOptPolicy` for ``Dict`` observations: a ``PixelEncoder`` when one entry is an image
    (the other entries are concatenated to its features), else SB3's ``CombinedExtractor``."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        cem_samples: int = DEFAULT_NUM_SAMPLES,
        cem_elites: int = DEFAULT_NUM_ELITES,
        cem_iterations: int = DEFAULT_NUM_ITERATIONS,
        cem_seed: int = 0,
        greedy_cem: Sequence[int] | None = None,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = PixelEncoder if has_image(observation_space) else CombinedExtractor
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch, activation_fn, features_extractor_class,
            features_extractor_kwargs, normalize_images, optimizer_class, optimizer_kwargs, n_critics,
            cem_samples, cem_elites, cem_iterations, cem_seed, greedy_cem,
        )  # fmt: skip
