"""A replay buffer for camera frames: ``uint8``, about one frame per transition.

SB3's ``ReplayBuffer`` keeps ``observations`` and ``next_observations`` as two arrays, so every
image transition costs two frames (a 200,000-transition buffer of 64 px RGB frames is 4.9 GB); its
``optimize_memory_usage=True`` stores one, but loses the last frame of an episode that timed out
and refuses ``handle_timeout_termination``. :class:`PixelReplayBuffer` stores each transition's
observation once, in a ring of frames; the next observation of a transition is the observation
of the next row whenever the episode went on (the buffer checks that the frames are equal when
it adds the next row). The frames a next row cannot give are kept beside, in a small store that
grows as needed and frees a slot when its row is overwritten:

* a time-out (``done`` with ``TimeLimit.truncated``): the target bootstraps from the last frame,
  so it is stored;
* any add whose observation is not the previous row's next observation (transitions added out
  of order, e.g. demos): the previous row's next frame is moved beside before it is lost;
* a termination: the target does not read the next observation (``1 - done = 0``), so by
  default it is not stored and the sample returns the transition's own observation in its place
  (``store_terminal_frames=True`` stores it).

So a buffer of ``N`` transitions holds ``N`` frames plus one per time-out (at most one per
``time_limit`` steps). ``Dict`` observations (an image and vectors, e.g. proprioception) store
their image entry this way and the vectors as SB3 does. Arrays are allocated with ``np.zeros``,
whose pages the OS provides on first write: the resident memory grows as the buffer fills.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import (
    get_action_dim,
    get_obs_shape,
    is_image_space,
    is_image_space_channels_first,
)
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

#: ``next_slot`` codes of a row; values >= 0 index the side store.
_NEXT_IS_NEXT_ROW = -1
_NEXT_NOT_STORED = -2

#: The buffer refuses to start when its estimate exceeds this fraction of the available memory.
MEMORY_FRACTION = 0.9
#: Arrays with one row per transition slot: a buffer that is still filling pickles only its written rows.
_ROW_ARRAYS = ("frames", "next_slot", "actions", "rewards", "dones", "timeouts")


def available_memory_bytes() -> int | None:
    """Memory available to new allocations (``psutil``, else ``/proc/meminfo``); ``None`` if unknown."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:  # pragma: no cover - psutil is an SB3 extra, present with rl_zoo3
        try:
            with open("/proc/meminfo") as handle:
                for line in handle:
                    if line.startswith("MemAvailable:"):
                        return int(line.split()[1]) * 1024
        except OSError:
            return None
    return None


