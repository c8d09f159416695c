"""Demo sets as Minari datasets: export, import, and the imported set replays exactly."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs
from dgql_envs import DemoSet, load_demos
from dgql_envs.demos import DemoMismatchError

minari = pytest.importorskip("minari")
from dgql_envs.minari_io import export_minari, import_minari  # noqa: E402

ABOUT = {"author": "dgql tests", "author_email": "tests@dgql.invalid", "code_permalink": "tests/test_minari.py"}


@pytest.fixture(autouse=True)
def _local_datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _assert_same_sets(a: DemoSet, b: DemoSet, observations: bool = True) -> None:
    assert (a.env_id, dict(a.env_kwargs), len(a), a.dynamics_version) == (
        b.env_id, dict(b.env_kwargs), len(b), b.dynamics_version
    )
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.actions, y.actions) and x.actions.dtype == y.actions.dtype
        assert np.array_equal(x.rewards, y.rewards)
        assert (x.success, x.reset_seed) == (y.success, y.reset_seed)
        assert np.array_equal(x.initial_state, y.initial_state)
        if observations:
            assert np.array_equal(x.observations, y.observations)


def _replayed_states(env_id: str, demo_set: DemoSet, seeds: range, **kwargs) -> list[tuple]:
    """Zero-noise replay at the last stage: the state reached and the reset info, per seed."""
    env = gym.make(env_id, demos=demo_set, replay_noise=0.0, **kwargs)
    states = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        states.append((env.unwrapped.capture_state().tolist(), np.asarray(obs).tolist(), info["demo_index"]))
    env.close()
    return states


@pytest.mark.parametrize("name", ["linegrid.npz", "mazegrid.npz", "roomsgrid.npz"])
def test_a_gridworld_set_round_trips_and_replays_the_same(name):
    original = load_demos(dgql_envs.shipped_demos(name))
    dataset = export_minari(original, f"dgql/{name[:-4]}/expert-v0", **ABOUT)
    episode = next(dataset.iterate_episodes())
    assert len(episode) == len(original[0]) and episode.terminations[-1] and episode.infos["is_success"][-1]
    imported = import_minari(f"dgql/{name[:-4]}/expert-v0")
    _assert_same_sets(original, imported)
    replayed = _replayed_states(original.env_id, imported, range(3))
    assert replayed == _replayed_states(original.env_id, original, range(3))
    back = dataset.recover_environment()
    assert back.spec.id == original.env_id and back.observation_space == dataset.observation_space


def test_a_dataset_id_that_exists_is_refused_and_a_mismatched_env_too():
    export_minari("demos/linegrid.npz", "dgql/linegrid/expert-v0", **ABOUT)
    with pytest.raises(ValueError, match="already exists"):
        export_minari("demos/linegrid.npz", "dgql/linegrid/expert-v0", **ABOUT)
    with pytest.raises(DemoMismatchError, match="recorded with length=20"):  # another line length
        export_minari("demos/linegrid.npz", "dgql/linegrid/short-v0", env_kwargs={"length": 10}, **ABOUT)


@pytest.mark.robot
def test_a_bingrasp_set_exports_with_lossless_images_and_its_env_recovers():
    full = load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))
    subset = dataclasses.replace(full, demos=full.demos[:2])
    dataset_id = "dgql/bingrasp/expert-v0"
    export_minari(subset, dataset_id, **ABOUT)
    dataset = minari.load_dataset(dataset_id)
    assert dataset.total_episodes == 2 and dataset.total_steps == int(subset.lengths.sum())
    env = dataset.recover_environment()
    assert env.spec.id == "DGQL/BinGrasp-v0" and env.observation_space.shape == (64, 64, 3)
    assert dataset.observation_space.shape == (3, 64, 64)  # stored channel-first: Minari keeps it raw
    # Lossless: the stored frames are exactly the env's own, re-rendered here by replaying the demo.
    demo, episode = subset[0], next(dataset.iterate_episodes())
    env.reset(seed=demo.reset_seed)
    env.unwrapped.restore_state(demo.initial_state)
    frames = [env.unwrapped.observe()[0]] + [env.step(action)[0] for action in demo.actions]
    assert np.array_equal(np.moveaxis(episode.observations, 1, -1), np.asarray(frames))
    env.close()
    imported = import_minari(dataset)
    _assert_same_sets(subset, imported, observations=False)
    assert imported[0].observations.shape == (len(demo) + 1, 64, 64, 3)  # the image id's own observations
    stage = {"curriculum_stage": 20}
    assert _replayed_states("DGQL/BinGraspState-v0", imported, range(2), **stage) == _replayed_states(
        "DGQL/BinGraspState-v0", subset, range(2), **stage
    )


def test_the_demo_generator_exports_and_imports(tmp_path, capsys):
    from dgql_envs.make_demos import main

    main(["to-minari", "demos/mazegrid.npz", "dgql/mazegrid/cli-v0", "--author", "dgql tests"])
    main(["from-minari", "dgql/mazegrid/cli-v0", "--out", str(tmp_path / "back.npz")])
    assert "1 episodes, 26 steps" in capsys.readouterr().out
    _assert_same_sets(load_demos(dgql_envs.shipped_demos("mazegrid.npz")), load_demos(tmp_path / "back.npz"))


def test_the_expert_labels_of_a_noisy_set_survive_export_and_import():
    shipped = load_demos(dgql_envs.shipped_demos("roomsgrid.npz"))
    labels = (shipped[0].actions + 1) % 4  # labels that differ from the executed actions
    labelled = dataclasses.replace(shipped, demos=(dataclasses.replace(shipped[0], expert_actions=labels),))
    export_minari(labelled, "dgql/roomsgrid/dart-v0", **ABOUT)
    imported = import_minari("dgql/roomsgrid/dart-v0")
    _assert_same_sets(labelled, imported)
    assert imported.has_expert_actions
    np.testing.assert_array_equal(imported[0].expert_actions, labels)
    assert imported[0].expert_actions.dtype == labels.dtype
    np.testing.assert_array_equal(imported[0].actions, shipped[0].actions)  # the executed ones still replay
    assert not import_minari(export_minari(shipped, "dgql/roomsgrid/plain-v0", **ABOUT)).has_expert_actions
