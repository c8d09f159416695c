"""Make demo sets: ``dgql-make-demos gridworld [--out FOLDER]`` (or ``python -m dgql_envs.make_demos``).

``gridworld`` writes one shortest-path demo per gridworld id (the paper uses a single demo).
``bingrasp --episodes N [--seed S] [--out FILE]`` records N successful scripted-expert demos of
``DGQL/BinGrasp-v0`` with a progress bar (about 15 demos/s on one core).
``--execution-noise SIGMA`` records them DART-style: the env executes the expert's action plus
Gaussian noise of std SIGMA (action units) on ``dx, dy, dz, dyaw`` (``--noise-probability``: on
that share of steps; ``--grip-flip``: the chance per step of a flipped gripper command), and the set
stores the expert's own actions as labels (``expert_actions``, demo format 3) beside the executed
ones. ``--chunk-size N`` makes the recording resumable: every N demos go to ``FILE.chunks/`` as
they are done, the same command run again after an interruption continues after the last chunk,
and the folder is removed once ``FILE`` is written.

``to-minari SET DATASET_ID [--env-id ID]`` writes a demo set as a local Minari dataset and
``from-minari DATASET_ID --out FILE`` reads one back (the ``minari`` extra; see
:mod:`dgql_envs.minari_io`).

Output goes where ``--out`` says; by default into the checkout's ``demos/`` folder when dgql runs
from a source checkout, else into the working folder (never into the installed package).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

import dgql_envs
from dgql_envs.demos import Demo, DemoSet, save_demos
from dgql_envs.gridworld.base import GridWorldEnv
from dgql_envs.shipped import default_demo_output_dir
from dgql_envs.wrappers import effective_kwargs

if TYPE_CHECKING:
    from dgql_envs.bingrasp.expert import ExecutionNoise


def gridworld_demo_set(env_id: str, seed: int = 0, env_kwargs: Mapping[str, Any] | None = None) -> DemoSet:
    """A set holding one shortest-path demo of the gridworld ``env_id``, checked by rolling it out.

    ``env_kwargs`` (e.g. ``{"length": 8}`` for the line grid) go to the env and are recorded.
    """
    env_cls = dgql_envs.GRIDWORLDS[env_id][0]
    env_kwargs = dict(env_kwargs or {})
    env = gym.make(env_id, **env_kwargs)
    base = env.unwrapped
    assert isinstance(base, GridWorldEnv)
    actions = base.shortest_path_actions()
    obs, _ = env.reset(seed=seed)
    initial_state = base.capture_state()
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    if not (terminated and info["is_success"]):
        raise RuntimeError(f"the shortest path of {env_id} did not reach the goal; the layout is broken")
    demo = Demo(
        actions=actions,
        rewards=np.asarray(rewards, dtype=np.float64),
        success=True,
        reset_seed=seed,
        initial_state=initial_state,
        observations=np.asarray(observations, dtype=np.int64),
    )
    return DemoSet(
        env_id=env_id,
        env_kwargs={k: v for k, v in effective_kwargs(env_cls, env_kwargs).items() if k != "render_mode"},
        demos=(demo,),
        package_version=dgql_envs.__version__,
    )


def _demo_file(text: str) -> Path:
    """argparse type of a demo file to write: a ``.npz`` path that is not a folder."""
    path = Path(text)
    if path.suffix != ".npz":
        raise argparse.ArgumentTypeError(f"demo sets are .npz files; got {text!r}")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; give the .npz file to write")
    return path


def _demo_folder(text: str) -> Path:
    """argparse type of a folder to write demo sets into: not an existing file."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file; give the folder to write the demo sets into")
    return path


