"""Behaviour cloning: supervised learning of the demo actions, in SB3's off-policy shape."""

from __future__ import annotations

import copy
import dataclasses
import warnings
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from dgql_envs.demos import DemoFormatError, DemoSet, check_labels, load_demos
from dgql_envs.shipped import resolve_demo_path
from dgql_envs.wrappers import DemoSource
from dgql_sb3.bc.policies import BCPolicy, CnnPolicy, MlpPolicy, MultiInputPolicy
from dgql_sb3.buffers import DemoLearnerMixin, DemoTransitions, add_transitions, demo_transitions
from dgql_sb3.qtopt.encoders import ShiftAugmentationMixin

SelfBC = TypeVar("SelfBC", bound="BC")

#: What BC learns to output: the expert's labels where a set has them, or the executed actions.
Labels = Literal["expert", "executed"]


def with_expert_labels(transitions: DemoTransitions, demo_set: DemoSet) -> DemoTransitions:
    """``transitions`` (of ``demo_set``, in order) with the set's ``expert_actions`` as their actions.

    The observations stay those the executed actions led to: DART's pairs of (state the noisy
    execution visited, action the expert chose there).

    Raises:
        DemoFormatError: the labels do not fit the transitions (shape, dtype or count), naming them.
    """
    labels = demo_set.expert_actions()
    if labels is None:
        raise DemoFormatError("the demo set has no expert_actions to label its transitions with")
    check_labels(labels, transitions.actions, f"expert_actions of the {demo_set.env_id!r} demo set")
    return dataclasses.replace(transitions, actions=labels.astype(transitions.actions.dtype, copy=False))


