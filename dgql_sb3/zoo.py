"""The one place that teaches rl_zoo3 the dgql algorithms: ``dgql-zoo train ...`` (``python -m dgql_sb3.zoo``).

``dgql-zoo train --algo qtopt --env DGQL/BinGraspState-v0`` behaves exactly like ``rl_zoo3 train``
(same arguments, logs, saved models), with the algorithms of :data:`ALGORITHMS` added to rl_zoo3's
``ALGOS`` and the ``DGQL/...`` ids registered. When ``-conf``/``--conf-file`` is not given, the
YAML shipped with dgql (``hyperparams/<algo>.yml``, inside the installed package) is used where
there is one (the dgql algorithms and ``dqn``); rl_zoo3 would look inside its own package.

``train --env-kwargs KEY:VALUE ...`` adds to the YAML entry's ``env_kwargs`` (the command line wins
key by key) where rl_zoo3 would replace them: ``--env DGQL/BinGraspStateReplay-v0 --env-kwargs
demos:"'mine.npz'"`` keeps the entry's ``object_centric``, ``num_stages`` and replay settings.

``enjoy`` and ``record-video`` (rl_zoo3's ``record_video``, which cannot make a DGQL id on its own)
run a curriculum env at stage 0, the task's true start, unless ``--env-kwargs curriculum_stage:N``
asks for another stage: a model trained with DGQL is watched on the task as it is, not next to the
goal where the curriculum began.

A YAML asks for a :class:`~dgql_sb3.buffers.DemoMixReplayBuffer` with the algorithms' typed
``demo_ratio: 0.5`` (CQL, AWAC, QT-Opt; in a DGQL entry, QT-Opt on a ``...Replay-v0`` id, the demos
are the curriculum's own, so ``--env-kwargs demos:...`` changes both); the zoo entry sets no attribute
on rl_zoo3's modules (rl_zoo3 evaluates a ``replay_buffer_class`` string in its own namespace, which
does not know dgql).
"""

from __future__ import annotations

import argparse
import os
import runpy
import sys
from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.base_class import BaseAlgorithm

from dgql_sb3.awac import AWAC
from dgql_sb3.bc import BC
from dgql_sb3.cql import CQLDQN, CQLQTOpt
from dgql_sb3.qlearning import QLearning
from dgql_sb3.qtopt import QTOpt

#: rl_zoo3 names of the dgql algorithms (each has ``hyperparams/<name>.yml``).
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {
    "qtopt": QTOpt,
    "bc": BC,
    "cql_dqn": CQLDQN,
    "cql_qtopt": CQLQTOpt,
    "awac": AWAC,
    "qlearning": QLearning,
}

#: Subcommands: rl_zoo3 module run for each.
COMMANDS: dict[str, str] = {"train": "rl_zoo3.train", "enjoy": "rl_zoo3.enjoy", "record-video": "rl_zoo3.record_video"}

#: Commands that watch a trained model: they run curriculum envs at the true start by default.
_WATCH_COMMANDS = ("enjoy", "record-video")


#: The hyperparameter folder shipped with dgql (a package resource; the checkout's ``hyperparams/``).
HYPERPARAMS_DIR = Path(str(files("dgql_sb3").joinpath("hyperparams")))


def shipped_hyperparams(algo: str) -> Path | None:
    """The YAML shipped with dgql for ``algo`` (``hyperparams/<algo>.yml``), or ``None`` if there is none."""
    path = HYPERPARAMS_DIR / f"{algo}.yml"
    return path if path.is_file() else None


def register_algorithms() -> None:
    """Add :data:`ALGORITHMS` to ``rl_zoo3.utils.ALGOS`` (the dict rl_zoo3's train and enjoy read).

    Raises:
        ValueError: rl_zoo3 already has one of the names for another class.
    """
    from rl_zoo3.utils import ALGOS

    for name, cls in ALGORITHMS.items():
        if ALGOS.get(name, cls) is not cls:
            raise ValueError(
                f"rl_zoo3 already has {name!r} ({ALGOS[name].__name__}); cannot add {cls.__name__}"
            )
        ALGOS[name] = cls


