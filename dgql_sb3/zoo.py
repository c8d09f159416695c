"""The one place that teaches rl_zoo3 the dgql algorithms: ``python -m dgql_sb3.zoo train ...``.

``python -m dgql_sb3.zoo train --algo qtopt --env DGQL/BinGraspState-v0`` behaves exactly like
``rl_zoo3 train`` (same arguments, logs, saved models), with the algorithms of :data:`ALGORITHMS`
added to rl_zoo3's ``ALGOS`` and the ``DGQL/...`` ids registered. ``enjoy`` works the same way.
When ``-conf``/``--conf-file`` is not given for a dgql algorithm, the repository's
``hyperparams/<algo>.yml`` is used (rl_zoo3 would look inside its own package). DQN and SAC
stay on plain ``rl_zoo3 train``. A YAML may name ``dgql_sb3.buffers.DemoMixReplayBuffer`` as
``replay_buffer_class``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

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

#: The repository's hyperparameter folder.
HYPERPARAMS_DIR = Path(__file__).resolve().parent.parent / "hyperparams"

_COMMANDS = ("train", "enjoy")


def register_algorithms() -> None:
    """Add :data:`ALGORITHMS` to ``rl_zoo3.utils.ALGOS`` (the dict rl_zoo3's train and enjoy read).

    Raises:
        ValueError: rl_zoo3 already has one of the names for another class.
    """
    import rl_zoo3.exp_manager
    from rl_zoo3.utils import ALGOS

    import dgql_sb3

    for name, cls in ALGORITHMS.items():
        if ALGOS.get(name, cls) is not cls:
            raise ValueError(
                f"rl_zoo3 already has {name!r} ({ALGOS[name].__name__}); cannot add {cls.__name__}"
            )
        ALGOS[name] = cls
    # rl_zoo3 evaluates `replay_buffer_class: ...` strings in its exp_manager module; giving it the
    # package name lets a YAML say `replay_buffer_class: dgql_sb3.buffers.DemoMixReplayBuffer`.
    rl_zoo3.exp_manager.dgql_sb3 = dgql_sb3  # type: ignore[attr-defined]


def _with_default_config(args: list[str]) -> list[str]:
    """``args`` plus ``--conf-file hyperparams/<algo>.yml`` for a dgql algorithm without a config."""
    if any(a in ("-conf", "--conf-file") or a.startswith("--conf-file=") for a in args):
        return args
    algo = None
    for i, arg in enumerate(args):
        if arg == "--algo" and i + 1 < len(args):
            algo = args[i + 1]
        elif arg.startswith("--algo="):
            algo = arg.split("=", 1)[1]
    if algo in ALGORITHMS:
        return [*args, "--conf-file", str(HYPERPARAMS_DIR / f"{algo}.yml")]
    return args


def main(argv: Sequence[str] | None = None) -> None:
    """Run ``train`` or ``enjoy`` of rl_zoo3 with the dgql algorithms and envs registered."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in _COMMANDS:
        raise SystemExit(
            f"usage: python -m dgql_sb3.zoo {{{','.join(_COMMANDS)}}} [rl_zoo3 arguments]; "
            f"dgql algorithms: {', '.join(ALGORITHMS)}"
        )
    command, rest = args[0], args[1:]
    import dgql_envs  # noqa: F401  (registers the DGQL ids)

    register_algorithms()
    if command == "train":
        from rl_zoo3.train import train as run
    else:
        from rl_zoo3.enjoy import enjoy as run
    sys.argv = [f"rl_zoo3 {command}", *(_with_default_config(rest) if command == "train" else rest)]
    run()


if __name__ == "__main__":
    main()
