"""Demo sets as Minari datasets (https://minari.farama.org): export one, import one back.

Needs the ``minari`` extra (``pip install "dgql[minari]"``: minari 0.5.1-0.5.3, the versions that
install beside robosuite's numpy < 2, with h5py).

:func:`export_minari` writes one Minari episode per demo: observations (the set's own where it
has them and the export env is the set's, else re-rendered by a zero-noise replay in the export
env), actions, rewards, terminations and truncations (a demo that ends without the env ending the
episode ends in a truncation). The replay must reproduce the recorded rewards and success, or the
export stops with :class:`~dgql_envs.demos.DemoMismatchError`. Per-episode metadata holds the
reset seed (Minari's ``seed``), the exact initial simulator state (``initial_state``), the
success flag and, for a set recorded with execution noise, the expert's labels (``expert_actions``,
beside the executed ``actions``), so that :func:`import_minari` rebuilds a set that replays exactly
and keeps what behaviour cloning learns from. The dataset's env
spec is the export env's id (no curriculum), so ``dataset.recover_environment()`` builds it.

**Images are stored lossless.** Minari 0.5 JPEG-encodes every ``uint8`` array shaped like an image
(``(T, H, W, 1 or 3)``, ``(T, H, W)``). dgql therefore stores ``uint8`` image observations
channel-first, ``(3, H, W)`` (the layout SB3's CNN policies take), which Minari keeps as raw
bytes; the dataset's ``observation_space`` says so and :func:`import_minari` turns them back.
The set-level record (env id and kwargs, package version, extras, dynamics version, the layout) is the dataset
metadata key ``dgql``, a JSON string.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dgql_envs.demos import Demo, DemoFormatError, DemoMismatchError, DemoSet, load_demos
from dgql_envs.shipped import resolve_demo_path
from dgql_envs.wrappers import DemoSource, observation_at, reset_to_start

if TYPE_CHECKING:
    from minari import MinariDataset

#: Dataset metadata key of dgql's set-level record.
METADATA_KEY = "dgql"


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise ImportError(
            'Minari export/import needs the minari extra: pip install "dgql[minari]" '
            '(minari>=0.5.1,<0.5.4 and h5py, which install beside numpy < 2)'
        ) from None
    return minari


def _channel_first(space: spaces.Space) -> bool:
    """Whether Minari 0.5 would JPEG-encode observations of ``space`` (uint8 images, channel-last or grey)."""
    return (
        isinstance(space, spaces.Box)
        and space.dtype == np.uint8
        and (space.shape is not None and len(space.shape) == 3 and space.shape[-1] in (1, 3))
    )


def stored_observation_space(space: spaces.Space) -> spaces.Space:
    """The observation space a Minari export stores for an env's ``space`` (images channel-first)."""
    if not _channel_first(space):
        if isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 2:
            raise ValueError("grey-scale (H, W) uint8 observations are not supported by the Minari export yet")
        return space
    assert isinstance(space, spaces.Box)
    return spaces.Box(
        np.moveaxis(space.low, -1, 0), np.moveaxis(space.high, -1, 0), dtype=np.uint8
    )  # fmt: skip


def _replay(
    env: gym.Env[Any, Any], demo: Demo, index: int, env_id: str
) -> tuple[list[Any], list[bool], list[bool], list[bool]]:
    """Zero-noise replay of ``demo`` from its start: observations, terminations, truncations, successes."""
    observed = reset_to_start(env, demo.reset_seed, demo.initial_state)
    obs, info = observation_at(env, observed)
    observations, terminations, truncations, rewards = [obs], [], [], []
    successes = [bool(info.get("is_success", False))]
    terminated = truncated = False
    for step, action in enumerate(demo.actions):
        if terminated or truncated:
            raise DemoMismatchError(
                f"demo {index} has {len(demo)} actions but its replay in {env_id!r} ended after {step}"
            )
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        terminations.append(bool(terminated))
        truncations.append(bool(truncated))
        rewards.append(float(reward))
        successes.append(bool(info.get("is_success", terminated)))
    if not np.allclose(rewards, demo.rewards, rtol=0.0, atol=1e-6):
        raise DemoMismatchError(f"replaying demo {index} in {env_id!r} gave other rewards than the recorded ones")
    if bool(info.get("is_success", terminated)) != bool(demo.success):
        raise DemoMismatchError(f"demo {index} is recorded as success={demo.success}; its replay in {env_id!r} differs")
    if not (terminations[-1] or truncations[-1]):
        truncations[-1] = True  # the demo stops here: for a dataset, the episode is cut off
    return observations, terminations, truncations, successes


