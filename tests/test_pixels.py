"""QT-Opt from pixels: the encoder runs once per observation, the uint8 frame buffer, shifts, bad input, exit."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

import dgql_envs
from dgql_sb3.pixel_buffer import PixelReplayBuffer
from dgql_sb3.qtopt import QTOpt
from dgql_sb3.qtopt.encoders import KEYPOINT_CONV_LAYERS, PixelEncoder, RandomShiftsAug, SpatialSoftmax

IMAGE_ID, STATE_ID = "DGQL/BinGrasp-v0", "DGQL/BinGraspState-v0"
TINY = dict(net_arch=[8], features_extractor_kwargs=dict(conv_layers=((4, 8, 8), (8, 3, 1)), trunk_dim=8))
FRAME = (3, 16, 16)


def _frames(count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(count, *FRAME), dtype=np.uint8)


def _pixel_buffer(size: int, **kwargs) -> PixelReplayBuffer:
    return PixelReplayBuffer(
        size, spaces.Box(0, 255, FRAME, np.uint8), spaces.Box(-1, 1, (2,), np.float32), device="cpu", **kwargs
    )



def _mirror_adds(buffer: ReplayBuffer, reference: ReplayBuffer) -> None:
    """Every transition the learner adds to ``buffer`` goes to ``reference`` too (to compare what they store)."""
    original_add = buffer.add

    def add_both(*args, **kwargs) -> None:
        reference.add(*args, **kwargs)
        original_add(*args, **kwargs)

    buffer.add = add_both  # type: ignore[method-assign]

# -- the buffer (pure: synthetic frames) ------------------------------------------------------------
def test_buffer_stores_one_uint8_frame_per_transition_and_gives_next_observations_across_episode_ends() -> None:
    """Episodes that go on, terminate and time out; every sample's next observation is the one added."""
    frames = _frames(40)
    buffer = _pixel_buffer(100)
    added = []  # (obs index, next obs index, done, timeout)
    index = 0
    for length, ending in ((5, "terminated"), (3, "timeout"), (4, "terminated"), (6, "running")):
        for t in range(length):
            last = t == length - 1 and ending != "running"
            timeout = last and ending == "timeout"
            buffer.add(frames[index][None], frames[index + 1][None], np.zeros((1, 2)), np.ones(1), np.array([last]),
                       [{"TimeLimit.truncated": timeout}])  # fmt: skip
            added.append((index, index + 1, last, timeout))
            index += 1
        index += 1  # the next episode starts from another frame
    assert buffer.frames.dtype == np.uint8
    assert buffer.side_frame_count() == 1, "only the time-out's last frame is kept beside the ring"
    rows = np.arange(len(added))
    next_frames = buffer.next_frames(rows, np.zeros_like(rows))
    for row, (obs, nxt, done, timeout) in enumerate(added):
        assert np.array_equal(buffer.frames[row, 0].transpose(2, 0, 1), frames[obs])
        expected = frames[obs] if done and not timeout else frames[nxt]  # terminated: next obs not stored
        assert np.array_equal(next_frames[row].transpose(2, 0, 1), expected), row
    sample = buffer.sample(64)
    assert sample.observations.dtype == th.uint8 and sample.observations.shape == (64, *FRAME)
    assert sample.observations.is_contiguous(memory_format=th.channels_last)
    # time-outs bootstrap: the sampled done is 0 there, 1 at terminations
    assert set(sample.dones.flatten().tolist()) <= {0.0, 1.0}


def test_buffer_wraps_around_and_frees_the_frames_it_kept_beside() -> None:
    frames = _frames(300, seed=1)
    buffer = _pixel_buffer(16, store_terminal_frames=True)
    for step in range(200):
        done = step % 7 == 6
        buffer.add(frames[step][None], frames[step + 1 + done][None], np.zeros((1, 2)), np.zeros(1), np.array([done]),
                   [{"TimeLimit.truncated": False}])  # fmt: skip
    assert buffer.full and buffer.size() == 16
    assert buffer.side_frame_count() == sum(1 for step in range(184, 200) if step % 7 == 6)
    rows = np.arange(16)
    steps = (rows - buffer.pos) % 16 + 184  # the step each row holds
    next_frames = buffer.next_frames(rows, np.zeros_like(rows))
    for row, step in zip(rows, steps, strict=True):
        done = step % 7 == 6
        assert np.array_equal(next_frames[row].transpose(2, 0, 1), frames[step + 1 + done]), row


