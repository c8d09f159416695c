"""The folder of replayed demo transitions: hits load what the replay gave, anything else replays again."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dgql_envs.demos import DemoMismatchError, load_demos
from dgql_sb3 import demo_cache
from dgql_sb3.buffers import DemoTransitions, demo_transitions
from dgql_sb3.demo_cache import cache_folder, cache_key, load_cached, store, transitions_cache

LINE = "demos/linegrid.npz"


def _fields(transitions: DemoTransitions) -> dict:
    return {name: getattr(transitions, name) for name in demo_cache.FIELDS}


def test_a_replay_is_stored_once_and_then_loaded_from_the_folder(tmp_path) -> None:
    with transitions_cache(tmp_path) as use:
        first = demo_transitions(LINE)
        files = list(tmp_path.glob("*.npz"))
        assert len(files) == 1 and (use.loaded, use.stored) == (0, 1)
        # A hit is read from the file, not replayed: a file that says otherwise is what comes back.
        fields = _fields(first)
        store(tmp_path, files[0].stem, {**fields, "rewards": fields["rewards"] + 5.0})
        again = demo_transitions(LINE)
        assert use.loaded == 1
    np.testing.assert_array_equal(again.rewards, first.rewards + 5.0)
    for name in set(demo_cache.FIELDS) - {"rewards"}:
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
        assert getattr(again, name).dtype == getattr(first, name).dtype
    assert not list(tmp_path.glob("*.tmp")), "no temporary file is left behind"


def test_the_key_changes_with_the_demos_the_env_and_the_tolerance() -> None:
    demo_set = load_demos(LINE)
    key = cache_key(demo_set, demo_set.env_id, demo_set.env_kwargs, 1e-6)
    assert key == cache_key(load_demos(LINE), demo_set.env_id, dict(demo_set.env_kwargs), 1e-6)
    changed = demo_set[0].actions.copy()
    changed[0] += 1
    other_actions = dataclasses.replace(demo_set[0], actions=changed)
    other_seed = dataclasses.replace(demo_set[0], reset_seed=demo_set[0].reset_seed + 1)
    others = {
        cache_key(dataclasses.replace(demo_set, demos=(other_actions,)), demo_set.env_id, demo_set.env_kwargs, 1e-6),
        cache_key(dataclasses.replace(demo_set, demos=(other_seed,)), demo_set.env_id, demo_set.env_kwargs, 1e-6),
        cache_key(demo_set, "DGQL/LineGridReplay-v0", demo_set.env_kwargs, 1e-6),
        cache_key(demo_set, demo_set.env_id, {**demo_set.env_kwargs, "slip": 0.1}, 1e-6),
        cache_key(demo_set, demo_set.env_id, demo_set.env_kwargs, 1e-3),
    }
    assert key not in others and len(others) == 5


def test_a_file_that_does_not_read_back_is_replayed_again_and_replaced(tmp_path) -> None:
    with transitions_cache(tmp_path):
        reference = demo_transitions(LINE)
        (path,) = tmp_path.glob("*.npz")
        path.write_bytes(path.read_bytes()[:100])  # cut off, as by a full disk
        with pytest.warns(UserWarning, match="do not read back"):
            again = demo_transitions(LINE)
        np.testing.assert_array_equal(again.observations, reference.observations)
        assert load_cached(tmp_path, path.stem) is not None  # the file is whole again
        store(tmp_path, "another", _fields(reference))
        path.write_bytes((tmp_path / "another.npz").read_bytes())  # a file of another key under this name
        with pytest.warns(UserWarning, match="holds key 'another'"):
            assert load_cached(tmp_path, path.stem) is None


def test_a_replay_that_fails_its_checks_stores_nothing(tmp_path) -> None:
    demo_set = load_demos(LINE)
    wrong = dataclasses.replace(demo_set[0], rewards=demo_set[0].rewards + 1.0)
    with transitions_cache(tmp_path), pytest.raises(DemoMismatchError, match="rewards"):
        demo_transitions(dataclasses.replace(demo_set, demos=(wrong,)))
    assert not list(tmp_path.iterdir())


def test_dict_observations_round_trip(tmp_path) -> None:
    count = 4
    fields = {
        "observations": {"image": np.zeros((count, 8, 8, 3), np.uint8), "state": np.ones((count, 2), np.float32)},
        "actions": np.arange(count, dtype=np.int64),
        "rewards": np.zeros(count, np.float32),
        "next_observations": {"image": np.full((count, 8, 8, 3), 7, np.uint8), "state": np.ones((count, 2))},
        "terminated": np.array([False, False, False, True]),
        "demo_end": np.array([False, False, False, True]),
        "demo_index": np.zeros(count, np.int64),
    }
    store(tmp_path, "k", fields)
    loaded = load_cached(tmp_path, "k")
    assert loaded is not None and set(loaded["observations"]) == {"image", "state"}
    image = loaded["next_observations"]["image"]
    assert image.dtype == np.uint8 and image[0, 0, 0, 0] == 7
    assert len(DemoTransitions(**loaded)) == count


def test_the_folder_comes_from_the_block_else_the_environment(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv(demo_cache.ENV_VARIABLE, raising=False)
    assert cache_folder() is None
    monkeypatch.setenv(demo_cache.ENV_VARIABLE, str(tmp_path))
    assert cache_folder() == tmp_path
    with transitions_cache(None):
        assert cache_folder() is None  # a block without a cache, whatever the environment says
        demo_transitions(LINE)
    assert not list(tmp_path.iterdir())
    monkeypatch.setenv(demo_cache.ENV_VARIABLE, "off")
    assert cache_folder() is None