def export_minari(
    demos: DemoSource,
    dataset_id: str,
    env_id: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
) -> MinariDataset:
    """Write a demo set as the local Minari dataset ``dataset_id`` (e.g. ``"dgql/linegrid/expert-v0"``).

    Args:
        demos: a demo set or the path of one.
        dataset_id: Minari id, ``(namespace/)(env_name/)name-v(version)``; it must not exist yet.
        env_id: the env whose observations the dataset holds (e.g. ``"DGQL/BinGraspState-v0"`` for
            a set recorded on ``DGQL/BinGrasp-v0``); ``None``: the set's own id.
        env_kwargs: kwargs of that env; ``None``: the set's recorded kwargs with the set's id, the
            id's defaults with another id.
        author: the dataset's author (Minari warns when it, ``author_email`` or ``code_permalink`` is missing).
        author_email: the author's contact.
        code_permalink: link to the versioned code that made the demos.
        description: the dataset's description.

    Returns:
        The new dataset (also found later by ``minari.load_dataset(dataset_id)``).

    Raises:
        DemoMismatchError: a zero-noise replay does not reproduce a demo.
    """
    minari = _minari()
    from minari.data_collector import EpisodeBuffer

    from dgql_envs import __version__

    demo_set = load_demos(resolve_demo_path(demos))
    own_env = (env_id is None or env_id == demo_set.env_id) and env_kwargs is None
    env_id = demo_set.env_id if env_id is None else env_id
    kwargs = dict(demo_set.env_kwargs if own_env else env_kwargs or {})
    spec = gym.spec(env_id)
    env = gym.make(dataclasses.replace(spec, max_episode_steps=None), **kwargs)
    ignored = ("render_mode", *getattr(type(env.unwrapped), "DEMO_IGNORED_KWARGS", ()))
    try:
        demo_set.check_compatible(
            None, env.action_space, kwargs, ignored, getattr(env.unwrapped, "dynamics_version", None)
        )
    except DemoMismatchError:
        env.close()
        raise
    space = env.observation_space
    layout = "channel_first" if _channel_first(space) else "as_env"
    buffers, metadata = [], []
    try:
        for index, demo in enumerate(demo_set):
            observations, terminations, truncations, successes = _replay(env, demo, index, env_id)
            if own_env and demo.observations is not None:  # the set's own observations, in its own env
                observations = list(demo.observations)
            stacked = np.asarray(observations)
            if layout == "channel_first":
                stacked = np.ascontiguousarray(np.moveaxis(stacked, -1, 1))
            buffers.append(
                EpisodeBuffer(
                    id=index,
                    seed=int(demo.reset_seed),
                    observations=stacked,
                    actions=np.asarray(demo.actions),
                    rewards=list(np.asarray(demo.rewards, dtype=np.float64)),
                    terminations=terminations,
                    truncations=truncations,
                    infos={"is_success": np.asarray(successes)},
                )
            )
            episode: dict[str, Any] = {"success": bool(demo.success)}
            if demo.initial_state is not None:
                episode["initial_state"] = np.asarray(demo.initial_state, dtype=np.float64)
            if demo.expert_actions is not None:
                episode["expert_actions"] = np.asarray(demo.expert_actions)
            metadata.append(episode)
    finally:
        env.close()
    record = {
        "format": "dgql-demos",
        "env_id": demo_set.env_id,
        "env_kwargs": dict(demo_set.env_kwargs),
        "package_version": demo_set.package_version,
        "extras": dict(demo_set.extras),
        "dynamics_version": demo_set.dynamics_version,
        "observation_env_id": env_id,
        "observation_env_kwargs": kwargs,
        "observation_layout": layout,
    }
    dataset_env = dataclasses.replace(spec, kwargs={**spec.kwargs, **kwargs})
    dataset = minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        env=dataset_env,
        eval_env=dataset_env,
        observation_space=stored_observation_space(space),
        action_space=env.action_space,
        algorithm_name="dgql demo set",
        author=author,
        author_email=author_email,
        code_permalink=code_permalink,
        description=description or f"dgql demo set of {demo_set.env_id} ({len(demo_set)} demos)",
        data_format="hdf5",
        requirements=[f"dgql>={__version__}"],
    )
    dataset.storage.update_episode_metadata(metadata)
    dataset.storage.update_metadata({METADATA_KEY: json.dumps(record)})
    return dataset