def _with_default_config(args: list[str]) -> list[str]:
    """``args`` plus ``--conf-file <shipped hyperparams/<algo>.yml>`` when no config is given and one is shipped."""
    if any(a in ("-conf", "--conf-file") or a.startswith("--conf-file=") for a in args):
        return args
    algo = _watch_parser().parse_known_args(args)[0].algo
    config = shipped_hyperparams(algo) if algo else None
    return args if config is None else [*args, "--conf-file", str(config)]


def _config_path(args: list[str]) -> Path | None:
    """The YAML file ``-conf``/``--conf-file`` names in ``args``, or ``None`` (none given, or a Python module)."""
    for index, arg in enumerate(args):
        value = None
        if arg in ("-conf", "--conf-file") and index + 1 < len(args):
            value = args[index + 1]
        elif arg.startswith("--conf-file="):
            value = arg.split("=", 1)[1]
        if value is not None and value.endswith((".yml", ".yaml")) and Path(value).is_file():
            return Path(value)
    return None


def _with_entry_env_kwargs(args: list[str]) -> list[str]:
    """``train`` ``args`` whose ``--env-kwargs`` also carry the YAML entry's env kwargs they do not name.

    rl_zoo3 replaces an entry's ``env_kwargs`` by the command line's when there are any; for the
    DGQL entries that would silently drop the observation (``object_centric``) and the curriculum's
    settings, so the entry's kwargs go first and the command line's override them key by key.
    """
    known = _watch_parser().parse_known_args(args)[0]
    config = _config_path(args)
    if known.env_kwargs is None or known.env is None or config is None or "--env-kwargs" not in args:
        return args
    import yaml

    entry = (yaml.safe_load(config.read_text()) or {}).get(known.env) or {}
    given = _env_kwargs_values(known.env_kwargs)
    extra = [f"{key}:{value!r}" for key, value in dict(entry.get("env_kwargs") or {}).items() if key not in given]
    if not extra:
        return args
    print(f"dgql: train keeps {config.name}'s env_kwargs for {known.env} that --env-kwargs does not name: "
          f"{', '.join(extra)}")  # fmt: skip
    at = args.index("--env-kwargs") + 1
    return [*args[:at], *extra, *args[at:]]