def _execution_noise(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ExecutionNoise | None:
    """The ``--execution-noise`` options as an :class:`ExecutionNoise` (``None``: noiseless); bad values exit."""
    from dgql_envs.bingrasp.expert import ExecutionNoise  # imports robosuite

    try:
        noise = ExecutionNoise(args.execution_noise, probability=args.noise_probability,
                               grip_flip=args.grip_flip, seed=args.noise_seed)  # fmt: skip
    except ValueError as error:
        parser.error(str(error))
    return noise if noise.active else None


def remove_chunks(folder: Path) -> None:
    """Delete a finished recording's chunk files and their folder (nothing else is touched)."""
    for chunk in folder.glob("chunk_*.npz"):
        chunk.unlink()
    try:
        folder.rmdir()
    except OSError:  # something else lives there: leave it
        pass


def main(argv: Sequence[str] | None = None) -> None:
    """Parse ``argv`` (checking ``--out`` before any demo is recorded) and write the demo sets."""
    default_dir = default_demo_output_dir()
    parser = argparse.ArgumentParser(
        prog="dgql-make-demos", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="kind", required=True)
    grid = sub.add_parser("gridworld", help="one shortest-path demo per gridworld id")
    grid.add_argument(
        "--out", type=_demo_folder, default=default_dir, help=f"folder to write into (default {default_dir})"
    )
    grasp = sub.add_parser("bingrasp", help="scripted-expert demos of DGQL/BinGrasp-v0 (needs robosuite)")
    grasp.add_argument("--episodes", type=int, default=100, help="number of successful demos in the set")
    grasp.add_argument("--seed", type=int, default=0, help="first scene seed (scenes seed, seed+1, ...)")
    grasp.add_argument(
        "--out", type=_demo_file, default=None, help=f"file to write (default {default_dir}/bingrasp_N.npz)"
    )
    grasp.add_argument(
        "--arm-drive", choices=("weld", "robosuite_osc"), default="weld",
        help="the env's arm drive the demos are recorded (and must be replayed) with",
    )  # fmt: skip
    grasp.add_argument(
        "--execution-noise", type=float, default=0.0, metavar="SIGMA",
        help="std (action units) of the Gaussian noise added to the executed dx, dy, dz, dyaw (DART); "
        "the expert's own actions are stored as labels (default 0: noiseless, no labels)",
    )  # fmt: skip
    grasp.add_argument(
        "--expert-target", choices=("clearance", "nearest"), default="clearance",
        help="the object the expert grasps: the one with the most finger clearance (default, the shipped sets) "
        "or the one horizontally nearest the grip point at the reset (the observation's object block)",
    )  # fmt: skip
    grasp.add_argument("--noise-probability", type=float, default=1.0, help="share of steps perturbed (default 1)")
    grasp.add_argument("--grip-flip", type=float, default=0.0, help="chance per step of a flipped gripper command")
    grasp.add_argument("--noise-seed", type=int, default=0, help="seed of the execution noise (with each scene's)")
    grasp.add_argument(
        "--chunk-size", type=int, default=0,
        help="save every N demos to FILE.chunks/ and resume from there when run again (default 0: in memory)",
    )  # fmt: skip
    to_minari = sub.add_parser("to-minari", help="write a demo set as a local Minari dataset (minari extra)")
    to_minari.add_argument("demos", help="demo set file (a relative demos/NAME may name a shipped set)")
    to_minari.add_argument("dataset_id", help="Minari dataset id, e.g. dgql/linegrid/expert-v0")
    to_minari.add_argument("--env-id", default=None, help="env whose observations to store (default: the set's)")
    to_minari.add_argument("--author", default=None)
    to_minari.add_argument("--author-email", default=None)
    to_minari.add_argument("--code-permalink", default=None)
    from_minari = sub.add_parser("from-minari", help="read a local Minari dataset back as a demo set")
    from_minari.add_argument("dataset_id", help="Minari dataset id")
    from_minari.add_argument("--out", type=_demo_file, required=True, help="demo set file to write")
    args = parser.parse_args(argv)
    if args.kind == "to-minari":
        from dgql_envs.minari_io import export_minari

        dataset = export_minari(
            args.demos, args.dataset_id, env_id=args.env_id, author=args.author,
            author_email=args.author_email, code_permalink=args.code_permalink,
        )  # fmt: skip
        print(f"wrote Minari dataset {dataset.id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    if args.kind == "from-minari":
        from dgql_envs.minari_io import import_minari

        demo_set = import_minari(args.dataset_id)
        print(f"{demo_set.env_id}: wrote {len(demo_set)} demos to {save_demos(demo_set, args.out)}")
    if args.kind == "bingrasp":
        if args.episodes < 1:
            parser.error(f"--episodes must be >= 1, got {args.episodes}")
        if args.chunk_size < 0:
            parser.error(f"--chunk-size must be >= 0, got {args.chunk_size}")
        noise = _execution_noise(parser, args)
        from dgql_envs.bingrasp.expert import record_demo_set  # imports robosuite

        suffix = "" if noise is None else f"_dart{args.execution_noise:g}"
        suffix += "" if args.expert_target == "clearance" else f"_{args.expert_target}"
        out = args.out or default_dir / f"bingrasp_{args.episodes}{suffix}.npz"
        chunks = out.with_name(out.name + ".chunks") if args.chunk_size > 0 else None
        demo_set = record_demo_set(args.episodes, seed=args.seed, arm_drive=args.arm_drive, noise=noise,
                                   chunk_dir=chunks, chunk_size=max(args.chunk_size, 1),
                                   target=args.expert_target)  # fmt: skip
        path = save_demos(demo_set, out)
        if chunks is not None:
            remove_chunks(chunks)
        tried = demo_set.extras["scenes_tried"]
        print(f"{demo_set.env_id}: wrote {len(demo_set)} demos to {path} ({tried} scenes tried)")
    if args.kind == "gridworld":
        for env_id, (_cls, _limit, demo_file) in dgql_envs.GRIDWORLDS.items():
            path = save_demos(gridworld_demo_set(env_id), args.out / demo_file)
            print(f"{env_id}: wrote {path}")


if __name__ == "__main__":
    main()
