"""Read an entry of ``hyperparams/<algo>.yml`` the way rl_zoo3 does, without evaluating strings.

rl_zoo3 YAMLs write ``policy_kwargs`` as a Python expression string (``"dict(net_arch=[64, 64])"``)
and rl_zoo3 ``eval``s it. Experiment scripts here read the same files but accept only literals:
``dict(...)`` calls and ``{...}`` displays whose values are numbers, strings, lists, tuples or
nested dicts of them. Anything else raises ``ValueError`` naming the key.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Any

import yaml

from dgql_sb3.zoo import HYPERPARAMS_DIR

#: Keys of an rl_zoo3 entry that rl_zoo3 itself consumes: everything else goes to the algorithm.
ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "callback", "env_wrapper", "normalize", "frame_stack")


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


def model_kwargs(entry: dict[str, Any], drop: tuple[str, ...] = ()) -> dict[str, Any]:
    """The constructor kwargs of the algorithm in an entry: all but :data:`ZOO_KEYS` and ``drop``.

    >>> model_kwargs({"n_timesteps": 10, "policy": "MlpPolicy", "gamma": 0.9, "demos": "x.npz"}, drop=("demos",))
    {'gamma': 0.9}
    """
    return {key: value for key, value in entry.items() if key not in ZOO_KEYS and key not in drop}
