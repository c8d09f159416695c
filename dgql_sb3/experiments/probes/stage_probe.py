"""What a trained BinGrasp model believes at a curriculum stage: Q of a few fixed actions, greedy success.

``python -m dgql_sb3.experiments.probes.stage_probe MODEL.zip --stage 13`` resets
``DGQL/BinGraspStateReplay-v0`` (the env settings of the model's run, ``MODEL.json`` of
``bingrasp_run``, when it is there, else of ``hyperparams/qtopt.yml``; no start reuse) at the
stage on ``--episodes`` seeds and prints, averaged over those starts:

* Q (the first head) of: terminate now; one lift step with the gripper closed; the greedy (CEM) action;
* which way the greedy action's gripper and terminate commands point;
* the outcome (success) of "terminate now", of "lift once, then terminate" and of the greedy policy;
* Q of "terminate" in the state one lift step later (what the lift's TD target bootstraps from).

The model is any the grasping suite saves: QT-Opt (DGQL, QT-Opt, the guide's learner), CQL-QT-Opt,
SAC, AWAC (Q of their first critic) or BC (no critic: its Q rows print ``n/a``); ``--algo auto``
reads which from the job name (``<method>__<condition>__seed<k>.zip``), else QT-Opt.

It tells apart "the critic ranks the actions wrongly" from "the critic is right but CEM does not
find its argmax" and from "the critic has not seen the transitions". ``--trace N`` also prints N
greedy episodes step by step: gripper command (C closed / o open, T terminate), dz, finger opening
and the highest object's height (the success line is 0.91 m). ``--cem 256,16,3 ...`` measures the
greedy success again on the same starts with other CEM settings (samples, elites, iterations): if
it rises with a more thorough argmax, the critic knows better than the policy acts on it.
``--held-out N`` also measures, for the model's CEM and each ``--cem`` setting, the greedy success
from the true start (the plain id, no replay) on the N held-out scenes of ``bingrasp_run``
(seeds 1,000,000, ...): next to the stage's starts (demo scenes), how far the policy generalizes.
``--by-object`` splits Q(greedy) and the greedy success by the object nearest under the gripper at
the start (at a descent stage: the one the demo is about to grasp), and with ``--held-out`` the
true-start success too. ``--scene-start S`` takes the true-start scenes from seed S instead (e.g.
2,000,000: a validation range, so that a diagnosis does not read the scenes a run reports);
``--trace-failures N`` prints N failed true-start episodes step by step. Each true-start line is
followed by how its episodes ended: success, an object lifted (> 1 cm) but not to the line, the
gripper closed without lifting anything, or the gripper never closed.
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path
from typing import cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

import dgql_envs  # noqa: F401
from dgql_envs.bingrasp.task import OBJECT_SPECS
from dgql_envs.wrappers import CURRICULUM_KWARGS
from dgql_sb3 import AWAC, BC, CQLQTOpt, QTOpt
from dgql_sb3.experiments.bingrasp_run import HELD_OUT_SEED_START
from dgql_sb3.experiments.hyperparams import read_hyperparams
from dgql_sb3.qtopt.policies import QTOptPolicy

TERMINATE = np.array([0, 0, 0, 0, 1, 1], dtype=np.float32)
LIFT_CLOSED = np.array([0, 0, 1, 0, 1, -1], dtype=np.float32)


class NormalizedObservations(gym.ObservationWrapper):
    """The observations a model trained behind ``VecNormalize`` saw: its statistics (or their saved file), frozen."""

    def __init__(self, env: gym.Env, statistics: Path | VecNormalize) -> None:
        super().__init__(env)
        loaded: object = statistics
        if not isinstance(statistics, VecNormalize):
            with open(statistics, "rb") as handle:
                loaded = pickle.load(handle)  # noqa: S301 (a file the run script wrote)
        if not isinstance(loaded, VecNormalize):
            raise TypeError(f"{statistics} holds a {type(loaded).__name__}, not VecNormalize statistics")
        self.vec_normalize = loaded

    def observation(self, observation: np.ndarray) -> np.ndarray:
        normalized = self.vec_normalize.normalize_obs(observation)
        assert isinstance(normalized, np.ndarray)  # a Box observation stays an array
        return normalized


#: ``--algo`` choices: the class that loads the model. The suite's methods map onto them by name.
ALGOS: dict[str, type[BaseAlgorithm]] = {"qtopt": QTOpt, "cql": CQLQTOpt, "sac": SAC, "awac": AWAC, "bc": BC}
_METHOD_ALGOS = {"dgql": "qtopt", "guide": "qtopt", **{name: name for name in ALGOS}}


def algo_of(model_path: Path) -> str:
    """The ``--algo`` of a suite model from its job name (``<method>__...``); QT-Opt for other names."""
    return _METHOD_ALGOS.get(model_path.stem.split("__")[0], "qtopt")


def q_first_head(model: BaseAlgorithm, obs: np.ndarray, action: np.ndarray) -> float:
    """Q_1(s, a) of the model's first critic (NaN for BC: it has none); the Box is [-1, 1] already."""
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    action_tensor = th.as_tensor(action[None], dtype=th.float32)
    with th.no_grad():
        if isinstance(model, QTOpt):
            return float(model.q_net(obs_tensor, action_tensor)[0, 0])
        if isinstance(model, SAC):
            return float(model.critic(obs_tensor, action_tensor)[0][0, 0])  # a tuple of (B, 1) heads
        if isinstance(model, AWAC):
            return float(model.critic(obs_tensor, action_tensor)[0, 0])  # (n_critics, B)
    return float("nan")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="a saved model (.zip)")
    parser.add_argument(
        "--algo", choices=["auto", *ALGOS], default="auto",
        help="the model's algorithm (auto: from the suite's job name, <method>__..., else qtopt)",
    )  # fmt: skip
    parser.add_argument("--stage", type=int, required=True, help="the curriculum stage to probe")
    parser.add_argument("--episodes", type=int, default=30, help="starts to average over (seeds 1000, 1001, ...)")
    parser.add_argument("--env-id", default="DGQL/BinGraspStateReplay-v0", help="the id the model was trained on")
    parser.add_argument("--num-stages", type=int, default=None, help="K the model trained with (default: the YAML's)")
    parser.add_argument("--trace", type=int, default=0, help="also print this many greedy episodes step by step")
    parser.add_argument(
        "--vecnormalize", type=Path, default=None,
        help="VecNormalize statistics the model trained with (default: MODEL.vecnormalize.pkl when it exists)",
    )  # fmt: skip
    parser.add_argument(
        "--cem", nargs="+", type=_cem_setting, default=[], metavar="SAMPLES,ELITES,ITERATIONS",
        help="also measure the greedy success with these CEM settings (the model's own: 64,6,2 by default; "
        "QT-Opt and CQL-QT-Opt models only)",
    )  # fmt: skip
    parser.add_argument(
        "--held-out", type=int, default=0, metavar="N",
        help="also measure greedy success from the true start on N held-out scenes (seeds 1,000,000+)",
    )  # fmt: skip
    parser.add_argument(
        "--scene-start", type=int, default=HELD_OUT_SEED_START, metavar="SEED",
        help="first seed of the --held-out scenes (default 1,000,000: the scenes the runs report)",
    )  # fmt: skip
    parser.add_argument(
        "--trace-failures", type=int, default=0, metavar="N",
        help="with --held-out: print up to N failed true-start episodes (the model's CEM) step by step",
    )  # fmt: skip
    parser.add_argument(
        "--by-object", action="store_true",
        help="also split Q(greedy) and greedy success by the object under the gripper",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.scene_start < 0 or args.held_out < 0 or args.trace_failures < 0:
        parser.error("--scene-start, --held-out and --trace-failures must be >= 0")
    if not args.model.is_file():
        parser.error(f"no model file {args.model}")
    algo = algo_of(args.model) if args.algo == "auto" else args.algo
    if args.cem and not issubclass(ALGOS[algo], QTOpt):
        parser.error(f"--cem needs a QT-Opt model (CEM is its argmax); {args.model.name} is {algo}")
    # The run's env settings when the model has a bingrasp_run record beside it, else the YAML's.
    record = args.model.with_suffix(".json")
    run_kwargs = json.loads(record.read_text()).get("settings", {}).get("env_kwargs") if record.is_file() else None
    yaml_kwargs = read_hyperparams("qtopt", args.env_id).get("env_kwargs", {})
    kwargs = {**(yaml_kwargs if run_kwargs is None else run_kwargs), "start_pool_size": 0}
    if args.num_stages is not None:
        kwargs["num_stages"] = args.num_stages
    env: gym.Env = gym.make(args.env_id, **{**kwargs, "curriculum_stage": args.stage})
    statistics = args.vecnormalize or args.model.with_suffix(".vecnormalize.pkl")
    if args.vecnormalize is not None or statistics.is_file():
        env = NormalizedObservations(env, statistics)
    model = ALGOS[algo].load(args.model, device="cpu")
    rows: dict[str, list[float]] = {name: [] for name in (
        "Q(terminate)", "Q(lift closed)", "Q(greedy)", "greedy closes", "greedy terminates",
        "success: terminate", "success: lift, terminate", "success: greedy", "Q(terminate) after a lift",
    )}  # fmt: skip
    target_objects: list[int] = []
    for i in range(args.episodes):
        obs, _ = env.reset(seed=1000 + i)
        target_objects.append(env.unwrapped.nearest_object())  # type: ignore[attr-defined]
        greedy, _ = model.predict(obs, deterministic=True)
        rows["Q(terminate)"].append(q_first_head(model, obs, TERMINATE))
        rows["Q(lift closed)"].append(q_first_head(model, obs, LIFT_CLOSED))
        rows["Q(greedy)"].append(q_first_head(model, obs, greedy))
        rows["greedy closes"].append(float(greedy[4] > 0))
        rows["greedy terminates"].append(float(greedy[5] > 0))
        rows["success: terminate"].append(float(env.step(TERMINATE)[1]))
        env.reset(seed=1000 + i)
        lifted, *_ = env.step(LIFT_CLOSED)
        rows["Q(terminate) after a lift"].append(q_first_head(model, lifted, TERMINATE))
        rows["success: lift, terminate"].append(float(env.step(TERMINATE)[1]))
        rows["success: greedy"].append(greedy_success(model, env, 1000 + i))
    print(f"{args.model} ({type(model).__name__}) at stage {args.stage} of {kwargs.get('num_stages')}, "
          f"{args.episodes} starts:")  # fmt: skip
    for name, values in rows.items():
        if np.isnan(values).any():
            print(f"  {name:28s}    n/a  (no critic)")
        else:
            print(f"  {name:28s} {np.mean(values):6.3f}  (std {np.std(values):.3f})")
    if args.by_object:
        print("  by the object under the gripper at the start: starts, Q(greedy), success: greedy")
        _print_by_object(target_objects, [rows["Q(greedy)"], rows["success: greedy"]])
    cem_model = isinstance(model, QTOpt)
    policy = cast(QTOptPolicy, model.policy) if cem_model else None
    own = None  # the CEM of the model's greedy actions: its greedy_cem, else the training CEM's
    if policy is not None:
        own = policy.greedy_cem or (policy.cem_samples, policy.cem_elites, policy.cem_iterations)
        model_greedy_cem = policy.greedy_cem
    held_out_env: gym.Env | None = None
    if args.held_out > 0:
        plain_id = args.env_id.replace("Replay-v0", "-v0")
        held_out_env = gym.make(plain_id, **{k: v for k, v in kwargs.items() if k not in CURRICULUM_KWARGS})
        if args.vecnormalize is not None or statistics.is_file():
            held_out_env = NormalizedObservations(held_out_env, statistics)
    for setting in [own, *args.cem]:
        if policy is not None:
            policy.greedy_cem = setting  # greedy actions only
        if setting != own or setting in args.cem:
            successes = [greedy_success(model, env, 1000 + i) for i in range(args.episodes)]
            print(f"  success: greedy, CEM {setting} (model's {own})  {np.mean(successes):6.3f}")
        if held_out_env is not None:
            scenes = [args.scene_start + i for i in range(args.held_out)]
            episodes = [greedy_episode(model, held_out_env, seed) for seed in scenes]
            successes = [reward for reward, _outcome in episodes]
            acting = f"CEM {setting}" if cem_model else "the policy's mean action"
            print(f"  true start, {args.held_out} held-out scenes from seed {args.scene_start:,}, {acting}  "
                  f"{np.mean(successes):6.3f}")  # fmt: skip
            counts = [sum(outcome == kind for _reward, outcome in episodes) for kind in OUTCOMES]
            print("    outcomes: " + ", ".join(f"{kind} {count}" for kind, count in zip(OUTCOMES, counts)))
            if setting == own and args.by_object:
                targets = []
                for seed in scenes:
                    held_out_env.reset(seed=seed)
                    targets.append(held_out_env.unwrapped.nearest_object())  # type: ignore[attr-defined]
                print("  true start by the object under the gripper at the start: scenes, success: greedy")
                _print_by_object(targets, [successes])
            if setting == own:
                failures = [seed for seed, success in zip(scenes, successes) if success < 1][: args.trace_failures]
                for seed in failures:
                    print(f"  failed true start, scene {seed}: {trace_episode(model, held_out_env, seed)}")
    if policy is not None:
        policy.greedy_cem = model_greedy_cem
    for i in range(args.trace):
        print(f"greedy episode from seed {1000 + i}: {trace_episode(model, env, 1000 + i)}")


def _cem_setting(text: str) -> tuple[int, int, int]:
    """argparse type of ``SAMPLES,ELITES,ITERATIONS``."""
    try:
        samples, elites, iterations = (int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SAMPLES,ELITES,ITERATIONS (three integers), got {text!r}") from None
    if not 1 <= elites <= samples or iterations < 1:
        raise argparse.ArgumentTypeError(f"need 1 <= ELITES <= SAMPLES and ITERATIONS >= 1, got {text!r}")
    return samples, elites, iterations


def _print_by_object(targets: list[int], columns: list[list[float]]) -> None:
    """One row per object (index into ``OBJECT_SPECS``) in ``targets``: its count and each column's mean."""
    for index, spec in enumerate(OBJECT_SPECS):
        chosen = np.array(targets) == index
        if chosen.any():
            means = "".join(f"  {np.mean(np.array(column)[chosen]):6.3f}" for column in columns)
            print(f"    {spec.name:12s} {int(chosen.sum()):4d}{means}")


#: How a greedy episode ends (:func:`greedy_episode`), in the order they are printed.
OUTCOMES = ("success", "lifts, fails", "closes, no lift", "never closes")


def greedy_episode(model: BaseAlgorithm, env: gym.Env, seed: int) -> tuple[float, str]:
    """The reward (1 on success) of one greedy episode from ``env.reset(seed=seed)`` and its outcome.

    The outcome (one of :data:`OUTCOMES`) tells failures apart: an object lifted by > 1 cm but not
    to the success line, the gripper closed but nothing lifted, or the gripper never closed.
    """
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    start_height = float(base.task.object_positions()[:, 2].max())  # type: ignore[attr-defined]
    done, reward, closed, lifted = False, 0.0, False, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, step_reward, terminated, truncated, _ = env.step(action)
        reward, done = float(step_reward), terminated or truncated
        closed = closed or bool(action[4] > 0)
        lifted = lifted or float(base.task.object_positions()[:, 2].max()) > start_height + 0.01  # type: ignore[attr-defined]
    outcome = OUTCOMES[0] if reward > 0 else OUTCOMES[1] if lifted else OUTCOMES[2] if closed else OUTCOMES[3]
    return reward, outcome


def greedy_success(model: BaseAlgorithm, env: gym.Env, seed: int) -> float:
    """The reward (1 on success) of one greedy episode from ``env.reset(seed=seed)``."""
    return greedy_episode(model, env, seed)[0]


def trace_episode(model: BaseAlgorithm, env: gym.Env, seed: int, max_steps: int = 20) -> str:
    """One greedy episode, a token per step: grip/terminate commands, dz, finger opening, top object height."""
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    tokens, reward = [], 0.0
    for _ in range(max_steps):
        action, _ = model.predict(obs, deterministic=True)
        obs, step_reward, terminated, truncated, _ = env.step(action)
        reward = float(step_reward)
        height = float(base.task.object_positions()[:, 2].max())  # type: ignore[attr-defined]
        command = ("C" if action[4] > 0 else "o") + ("T" if action[5] > 0 else "")
        tokens.append(f"{command} dz{action[2]:+.1f} f{base.finger_opening:.3f} z{height:.3f}")  # type: ignore[attr-defined]
        if terminated or truncated:
            break
    return f"reward {reward:.0f}: " + " | ".join(tokens)


if __name__ == "__main__":
    main()
