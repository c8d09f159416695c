"""Make demo sets: ``python -m dgql_envs.make_demos gridworld [--out demos/]``.

``gridworld`` writes one shortest-path demo per gridworld id (the paper uses a single demo).
``bingrasp --episodes N [--seed S] [--out FILE]`` records N successful scripted-expert demos of
``DGQL/BinGrasp-v0`` with a progress bar (about 15 demos/s on one core).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import dgql_envs
from dgql_envs.demos import Demo, DemoSet, save_demos
from dgql_envs.gridworld.base import GridWorldEnv
from dgql_envs.wrappers import effective_kwargs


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


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m dgql_envs.make_demos", description=__doc__)
    sub = parser.add_subparsers(dest="kind", required=True)
    grid = sub.add_parser("gridworld", help="one shortest-path demo per gridworld id")
    grid.add_argument("--out", type=Path, default=dgql_envs.DEMOS_DIR, help="folder to write into")
    grasp = sub.add_parser("bingrasp", help="scripted-expert demos of DGQL/BinGrasp-v0 (needs robosuite)")
    grasp.add_argument("--episodes", type=int, default=100, help="number of successful demos in the set")
    grasp.add_argument("--seed", type=int, default=0, help="first scene seed (scenes seed, seed+1, ...)")
    grasp.add_argument("--out", type=Path, default=None, help="file to write (default demos/bingrasp_N.npz)")
    grasp.add_argument(
        "--arm-drive", choices=("weld", "robosuite_osc"), default="weld",
        help="the env's arm drive the demos are recorded (and must be replayed) with",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.kind == "bingrasp":
        from dgql_envs.bingrasp.expert import record_demo_set  # imports robosuite

        out = args.out or dgql_envs.DEMOS_DIR / f"bingrasp_{args.episodes}.npz"
        demo_set = record_demo_set(args.episodes, seed=args.seed, arm_drive=args.arm_drive)
        path = save_demos(demo_set, out)
        tried = demo_set.extras["scenes_tried"]
        print(f"{demo_set.env_id}: wrote {len(demo_set)} demos to {path} ({tried} scenes tried)")
    if args.kind == "gridworld":
        for env_id, (_cls, _limit, demo_file) in dgql_envs.GRIDWORLDS.items():
            path = save_demos(gridworld_demo_set(env_id), args.out / demo_file)
            print(f"{env_id}: wrote {path}")


if __name__ == "__main__":
    main()
