"""Does BC on BinGrasp copy the gripper command in force? Clone with that one feature kept, and hidden.

``python -m dgql_sb3.experiments.probes.bc_copycat --demos demos/bingrasp_1000.npz --seeds 3`` trains the
suite's BC entry (``hyperparams/bc.yml``, ``DGQL/BinGraspState-v0``: its learning rate, batch, net,
observation normalization and ``n_timesteps * gradient_steps`` updates) on the demos twice per seed:
as the suite does, and with the observation's gripper command (the grip in force, which the expert
changes once per demo) set to 0 in every demo transition and at every step of the clone's own
episodes. It prints, per clone, how it closes where the expert starts to close on its own training
states (open loop) and, from the true start on ``--scenes`` validation scenes, the closed-loop
measures of :mod:`dgql_sb3.experiments.probes.imitation_probe` (success, closes, reaches and closes at the
grasp pose), then each variant's mean and std over seeds.

A clone that only learnt to repeat the command in force never starts a grasp in closed loop;
hidden, the command cannot be copied and the close must be read from the scene. A diagnosis of the
baseline (docs/results.md, 2.3), not a method of the suite: there every method sees the same
observation.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import dgql_envs
from dgql_sb3 import BC
from dgql_sb3.buffers import DemoTransitions, demo_transitions
from dgql_sb3.experiments.grasping.jobs import make_bc
from dgql_sb3.experiments.hyperparams import read_hyperparams
from dgql_sb3.experiments.probes.imitation_probe import (
    GRIP_COMMAND_FEATURE,
    STATE_ID,
    closed_loop_episode,
    open_loop_fit,
)
from dgql_sb3.experiments.probes.stage_probe import NormalizedObservations

VARIANTS = ("kept", "hidden")


class HiddenCommand(gym.ObservationWrapper):
    """The state observation with the gripper command in force set to 0 (as after a reset)."""

    def observation(self, observation: np.ndarray) -> np.ndarray:
        observation = observation.copy()
        observation[GRIP_COMMAND_FEATURE] = 0.0
        return observation


def hide_command(transitions: DemoTransitions) -> DemoTransitions:
    """The transitions with the gripper command in force set to 0 in every observation."""
    assert isinstance(transitions.observations, np.ndarray) and isinstance(transitions.next_observations, np.ndarray)
    observations, next_observations = transitions.observations.copy(), transitions.next_observations.copy()
    observations[:, GRIP_COMMAND_FEATURE] = next_observations[:, GRIP_COMMAND_FEATURE] = 0.0
    return dataclasses.replace(transitions, observations=observations, next_observations=next_observations)


def clone(entry: dict[str, Any], transitions: DemoTransitions, make_env: Any, seed: int, updates: int) -> BC:
    """The entry's BC, as the suite builds it, trained ``updates`` steps on ``transitions`` (statistics from them)."""
    return make_bc(entry, make_env(), transitions, seed).pretrain(updates)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=Path, default=Path("demos/bingrasp_1000.npz"), help="the demo set to clone")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 of each variant")
    parser.add_argument("--scenes", type=int, default=30, help="closed-loop true-start episodes per clone")
    parser.add_argument(
        "--scene-start", type=int, default=2_000_000,
        help="first scene seed (default: the validation range, not the suite's held-out scenes)",
    )  # fmt: skip
    parser.add_argument(
        "--updates", type=int, default=None,
        help="gradient steps per clone (default: the entry's n_timesteps * gradient_steps)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.scenes < 1 or args.scene_start < 0 or (args.updates is not None and args.updates < 1):
        parser.error("--seeds, --scenes and --updates must be >= 1, --scene-start >= 0")
    th.set_num_threads(1)
    entry = read_hyperparams("bc", STATE_ID)
    updates = args.updates or int(entry["n_timesteps"]) * int(entry["gradient_steps"])
    env_kwargs = read_hyperparams("qtopt", STATE_ID).get("env_kwargs", {})  # the observation of every suite method
    demos = dgql_envs.resolve_demo_path(args.demos)
    replayed = demo_transitions(demos, STATE_ID, env_kwargs)
    print(f"{args.demos}: {len(replayed)} demo steps; BC entry of bc.yml, {updates} updates per clone; "
          f"closed loop on {args.scenes} scenes from {args.scene_start:,}")  # fmt: skip
    results: dict[str, list[dict[str, float]]] = {variant: [] for variant in VARIANTS}
    for variant in VARIANTS:
        hidden = variant == "hidden"
        transitions = hide_command(replayed) if hidden else replayed

        def make_env(hidden: bool = hidden) -> gym.Env:
            env = gym.make(STATE_ID, **env_kwargs)
            return HiddenCommand(env) if hidden else env

        for seed in range(args.seeds):
            model = clone(entry, transitions, make_env, seed, updates)
            statistics = model.get_vec_normalize_env()
            if statistics is not None:
                statistics.training = False
            # Open loop on its training states, the expert's close steps found on the observations as they are.
            assert isinstance(transitions.observations, np.ndarray)  # the state id's
            fit = open_loop_fit(model, statistics, replayed, shown=transitions.observations)
            env = make_env()
            if statistics is not None:
                env = NormalizedObservations(env, statistics)
            episodes = [closed_loop_episode(model, env, args.scene_start + i, 0.01, 0.015) for i in range(args.scenes)]
            env.close()
            row = {"closes where the expert starts to": fit["closes where the expert starts to"]}
            for field in ("success", "closed", "reached_pose", "closed_at_pose"):
                row[field.replace("_", " ")] = float(np.mean([getattr(e, field) for e in episodes]))
            results[variant].append(row)
            measured = ", ".join(f"{key} {value:.2f}" for key, value in row.items())
            print(f"  command {variant:6s} seed {seed}: {measured}", flush=True)
    for variant, rows in results.items():
        means = {key: (np.mean([r[key] for r in rows]), np.std([r[key] for r in rows])) for key in rows[0]}
        spread = ", ".join(f"{key} {mean:.2f} ± {std:.2f}" for key, (mean, std) in means.items())
        print(f"command {variant:6s} ({len(rows)} seeds): {spread}")


if __name__ == "__main__":
    main()
