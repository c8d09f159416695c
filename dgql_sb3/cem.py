"""The cross-entropy method (CEM) over a box of actions: the argmax of QT-Opt (pure, no env needed).

QT-Opt (Kalashnikov et al. 2018, https://arxiv.org/abs/1806.10293, section 4.2) maximises
``Q(s, a)`` over continuous actions by CEM: sample ``num_samples`` actions from a Gaussian, keep the
``num_elites`` best, refit the Gaussian to them, repeat ``num_iterations`` times. The paper's
defaults are 64 samples, 6 elites and 2 iterations.

:func:`cem_maximize` works on a batch of independent problems (one per state) at once: the
objective receives a ``(batch, num_samples, action_dim)`` tensor and returns ``(batch, num_samples)``
values, so a Q-network evaluates all samples of all states in one forward pass.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch as th

#: The QT-Opt paper's CEM settings (section 4.2).
DEFAULT_NUM_SAMPLES = 64
DEFAULT_NUM_ELITES = 6
DEFAULT_NUM_ITERATIONS = 2


class CEMResult(NamedTuple):
    """The best action found per problem and its objective value.

    Attributes:
        actions: ``(batch, action_dim)``, the best sample seen over all iterations.
        values: ``(batch,)``, the objective at ``actions``.
    """

    actions: th.Tensor
    values: th.Tensor


def validate_cem_settings(num_samples: int, num_elites: int, num_iterations: int) -> None:
    """Raise ``ValueError`` unless ``1 <= num_elites <= num_samples`` and ``num_iterations >= 1``."""
    for name, value in (
        ("num_samples", num_samples),
        ("num_elites", num_elites),
        ("num_iterations", num_iterations),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"CEM {name} must be an integer >= 1, got {value!r}")
    if num_elites > num_samples:
        raise ValueError(f"CEM num_elites ({num_elites}) must not exceed num_samples ({num_samples})")


def cem_maximize(
    objective: Callable[[th.Tensor], th.Tensor],
    batch_size: int,
    action_dim: int,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    num_elites: int = DEFAULT_NUM_ELITES,
    num_iterations: int = DEFAULT_NUM_ITERATIONS,
    low: float = -1.0,
    high: float = 1.0,
    generator: th.Generator | None = None,
    device: th.device | str = "cpu",
    dtype: th.dtype = th.float32,
) -> CEMResult:
    """Maximise ``objective`` over actions in ``[low, high]^action_dim`` by CEM, for a batch of problems.

    The first Gaussian is centred in the box with a std of half its width; samples are clipped to
    the box. Each iteration refits mean and std to the elites. The returned action is the best
    sample seen in any iteration (not the final mean), so the value returned is one the objective
    actually produced.

    Args:
        objective: maps actions ``(batch, num_samples, action_dim)`` to values ``(batch, num_samples)``.
        batch_size: number of independent problems (e.g. states).
        action_dim: dimension of an action.
        num_samples: samples per problem per iteration.
        num_elites: best samples the Gaussian is refitted to.
        num_iterations: sampling rounds.
        low: lower bound of every action dimension.
        high: upper bound of every action dimension.
        generator: torch generator for the samples (``None``: torch's global generator).
        device: device of the samples.
        dtype: dtype of the samples.

    Returns:
        The best actions and their values.

    Example:
        >>> import torch as th
        >>> target = th.tensor([0.3, -0.5])
        >>> result = cem_maximize(lambda a: -((a - target) ** 2).sum(-1), batch_size=1, action_dim=2,
        ...                       num_iterations=6, generator=th.Generator().manual_seed(0))
        >>> bool(th.allclose(result.actions[0], target, atol=0.05))
        True
    """
    validate_cem_settings(num_samples, num_elites, num_iterations)
    if batch_size < 1 or action_dim < 1:
        raise ValueError(f"batch_size and action_dim must be >= 1, got {batch_size} and {action_dim}")
    if not low < high:
        raise ValueError(f"CEM needs low < high, got low={low}, high={high}")
    mean = th.full((batch_size, 1, action_dim), (low + high) / 2, device=device, dtype=dtype)
    std = th.full_like(mean, (high - low) / 2)
    best_actions = th.empty((batch_size, action_dim), device=device, dtype=dtype)
    best_values = th.full((batch_size,), -th.inf, device=device, dtype=dtype)
    rows = th.arange(batch_size, device=device)
    for _ in range(num_iterations):
        noise = th.randn(
            (batch_size, num_samples, action_dim), generator=generator, device=device, dtype=dtype
        )
        samples = (mean + std * noise).clamp_(low, high)
        values = objective(samples)
        if values.shape != (batch_size, num_samples):
            raise ValueError(
                f"the CEM objective must return shape ({batch_size}, {num_samples}) for samples of shape "
                f"{tuple(samples.shape)}, got {tuple(values.shape)}"
            )
        elite_values, elite_index = values.topk(num_elites, dim=1)
        # Keep the best sample so far: the top elite of this round against the running best.
        improved = elite_values[:, 0] > best_values
        best_values = th.where(improved, elite_values[:, 0], best_values)
        best_actions = th.where(improved[:, None], samples[rows, elite_index[:, 0]], best_actions)
        elites = samples.gather(1, elite_index[:, :, None].expand(-1, -1, action_dim))
        mean = elites.mean(dim=1, keepdim=True)
        # A floor on the std keeps later rounds exploring when all elites coincide (clipped samples).
        std = elites.std(dim=1, keepdim=True, unbiased=False).clamp_min(1e-3 * (high - low))
    return CEMResult(best_actions, best_values)
