"""Pixel inputs of QT-Opt sized for a CPU: a small conv encoder and DrQ's random-shift augmentation.

:class:`PixelEncoder` is an SB3 features extractor for 64 px camera images (optionally with a
vector of proprioceptive inputs beside them, a ``Dict`` observation). Its default stem is a
4x4 stride-4 patch convolution (16 channels) followed by two 3x3 convolutions (32 channels,
strides 2 and 1) and a DrQ-v2 trunk (linear, LayerNorm, tanh). Measured on this project's 2-core
CPU (``benchmarks/bench_pixels.py``), a QT-Opt gradient step (batch 64) costs about a third of
``NatureCNN``'s; DrQ-v2's own stem (four 3x3 convolutions of 32 channels, the first of stride 2)
costs more than ``NatureCNN`` at 64 px, because of its 31x31 first feature map.

:class:`RandomShiftsAug` is DrQ-v2's augmentation (Kostrikov et al. 2020,
https://arxiv.org/abs/2004.13649; Yarats et al. 2021, https://arxiv.org/abs/2107.09645): pad by
``pad`` pixels (edge replicated), crop back to the original size at a random offset per image. It
shifts by whole pixels, so it is done by indexing on the stored ``uint8`` frames (no interpolation).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

#: An SB3 samples tuple (``ReplayBufferSamples``, ``DictReplayBufferSamples``, ...).
SamplesT = TypeVar("SamplesT", bound=Any)

#: Default conv stack of :class:`PixelEncoder`: (out_channels, kernel, stride) per layer.
DEFAULT_CONV_LAYERS: tuple[tuple[int, int, int], ...] = ((16, 4, 4), (32, 3, 2), (32, 3, 1))
#: Conv stack for ``spatial_softmax=True``: no second stride, so the keypoints are read from a 12x12
#: map (the default stack's is 5x5) at 64 px.
KEYPOINT_CONV_LAYERS: tuple[tuple[int, int, int], ...] = ((16, 4, 4), (32, 3, 1), (32, 3, 1))


class SpatialSoftmax(nn.Module):
    """Keypoints of a feature map: per channel, the softmax-weighted mean image position (x, y).

    Levine et al. 2016 (https://arxiv.org/abs/1504.00702) read image positions this way; robomimic's
    image encoders end in one. Input ``(B, C, H, W)``, output ``(B, 2 C)``: every channel's expected x
    then y, in ``[-1, 1]`` (left/top = -1). A learnt temperature (one per module, initial 1) sharpens
    or flattens the softmax.
    """

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        if height < 1 or width < 1:
            raise ValueError(f"SpatialSoftmax needs a map of at least 1x1, got {height}x{width}")
        ys, xs = th.meshgrid(th.linspace(-1.0, 1.0, height), th.linspace(-1.0, 1.0, width), indexing="ij")
        self.register_buffer("positions", th.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))  # (H W, 2)
        self.log_temperature = nn.Parameter(th.zeros(()))

    def forward(self, features: th.Tensor) -> th.Tensor:
        batch, channels = features.shape[:2]
        weights = th.softmax(features.reshape(batch, channels, -1) / self.log_temperature.exp(), dim=-1)
        return (weights @ self.positions).reshape(batch, 2 * channels)  # type: ignore[operator]


def image_keys(observation_space: spaces.Space) -> list[str]:
    """Keys of a ``Dict`` space that hold images (SB3's test, channel-first or last); ``[]`` otherwise."""
    if not isinstance(observation_space, spaces.Dict):
        return []
    return [key for key, space in observation_space.spaces.items() if is_image_space(space, check_channels=False)]


def has_image(observation_space: spaces.Space) -> bool:
    """Whether the observation is an image or a ``Dict`` with an image in it."""
    if isinstance(observation_space, spaces.Dict):
        return bool(image_keys(observation_space))
    return is_image_space(observation_space, check_channels=False)


def _channels_first_shape(space: spaces.Box) -> tuple[int, int, int]:
    """``(C, H, W)`` of an image space in either layout (SB3 transposes channel-last images)."""
    shape = tuple(int(n) for n in space.shape)
    if shape[0] in (1, 3, 4) and shape[-1] not in (1, 3, 4):
        return shape  # type: ignore[return-value]
    if shape[-1] in (1, 3, 4):
        return (shape[2], shape[0], shape[1])
    return shape  # type: ignore[return-value]


class PixelEncoder(BaseFeaturesExtractor):
    """A small conv encoder for camera images, with optional vector inputs beside the image.

    Output: ``features_dim`` features: the trunk's ``trunk_dim`` (or the flattened conv output when
    ``trunk_dim`` is ``None``) plus, for a ``Dict`` observation, every non-image entry flattened.
    Images are expected as SB3 feeds them: channel-first floats in ``[0, 1]``
    (``normalize_images=True``). The encoder runs once per observation; QT-Opt's heads evaluate the
    CEM samples on its output (:class:`dgql_sb3.qtopt.policies.ContinuousQNetwork`).

    Args:
        observation_space: an image ``Box`` (``uint8``, channel-first or last) or a ``Dict`` with one
            image entry and any number of vector entries (e.g. proprioception).
        conv_layers: ``(out_channels, kernel, stride)`` per conv layer, each followed by a ReLU.
        trunk_dim: size of the linear + LayerNorm + tanh trunk after the convs (DrQ-v2's); ``None``: none.
        spatial_softmax: read the last conv map as keypoints (:class:`SpatialSoftmax`, two numbers per
            channel: where in the image that channel fires) instead of flattening it; the last layer
            gets no ReLU then. Pair it with a conv stack that keeps a finer map, e.g.
            :data:`KEYPOINT_CONV_LAYERS`.

    Raises:
        ValueError: the observation has no image, more than one image, an image smaller than
            the conv stack's receptive field, or bad layer sizes.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        conv_layers: Sequence[Sequence[int]] = DEFAULT_CONV_LAYERS,
        trunk_dim: int | None = 64,
        spatial_softmax: bool = False,
    ) -> None:
        if not isinstance(spatial_softmax, (bool, np.bool_)):
            raise ValueError(f"spatial_softmax must be True or False, got {spatial_softmax!r}")
        if isinstance(observation_space, spaces.Dict):
            keys = image_keys(observation_space)
            if len(keys) != 1:
                raise ValueError(
                    f"PixelEncoder takes a Dict observation with exactly one image entry, got image keys {keys} "
                    f"in {observation_space}"
                )
            image_key: str | None = keys[0]
            image_space = observation_space.spaces[keys[0]]
            vector_keys = [key for key in observation_space.spaces if key != keys[0]]
            vector_dim = 0
            for key in vector_keys:
                space = observation_space.spaces[key]
                if not isinstance(space, spaces.Box):
                    raise ValueError(f"PixelEncoder's vector entries must be Box spaces, {key!r} is {space}")
                vector_dim += int(th.Size(space.shape).numel())
        elif is_image_space(observation_space, check_channels=False):
            image_key, image_space, vector_keys, vector_dim = None, observation_space, [], 0
        else:
            raise ValueError(
                f"PixelEncoder (CnnPolicy) needs image observations (a uint8 Box image or a Dict with one), got "
                f"{observation_space}; for state observations (e.g. DGQL/BinGraspState-v0) use MlpPolicy"
            )
        assert isinstance(image_space, spaces.Box)
        channels, height, width = _channels_first_shape(image_space)
        layers: list[nn.Module] = []
        size_h, size_w, in_channels = height, width, channels
        for index, layer in enumerate(conv_layers):
            if len(layer) != 3 or any(isinstance(n, bool) or int(n) < 1 for n in layer):
                raise ValueError(f"conv_layers[{index}] must be (out_channels, kernel, stride) >= 1, got {layer!r}")
            out_channels, kernel, stride = (int(n) for n in layer)
            size_h, size_w = (size_h - kernel) // stride + 1, (size_w - kernel) // stride + 1
            if size_h < 1 or size_w < 1:
                raise ValueError(
                    f"conv_layers {list(conv_layers)} do not fit a {height}x{width} image (layer {index} has no output)"
                )
            layers += [nn.Conv2d(in_channels, out_channels, kernel, stride), nn.ReLU()]
            in_channels = out_channels
        if not layers:
            raise ValueError("conv_layers must have at least one layer")
        if trunk_dim is not None and (isinstance(trunk_dim, bool) or int(trunk_dim) < 1):
            raise ValueError(f"trunk_dim must be None or an integer >= 1, got {trunk_dim!r}")
        if spatial_softmax:
            # the softmax reads the last map's raw activations (a ReLU would zero its negative logits)
            layers = [*layers[:-1], SpatialSoftmax(size_h, size_w)]
            flat = 2 * in_channels
        else:
            layers.append(nn.Flatten())
            flat = in_channels * size_h * size_w
        image_dim = flat if trunk_dim is None else int(trunk_dim)
        super().__init__(observation_space, features_dim=image_dim + vector_dim)
        self.image_key = image_key
        self.vector_keys = vector_keys
        self.conv_output_dim = flat
        self.convs = nn.Sequential(*layers)
        self.trunk: nn.Module = (
            nn.Identity() if trunk_dim is None
            else nn.Sequential(nn.Linear(flat, image_dim), nn.LayerNorm(image_dim), nn.Tanh())
        )  # fmt: skip

    def forward(self, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """Features ``(B, features_dim)`` of images in ``[0, 1]`` (floats) or raw ``uint8`` frames.

        Raw frames skip a pass over the pixels: the first convolution is linear, so
        ``conv(x / 255, W) = conv(x, W / 255)`` scales its weights instead of the images
        (:class:`~dgql_sb3.qtopt.policies.ContinuousQNetwork` feeds frames this way).
        """
        if isinstance(observations, dict):
            assert self.image_key is not None
            image = observations[self.image_key]
        else:
            image = observations
        # channels_last is the faster layout of oneDNN's CPU convolutions (measured: 10-25% per step);
        # the pixel replay buffer already returns frames in it.
        image = image.contiguous(memory_format=th.channels_last)
        if image.dtype == th.uint8:
            first = self.convs[0]
            assert isinstance(first, nn.Conv2d)
            hidden = F.conv2d(image.float(), first.weight * (1.0 / 255.0), first.bias, first.stride)
            features = self.trunk(self.convs[1:](hidden))
        else:
            features = self.trunk(self.convs(image))
        if not self.vector_keys:
            return features
        assert isinstance(observations, dict)
        vectors = [observations[key].flatten(1).float() for key in self.vector_keys]
        return th.cat([features, *vectors], dim=1)


def check_augmentation_pad(pad: int, observation_space: spaces.Space) -> int:
    """Validate a random-shift pad for ``observation_space``; return it as an int (0: no augmentation).

    Raises:
        TypeError: ``pad`` is not an integer.
        ValueError: a negative pad, a pad >= the image's side, or a pad > 0 on observations without an image.
    """
    if isinstance(pad, bool) or not isinstance(pad, int):
        raise TypeError(f"augmentation_pad must be an integer (pixels; 0 = off), got {pad!r}")
    if pad < 0:
        raise ValueError(f"augmentation_pad must be >= 0 (pixels; 0 = off, DrQ uses 4), got {pad}")
    if pad == 0:
        return 0
    if not has_image(observation_space):
        raise ValueError(
            f"augmentation_pad={pad} shifts images, but the observations have none ({observation_space}); "
            "use augmentation_pad=0 on state observations"
        )
    keys = image_keys(observation_space)
    space = observation_space.spaces[keys[0]] if keys else observation_space  # type: ignore[attr-defined]
    _, height, width = _channels_first_shape(space)  # type: ignore[arg-type]
    if pad >= min(height, width):
        raise ValueError(
            f"augmentation_pad must be smaller than the image ({height}x{width}), got {pad}; DrQ uses 4 at 84 px"
        )
    return pad


class RandomShiftsAug(nn.Module):
    """Shift each image by up to ``pad`` pixels in x and y (edge pixels replicated), as DrQ-v2.

    Works on channel-first batches ``(B, C, H, W)`` of any dtype (the replay's ``uint8`` frames):
    the shift is by whole pixels, so it is a crop of the padded image, with no interpolation.

    Args:
        pad: largest shift in pixels (DrQ: 4); 0 returns the input unchanged.

    Example:
        >>> import torch as th
        >>> aug = RandomShiftsAug(pad=2)
        >>> images = th.arange(2 * 3 * 8 * 8, dtype=th.float32).reshape(2, 3, 8, 8)
        >>> aug(images).shape
        torch.Size([2, 3, 8, 8])
    """

    def __init__(self, pad: int) -> None:
        super().__init__()
        if isinstance(pad, bool) or not isinstance(pad, int) or pad < 0:
            raise ValueError(f"pad must be an integer >= 0, got {pad!r}")
        self.pad = pad

    def forward(self, images: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        if self.pad == 0:
            return images
        if images.dim() != 4:
            raise ValueError(f"RandomShiftsAug takes (B, C, H, W) images, got shape {tuple(images.shape)}")
        batch, _, height, width = images.shape
        pad = self.pad
        if images.device.type == "cpu" and generator is None and images.is_contiguous(memory_format=th.channels_last):
            return self._shift_cpu(images)
        # replicate-padding is defined for float tensors only; pad the uint8 frames by index clamping.
        rows = th.arange(-pad, height + pad, device=images.device).clamp_(0, height - 1)
        cols = th.arange(-pad, width + pad, device=images.device).clamp_(0, width - 1)
        shifts = th.randint(0, 2 * pad + 1, (batch, 2), device=images.device, generator=generator)
        row_index = rows[shifts[:, :1] + th.arange(height, device=images.device)]  # (B, H)
        col_index = cols[shifts[:, 1:] + th.arange(width, device=images.device)]  # (B, W)
        batch_index = th.arange(batch, device=images.device)[:, None, None]
        # (B, H, W, C) gathered, then back to (B, C, H, W).
        shifted = images.permute(0, 2, 3, 1)[batch_index, row_index[:, :, None], col_index[:, None, :]]
        return shifted.permute(0, 3, 1, 2)

    def _shift_cpu(self, images: th.Tensor) -> th.Tensor:
        """The same shifts as ``forward``, by numpy slicing of channels-last frames (4x faster on a CPU)."""
        batch, _, height, width = images.shape
        pad = self.pad
        frames = images.detach().permute(0, 2, 3, 1).numpy()  # (B, H, W, C), a view of the same memory
        padded = np.pad(frames, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
        shifts = th.randint(0, 2 * pad + 1, (batch, 2)).tolist()
        out = np.empty_like(frames)
        for index, (dy, dx) in enumerate(shifts):
            out[index] = padded[index, dy : dy + height, dx : dx + width]
        return th.from_numpy(out).permute(0, 3, 1, 2)

    def extra_repr(self) -> str:
        return f"pad={self.pad}"


def shifted_samples(augment: RandomShiftsAug, data: SamplesT, observation_space: spaces.Space) -> SamplesT:
    """Replay samples with the images of their observations and next observations shifted by ``augment``.

    ``data`` is any SB3 samples tuple with ``observations`` and ``next_observations`` (a ``Dict``
    observation has only its image keys shifted); each image gets its own shift, ``s`` and ``s'``
    independently (DrQ). QT-Opt, AWAC and BC take it as their ``augmentation_pad``.
    """
    keys = image_keys(observation_space)

    def shift(observations: Any) -> Any:
        if isinstance(observations, dict):
            return {key: augment(value) if key in keys else value for key, value in observations.items()}
        return augment(observations)

    return data._replace(observations=shift(data.observations), next_observations=shift(data.next_observations))



class ShiftAugmentationMixin:
    """An off-policy algorithm's ``augmentation_pad``: checked, built and applied to its replay samples.

    QT-Opt, AWAC and BC mix it in: ``__init__`` calls :meth:`_init_augmentation` (the pad is checked
    at once when there is an env; after ``load`` by :meth:`_setup_augmentation`, once the spaces are
    known), ``_setup_model`` calls :meth:`_setup_augmentation`, and ``train`` draws its batches with
    :meth:`_sample_replay` (DrQ's shifts on ``s`` and ``s'`` when the pad is > 0).
    """

    augmentation_pad: int
    augment: RandomShiftsAug | None
    observation_space: spaces.Space
    replay_buffer: Any
    _vec_normalize_env: Any

    def _init_augmentation(self, augmentation_pad: int, env: Any) -> None:
        self.augmentation_pad = augmentation_pad
        if env is not None:
            check_augmentation_pad(augmentation_pad, self.observation_space)

    def _setup_augmentation(self) -> None:
        pad = check_augmentation_pad(getattr(self, "augmentation_pad", 0), self.observation_space)
        self.augment = RandomShiftsAug(pad) if pad > 0 else None

    def _sample_replay(self, batch_size: int) -> Any:
        """A batch of the replay buffer, its images shifted if the pad is > 0."""
        data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
        return data if self.augment is None else shifted_samples(self.augment, data, self.observation_space)

__all__ = [
    "DEFAULT_CONV_LAYERS",
    "KEYPOINT_CONV_LAYERS",
    "PixelEncoder",
    "RandomShiftsAug",
    "ShiftAugmentationMixin",
    "SpatialSoftmax",
    "check_augmentation_pad",
    "has_image",
    "image_keys",
    "shifted_samples",
]
