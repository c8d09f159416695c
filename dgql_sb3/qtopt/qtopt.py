"""QT-Opt: Q-learning for continuous actions with a CEM argmax (Kalashnikov et al. 2018)."""

from __future__ import annotations

import inspect
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import LinearSchedule, get_parameters_by_name, polyak_update
from torch.nn import functional as F

from dgql_envs.wrappers import DemoSource
from dgql_sb3.buffers import DemoLearnerMixin, DemoTransitions, demo_mix_buffer, frame_once_buffer_class
from dgql_sb3.qtopt.encoders import ShiftAugmentationMixin
from dgql_sb3.qtopt.policies import (
    CnnPolicy,
    ContinuousQNetwork,
    MlpPolicy,
    MultiInputPolicy,
    QTOptPolicy,
    refuse_flattened_images,
)

SelfQTOpt = TypeVar("SelfQTOpt", bound="QTOpt")

_LOSSES = ("mse", "huber")
#: What an epsilon step does: a whole uniform random action, or the greedy one with one component resampled.
EXPLORATION_MODES = ("uniform", "one_dimension")


class QTOpt(ShiftAugmentationMixin, DemoLearnerMixin, OffPolicyAlgorithm):
    """QT-Opt: a Q(s, a) critic for ``Box`` actions, maximised over actions by the cross-entropy method.

    Paper: https://arxiv.org/abs/1806.10293 (section 4.2). The TD target is the clipped double-Q
    target of the paper: the CEM argmax ``a*`` of the first target head at ``s'``, and the minimum
    of all target heads at ``a*``. Acting is greedy (CEM on the online critic) with epsilon-greedy
    uniform random actions and, optionally, SB3 action noise. DGQL on continuous tasks is QT-Opt
    trained on a curriculum env (``...Replay-v0`` ids) with ``dgql_sb3.CurriculumCallback``.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a :class:`QTOptPolicy` subclass.
        env: the env (or its id); a ``Box`` action space.
        learning_rate: learning rate of the critic (a float or a schedule of the progress remaining).
        buffer_size: replay buffer capacity.
        learning_starts: env steps of uniform random actions before learning starts.
        batch_size: minibatch size.
        tau: Polyak coefficient of the target update (1 = hard copy).
        gamma: discount factor.
        train_freq: update every this many steps (or ``(n, "episode")``).
        gradient_steps: gradient steps per update (-1: as many as env steps).
        action_noise: optional SB3 action noise added to the greedy action.
        replay_buffer_class: replay buffer class (e.g. :class:`dgql_sb3.buffers.DemoMixReplayBuffer`).
        replay_buffer_kwargs: its kwargs.
        optimize_memory_usage: SB3's memory-saving buffer variant.
        n_steps: n-step returns (SB3's ``NStepReplayBuffer``) when > 1.
        target_update_interval: gradient steps between target updates.
        exploration_fraction: fraction of training over which epsilon decays.
        exploration_initial_eps: initial probability of a uniform random action.
        exploration_final_eps: final probability of a uniform random action.
        exploration_mode: what an epsilon step takes: ``"uniform"`` (default, the paper's "random
            policy"), a uniform random action; ``"one_dimension"``, the greedy action with one
            component, chosen at random, redrawn uniformly in its bounds (a single deviation such as
            "open the gripper" or "do not lift yet" while the rest stays greedy).
        loss: ``"mse"`` or ``"huber"`` TD loss.
        augmentation_pad: image observations only: DrQ's random shifts by up to this many pixels
            (:class:`~dgql_sb3.qtopt.encoders.RandomShiftsAug`, one shift per image, on ``s`` and
            ``s'`` independently) in every gradient step; 0 (default) turns it off. Acting never shifts.
        max_grad_norm: gradient clipping norm.
        stats_window_size: episodes averaged in the rollout logs.
        tensorboard_log: tensorboard folder (``None``: none).
        policy_kwargs: kwargs of the policy (``net_arch``, ``n_critics``, ``cem_samples``, ...).
        verbose: 0 silent, 1 info, 2 debug.
        seed: random seed.
        device: torch device.
        demos: a demo set (or path) whose replayed transitions join the replay buffer before learning;
            ``None`` (default): none, unless ``demo_ratio`` is set on a curriculum env (below).
        demo_env_id: env to replay ``demos`` in (``None``: the set's id).
        demo_env_kwargs: its kwargs (``None``: the set's recorded kwargs).
        demo_ratio: fraction of each batch drawn from the demos' transitions (a
            :class:`~dgql_sb3.buffers.DemoMixReplayBuffer`, as RLPD); ``None`` (default): the demos, if any,
            sit among the online data. Without ``demos`` the demos are the training env's curriculum's
            (a ``...Replay-v0`` id: its ``demos``, replayed exactly in its own observation), so a DGQL
            YAML entry asks for the mix with ``demo_ratio: 0.5`` alone.
        _init_setup_model: build the networks now.

    With image observations (an image ``Box`` or a ``Dict`` with one) and no ``replay_buffer_class``,
    the replay buffer is a :class:`~dgql_sb3.pixel_buffer.PixelReplayBuffer` (``uint8`` frames,
    about one per transition); a :class:`~dgql_sb3.buffers.DemoMixReplayBuffer` becomes its
    frame-once twin (:func:`~dgql_sb3.buffers.frame_once_buffer_class`).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: QTOptPolicy
    q_net: ContinuousQNetwork
    q_net_target: ContinuousQNetwork
    exploration_schedule: Schedule

    def __init__(
        self,
        policy: str | type[QTOptPolicy],
        env: GymEnv | str,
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
        augmentation_pad: int = 0,
        max_grad_norm: float = 10.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        demos: DemoSource | None = None,
        demo_env_id: str | None = None,
        demo_env_kwargs: dict[str, Any] | None = None,
        demo_ratio: float | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        self.demos = demos
        self.demo_env_id = demo_env_id
        self.demo_env_kwargs = demo_env_kwargs
        self.demo_ratio = demo_ratio
        replay_buffer_class, replay_buffer_kwargs = demo_mix_buffer(
            demo_ratio, replay_buffer_class, replay_buffer_kwargs
        )
        if loss not in _LOSSES:
            raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")
        if exploration_mode not in EXPLORATION_MODES:
            raise ValueError(f"exploration_mode must be one of {EXPLORATION_MODES}, got {exploration_mode!r}")
        for name, eps in (
            ("exploration_initial_eps", exploration_initial_eps),
            ("exploration_final_eps", exploration_final_eps),
        ):
            if not 0.0 <= eps <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {eps}")
        action_space = getattr(env, "action_space", None)
        if action_space is not None and not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"QT-Opt needs a Box action space, got {action_space}; for Discrete actions use DQN or CQLDQN"
            )
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {target_update_interval}")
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
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_mode = exploration_mode
        self.target_update_interval = target_update_interval
        self.loss = loss
        self._init_augmentation(augmentation_pad, env)
        self.max_grad_norm = max_grad_norm
        self.exploration_rate = 0.0
        if _init_setup_model:
            self._setup_model()

    def _demo_source(self) -> tuple[DemoSource | DemoTransitions | None, str | None, dict[str, Any] | None]:
        """``demos`` as given, else, with ``demo_ratio``, the training env's curriculum demos and replay env."""
        if self.demos is not None or self.demo_ratio is None:
            return super()._demo_source()
        if self.env is None:
            raise ValueError("demo_ratio without demos= takes the training env's demos: set an env first")
        try:
            names = ("demos", "demo_env_id", "demo_env_kwargs")
            demos, env_id, env_kwargs = (self.env.get_attr(name)[0] for name in names)
        except AttributeError as error:
            raise ValueError(
                f"demo_ratio={self.demo_ratio} without demos=... takes the demos of the training env's curriculum "
                f"(a ...Replay-v0 id, or make_replay_env), and this env has none; pass demos=..."
            ) from error
        if self.demo_env_id is not None or self.demo_env_kwargs is not None:
            return demos, self.demo_env_id, self.demo_env_kwargs
        return demos, env_id, env_kwargs

    def _setup_model(self) -> None:
        # SB3 builds the replay buffer before the policy: a policy that cannot take these observations is
        # refused first, before the buffer's memory check could report a less useful problem
        default = inspect.signature(self.policy_class).parameters.get("features_extractor_class")
        extractor = self.policy_kwargs.get("features_extractor_class", None if default is None else default.default)
        refuse_flattened_images(extractor, self.observation_space)
        self.replay_buffer_class = frame_once_buffer_class(
            self.replay_buffer_class, self.observation_space, self.optimize_memory_usage
        )
        super()._setup_model()
        self._demos_added = False  # a fresh buffer (also after load): the demos go in at the next learn
        self._create_aliases()
        self._setup_augmentation()
        self.batch_norm_stats = get_parameters_by_name(self.q_net, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.q_net_target, ["running_"])
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )

    def _create_aliases(self) -> None:
        self.q_net = self.policy.q_net
        self.q_net_target = self.policy.q_net_target

    def _on_step(self) -> None:
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def td_target(self, data: ReplayBufferSamples) -> th.Tensor:
        """Clipped double-Q TD target ``r + gamma (1 - d) min_i Q'_i(s', argmax_a Q'_1(s', a))``, ``(B,)``."""
        discounts = data.discounts if data.discounts is not None else self.gamma
        with th.no_grad():
            features = self.q_net_target.features(data.next_observations)
            # CEM on the first target head; the other heads are evaluated at its argmax only.
            best_actions, _, parts = self.policy.greedy_actions(self.q_net_target, features)
            next_q = self.q_net_target.q_from_parts(parts, best_actions).min(dim=0).values
            return (data.rewards + (1 - data.dones) * discounts * next_q[:, None]).squeeze(-1)

    def td_loss(self, current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
        """The TD loss of every head, summed over heads: ``current_q`` is ``(n_critics, B)``."""
        target = target_q.expand_as(current_q)
        if self.loss == "huber":
            return F.smooth_l1_loss(current_q, target, reduction="none").mean(dim=1).sum()
        return F.mse_loss(current_q, target, reduction="none").mean(dim=1).sum()

    def extra_loss(
        self, data: ReplayBufferSamples, features: th.Tensor, current_q: th.Tensor
    ) -> tuple[th.Tensor, dict[str, float]]:
        """A loss added to the TD loss (0 here; CQL adds its penalty) and values to log under ``train/``."""
        return current_q.new_zeros(()), {}

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses, q_means, target_means = [], [], []
        extras: dict[str, list[float]] = {}
        for _ in range(gradient_steps):
            data = self._sample_replay(batch_size)
            target_q = self.td_target(data)
            # Features once per state; every head reads them.
            features = self.q_net.features(data.observations)
            current_q = self.q_net.q_from_parts(self.q_net.state_parts(features), data.actions)
            loss = self.td_loss(current_q, target_q)
            extra, logs = self.extra_loss(data, features, current_q)
            loss = loss + extra
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
            losses.append(loss.item())
            q_means.append(current_q.mean().item())
            target_means.append(target_q.mean().item())
            for key, value in logs.items():
                extras.setdefault(key, []).append(value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))
        self.logger.record("train/q_mean", float(np.mean(q_means)))
        self.logger.record("train/target_q_mean", float(np.mean(target_means)))
        for key, values in extras.items():
            self.logger.record(f"train/{key}", float(np.mean(values)))

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """The CEM-greedy action; if not ``deterministic``, with probability epsilon an ``exploration_mode`` step."""
        action, state = self.policy.predict(observation, state, episode_start, deterministic)
        single = len(self.action_space.shape or ())
        if not deterministic and self.exploration_rate > 0:
            batch = action if action.ndim > single else action[None]
            # The global generator, as SB3's DQN: set_random_seed(seed) seeds it.
            explore = np.random.rand(len(batch)) < self.exploration_rate  # noqa: NPY002
            if explore.any():
                batch = batch.copy()
                if getattr(self, "exploration_mode", "uniform") == "one_dimension":
                    rows = np.flatnonzero(explore)
                    flat = batch.reshape(len(batch), -1)
                    assert isinstance(self.action_space, spaces.Box)
                    low, high = self.action_space.low.reshape(-1), self.action_space.high.reshape(-1)
                    dims = np.random.randint(flat.shape[1], size=len(rows))  # noqa: NPY002
                    flat[rows, dims] = np.random.uniform(low[dims], high[dims])  # noqa: NPY002
                    batch = flat.reshape(batch.shape)
                else:
                    batch[explore] = np.stack([self.action_space.sample() for _ in range(int(explore.sum()))])
            action = batch if action.ndim > single else batch[0]
        return action, state

    def learn(
        self: SelfQTOpt,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "QTOpt",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfQTOpt:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "q_net", "q_net_target", "augment"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
