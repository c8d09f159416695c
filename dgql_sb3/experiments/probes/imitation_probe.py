"""How closely a BinGrasp policy imitates the scripted expert: on the demos' states, and in closed loop.

``python -m dgql_sb3.experiments.probes.imitation_probe MODEL.zip [MODEL.zip ...]`` prints, per model:

* **Open loop** (the demos' own states, replayed without noise in ``DGQL/BinGraspState-v0``): the
  squared error of the policy's mean action on each action dim ``[dx, dy, dz, dyaw, grip,
  terminate]``, and how often its grip and terminate commands have the expert's sign (what the
  env reads of them), at how many of the steps where the expert starts to close the gripper the
  policy closes it too, and how often its grip merely repeats the command the observation says is
  in force (the expert changes it once per demo: a clone can fit ~96% of grip labels by copying it),
  on each ``--demos`` set and on up to ``--unseen`` demos of ``--unseen-from``
  whose scenes are in none of the ``--demos`` sets (states the policy never learnt from).
* **Closed loop** (the true start, no replay, ``--scenes`` scenes from ``--scene-start``): success;
  whether the gripper ever closes; whether it ever reaches the **grasp pose**, the spot where the
  expert closes (the grip point within ``--pose-xy`` of the nearest object horizontally and
  ``--pose-z`` of its centre's height; the expert closes at 0.0 of both); whether it closes
  there; and the median over scenes of the closest horizontal approach to the nearest object.

It tells apart "the policy does not fit the expert's actions" (open-loop errors), "it fits them on
the demos' states but drifts off them in closed loop" (grasp pose not reached) and "it gets there
but does not close" (closes at the grasp pose rarely while reaching it). Any model the grasping
suite saves with a policy (BC, SAC, AWAC, QT-Opt: its CEM argmax) reads, with its
``.vecnormalize.pkl`` statistics where they are beside it (``--algo`` as in
:mod:`dgql_sb3.experiments.probes.stage_probe`).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

import dgql_envs
from dgql_envs.demos import DemoSet
from dgql_sb3.buffers import DemoTransitions, demo_transitions
from dgql_sb3.experiments.hyperparams import read_hyperparams
from dgql_sb3.experiments.probes.stage_probe import ALGOS, NormalizedObservations, algo_of

STATE_ID = "DGQL/BinGraspState-v0"
ACTION_DIMS = ("dx", "dy", "dz", "dyaw", "grip", "terminate")
#: Where the state observation holds the gripper command in force (the last step's grip, +1 closed / -1
#: open, 0 after a reset): after the grip point (3), the yaw's sin and cos (2) and the fingers (2).
GRIP_COMMAND_FEATURE = 7


def unseen_demos(source: DemoSet, seen: list[DemoSet], count: int) -> DemoSet:
    """The first ``count`` demos of ``source`` whose scene (reset seed) is in none of the ``seen`` sets."""
    seen_seeds = {demo.reset_seed for demo_set in seen for demo in demo_set.demos}
    fresh = tuple(demo for demo in source.demos if demo.reset_seed not in seen_seeds)[:count]
    if not fresh:
        raise ValueError(f"every demo of the {len(source.demos)} in --unseen-from is in a --demos set: none unseen")
    return dataclasses.replace(source, demos=fresh)


def open_loop_fit(
    model: BaseAlgorithm,
    statistics: VecNormalize | None,
    transitions: DemoTransitions,
    shown: np.ndarray | None = None,
) -> dict[str, float]:
    """Squared error of the policy's mean action per dim, sign agreement of grip and terminate, and the close.

    ``closes where the expert starts to``: the share of the steps where the expert closes the open
    gripper at which the policy closes it too; ``grip copies the command``: how often the policy's grip
    sign is the one the observation says is in force (the expert changes it once per demo). ``shown``:
    the observations the policy gets instead of the transitions' own (e.g. with a feature hidden);
    the command in force is still read from the transitions' own.
    """
    observations: np.ndarray | dict[str, np.ndarray] = transitions.observations if shown is None else shown
    assert isinstance(transitions.observations, np.ndarray)  # the state id's
    command_in_force = transitions.observations[:, GRIP_COMMAND_FEATURE] > 0
    if statistics is not None:
        observations = statistics.normalize_obs(observations)
    predicted, _ = model.predict(observations, deterministic=True)
    expert = transitions.actions
    fit = {f"mse {name}": float(np.mean((predicted[:, i] - expert[:, i]) ** 2)) for i, name in enumerate(ACTION_DIMS)}
    fit["grip sign agrees"] = float(np.mean((predicted[:, 4] > 0) == (expert[:, 4] > 0)))
    fit["terminate sign agrees"] = float(np.mean((predicted[:, 5] > 0) == (expert[:, 5] > 0)))
    starts_closing = (expert[:, 4] > 0) & ~command_in_force
    fit["closes where the expert starts to"] = float(np.mean(predicted[starts_closing, 4] > 0))
    fit["grip copies the command"] = float(np.mean((predicted[:, 4] > 0) == command_in_force))
    return fit


@dataclasses.dataclass
class Approach:
    """One closed-loop episode: how it ended and how near the grip point came to the expert's grasp pose."""

    success: bool
    closed: bool
    reached_pose: bool
    closed_at_pose: bool
    closest_xy: float