def test_buffer_keeps_the_next_frame_of_transitions_added_out_of_order() -> None:
    """Transitions that do not follow each other (demo rows, shuffled adds) keep their own next frames."""
    frames = _frames(20, seed=2)
    buffer = _pixel_buffer(10)
    for obs, nxt in ((0, 1), (5, 6), (6, 7), (11, 12)):
        buffer.add(frames[obs][None], frames[nxt][None], np.zeros((1, 2)), np.zeros(1), np.array([False]), [{}])
    next_frames = buffer.next_frames(np.arange(4), np.zeros(4, dtype=int))
    for row, nxt in enumerate((1, 6, 7, 12)):
        assert np.array_equal(next_frames[row].transpose(2, 0, 1), frames[nxt])
    assert buffer.side_frame_count() == 2


@pytest.mark.parametrize("steps", [7, 40])  # still filling (only the written rows are pickled); wrapped around
def test_a_pickled_buffer_holds_only_its_written_rows_and_loads_back_the_same(steps: int) -> None:
    import pickle

    space = spaces.Dict({"image": spaces.Box(0, 255, FRAME, np.uint8), "proprio": spaces.Box(-1, 1, (2,), np.float32)})
    buffer = PixelReplayBuffer(32, space, spaces.Box(-1, 1, (2,), np.float32), device="cpu")
    frames = _frames(steps + 1, seed=4)
    for step in range(steps):
        obs = {"image": frames[step][None], "proprio": np.full((1, 2), step, np.float32)}
        nxt = {"image": frames[step + 1][None], "proprio": np.full((1, 2), step + 1, np.float32)}
        buffer.add(obs, nxt, np.full((1, 2), step / steps), np.ones(1), np.array([step % 5 == 4]),
                   [{"TimeLimit.truncated": step % 10 == 9}])  # fmt: skip
    data = pickle.dumps(buffer)
    loaded = pickle.loads(data)
    frame_bytes = int(np.prod(FRAME))
    if steps < 32:
        assert len(data) < (steps + 8) * frame_bytes + 32 * 64, "a filling buffer pickles its written rows only"
    else:
        assert len(data) > 32 * frame_bytes
    assert (loaded.pos, loaded.full, loaded.size()) == (buffer.pos, buffer.full, buffer.size())
    for name in ("frames", "next_slot", "actions", "rewards", "dones", "timeouts"):
        assert getattr(loaded, name).shape == getattr(buffer, name).shape
        assert np.array_equal(getattr(loaded, name), getattr(buffer, name)), name
    for key in ("proprio",):
        assert np.array_equal(loaded.vectors[key], buffer.vectors[key])
        assert np.array_equal(loaded.next_vectors[key], buffer.next_vectors[key])
    rows = np.arange(buffer.size())
    assert np.array_equal(loaded.next_frames(rows, np.zeros_like(rows)), buffer.next_frames(rows, np.zeros_like(rows)))
    # it goes on filling as the original does
    for target in (buffer, loaded):
        obs = {"image": frames[0][None], "proprio": np.zeros((1, 2), np.float32)}
        target.add(obs, obs, np.zeros((1, 2)), np.zeros(1), np.array([False]), [{}])
    assert np.array_equal(loaded.frames, buffer.frames) and loaded.pos == buffer.pos


def test_dict_observations_store_the_image_as_frames_and_the_vectors_as_sb3_does() -> None:
    space = spaces.Dict({"image": spaces.Box(0, 255, FRAME, np.uint8), "proprio": spaces.Box(-1, 1, (2,), np.float32)})
    buffer = PixelReplayBuffer(10, space, spaces.Box(-1, 1, (2,), np.float32), device="cpu")
    frames = _frames(6, seed=3)
    for step in range(5):
        obs = {"image": frames[step][None], "proprio": np.full((1, 2), step, np.float32)}
        nxt = {"image": frames[step + 1][None], "proprio": np.full((1, 2), step + 1, np.float32)}
        buffer.add(obs, nxt, np.zeros((1, 2)), np.zeros(1), np.array([step == 4]), [{}])
    sample = buffer.sample(32)
    rows = sample.observations["proprio"][:, 0].long().numpy()
    for i, row in enumerate(rows):
        assert np.array_equal(sample.observations["image"][i].numpy(), frames[row])
        if row < 4:
            assert np.array_equal(sample.next_observations["image"][i].numpy(), frames[row + 1])
        assert float(sample.next_observations["proprio"][i, 0]) == row + 1