class BC(ShiftAugmentationMixin, DemoLearnerMixin, OffPolicyAlgorithm):
    """Behaviour cloning (Pomerleau 1989; paper ref. [2]) on demo (observation, action) pairs.

    The demos are replayed through their env (:func:`dgql_sb3.buffers.demo_transitions`) into a
    buffer of exactly their size; training samples only from it. ``learn(total_timesteps)`` steps
    the env with the current policy so that SB3's rollout logs and callbacks (``EvalCallback``,
    rl_zoo3) see how the clone does, but those steps are not learned from: every env step is
    followed by ``gradient_steps`` supervised updates. :meth:`pretrain` trains without the env.
    The trained model is a guide policy for :class:`dgql_envs.guide.GuidePolicyCurriculum`.

    **Labels.** A demo set recorded with execution noise (DART, Laskey et al. 2017; demo format 3,
    ``dgql-make-demos bingrasp --execution-noise``) stores what the env executed as ``actions`` and
    the expert's own actions as ``expert_actions``. With ``labels="expert"`` (the default) BC learns
    the expert's actions at the states the noisy execution visited, which is what DART asks of the
    learner; a set without them (a noiseless expert's: the two are the same) is learnt from its
    ``actions``, and BC says so once with a ``UserWarning``. ``labels="executed"`` learns the
    executed actions. Demos given as :class:`~dgql_sb3.buffers.DemoTransitions` are learnt as they
    are (label them with :func:`with_expert_labels`). For actions read by sign (BinGrasp's grip and
    terminate) the policy can classify instead of regress: ``policy_kwargs=dict(sign_dims=[4, 5])``.

    **Weight averaging.** With ``ema=0.999`` BC also keeps an exponential moving average of the
    policy's weights (Polyak averaging; the decay warms up as ``min(ema, (1 + n) / (10 + n))`` after
    ``n`` updates, so short runs are not stuck near the initial weights) and acts with it:
    :meth:`predict` (rollouts, evaluations, the guide) uses :attr:`ema_policy`, while the updates
    train :attr:`policy` exactly as without it. Both are saved with the model.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a :class:`BCPolicy` subclass.
        env: the env (or its id), used for the spaces and for monitoring rollouts.
        demos: the demo set (or its path) to clone, or its transitions already replayed
            (:class:`dgql_sb3.buffers.DemoTransitions`, e.g. with a feature edited); required to learn.
        learning_rate: learning rate (a float or a schedule of the progress remaining).
        batch_size: minibatch size.
        train_freq: supervised updates happen every this many env steps.
        gradient_steps: supervised updates per ``train_freq``.
        demo_env_id: env to replay the demos in (``None``: the demo set's id).
        demo_env_kwargs: its kwargs (``None``: the set's recorded kwargs).
        labels: ``"expert"``: learn the set's ``expert_actions`` where it has them, else its actions
            (with a warning); ``"executed"``: learn the executed actions.
        augmentation_pad: image observations only: DrQ's random shifts by up to this many pixels on
            every sampled frame (:func:`~dgql_sb3.qtopt.encoders.shifted_samples`, as QT-Opt's and
            AWAC's); 0 (default) turns it off. Acting never shifts.
        ema: decay of the moving average of the weights that acts (``0`` (default): none, the trained
            weights act); in ``[0, 1)``.
        stats_window_size: episodes averaged in the rollout logs.
        tensorboard_log: tensorboard folder (``None``: none).
        policy_kwargs: kwargs of the policy (``net_arch``, ...).
        verbose: 0 silent, 1 info, 2 debug.
        seed: random seed.
        device: torch device.
        _init_setup_model: build the network now.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: BCPolicy

    def __init__(
        self,
        policy: str | type[BCPolicy],
        env: GymEnv | str,
        demos: DemoSource | DemoTransitions | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 64,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        demo_env_id: str | None = None,
        demo_env_kwargs: dict[str, Any] | None = None,
        labels: Labels = "expert",
        augmentation_pad: int = 0,
        ema: float = 0.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=1,  # a placeholder: the demo buffer is sized to the demos when they are added
            learning_starts=0,
            batch_size=batch_size,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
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
        if labels not in ("expert", "executed"):
            raise ValueError(f"labels must be 'expert' or 'executed', got {labels!r}")
        if not 0.0 <= ema < 1.0:
            raise ValueError(f"ema (the weights' moving-average decay) must be in [0, 1), got {ema!r}")
        self.ema = float(ema)
        self.demos = demos
        self.labels = labels
        self._init_augmentation(augmentation_pad, env)
        self.demo_env_id = demo_env_id
        self.demo_env_kwargs = demo_env_kwargs
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self._setup_augmentation()
        self._demos_added = False
        self.ema_policy: BCPolicy | None = None
        if self.ema > 0.0:
            self.ema_policy = copy.deepcopy(self.policy)
            self.ema_policy.optimizer = None  # type: ignore[assignment]  # never trained: no optimizer state
            self.ema_policy.requires_grad_(False)
            self.ema_policy.set_training_mode(False)
            self.ema_updates = getattr(self, "ema_updates", 0)  # kept by load (set before _setup_model)

    def _update_ema(self) -> None:
        assert self.ema_policy is not None
        decay = min(self.ema, (1.0 + self.ema_updates) / (10.0 + self.ema_updates))
        with th.no_grad():
            for averaged, trained in zip(self.ema_policy.parameters(), self.policy.parameters(), strict=True):
                averaged.lerp_(trained, 1.0 - decay)
        self.ema_updates += 1

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """The action of :attr:`ema_policy` (the averaged weights) where ``ema`` is on, else of :attr:`policy`."""
        acting = self.policy if self.ema_policy is None else self.ema_policy
        return acting.predict(observation, state, episode_start, deterministic)

    def _add_demos_once(self) -> None:
        if self._demos_added:
            return
        if self.demos is None:
            raise ValueError("BC needs demos=... (a demo set or the path of one) to learn from")
        transitions = self.demos if isinstance(self.demos, DemoTransitions) else self._labelled_transitions()
        self._count_in_normalizer(transitions)
        self.replay_buffer = ReplayBuffer(
            len(transitions) + 1, self.observation_space, self.action_space, device=self.device, n_envs=1
        )
        self.num_demo_transitions = add_transitions(self.replay_buffer, transitions)
        self._demos_added = True

    def _labelled_transitions(self) -> DemoTransitions:
        """The demos replayed through their env, with the labels :attr:`labels` asks for."""
        assert self.demos is not None and not isinstance(self.demos, DemoTransitions)
        demo_set = load_demos(resolve_demo_path(self.demos))
        transitions = demo_transitions(demo_set, self.demo_env_id, self.demo_env_kwargs)
        if self.labels == "executed":
            return transitions
        if not demo_set.has_expert_actions:
            warnings.warn(
                f"BC(labels='expert'): the {demo_set.env_id!r} demo set ({len(demo_set)} demos) has no "
                "expert_actions; learning its executed actions instead (record labels with "
                "`dgql-make-demos bingrasp --execution-noise SIGMA`, or pass labels='executed')",
                UserWarning,
                stacklevel=4,
            )
            return transitions
        return with_expert_labels(transitions, demo_set)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # BC learns from the demos only: online steps are for monitoring and are not stored.
        self._last_obs = new_obs
        if self._vec_normalize_env is not None:
            self._last_original_obs = self._vec_normalize_env.get_original_obs()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses, accuracies = [], []
        for _ in range(gradient_steps):
            data = self._sample_replay(batch_size)
            loss = self.policy.bc_loss(data.observations, data.actions)
            self.policy.optimizer.zero_grad()
            loss.backward()
            self.policy.optimizer.step()
            if self.ema_policy is not None:
                self._update_ema()
            losses.append(loss.item())
            if self.policy.discrete:
                with th.no_grad():
                    predicted = self.policy(data.observations).argmax(dim=1)
                    accuracies.append((predicted == data.actions.long().reshape(-1)).float().mean().item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))
        if accuracies:
            self.logger.record("train/accuracy", float(np.mean(accuracies)))

    def learn(
        self: SelfBC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "BC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfBC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "num_demo_transitions", "augment", "ema_policy"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", *(["ema_policy"] if self.ema_policy is not None else [])], []