class PixelReplayBuffer(ReplayBuffer):
    """A replay buffer that stores image observations once per transition (see the module docstring).

    Drop-in for SB3's ``ReplayBuffer``/``DictReplayBuffer`` in off-policy algorithms (QT-Opt picks it
    for image observations). Samples are ``ReplayBufferSamples`` (``DictReplayBufferSamples`` for
    ``Dict`` observations) with the frames as ``uint8`` tensors, channel-first as stored.

    Args:
        buffer_size: transitions kept per env (the oldest are overwritten).
        observation_space: an image ``Box`` (``uint8``), or a ``Dict`` with exactly one image entry.
        action_space: the action space.
        device: torch device of the samples (``"auto"``: CUDA when available).
        n_envs: number of envs adding transitions.
        optimize_memory_usage: must be False (this buffer is the memory-saving one).
        handle_timeout_termination: time-outs bootstrap (``done`` is cleared in samples), as SB3's.
        store_terminal_frames: also store the last frame of terminated episodes (never read by a TD target).

    Raises:
        ValueError: no image in the observation space, ``optimize_memory_usage=True``, or a buffer
            whose estimated size does not fit in the available memory.
    """

    observation_space: spaces.Box | spaces.Dict  # type: ignore[assignment]

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        store_terminal_frames: bool = False,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError(
                "PixelReplayBuffer already stores one frame per transition; pass optimize_memory_usage=False"
            )
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, (int, np.integer)) or buffer_size < 1:
            raise ValueError(f"buffer_size must be an integer >= 1, got {buffer_size!r}")
        BaseBuffer.__init__(self, int(buffer_size), observation_space, action_space, device, n_envs=n_envs)
        if isinstance(observation_space, spaces.Dict):
            keys = [k for k, s in observation_space.spaces.items() if is_image_space(s, check_channels=False)]
            if len(keys) != 1:
                raise ValueError(
                    f"PixelReplayBuffer needs a Dict observation with exactly one image entry, got image keys {keys}"
                )
            self.image_key: str | None = keys[0]
            image_space = observation_space.spaces[keys[0]]
            self.vector_shapes = {
                key: get_obs_shape(space) for key, space in observation_space.spaces.items() if key != keys[0]
            }
        elif is_image_space(observation_space, check_channels=False):
            self.image_key, image_space, self.vector_shapes = None, observation_space, {}
        else:
            raise ValueError(
                f"PixelReplayBuffer stores image observations, got {observation_space}; use SB3's ReplayBuffer "
                "for state observations"
            )
        self.frame_shape = tuple(int(n) for n in image_space.shape or ())
        # Channel-first frames (SB3 transposes images for its CNNs) are kept channel-last: a batch of
        # them is then a channels-last tensor without a copy (the faster layout of CPU convolutions).
        self.channels_first = is_image_space_channels_first(image_space)  # type: ignore[arg-type]
        channels, height, width = self.frame_shape if self.channels_first else (0, 0, 0)
        self.stored_shape = (height, width, channels) if self.channels_first else self.frame_shape
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.store_terminal_frames = bool(store_terminal_frames)
        self.action_dim = get_action_dim(action_space)
        self.obs_shape = self.frame_shape if self.image_key is None else get_obs_shape(observation_space)  # type: ignore[assignment]

        self.check_fits_in_memory()
        size, envs = self.buffer_size, self.n_envs
        self.frames = np.zeros((size, envs, *self.stored_shape), dtype=np.uint8)
        self.next_slot = np.full((size, envs), _NEXT_IS_NEXT_ROW, dtype=np.int64)
        self.actions = np.zeros((size, envs, self.action_dim), dtype=self._maybe_cast_dtype(action_space.dtype))
        self.rewards = np.zeros((size, envs), dtype=np.float32)
        self.dones = np.zeros((size, envs), dtype=np.float32)
        self.timeouts = np.zeros((size, envs), dtype=np.float32)
        self.vectors = {
            key: np.zeros((size, envs, *shape), dtype=observation_space[key].dtype)  # type: ignore[index]
            for key, shape in self.vector_shapes.items()
        }
        self.next_vectors = {key: np.zeros_like(array) for key, array in self.vectors.items()}
        # The newest row's next frame, until the next add shows whether the episode went on.
        self.pending_next = np.zeros((envs, *self.stored_shape), dtype=np.uint8)
        self._has_rows = np.zeros(envs, dtype=bool)
        # Side store of next frames that the next row cannot give, with a free list.
        self.side_frames = np.zeros((0, *self.stored_shape), dtype=np.uint8)
        self._free_slots: list[int] = []

    # -- memory ---------------------------------------------------------------------------------
    @property
    def frame_bytes(self) -> int:
        """Bytes of one stored frame."""
        return int(np.prod(self.frame_shape))

    def estimated_bytes(self) -> int:
        """Bytes of a full buffer: one frame per transition, vectors twice, actions, rewards, flags."""
        per_row = self.frame_bytes + 8 + 3 * 4 + self.action_dim * 4
        for key, shape in self.vector_shapes.items():
            per_row += 2 * int(np.prod(shape)) * np.dtype(self.observation_space[key].dtype).itemsize  # type: ignore[index,arg-type]
        return self.buffer_size * self.n_envs * per_row

    def check_fits_in_memory(self) -> None:
        """Raise ``ValueError`` if a full buffer would not fit in the memory available now."""
        available = available_memory_bytes()
        needed = self.estimated_bytes()
        if available is not None and needed > MEMORY_FRACTION * available:
            raise ValueError(
                f"a full replay buffer of {self.buffer_size:,} transitions x {self.n_envs} env(s) of "
                f"{self.frame_shape} uint8 frames needs about {needed / 2**30:.2f} GiB, but only "
                f"{available / 2**30:.2f} GiB of memory is available; lower buffer_size (at most "
                f"~{int(MEMORY_FRACTION * available / max(needed / self.buffer_size, 1)):,}) or image_size"
            )

    def side_frame_count(self) -> int:
        """Frames held beside the ring (time-outs, out-of-order adds) now."""
        return len(self.side_frames) - len(self._free_slots)

    # -- adding -----------------------------------------------------------------------------------
    def _split(self, obs: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The frames (in the stored layout) and the vector entries of one add's observations."""
        image = np.asarray(obs if self.image_key is None else obs[self.image_key])
        image = image.reshape((self.n_envs, *self.frame_shape))
        if self.channels_first:
            image = image.transpose(0, 2, 3, 1)
        if self.image_key is None:
            return image, {}
        vectors = {
            key: np.asarray(obs[key]).reshape((self.n_envs, *shape)) for key, shape in self.vector_shapes.items()
        }
        return image, vectors

    def _store_side(self, frame: np.ndarray) -> int:
        if not self._free_slots:
            old = len(self.side_frames)
            grown = np.zeros((max(16, 2 * old), *self.stored_shape), dtype=np.uint8)
            grown[:old] = self.side_frames
            self.side_frames = grown
            self._free_slots = list(range(len(grown) - 1, old - 1, -1))
        slot = self._free_slots.pop()
        self.side_frames[slot] = frame
        return slot

    def _release(self, row: int, env: int) -> None:
        slot = int(self.next_slot[row, env])
        if slot >= 0:
            self._free_slots.append(slot)
        self.next_slot[row, env] = _NEXT_IS_NEXT_ROW

    def add(  # type: ignore[override]
        self,
        obs: Any,
        next_obs: Any,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        image, vectors = self._split(obs)
        next_image, next_vectors = self._split(next_obs)
        done = np.asarray(done, dtype=np.float32).reshape(self.n_envs)
        timeouts = np.array([info.get("TimeLimit.truncated", False) for info in infos], dtype=np.float32)
        pos = self.pos
        previous = (pos - 1) % self.buffer_size
        for env in range(self.n_envs):
            # The previous row of this env waited for this frame; if it is not its next observation
            # (another episode, or transitions added out of order), move that frame beside first.
            if (
                self._has_rows[env]
                and self.next_slot[previous, env] == _NEXT_IS_NEXT_ROW
                and not np.array_equal(image[env], self.pending_next[env])
            ):
                self.next_slot[previous, env] = self._store_side(self.pending_next[env])
            if self.full:
                self._release(pos, env)
            self.frames[pos, env] = image[env]
            timeout = bool(timeouts[env]) and self.handle_timeout_termination
            if done[env] and not timeout and not self.store_terminal_frames:
                self.next_slot[pos, env] = _NEXT_NOT_STORED
            elif done[env]:
                self.next_slot[pos, env] = self._store_side(next_image[env])
            else:
                self.next_slot[pos, env] = _NEXT_IS_NEXT_ROW
                self.pending_next[env] = next_image[env]
            self._has_rows[env] = True
        for key in self.vectors:
            self.vectors[key][pos] = vectors[key]
            self.next_vectors[key][pos] = next_vectors[key]
        self.actions[pos] = np.asarray(action).reshape((self.n_envs, self.action_dim))
        self.rewards[pos] = np.asarray(reward).reshape(self.n_envs)
        self.dones[pos] = done
        if self.handle_timeout_termination:
            self.timeouts[pos] = timeouts
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def reset(self) -> None:
        super().reset()
        self.next_slot[:] = _NEXT_IS_NEXT_ROW
        self._has_rows[:] = False
        self.side_frames = np.zeros((0, *self.stored_shape), dtype=np.uint8)
        self._free_slots = []

    # -- pickling (save_replay_buffer, the grasping jobs' checkpoints) ------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """The buffer's state with only the rows written so far while it is not full.

        A pixel buffer is allocated at its full size (2.5 GB of frames for 200,000 64 px transitions);
        a checkpoint of one that holds 20,000 of them is then ~250 MB, not 2.5 GB.
        """
        state = self.__dict__.copy()
        if not self.full:
            rows = self.pos
            for name in _ROW_ARRAYS:
                state[name] = state[name][:rows]
            for name in ("vectors", "next_vectors"):
                state[name] = {key: array[:rows] for key, array in state[name].items()}
            state["_rows_saved"] = rows
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        rows = state.pop("_rows_saved", None)
        self.__dict__.update(state)
        if rows is None:
            return

        def full_size(array: np.ndarray, fill: int = 0) -> np.ndarray:
            grown = np.full((self.buffer_size, *array.shape[1:]), fill, dtype=array.dtype) if fill else \
                np.zeros((self.buffer_size, *array.shape[1:]), dtype=array.dtype)  # fmt: skip
            grown[:rows] = array
            return grown

        for name in _ROW_ARRAYS:
            setattr(self, name, full_size(getattr(self, name), _NEXT_IS_NEXT_ROW if name == "next_slot" else 0))
        for name in ("vectors", "next_vectors"):
            setattr(self, name, {key: full_size(array) for key, array in getattr(self, name).items()})

    # -- sampling ---------------------------------------------------------------------------------
    def _frames_to_torch(self, frames: np.ndarray) -> th.Tensor:
        """Stored ``uint8`` frames as a tensor in the observation space's layout."""
        tensor = th.from_numpy(np.ascontiguousarray(frames))
        if self.channels_first:
            tensor = tensor.permute(0, 3, 1, 2)  # (B, C, H, W) in channels-last memory: no copy
        return tensor.to(self.device)

    def next_frames(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """The next observation's frame of rows ``batch_inds`` of envs ``env_indices``."""
        slots = self.next_slot[batch_inds, env_indices]
        following = (batch_inds + 1) % self.buffer_size
        frames = self.frames[following, env_indices]
        newest = (batch_inds == (self.pos - 1) % self.buffer_size) & (slots == _NEXT_IS_NEXT_ROW)
        if newest.any():
            frames[newest] = self.pending_next[env_indices[newest]]
        side = slots >= 0
        if side.any():
            frames[side] = self.side_frames[slots[side]]
        not_stored = slots == _NEXT_NOT_STORED
        if not_stored.any():
            frames[not_stored] = self.frames[batch_inds[not_stored], env_indices[not_stored]]
        return frames

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> ReplayBufferSamples | DictReplayBufferSamples:
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))  # noqa: NPY002  (SB3's)
        frames = self.frames[batch_inds, env_indices]
        next_frames = self.next_frames(batch_inds, env_indices)
        dones = (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1)
        actions = self.to_torch(self.actions[batch_inds, env_indices])
        rewards = self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env))
        if self.image_key is None:
            return ReplayBufferSamples(
                self._frames_to_torch(frames),
                actions,
                self._frames_to_torch(next_frames),
                self.to_torch(dones),
                rewards,
            )
        obs = {key: array[batch_inds, env_indices] for key, array in self.vectors.items()}
        next_obs = {key: array[batch_inds, env_indices] for key, array in self.next_vectors.items()}
        obs, next_obs = self._normalize_obs(obs, env), self._normalize_obs(next_obs, env)  # type: ignore[assignment]
        observations = {key: self.to_torch(value) for key, value in obs.items()}
        next_observations = {key: self.to_torch(value) for key, value in next_obs.items()}
        observations[self.image_key] = self._frames_to_torch(frames)
        next_observations[self.image_key] = self._frames_to_torch(next_frames)
        return DictReplayBufferSamples(observations, actions, next_observations, self.to_torch(dones), rewards)