def test_a_buffer_that_cannot_fit_in_memory_is_refused_before_allocating() -> None:
    with pytest.raises(ValueError, match="GiB of memory is available; lower buffer_size"):
        PixelReplayBuffer(10**9, spaces.Box(0, 255, (3, 64, 64), np.uint8), spaces.Box(-1, 1, (6,)), device="cpu")
    buffer = _pixel_buffer(1000)
    per_transition = buffer.estimated_bytes() / 1000
    assert buffer.frame_bytes <= per_transition < buffer.frame_bytes + 64
    with pytest.raises(ValueError, match="image"):
        PixelReplayBuffer(10, spaces.Box(-1, 1, (5,)), spaces.Box(-1, 1, (2,)), device="cpu")


# -- the augmentation -----------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["channels_last", "contiguous"])
def test_random_shifts_are_whole_pixel_crops_of_the_edge_padded_image(layout: str) -> None:
    """Both code paths (numpy slicing for channels-last CPU frames, torch indexing otherwise)."""
    pad = 3
    images = th.from_numpy(_frames(32, seed=4))
    if layout == "channels_last":
        images = images.contiguous(memory_format=th.channels_last)
    th.manual_seed(0)
    shifted = RandomShiftsAug(pad)(images)
    assert shifted.shape == images.shape and shifted.dtype == th.uint8
    padded = np.pad(images.numpy(), ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
    offsets = set()
    for i in range(len(images)):
        matches = [
            (dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
            if np.array_equal(shifted[i].numpy(), padded[i, :, dy : dy + 16, dx : dx + 16])
        ]  # fmt: skip
        assert matches, f"image {i} is not a crop of its padded image"
        offsets.add(matches[0])
    assert len(offsets) > 10, "the shifts must differ between images"
    assert RandomShiftsAug(0)(images) is images


# -- keypoints ------------------------------------------------------------------------------------------
def test_spatial_softmax_reads_where_each_channel_fires_in_image_coordinates() -> None:
    """A channel with one strong pixel at row r, column c reads (x, y) = that pixel's place in [-1, 1]."""
    maps = th.full((2, 3, 5, 7), -50.0)
    places = [[(0, 0), (4, 6), (2, 3)], [(1, 5), (3, 1), (0, 6)]]
    for b, channels in enumerate(places):
        for c, (row, col) in enumerate(channels):
            maps[b, c, row, col] = 50.0
    keypoints = SpatialSoftmax(5, 7)(maps).reshape(2, 3, 2)
    expected = th.tensor([[[-1 + 2 * col / 6, -1 + 2 * row / 4] for row, col in channels] for channels in places])
    assert th.allclose(keypoints, expected, atol=1e-4)
    flat = SpatialSoftmax(5, 7)(th.zeros(1, 2, 5, 7))
    assert th.allclose(flat, th.zeros(1, 4), atol=1e-6), "a flat map reads the image centre"


def test_keypoint_encoder_gives_two_numbers_per_channel_and_reads_frames_as_floats_do() -> None:
    space = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    raw = PixelEncoder(space, conv_layers=KEYPOINT_CONV_LAYERS, trunk_dim=None, spatial_softmax=True)
    assert raw.features_dim == 2 * KEYPOINT_CONV_LAYERS[-1][0]
    frames = th.from_numpy(np.random.default_rng(1).integers(0, 256, size=(4, 3, 64, 64), dtype=np.uint8))
    keypoints = raw(frames)
    assert keypoints.shape == (4, raw.features_dim) and bool((keypoints.abs() <= 1).all())
    assert th.allclose(keypoints, raw(frames.float() / 255), atol=1e-5)
    assert not isinstance(raw.convs[-1], th.nn.ReLU), "the softmax reads the last map's raw logits"
    with pytest.raises(ValueError, match="spatial_softmax must be True or False"):
        PixelEncoder(space, spatial_softmax="yes")  # type: ignore[arg-type]


@pytest.mark.parametrize("method", ["bc", "awac"])
def test_bc_and_awac_image_policies_use_qtopts_pixel_encoder(method: str) -> None:
    """The pixel comparison compares methods, not encoders: every image policy gets ``PixelEncoder``."""
    from stable_baselines3.common.torch_layers import CombinedExtractor

    from dgql_sb3.awac import policies as awac_policies
    from dgql_sb3.bc import policies as bc_policies

    module = {"bc": bc_policies, "awac": awac_policies}[method]
    image = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    actions = spaces.Box(-1, 1, (6,), np.float32)
    with_vector = spaces.Dict({"image": image, "proprio": spaces.Box(-1, 1, (8,), np.float32)})
    vectors_only = spaces.Dict({"a": spaces.Box(-1, 1, (3,), np.float32), "b": spaces.Box(-1, 1, (2,), np.float32)})
    for policy_class, space, extractor in [(module.CnnPolicy, image, PixelEncoder),
                                           (module.MultiInputPolicy, with_vector, PixelEncoder),
                                           (module.MultiInputPolicy, vectors_only, CombinedExtractor)]:  # fmt: skip
        policy = policy_class(space, actions, lambda _: 1e-3, net_arch=[8])
        extractors = [m for m in policy.modules() if isinstance(m, (PixelEncoder, CombinedExtractor))]
        assert extractors and all(type(m) is extractor for m in extractors), (policy_class, space)
        obs = {k: th.as_tensor(v.sample()[None]) for k, v in space.spaces.items()} if isinstance(
            space, spaces.Dict) else th.as_tensor(space.sample()[None])  # fmt: skip
        assert policy._predict(obs, deterministic=True).shape == (1, 6)


# -- the learner on the real env -----------------------------------------------------------------------
@pytest.mark.robot
def test_pixel_encoder_runs_once_per_observation_for_acting_and_for_the_targets_argmax() -> None:
    model = QTOpt(
        "CnnPolicy", gym.make(IMAGE_ID), seed=0, learning_starts=20, batch_size=8, buffer_size=500,
        augmentation_pad=4, policy_kwargs=dict(TINY),
    )  # fmt: skip
    model.learn(60)
    assert isinstance(model.q_net.features_extractor, PixelEncoder)
    assert isinstance(model.replay_buffer, PixelReplayBuffer)
    calls: dict[str, list[int]] = {"online": [], "target": []}
    for name, net in (("online", model.q_net), ("target", model.q_net_target)):
        net.features_extractor.register_forward_hook(
            lambda module, inputs, output, name=name: calls[name].append(len(inputs[0]))
        )
    env = gym.make(IMAGE_ID)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)]).transpose(0, 3, 1, 2)
    model.predict(obs, deterministic=True)
    assert calls == {"online": [5], "target": []}, "CEM's 64 x 2 samples must reuse one encoder pass per state"
    calls["online"].clear()
    model.train(gradient_steps=1, batch_size=8)
    # One pass for s' in the target (its CEM argmax and both heads read it), one for s online.
    assert calls == {"online": [8], "target": [8]}


