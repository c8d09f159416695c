"""The demo file format: round trip, atomic writes, and a clear error for each kind of bad input."""

import json
import os
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs
from dgql_envs.demos import Demo, DemoFormatError, DemoMismatchError, DemoSet, load_demos, save_demos


def _demo(length=3, state=True, observations=False, actions=None):
    actions = np.arange(length) % 4 if actions is None else actions
    return Demo(
        actions=np.asarray(actions, dtype=np.int64),
        rewards=np.zeros(len(actions)),
        success=False,
        reset_seed=5,
        initial_state=np.array([1.0]) if state else None,
        observations=np.arange(len(actions) + 1) if observations else None,
    )


def _set(*demos, env_id="DGQL/LineGrid-v0", env_kwargs=None):
    return DemoSet(env_id, env_kwargs or {"length": 20}, tuple(demos) or (_demo(),), dgql_envs.__version__)


def test_round_trip_keeps_everything(tmp_path):
    original = _set(_demo(3, observations=True), _demo(5, observations=True))
    path = original.save(tmp_path / "set.npz")
    loaded = load_demos(path)
    assert loaded.env_id == original.env_id and dict(loaded.env_kwargs) == {"length": 20}
    assert loaded.package_version == dgql_envs.__version__
    assert len(loaded) == 2 and list(loaded.lengths) == [3, 5]
    for a, b in zip(original, loaded):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.initial_state, b.initial_state)
        np.testing.assert_array_equal(a.observations, b.observations)
        assert a.success == b.success and a.reset_seed == b.reset_seed


def test_shipped_gridworld_demos_load_and_are_shortest_paths():
    for env_id, (_cls, _limit, demo_file) in dgql_envs.GRIDWORLDS.items():
        demos = load_demos(dgql_envs.shipped_demos(demo_file))
        assert demos.env_id == env_id and len(demos) == 1 and demos.success_rate == 1.0
        env = gym.make(env_id)
        assert len(demos[0]) == len(env.unwrapped.shortest_path_actions())
        demos.check_compatible(env_id, env.action_space)


def test_save_is_atomic_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "set.npz"
    _set(_demo(3)).save(path)
    before = path.read_bytes()

    class Boom(Exception):
        pass

    original_savez = np.savez_compressed

    def exploding_savez(handle, **arrays):
        handle.write(b"partial garbage")
        raise Boom

    np.savez_compressed = exploding_savez
    try:
        with pytest.raises(Boom):
            _set(_demo(7)).save(path)
    finally:
        np.savez_compressed = original_savez
    assert path.read_bytes() == before, "a failed save must leave the old file untouched"
    assert sorted(os.listdir(tmp_path)) == ["set.npz"], "no temporary file may be left behind"


def test_save_rejects_other_suffix(tmp_path):
    with pytest.raises(ValueError, match=".npz"):
        save_demos(_set(), tmp_path / "set.pkl")


def test_missing_file_raises_file_not_found_with_hint(tmp_path):
    with pytest.raises(FileNotFoundError, match="make_demos"):
        load_demos(tmp_path / "nope.npz")