def _watch_parser() -> argparse.ArgumentParser:
    """The few rl_zoo3 arguments the zoo entry reads itself (the rest go to rl_zoo3 untouched)."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo")
    parser.add_argument("--env")
    parser.add_argument("-f", "--folder", default="rl-trained-agents")
    parser.add_argument("--exp-id", type=int, default=0)
    parser.add_argument("--env-kwargs", nargs="+")
    return parser


def _saved_env_kwargs(folder: str, algo: str, env_id: str, exp_id: int) -> dict[str, Any]:
    """The env kwargs rl_zoo3's ``enjoy`` reads from a run's folder (its config's, then its command line's)."""
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_latest_run_id, get_saved_hyperparams

    env_name = EnvironmentName(env_id)
    if exp_id == 0:
        exp_id = get_latest_run_id(os.path.join(folder, algo), env_name)
    log_path = os.path.join(folder, algo, f"{env_name}_{exp_id}") if exp_id > 0 else os.path.join(folder, algo)
    stats_path = os.path.join(log_path, env_name)
    kwargs = dict(get_saved_hyperparams(stats_path)[0].get("env_kwargs") or {})
    args_path = os.path.join(stats_path, "args.yml")
    if os.path.isfile(args_path):
        import yaml

        with open(args_path) as handle:
            saved = yaml.load(handle, Loader=yaml.UnsafeLoader)  # rl_zoo3 writes it with python tags
        kwargs = dict(saved.get("env_kwargs") or kwargs)
    return kwargs


def is_curriculum_env(env_id: str, env_kwargs: dict[str, Any]) -> bool:
    """Whether ``gym.make(env_id, **env_kwargs)`` has a curriculum (made once to find out)."""
    env = gym.make(env_id, **env_kwargs)
    try:
        env.get_wrapper_attr("num_stages")
        return True
    except AttributeError:
        return False
    finally:
        env.close()


def _at_true_start(command: str, args: list[str]) -> list[str]:
    """``args`` of ``enjoy``/``record-video`` with the run's env kwargs and, for a curriculum env, stage 0.

    The env kwargs the run was trained with (its ``config.yml``, i.e. the YAML entry's or the
    training command line's) are passed on unless the user names them: rl_zoo3's ``record_video``
    does not read them, and its ``enjoy`` drops them when the training command line had any, so a
    run trained with, say, ``object_centric: true`` would be watched with another observation.
    ``--env-kwargs curriculum_stage:0`` (the true start) is added for a curriculum env unless the
    user names a stage.
    """
    known = _watch_parser().parse_known_args(args)[0]
    given = _env_kwargs_values(known.env_kwargs or [])
    if known.env is None or known.algo is None:
        return args
    import dgql_envs  # noqa: F401  (registers the DGQL ids)

    try:
        saved = _saved_env_kwargs(known.folder, known.algo, known.env, known.exp_id)
    except (OSError, ValueError):
        saved = {}  # no such run: rl_zoo3 reports that itself
    extra = [f"{key}:{value!r}" for key, value in saved.items() if key not in given and key != "curriculum_stage"]
    if "curriculum_stage" not in given and is_curriculum_env(known.env, {**saved, **given}):
        print(
            f"dgql: {command} runs {known.env} at curriculum stage 0, the task's true start "
            "(pass --env-kwargs curriculum_stage:N to watch another stage)"
        )
        extra.append("curriculum_stage:0")
    if not extra:
        return args
    if "--env-kwargs" in args:
        at = args.index("--env-kwargs") + 1
        return [*args[:at], *extra, *args[at:]]
    return [*args, "--env-kwargs", *extra]


def _env_kwargs_values(pairs: Sequence[str]) -> dict[str, Any]:
    """``key:value`` command-line pairs evaluated the way rl_zoo3's ``StoreDict`` does."""
    from rl_zoo3.utils import StoreDict

    namespace = argparse.Namespace()
    StoreDict(option_strings=["--env-kwargs"], dest="env_kwargs", nargs="+")(
        argparse.ArgumentParser(), namespace, list(pairs)
    )
    return dict(namespace.env_kwargs)


def _usage() -> str:
    return (
        f"usage: dgql-zoo {{{','.join(COMMANDS)}}} [rl_zoo3 arguments]\n\n"
        "rl_zoo3 train / enjoy / record_video with the dgql algorithms and DGQL ids registered.\n"
        f"dgql algorithms: {', '.join(ALGORITHMS)}. Without -conf, train uses the YAML shipped with dgql.\n"
        "enjoy and record-video run curriculum envs at stage 0 (the true start) unless\n"
        "--env-kwargs curriculum_stage:N is given. train's --env-kwargs add to the YAML entry's env_kwargs\n"
        "(rl_zoo3 would replace them). `dgql-zoo COMMAND --help` lists rl_zoo3's arguments."
    )


def main(argv: Sequence[str] | None = None) -> None:
    """Run rl_zoo3's ``train``, ``enjoy`` or ``record_video`` with the dgql algorithms and envs registered."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] in (["-h"], ["--help"]):
        print(_usage())
        return
    if not args or args[0] not in COMMANDS:
        raise SystemExit(_usage())
    command, rest = args[0], args[1:]
    import dgql_envs  # noqa: F401  (registers the DGQL ids)

    register_algorithms()
    if command == "train":
        rest = _with_entry_env_kwargs(_with_default_config(rest))
    elif "-h" not in rest and "--help" not in rest:
        rest = _at_true_start(command, rest)
    sys.argv = [f"dgql-zoo {command}", *rest]
    if command == "record-video":
        # rl_zoo3's record_video is a script (its code runs under `if __name__ == "__main__"`).
        runpy.run_module(COMMANDS[command], run_name="__main__", alter_sys=True)
    elif command == "train":
        from rl_zoo3.train import train

        train()
    else:
        from rl_zoo3.enjoy import enjoy

        enjoy()


if __name__ == "__main__":
    main()