@pytest.mark.robot
def test_qtopt_learns_from_the_frame_and_the_grippers_state_of_the_image_id() -> None:
    env = gym.make("DGQL/BinGraspReplay-v0", proprioception=True, image_size=32, curriculum_stage=20, num_stages=25)
    model = QTOpt("MultiInputPolicy", env, seed=0, learning_starts=20, batch_size=8, buffer_size=500,
                  augmentation_pad=2, policy_kwargs=dict(TINY))  # fmt: skip
    model.learn(30)
    encoder = model.q_net.features_extractor
    assert isinstance(encoder, PixelEncoder) and encoder.vector_keys == ["proprio"]
    assert encoder.features_dim == 8 + 8  # the trunk's 8 and the 8 proprioceptive inputs
    assert isinstance(model.replay_buffer, PixelReplayBuffer)
    assert model.replay_buffer.frames.dtype == np.uint8 and model.replay_buffer.vectors["proprio"].dtype == np.float32
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert model.action_space.contains(action)
    env.close()


@pytest.mark.robot
def test_pixel_buffer_matches_sb3s_replay_buffer_on_a_real_rollout_with_time_outs() -> None:
    """Every transition SB3's two-frame buffer stores, the one-frame buffer gives back (time limit 4)."""
    model = QTOpt("CnnPolicy", gym.make(IMAGE_ID, time_limit=4), seed=1, learning_starts=10**6, buffer_size=200,
                  policy_kwargs=dict(TINY))  # fmt: skip
    reference = ReplayBuffer(200, model.observation_space, model.action_space, device="cpu")
    pixel = model.replay_buffer
    assert isinstance(pixel, PixelReplayBuffer)
    _mirror_adds(pixel, reference)
    model.learn(120)
    rows = np.arange(pixel.size())
    envs = np.zeros_like(rows)
    assert np.array_equal(pixel.frames[rows, 0].transpose(0, 3, 1, 2), reference.observations[rows, 0])
    next_frames = pixel.next_frames(rows, envs).transpose(0, 3, 1, 2)
    needed = (reference.dones[rows, 0] == 0) | (reference.timeouts[rows, 0] == 1)
    assert reference.timeouts[rows, 0].sum() >= 3, "the rollout must contain time-outs"
    assert np.array_equal(next_frames[needed], reference.next_observations[rows, 0][needed])
    assert pixel.side_frame_count() == int(reference.timeouts[rows, 0].sum())


