"""The cross-entropy method finds maxima of known functions and rejects bad settings."""

from __future__ import annotations

import pytest
import torch as th

from dgql_sb3.cem import cem_maximize


def _quadratic(target: th.Tensor):
    """``-|a - target_b|^2`` per problem ``b``: the maximum is at ``target_b``."""

    def objective(actions: th.Tensor) -> th.Tensor:
        return -((actions - target[:, None, :]) ** 2).sum(dim=-1)

    return objective


def test_finds_maximum_of_a_batch_of_quadratics() -> None:
    generator = th.Generator().manual_seed(0)
    target = th.rand((32, 3), generator=generator) * 1.6 - 0.8
    result = cem_maximize(
        _quadratic(target), batch_size=32, action_dim=3, num_iterations=5, generator=generator
    )
    assert result.actions.shape == (32, 3) and result.values.shape == (32,)
    assert th.max(th.abs(result.actions - target)) < 0.1
    # The value returned is the objective at the action returned.
    assert th.allclose(result.values, -((result.actions - target) ** 2).sum(-1))


def test_paper_defaults_get_close_and_improve_on_random_search() -> None:
    generator = th.Generator().manual_seed(1)
    target = th.rand((64, 2), generator=generator) * 1.6 - 0.8
    cem = cem_maximize(_quadratic(target), batch_size=64, action_dim=2, generator=generator)
    one_round = cem_maximize(
        _quadratic(target), batch_size=64, action_dim=2, num_iterations=1, generator=generator
    )
    assert th.mean(th.abs(cem.actions - target)) < 0.1
    assert cem.values.mean() > one_round.values.mean()


def test_maximum_on_the_boundary_stays_inside_the_box() -> None:
    # f(a) = a_0 + a_1 is maximal at the corner (high, high).
    result = cem_maximize(
        lambda a: a.sum(-1), batch_size=4, action_dim=2, low=-2.0, high=0.5, num_iterations=4,
        generator=th.Generator().manual_seed(0),
    )  # fmt: skip
    assert th.all(result.actions <= 0.5) and th.all(result.actions >= -2.0)
    assert th.all(result.actions > 0.4)


def test_multimodal_function_picks_the_higher_peak() -> None:
    def two_peaks(a: th.Tensor) -> th.Tensor:
        x = a[..., 0]
        return th.exp(-((x + 0.6) ** 2) / 0.02) + 2 * th.exp(-((x - 0.5) ** 2) / 0.02)

    result = cem_maximize(
        two_peaks, batch_size=16, action_dim=1, num_iterations=4, generator=th.Generator().manual_seed(0)
    )
    assert th.all(th.abs(result.actions[:, 0] - 0.5) < 0.05)


def test_same_generator_seed_gives_same_result() -> None:
    target = th.tensor([[0.2, -0.3]])
    a = cem_maximize(_quadratic(target), 1, 2, generator=th.Generator().manual_seed(7))
    b = cem_maximize(_quadratic(target), 1, 2, generator=th.Generator().manual_seed(7))
    assert th.equal(a.actions, b.actions)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_samples": 4, "num_elites": 6}, "must not exceed"),
        ({"num_iterations": 0}, "num_iterations"),
        ({"num_elites": 0}, "num_elites"),
        ({"low": 1.0, "high": 1.0}, "low < high"),
    ],
)
def test_bad_settings_raise_value_error(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        cem_maximize(lambda a: a.sum(-1), batch_size=1, action_dim=1, **kwargs)


def test_objective_of_wrong_shape_is_reported() -> None:
    with pytest.raises(ValueError, match="must return shape"):
        cem_maximize(lambda a: a.sum(), batch_size=2, action_dim=1)