def test_a_text_file_given_as_a_demo_set_is_not_a_demo_file(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("these are my notes, not demonstrations\n")
    with pytest.raises(DemoFormatError, match="is not a demo file") as error:
        load_demos(path)
    assert "pickle" not in str(error.value)
    with pytest.raises(DemoFormatError, match="is not a demo file"):
        gym.make("DGQL/LineGrid-v0", demos=str(path))


def test_truncated_file_raises_format_error(tmp_path):
    path = _set(_demo(50)).save(tmp_path / "set.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoFormatError):
        load_demos(path)


def test_npz_that_is_not_a_demo_set_is_rejected(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, x=np.zeros(3))
    with pytest.raises(DemoFormatError, match="lacks arrays"):
        load_demos(path)


def _rewrite(path, **changes):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_newer_format_version_is_rejected(tmp_path):
    path = _set().save(tmp_path / "set.npz")
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
    meta["format_version"] = 99
    _rewrite(path, meta=np.array(json.dumps(meta)))
    with pytest.raises(DemoFormatError, match="format_version 99"):
        load_demos(path)


def test_inconsistent_lengths_are_rejected(tmp_path):
    path = _set(_demo(3)).save(tmp_path / "set.npz")
    _rewrite(path, lengths=np.array([4]))
    with pytest.raises(DemoFormatError, match=r"expected \(4,\)"):
        load_demos(path)


def test_nan_actions_are_rejected(tmp_path):
    box = Demo(np.array([[0.1, np.nan]]), np.zeros(1), True, 0)
    path = tmp_path / "set.npz"
    _set(box, env_id="X-v0").save(path)
    with pytest.raises(DemoFormatError, match="NaN"):
        load_demos(path)


def test_empty_set_is_rejected_in_memory_and_on_disk(tmp_path):
    with pytest.raises(DemoFormatError, match="empty"):
        DemoSet("DGQL/LineGrid-v0", {}, (), "0")
    path = _set().save(tmp_path / "set.npz")
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
    meta["num_demos"] = 0
    _rewrite(path, meta=np.array(json.dumps(meta)), lengths=np.zeros(0, dtype=np.int64),
             reset_seeds=np.zeros(0, dtype=np.int64), successes=np.zeros(0, bool),
             actions=np.zeros(0, dtype=np.int64), rewards=np.zeros(0), initial_states=np.zeros((0, 1)))
    with pytest.raises(DemoFormatError, match="empty"):
        load_demos(path)


def test_demo_without_actions_or_with_mismatched_rewards_is_rejected():
    with pytest.raises(DemoFormatError, match="at least one action"):
        Demo(np.zeros(0, dtype=np.int64), np.zeros(0), False, 0)
    with pytest.raises(DemoFormatError, match="rewards"):
        Demo(np.zeros(3, dtype=np.int64), np.zeros(2), False, 0)


def test_mixed_initial_states_are_rejected():
    with pytest.raises(DemoFormatError, match="initial_state"):
        _set(_demo(state=True), _demo(state=False))


def test_demos_from_another_env_id_are_rejected_by_the_env(line_demos):
    demos = load_demos(line_demos)
    with pytest.raises(DemoMismatchError, match="recorded on 'DGQL/LineGrid-v0' but the env is 'DGQL/MazeGrid-v0'"):
        gym.make("DGQL/MazeGrid-v0", demos=demos)


def test_demos_recorded_with_other_kwargs_are_rejected(line_demos):
    with pytest.raises(DemoMismatchError, match="length=6 but the env has length=20"):
        gym.make("DGQL/LineGrid-v0", demos=line_demos)
    gym.make("DGQL/LineGrid-v0", demos=line_demos, length=6)  # the right world is accepted


def test_wrong_action_dtype_shape_and_range_are_rejected():
    space = gym.spaces.Discrete(4)
    with pytest.raises(DemoMismatchError, match="integer actions"):
        _set(Demo(np.zeros(3, dtype=np.float32), np.zeros(3), True, 0)).check_compatible(None, space)
    with pytest.raises(DemoMismatchError, match="range"):
        _set(_demo(actions=[0, 7])).check_compatible(None, space)
    box = gym.spaces.Box(-1, 1, shape=(2,))
    with pytest.raises(DemoMismatchError, match="shape"):
        _set(Demo(np.zeros((3, 3), np.float32), np.zeros(3), True, 0)).check_compatible(None, box)
    with pytest.raises(DemoMismatchError, match="float actions"):
        _set(Demo(np.zeros((3, 2), np.int64), np.zeros(3), True, 0)).check_compatible(None, box)
    with pytest.raises(DemoMismatchError, match="bounds"):
        _set(Demo(np.full((3, 2), 2.0), np.zeros(3), True, 0)).check_compatible(None, box)


def test_a_zip_without_meta_json_is_rejected(tmp_path):
    path = _set().save(tmp_path / "set.npz")
    _rewrite(path, meta=np.array("{not json"))
    with pytest.raises(DemoFormatError, match="JSON"):
        load_demos(path)
    assert zipfile.is_zipfile(path)


def test_dynamics_version_round_trips_and_format_1_files_still_load(tmp_path):
    import dataclasses

    versioned = dataclasses.replace(_set(), dynamics_version="gridworld-test-2")
    assert load_demos(versioned.save(tmp_path / "v2.npz")).dynamics_version == "gridworld-test-2"
    path = _set().save(tmp_path / "v1.npz")

    def rewrite_meta(**changes):
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
        meta.update(changes)
        meta = {key: value for key, value in meta.items() if value is not None}
        _rewrite(path, meta=np.array(json.dumps(meta)))

    rewrite_meta(format_version=1, dynamics_version=None)  # as a format-1 file: no dynamics key
    old = load_demos(path)
    assert old.dynamics_version is None and len(old) == 1
    old.check_compatible("DGQL/LineGrid-v0", gym.spaces.Discrete(4))  # an env without a version: fine
    with pytest.raises(DemoMismatchError, match="no dynamics version.*'gridworld-test-2'"):
        old.check_compatible("DGQL/LineGrid-v0", gym.spaces.Discrete(4), dynamics_version="gridworld-test-2")
    with pytest.raises(DemoMismatchError, match="'gridworld-test-2'.*'other-1'"):
        versioned.check_compatible(None, gym.spaces.Discrete(4), dynamics_version="other-1")
    rewrite_meta(format_version=2, dynamics_version=7)
    with pytest.raises(DemoFormatError, match="dynamics_version must be a string"):
        load_demos(path)


# -- format 3: the expert's labels beside the executed actions (DART) --------------------------------------
def _labelled(length=3, labels=None):
    actions = np.arange(length) % 4
    return Demo(
        actions=actions.astype(np.int64), rewards=np.zeros(length), success=True, reset_seed=7,
        initial_state=np.array([1.0]),
        expert_actions=np.asarray((actions + 1) % 4 if labels is None else labels),
    )  # fmt: skip


def test_expert_actions_round_trip_in_format_3(tmp_path):
    original = _set(_labelled(3), _labelled(5))
    path = original.save(tmp_path / "set.npz")
    with np.load(path) as data:
        assert json.loads(str(data["meta"]))["format_version"] == 3
        assert data["expert_actions"].shape == (8,)
    loaded = load_demos(path)
    assert loaded.has_expert_actions
    for a, b in zip(original, loaded, strict=True):
        np.testing.assert_array_equal(a.expert_actions, b.expert_actions)
        np.testing.assert_array_equal(a.actions, b.actions)  # the executed ones are kept apart
    np.testing.assert_array_equal(loaded.expert_actions(), np.concatenate([d.expert_actions for d in original]))
    loaded.check_compatible("DGQL/LineGrid-v0", gym.spaces.Discrete(4))
    assert not _set().has_expert_actions and _set().expert_actions() is None


def test_shipped_sets_of_formats_1_and_2_still_load_without_labels():
    for name in ("linegrid.npz", "mazegrid.npz", "roomsgrid.npz", "bingrasp_100.npz", "bingrasp_200.npz"):
        with np.load(dgql_envs.shipped_demos(name)) as data:
            assert json.loads(str(data["meta"]))["format_version"] in (1, 2)
        demos = load_demos(dgql_envs.shipped_demos(name))
        assert not demos.has_expert_actions and all(d.expert_actions is None for d in demos)


@pytest.mark.parametrize(
    ("labels", "message"),
    [
        (np.zeros(2, dtype=np.int64), r"a demo's expert_actions must have the shape of the actions, \(3,\)"),
        (np.zeros((3, 1), dtype=np.int64), r"must have the shape of the actions, \(3,\).*got \(3, 1\)"),
        (np.zeros(3, dtype=np.float32), "a demo's expert_actions has dtype float32 but the actions have dtype int64"),
    ],
)
def test_labels_of_the_wrong_length_shape_or_dtype_are_named(labels, message):
    with pytest.raises(DemoFormatError, match=message):
        _labelled(3, labels=labels)


def test_bad_labels_on_disk_are_named(tmp_path):
    path = _set(_labelled(3)).save(tmp_path / "set.npz")
    _rewrite(path, expert_actions=np.zeros(4, dtype=np.int64))
    with pytest.raises(DemoFormatError, match=r"'expert_actions' must have the shape of the actions, \(3,\)"):
        load_demos(path)
    _rewrite(path, expert_actions=np.zeros(3, dtype=np.float64))
    with pytest.raises(DemoFormatError, match="'expert_actions' has dtype float64"):
        load_demos(path)
    box = _set(Demo(np.zeros((2, 2)), np.zeros(2), True, 0, expert_actions=np.zeros((2, 2))), env_id="X-v0")
    path = box.save(tmp_path / "box.npz")
    _rewrite(path, expert_actions=np.array([[0.0, np.nan], [0.0, 0.0]]))
    with pytest.raises(DemoFormatError, match="'expert_actions' contains NaN"):
        load_demos(path)
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
    meta["format_version"] = 2
    _rewrite(path, meta=np.array(json.dumps(meta)), expert_actions=np.zeros((2, 2)))
    with pytest.raises(DemoFormatError, match="'expert_actions' needs format_version 3"):
        load_demos(path)


def test_labels_in_some_demos_only_or_out_of_bounds_are_rejected():
    with pytest.raises(DemoFormatError, match="every demo in a set has expert_actions or none"):
        _set(_labelled(3), _demo(3))
    with pytest.raises(DemoMismatchError, match=r"demo expert_actions range over \[1, 9\]"):
        _set(_labelled(3, labels=[1, 9, 2])).check_compatible(None, gym.spaces.Discrete(4))
