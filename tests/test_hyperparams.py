"""Reading YAML entries for the experiment scripts: action noise as rl_zoo3 builds it, overrides."""

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from dgql_sb3 import QTOpt
from dgql_sb3.experiments.hyperparams import apply_overrides, model_kwargs, read_hyperparams


def test_noise_keys_become_an_action_noise_of_the_action_size():
    kwargs = model_kwargs({"policy": "MlpPolicy", "gamma": 0.9, "noise_type": "normal", "noise_std": 0.3}, n_actions=6)
    noise = kwargs.pop("action_noise")
    assert kwargs == {"gamma": 0.9}
    assert isinstance(noise, NormalActionNoise) and noise().shape == (6,)
    np.testing.assert_allclose(noise._sigma, np.full(6, 0.3))
    ou = model_kwargs({"noise_type": "ornstein-uhlenbeck", "noise_std": 0.2}, n_actions=2)["action_noise"]
    assert isinstance(ou, OrnsteinUhlenbeckActionNoise)


@pytest.mark.parametrize(
    ("entry", "n_actions", "match"),
    [
        ({"noise_type": "uniform", "noise_std": 0.3}, 6, "noise_type must be one of"),
        ({"noise_type": "normal", "noise_std": -0.1}, 6, "noise_std must be >= 0"),
        ({"noise_std": 0.3}, 6, "noise_type is not"),
        ({"noise_type": "normal", "noise_std": 0.3}, None, "needs n_actions"),
    ],
)
def test_bad_noise_settings_are_refused(entry, n_actions, match):
    with pytest.raises(ValueError, match=match):
        model_kwargs(entry, n_actions=n_actions)


def test_overrides_set_model_and_env_keys_without_touching_the_entry():
    entry = read_hyperparams("qtopt", "DGQL/BinGraspStateReplay-v0")
    changed = apply_overrides(
        entry, ["noise_type=normal", "noise_std=0.3", "env_kwargs.num_stages=9", "policy_kwargs=dict(net_arch=[32])"]
    )
    assert changed["noise_type"] == "normal" and changed["noise_std"] == 0.3
    assert changed["env_kwargs"]["num_stages"] == 9 and changed["policy_kwargs"] == {"net_arch": [32]}
    assert entry["env_kwargs"]["num_stages"] == 25 and "noise_type" not in entry
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_overrides(entry, ["noise_std"])


def test_curriculum_overrides_set_the_curriculum_callbacks_keywords_only():
    entry = read_hyperparams("qtopt", "DGQL/BinGraspStateReplay-v0")
    changed = apply_overrides(entry, ["curriculum.gate=relative", "curriculum.threshold=0.7"])
    ((name, kwargs),) = changed["callback"][0].items()
    assert name == "dgql_sb3.callbacks.CurriculumCallback"
    assert kwargs["gate"] == "relative" and kwargs["threshold"] == 0.7 and kwargs["eval_freq"] == 500
    original = entry["callback"][0]["dgql_sb3.callbacks.CurriculumCallback"]
    assert original["threshold"] == 0.8 and "gate" not in original  # the entry read stays as it was
    with pytest.raises(ValueError, match="has no dgql_sb3.callbacks.CurriculumCallback"):
        apply_overrides(read_hyperparams("qtopt", "DGQL/BinGraspState-v0"), ["curriculum.gate=relative"])


def test_qtopt_explores_around_its_greedy_action_with_the_noise():
    """With epsilon 0, the stored actions are the CEM-greedy ones plus the Gaussian noise."""
    entry = {"noise_type": "normal", "noise_std": 0.3, "learning_starts": 0, "exploration_initial_eps": 0.0,
             "exploration_final_eps": 0.0, "batch_size": 8}  # fmt: skip
    model = QTOpt("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", **model_kwargs(entry, n_actions=1))
    model.learn(60)
    buffer = model.replay_buffer
    stored = buffer.actions[: buffer.pos, 0, 0]
    greedy = model.policy.scale_action(model.predict(buffer.observations[: buffer.pos, 0], deterministic=True)[0])
    # The critic changed while collecting, so compare spreads: the noise dominates the difference.
    assert 0.15 < np.std(stored - greedy[:, 0]) < 0.6
    plain = QTOpt("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", learning_starts=0, exploration_initial_eps=0.0,
                  exploration_final_eps=0.0, batch_size=8)  # fmt: skip
    plain.learn(60)
    actions = plain.replay_buffer.actions[: plain.replay_buffer.pos, 0, 0]
    assert model.action_noise is not None and plain.action_noise is None
    assert not np.allclose(stored, actions)


def test_a_lin_learning_rate_falls_linearly_over_learn_and_survives_save_load(tmp_path):
    """rl_zoo3's ``lin_X``: the optimizer's rate is X x the progress remaining, saved and loaded with the model."""
    entry = apply_overrides({"learning_rate": 0.001, "learning_starts": 0, "batch_size": 8},
                            ["learning_rate=lin_0.002"])
    model = QTOpt("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", **model_kwargs(entry))
    rates: list[tuple[int, float]] = []

    class Rates(BaseCallback):
        def _on_step(self) -> bool:
            rates.append((self.num_timesteps, self.model.policy.optimizer.param_groups[0]["lr"]))
            return True

    model.learn(100, callback=Rates())
    # The rate of the update before step t is set for the progress remaining after step t - 1.
    for step, rate in rates[1:]:
        assert rate == pytest.approx(0.002 * (1 - (step - 1) / 100), rel=1e-6)
    model.save(tmp_path / "m.zip")
    loaded = QTOpt.load(tmp_path / "m.zip", device="cpu")
    assert loaded.lr_schedule(0.25) == pytest.approx(0.0005)
    assert model_kwargs({"learning_rate": 0.0003})["learning_rate"] == 0.0003  # numbers stay numbers


@pytest.mark.parametrize("text", ["lin_", "lin_-1", "cos_0.001", "lin_abc", "lin_inf"])
def test_a_bad_learning_rate_string_is_refused(text):
    with pytest.raises(ValueError, match="learning_rate must be a number or 'lin_X'"):
        model_kwargs({"learning_rate": text})
