"""Read an entry of ``hyperparams/<algo>.yml`` the way rl_zoo3 does, without evaluating strings.

rl_zoo3 YAMLs write ``policy_kwargs`` as a Python expression string (``"dict(net_arch=[64, 64])"``)
and rl_zoo3 ``eval``s it. Experiment scripts here read the same files but accept only literals:
``dict(...)`` calls and ``{...}`` displays whose values are numbers, strings, lists, tuples or
nested dicts of them. Anything else raises ``ValueError`` naming the key.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from dgql_sb3.zoo import HYPERPARAMS_DIR

if TYPE_CHECKING:
    from stable_baselines3.common.utils import LinearSchedule

#: Keys of an rl_zoo3 entry that rl_zoo3 itself consumes: everything else goes to the algorithm.
ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "callback", "env_wrapper", "normalize", "frame_stack")
#: rl_zoo3's action-noise keys: turned into an SB3 ``action_noise`` (as rl_zoo3 does) by :func:`model_kwargs`.
NOISE_KEYS = ("noise_type", "noise_std")
#: The dotted name of the curriculum callback in a YAML entry's ``callback`` list (``curriculum.KEY=VALUE`` overrides).
CURRICULUM_CALLBACK = "dgql_sb3.callbacks.CurriculumCallback"


def parse_kwargs_string(text: str, key: str = "policy_kwargs") -> dict[str, Any]:
    """``"dict(net_arch=[64, 64])"`` -> ``{"net_arch": [64, 64]}`` (literals only).

    >>> parse_kwargs_string("dict(net_arch=[64, 64], n_critics=2)")
    {'net_arch': [64, 64], 'n_critics': 2}
    """
    try:
        node = ast.parse(text, mode="eval").body
        return _literal_dict(node)
    except (SyntaxError, ValueError) as error:
        raise ValueError(f"{key}: {text!r} is not a dict of literals ({error})") from None


def _literal_dict(node: ast.expr) -> dict[str, Any]:
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        return {kw.arg: _literal(kw.value) for kw in node.keywords if kw.arg is not None}
    if isinstance(node, ast.Dict):
        value = ast.literal_eval(node)
        if isinstance(value, dict):
            return value
    raise ValueError("expected dict(...) or {...}")


def _literal(node: ast.expr) -> Any:
    if isinstance(node, ast.Call):
        return _literal_dict(node)
    return ast.literal_eval(node)


def read_hyperparams(algo: str, env_id: str, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """The entry for ``env_id`` in ``<folder>/<algo>.yml``, with ``policy_kwargs`` parsed.

    Raises:
        FileNotFoundError: there is no YAML for ``algo``.
        KeyError: the YAML has no entry for ``env_id`` (the message lists the ids it has).
    """
    path = Path(folder) / f"{algo}.yml"
    if not path.is_file():
        raise FileNotFoundError(f"no hyperparameter file {path} for algorithm {algo!r}")
    with open(path) as handle:
        entries = yaml.safe_load(handle)
    if env_id not in entries:
        raise KeyError(f"{path} has no entry for {env_id!r}; it has {sorted(entries)}")
    entry = dict(entries[env_id])
    if isinstance(entry.get("policy_kwargs"), str):
        entry["policy_kwargs"] = parse_kwargs_string(entry["policy_kwargs"])
    return entry


def learning_rate_schedule(text: str) -> LinearSchedule:
    """rl_zoo3's ``lin_X`` learning rate: ``X`` at the start, falling linearly to 0 at the end of ``learn``.

    The fraction is SB3's progress over ``total_timesteps`` (policy steps; the grasping suite's
    ``learn`` gets the whole env-step budget, so a job that spends part of it on replays and
    evaluations stops above 0).

    >>> learning_rate_schedule("lin_0.0003")(0.5)
    0.00015

    Raises:
        ValueError: anything but ``lin_`` and a positive number.
    """
    prefix, _, value = text.partition("_")
    try:
        initial = float(value)
    except ValueError:
        initial = float("nan")
    if prefix != "lin" or not initial > 0 or not np.isfinite(initial):
        raise ValueError(f"learning_rate must be a number or 'lin_X' with X > 0 (rl_zoo3's linear schedule), "
                         f"got {text!r}")
    from stable_baselines3.common.utils import LinearSchedule

    return LinearSchedule(start=initial, end=0.0, end_fraction=1.0)


def model_kwargs(entry: dict[str, Any], drop: tuple[str, ...] = (), n_actions: int | None = None) -> dict[str, Any]:
    """The constructor kwargs of the algorithm in an entry: all but :data:`ZOO_KEYS` and ``drop``.

    ``noise_type`` (``"normal"`` or ``"ornstein-uhlenbeck"``) and ``noise_std`` become an SB3
    ``action_noise`` of ``n_actions`` dimensions with that std in each, as rl_zoo3 builds it.

    >>> model_kwargs({"n_timesteps": 10, "policy": "MlpPolicy", "gamma": 0.9, "demos": "x.npz"}, drop=("demos",))
    {'gamma': 0.9}
    >>> model_kwargs({"noise_type": "normal", "noise_std": 0.3}, n_actions=2)["action_noise"]
    NormalActionNoise(mu=[0. 0.], sigma=[0.3 0.3])

    Raises:
        ValueError: an unknown ``noise_type``, a negative ``noise_std``, or noise without ``n_actions``.
    """
    kwargs = {key: value for key, value in entry.items() if key not in (*ZOO_KEYS, *NOISE_KEYS, *drop)}
    if isinstance(kwargs.get("learning_rate"), str):
        kwargs["learning_rate"] = learning_rate_schedule(kwargs["learning_rate"])
    noise_type = entry.get("noise_type")
    if noise_type is None:
        if "noise_std" in entry:
            raise ValueError("noise_std is set but noise_type is not: name 'normal' or 'ornstein-uhlenbeck'")
        return kwargs
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    noises = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}
    if noise_type not in noises:
        raise ValueError(f"noise_type must be one of {sorted(noises)}, got {noise_type!r}")
    std = float(entry.get("noise_std", 0.1))
    if not std >= 0:
        raise ValueError(f"noise_std must be >= 0, got {entry.get('noise_std')!r}")
    if n_actions is None:
        raise ValueError("action noise needs n_actions (the size of the Box action space)")
    kwargs["action_noise"] = noises[noise_type](np.zeros(n_actions), std * np.ones(n_actions))
    return kwargs


def normalize_kwargs(entry: dict[str, Any]) -> dict[str, Any] | None:
    """The ``VecNormalize`` kwargs an entry's ``normalize`` key asks for (``None``: no normalization).

    rl_zoo3's forms: ``true`` (VecNormalize's defaults), ``false``, or a dict (or dict string) of
    kwargs such as ``"{'norm_obs': True, 'norm_reward': False}"``. As in rl_zoo3, the entry's
    ``gamma`` is passed on (it matters only for reward normalization).

    >>> normalize_kwargs({"normalize": "{'norm_obs': True, 'norm_reward': False}", "gamma": 0.9})
    {'norm_obs': True, 'norm_reward': False, 'gamma': 0.9}
    >>> normalize_kwargs({}) is None
    True

    Raises:
        ValueError: ``normalize`` is none of those forms.
    """
    value = entry.get("normalize", False)
    if value is False:
        return None
    if value is True:
        kwargs: dict[str, Any] = {}
    elif isinstance(value, str):
        kwargs = parse_kwargs_string(value, key="normalize")
    elif isinstance(value, dict):
        kwargs = dict(value)
    else:
        raise ValueError(f"normalize must be true, false or a dict of VecNormalize kwargs, got {value!r}")
    if "gamma" in entry:
        kwargs.setdefault("gamma", entry["gamma"])
    return kwargs


def apply_overrides(entry: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """A copy of ``entry`` with ``KEY=VALUE`` items set (``env_kwargs.KEY=VALUE`` for an env kwarg,
    ``curriculum.KEY=VALUE`` for a keyword of the entry's ``CurriculumCallback``).

    Values are read as YAML scalars (``0.3``, ``true``, ``normal``); ``policy_kwargs`` values are
    parsed like the file's.

    >>> apply_overrides({"gamma": 0.9, "env_kwargs": {"num_stages": 15}}, ["gamma=0.95", "env_kwargs.num_stages=25"])
    {'gamma': 0.95, 'env_kwargs': {'num_stages': 25}}
    >>> apply_overrides({"callback": [{CURRICULUM_CALLBACK: {"threshold": 0.8}}]}, ["curriculum.gate=relative"])
    {'callback': [{'dgql_sb3.callbacks.CurriculumCallback': {'threshold': 0.8, 'gate': 'relative'}}]}

    Raises:
        ValueError: an item without ``=``, or a ``curriculum.`` item for an entry without a curriculum.
    """
    entry = {**entry, "env_kwargs": dict(entry.get("env_kwargs", {}))} if "env_kwargs" in entry else dict(entry)
    if "callback" in entry:  # copied down to the kwargs, so the caller's entry stays as it was
        entry["callback"] = [{name: dict(kwargs or {}) for name, kwargs in item.items()} for item in entry["callback"]]
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(
                f"an override must read KEY=VALUE (or env_kwargs.KEY=VALUE, curriculum.KEY=VALUE), got {item!r}"
            )
        value = yaml.safe_load(text)
        if key == "policy_kwargs" and isinstance(value, str):
            value = parse_kwargs_string(value)
        if key.startswith("env_kwargs."):
            entry.setdefault("env_kwargs", {})[key.removeprefix("env_kwargs.")] = value
        elif key.startswith("curriculum."):
            curricula = [kwargs for c in entry.get("callback", []) for name, kwargs in c.items()
                         if name == CURRICULUM_CALLBACK]  # fmt: skip
            if not curricula:
                raise ValueError(f"{item!r}: this entry has no {CURRICULUM_CALLBACK} in its callback list")
            for kwargs in curricula:
                kwargs[key.removeprefix("curriculum.")] = value
        else:
            entry[key] = value
    return entry