@pytest.mark.robot
def test_bad_pixel_input_is_refused_before_training() -> None:
    with pytest.raises(ValueError, match="for state observations .* use MlpPolicy"):
        QTOpt("CnnPolicy", gym.make(STATE_ID), learning_starts=10)
    with pytest.raises(ValueError, match="use CnnPolicy for image ids"):
        QTOpt("MlpPolicy", gym.make(IMAGE_ID), learning_starts=10)
    image_env = gym.make(IMAGE_ID)
    with pytest.raises(ValueError, match="must be >= 0"):
        QTOpt("CnnPolicy", image_env, augmentation_pad=-1, policy_kwargs=dict(TINY))
    with pytest.raises(ValueError, match="smaller than the image"):
        QTOpt("CnnPolicy", image_env, augmentation_pad=64, policy_kwargs=dict(TINY))
    with pytest.raises(TypeError, match="integer"):
        QTOpt("CnnPolicy", image_env, augmentation_pad=2.5, policy_kwargs=dict(TINY))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="the observations have none"):
        QTOpt("MlpPolicy", gym.make(STATE_ID), augmentation_pad=4)
    with pytest.raises(ValueError, match="lower buffer_size"):
        QTOpt("CnnPolicy", image_env, buffer_size=10**9, policy_kwargs=dict(TINY))
    # a small buffer: the default 1,000,000 frames (~11.5 GiB) would be refused first on a loaded machine
    with pytest.raises(ValueError, match="do not fit a 64x64 image"):
        QTOpt("CnnPolicy", image_env, buffer_size=200, policy_kwargs=dict(net_arch=[8], features_extractor_kwargs=dict(
            conv_layers=((4, 8, 8), (8, 16, 1)))))  # fmt: skip


@pytest.mark.robot
def test_image_envs_exit_without_an_egl_traceback_when_not_closed(tmp_path: Path) -> None:
    script = textwrap.dedent(
        """
        import gymnasium as gym
        import dgql_envs
        env = gym.make("DGQL/BinGrasp-v0")
        env.reset(seed=0)
        env.step(env.action_space.sample())
        replay = gym.make("DGQL/BinGraspReplay-v0")
        replay.reset(seed=0)
        closed = gym.make("DGQL/BinGrasp-v0", image_size=32)
        closed.reset(seed=1)
        closed.close()
        print("done")
        """
    )
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=180, env=env,
                            cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "done"
    assert "Traceback" not in result.stderr and "EGL" not in result.stderr, result.stderr


@pytest.mark.robot
def test_demos_replay_into_dict_buffers_with_the_frame_and_the_grippers_state() -> None:
    """``proprioception=True`` demos: replayed as dicts, stored by SB3's Dict buffer and by the pixel buffer."""
    from stable_baselines3.common.buffers import DictReplayBuffer

    from dgql_envs.demos import load_demos
    from dgql_sb3.buffers import add_transitions, demo_transitions

    shipped = load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))
    two = dataclasses.replace(shipped, demos=shipped.demos[:2])
    kwargs = {"proprioception": True, "image_size": 32}
    transitions = demo_transitions(two, IMAGE_ID, kwargs)
    assert isinstance(transitions.observations, dict) and set(transitions.observations) == {"image", "proprio"}
    count = len(transitions)
    assert transitions.observations["image"].shape == (count, 32, 32, 3)
    assert transitions.observations["proprio"].shape == (count, 8)
    # within a demo, each next observation is the following observation
    same_demo = transitions.demo_index[1:] == transitions.demo_index[:-1]
    np.testing.assert_array_equal(transitions.next_observations["proprio"][:-1][same_demo],
                                  transitions.observations["proprio"][1:][same_demo])  # fmt: skip
    env = gym.make(IMAGE_ID, **kwargs)
    proprio = env.observation_space["proprio"]  # type: ignore[index]
    space = spaces.Dict({"image": spaces.Box(0, 255, (3, 32, 32), np.uint8), "proprio": proprio})
    for buffer in (DictReplayBuffer(count + 1, space, env.action_space, device="cpu"),
                   PixelReplayBuffer(count + 1, space, env.action_space, device="cpu")):  # fmt: skip
        assert add_transitions(buffer, transitions) == count
        sample = buffer.sample(4)
        assert tuple(sample.observations["image"].shape) == (4, 3, 32, 32)
        assert tuple(sample.next_observations["proprio"].shape) == (4, 8)
    env.close()