def closed_loop_episode(model: BaseAlgorithm, env: gym.Env, seed: int, pose_xy: float, pose_z: float) -> Approach:
    """One episode of the policy's mean action from ``env.reset(seed=seed)``, measured against the grasp pose."""
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    done, success, closed, reached, closed_at_pose, closest = False, False, False, False, False, np.inf
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        offset = base.task.object_positions()[base.nearest_object()] - base.grip_position  # type: ignore[attr-defined]
        horizontal = float(np.linalg.norm(offset[:2]))
        at_pose = horizontal <= pose_xy and abs(float(offset[2])) <= pose_z
        closest, reached = min(closest, horizontal), reached or at_pose
        closes = bool(action[4] > 0)
        closed, closed_at_pose = closed or closes, closed_at_pose or (closes and at_pose)
        obs, reward, terminated, truncated, _ = env.step(action)
        done, success = terminated or truncated, float(reward) > 0
    return Approach(success, closed, reached, closed_at_pose, closest)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", type=Path, nargs="+", help="saved models (.zip)")
    parser.add_argument("--algo", choices=["auto", *ALGOS], default="auto",
                        help="the models' algorithm (auto: from the suite's job name, <method>__...)")  # fmt: skip
    parser.add_argument("--demos", type=Path, nargs="+", default=[Path("demos/bingrasp_100.npz")],
                        help="demo sets to measure the open-loop fit on (their states and actions)")  # fmt: skip
    parser.add_argument("--max-demos", type=int, default=300,
                        help="use at most this many demos of each --demos set (the first ones)")  # fmt: skip
    parser.add_argument("--unseen-from", type=Path, default=Path("demos/bingrasp_2000.npz"),
                        help="demo set to draw demos from whose scenes are in no --demos set")  # fmt: skip
    parser.add_argument("--unseen", type=int, default=100, help="how many such demos (0: none)")
    parser.add_argument("--scenes", type=int, default=30, help="closed-loop true-start episodes (0: none)")
    parser.add_argument("--scene-start", type=int, default=2_000_000,
                        help="first scene seed of the closed loop (default: the validation range, not the "
                        "held-out scenes the suite reports)")  # fmt: skip
    parser.add_argument("--pose-xy", type=float, default=0.01,
                        help="grasp pose: horizontal distance to the nearest object, m")  # fmt: skip
    parser.add_argument("--pose-z", type=float, default=0.015,
                        help="grasp pose: height difference to its centre, m")  # fmt: skip
    args = parser.parse_args(argv)
    for path in args.models:
        if not path.is_file():
            parser.error(f"no model file {path}")
    if min(args.max_demos, args.scenes + 1, args.unseen + 1) < 1 or args.scene_start < 0:
        parser.error("--max-demos must be >= 1; --scenes, --unseen and --scene-start >= 0")
    if args.pose_xy <= 0 or args.pose_z <= 0:
        parser.error("--pose-xy and --pose-z must be > 0 (metres)")
    th.set_num_threads(1)
    kwargs = read_hyperparams("qtopt", STATE_ID).get("env_kwargs", {})  # the observation of every suite method
    demo_sets = [dgql_envs.load_demos(dgql_envs.resolve_demo_path(path)) for path in args.demos]
    fit_sets = {
        f"{path} (first {args.max_demos})": dataclasses.replace(demo_set, demos=demo_set.demos[: args.max_demos])
        for path, demo_set in zip(args.demos, demo_sets)
    }
    if args.unseen > 0:
        source = dgql_envs.load_demos(dgql_envs.resolve_demo_path(args.unseen_from))
        fresh = unseen_demos(source, demo_sets, args.unseen)
        fit_sets[f"{len(fresh.demos)} unseen demos of {args.unseen_from}"] = fresh
    transitions = {name: demo_transitions(demo_set, STATE_ID, kwargs) for name, demo_set in fit_sets.items()}
    env: gym.Env = gym.make(STATE_ID, **kwargs)
    for path in args.models:
        algo = algo_of(path) if args.algo == "auto" else args.algo
        model = ALGOS[algo].load(path, device="cpu")
        statistics_path = path.with_suffix(".vecnormalize.pkl")
        policy_env = NormalizedObservations(env, statistics_path) if statistics_path.is_file() else env
        statistics = policy_env.vec_normalize if isinstance(policy_env, NormalizedObservations) else None
        print(f"{path} ({type(model).__name__})")
        fits = {name: open_loop_fit(model, statistics, steps) for name, steps in transitions.items()}
        print("  open loop, the policy's mean action on demo states: " + " | ".join(next(iter(fits.values()))))
        for name, fit in fits.items():
            print(f"    {name} ({len(transitions[name])} steps): " + " ".join(f"{value:.3f}" for value in fit.values()))
        if args.scenes > 0:
            episodes = [closed_loop_episode(model, policy_env, args.scene_start + i, args.pose_xy, args.pose_z)
                        for i in range(args.scenes)]  # fmt: skip
            share = {field.name: np.mean([getattr(e, field.name) for e in episodes])
                     for field in dataclasses.fields(Approach) if field.name != "closest_xy"}  # fmt: skip
            closest = float(np.median([e.closest_xy for e in episodes]))
            print(f"  closed loop, {args.scenes} true starts from scene {args.scene_start:,} (grasp pose: "
                  f"|xy| <= {args.pose_xy} m, |z| <= {args.pose_z} m):")  # fmt: skip
            print("    " + ", ".join(f"{name.replace('_', ' ')} {value:.2f}" for name, value in share.items())
                  + f"; closest |xy| to the nearest object, median {closest:.4f} m")  # fmt: skip
    env.close()


if __name__ == "__main__":
    main()