def import_minari(dataset: str | MinariDataset) -> DemoSet:
    """A demo set from a Minari dataset (an id of a local dataset, or a loaded one).

    A dataset written by :func:`export_minari` gives back the set that was exported (observations
    only where they came from the set's own env). Another dataset needs each episode's ``seed``;
    its env id and kwargs come from its env spec, success from ``infos["is_success"]`` at the end
    (else the last termination), and it has no exact initial states.

    Raises:
        DemoFormatError: an episode without a reset seed, or a malformed dgql record.
    """
    minari = _minari()
    if isinstance(dataset, str):
        dataset = minari.load_dataset(dataset)
    raw = dataset.storage.metadata.get(METADATA_KEY)
    record = json.loads(raw) if raw is not None else None
    if record is not None and record.get("format") != "dgql-demos":
        raise DemoFormatError(f"dataset {dataset.id!r}: its {METADATA_KEY!r} record is not a dgql demo record")
    if record is None:
        if dataset.env_spec is None:
            raise DemoFormatError(f"dataset {dataset.id!r} has no env spec: the env its demos replay in is unknown")
        env_id, env_kwargs = dataset.env_spec.id, dict(dataset.env_spec.kwargs)
    else:
        env_id, env_kwargs = record["env_id"], dict(record["env_kwargs"])
    # Observations belong in the set only when they are the set's env's own (same id and kwargs).
    keep_observations = (
        record is not None
        and record["observation_env_id"] == env_id
        and record["observation_env_kwargs"] == env_kwargs
    )
    episodes_metadata = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    demos = []
    for episode, meta in zip(dataset.iterate_episodes(), episodes_metadata, strict=True):
        if "seed" not in meta:
            raise DemoFormatError(
                f"dataset {dataset.id!r}, episode {episode.id}: no reset seed; a demo must rebuild its start"
            )
        observations = None
        if keep_observations:
            observations = np.asarray(episode.observations)
            if record is not None and record["observation_layout"] == "channel_first":
                observations = np.ascontiguousarray(np.moveaxis(observations, 1, -1))
        if "success" in meta:
            success = bool(meta["success"])
        elif "is_success" in episode.infos:
            success = bool(np.asarray(episode.infos["is_success"])[-1])
        else:
            success = bool(episode.terminations[-1])
        state = meta.get("initial_state")
        labels = meta.get("expert_actions")
        demos.append(
            Demo(
                actions=np.asarray(episode.actions),
                rewards=np.asarray(episode.rewards, dtype=np.float64),
                success=success,
                reset_seed=int(meta["seed"]),
                initial_state=None if state is None else np.asarray(state, dtype=np.float64),
                observations=observations,
                expert_actions=None if labels is None else np.asarray(labels),
            )
        )
    return DemoSet(
        env_id=env_id,
        env_kwargs=env_kwargs,
        demos=tuple(demos),
        package_version=record["package_version"] if record is not None else "",
        extras=dict(record["extras"]) if record is not None else {"minari_dataset": dataset.id},
        dynamics_version=record.get("dynamics_version") if record is not None else None,
    )