@pytest.mark.robot  # the probe module imports the BinGrasp env
def test_the_pixel_probe_targets_the_object_each_scene_lifts() -> None:
    """``grasped_targets``: per frame, the offset from the grip to its scene's lifted object, and that object's x, y."""
    from dgql_sb3.experiments.probes.pixel_features import GRASPED_FEATURES, grasped_targets

    features = np.zeros((3, 8), dtype=np.float32)
    features[:, :3] = [[0.0, 0.0, 1.0], [0.1, 0.2, 1.1], [0.5, 0.5, 0.9]]  # grip positions
    objects = np.array([[[1, 1, 0.8], [2, 2, 0.8]], [[1, 1, 0.8], [2, 2, 0.8]], [[3, 3, 0.8], [4, 4, 0.85]]])
    scene = np.array([0, 0, 1])
    grasped = np.array([1, 0])  # scene 0 lifts object 1, scene 1 object 0
    targets = grasped_targets(features, objects.astype(np.float32), grasped, scene)
    assert targets.shape == (3, len(GRASPED_FEATURES))
    np.testing.assert_allclose(targets[0], [2.0, 2.0, -0.2, 2.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(targets[1], [1.9, 1.8, -0.3, 2.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(targets[2], [2.5, 2.5, -0.1, 3.0, 3.0], atol=1e-6)


@pytest.mark.robot
@pytest.mark.parametrize("algo", ["awac", "bc"])
def test_awac_and_bc_shift_the_frames_they_learn_from_and_refuse_bad_pads(algo: str) -> None:
    """One frame everywhere in the buffer: with a pad, the encoders see it shifted; without, as stored."""
    from stable_baselines3.common.logger import configure

    from dgql_sb3 import AWAC, BC
    from dgql_sb3.qtopt.encoders import PixelEncoder

    env = gym.make(IMAGE_ID, image_size=32)
    cls = AWAC if algo == "awac" else BC
    extra = {"buffer_size": 50} if algo == "awac" else {}
    seen: dict[int, list[th.Tensor]] = {}
    for pad in (0, 3):
        model = cls("CnnPolicy", env, seed=0, augmentation_pad=pad, policy_kwargs=dict(TINY), device="cpu",
                    **extra)  # type: ignore[arg-type]  # fmt: skip
        model.set_logger(configure(None, []))
        shape = model.observation_space.shape
        frame = (np.arange(np.prod(shape)) % 251).astype(np.uint8).reshape(shape)  # no two pixels alike nearby
        model.replay_buffer = ReplayBuffer(20, model.observation_space, model.action_space, device="cpu")
        for _ in range(10):
            model.replay_buffer.add(frame[None], frame[None], model.action_space.sample()[None], np.zeros(1),
                                    np.zeros(1), [{}])  # fmt: skip
        seen[pad] = []
        for module in model.policy.modules():
            if isinstance(module, PixelEncoder):
                module.register_forward_hook(lambda m, inputs, output, pad=pad: seen[pad].append(inputs[0]))
        model.train(gradient_steps=1, batch_size=8)
        assert seen[pad], f"{algo}'s encoders never ran"
    stored = th.as_tensor(frame, dtype=th.float32) / 255

    def unit(images: th.Tensor) -> th.Tensor:  # the encoder takes raw uint8 frames or floats in [0, 1]
        return images.float() / 255 if images.dtype == th.uint8 else images

    assert all(th.allclose(unit(images), stored.expand_as(images)) for images in seen[0])
    shifted = [image for images in seen[3] for image in unit(images)]
    assert sum(not th.allclose(image, stored) for image in shifted) > len(shifted) // 2  # 1/49 unshifted by chance
    with pytest.raises(ValueError, match="smaller than the image"):
        cls("CnnPolicy", env, augmentation_pad=32, policy_kwargs=dict(TINY), **extra)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="the observations have none"):
        cls("MlpPolicy", gym.make(STATE_ID), augmentation_pad=4, **extra)  # type: ignore[arg-type]


@pytest.mark.robot
def test_awacs_demo_mix_buffer_keeps_each_frame_once_and_samples_what_sb3s_would() -> None:
    """Image AWAC with ``demo_ratio``: both parts store one frame a transition, the batches are SB3's two-frame ones."""
    from dgql_envs.demos import load_demos
    from dgql_sb3 import AWAC
    from dgql_sb3.buffers import DemoMixReplayBuffer, PixelDemoMixReplayBuffer, demo_transitions

    shipped = load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))
    two = dataclasses.replace(shipped, demos=shipped.demos[:2])
    kwargs = {"image_size": 32}
    model = AWAC("CnnPolicy", gym.make(IMAGE_ID, time_limit=4, **kwargs), demos=two, demo_env_kwargs=kwargs,
                 demo_ratio=0.5, buffer_size=200, learning_starts=10**6, seed=0, policy_kwargs=dict(TINY),
                 device="cpu")  # fmt: skip
    mixed = model.replay_buffer
    assert isinstance(mixed, PixelDemoMixReplayBuffer)
    reference = DemoMixReplayBuffer(200, model.observation_space, model.action_space, device="cpu", demo_ratio=0.5)
    _mirror_adds(mixed, reference)
    model.learn(40)
    assert reference.add_demos(demo_transitions(two, IMAGE_ID, kwargs)) == model.num_demo_transitions > 0
    assert isinstance(mixed.demo_buffer, PixelReplayBuffer) and mixed.size() == reference.size() == 40
    # about one frame a transition in each part, against SB3's two
    for ours, theirs in ((mixed, reference), (mixed.demo_buffer, reference.demo_buffer)):
        assert theirs is not None
        ours_bytes = ours.frames[: ours.size()].nbytes + ours.side_frames.nbytes
        theirs_bytes = theirs.observations[: theirs.size()].nbytes + theirs.next_observations[: theirs.size()].nbytes
        assert ours_bytes < 0.8 * theirs_bytes, (ours_bytes, theirs_bytes)
    for seed in range(3):
        np.random.seed(seed)  # noqa: NPY002  (SB3's buffers sample with numpy's global generator)
        ours = mixed.sample(16)
        np.random.seed(seed)  # noqa: NPY002
        theirs = reference.sample(16)
        assert ours.observations.dtype == th.uint8 and tuple(ours.observations.shape) == (16, 3, 32, 32)
        for field in ("observations", "actions", "dones", "rewards"):
            assert th.equal(getattr(ours, field), getattr(theirs, field)), field
        read = theirs.dones[:, 0] == 0  # a TD target reads the next frame only there
        assert th.equal(ours.next_observations[read], theirs.next_observations[read])
    model.train(gradient_steps=2, batch_size=16)  # the learner takes the mixed batches


def test_image_observations_get_the_frame_once_buffers_and_others_keep_theirs() -> None:
    from stable_baselines3.common.buffers import DictReplayBuffer

    from dgql_sb3.buffers import DemoMixReplayBuffer, PixelDemoMixReplayBuffer, frame_once_buffer_class

    image = spaces.Box(0, 255, FRAME, np.uint8)
    with_vector = spaces.Dict({"image": image, "proprio": spaces.Box(-1, 1, (8,), np.float32)})
    state = spaces.Box(-1, 1, (50,), np.float32)
    for space in (image, with_vector):
        assert frame_once_buffer_class(None, space) is PixelReplayBuffer
        assert frame_once_buffer_class(DemoMixReplayBuffer, space) is PixelDemoMixReplayBuffer
        assert frame_once_buffer_class(DictReplayBuffer, space) is DictReplayBuffer  # a class asked for is kept
        assert frame_once_buffer_class(None, space, optimize_memory_usage=True) is None  # SB3's own one-frame layout
    assert frame_once_buffer_class(None, state) is None
    assert frame_once_buffer_class(DemoMixReplayBuffer, state) is DemoMixReplayBuffer
