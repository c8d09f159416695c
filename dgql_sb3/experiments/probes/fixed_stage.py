"""QT-Opt at one fixed BinGrasp curriculum stage, with raw and with normalized observations.

``python -m dgql_sb3.experiments.probes.fixed_stage --stage 13 --seeds 0 1 2`` trains QT-Opt (the
``DGQL/BinGraspStateReplay-v0`` entry of ``hyperparams/qtopt.yml``, its callback left out) on
resets fixed at ``--stage`` for ``--steps`` policy steps, once with the entry's ``normalize``
setting switched off (raw state features) and once on (``VecNormalize`` of the observations), and
every ``--eval-every`` steps measures greedy success at that stage on ``--episodes`` fixed starts
(seeds 5000+, start reuse off). Each finished (variant, seed) is written at once to ``--out``
(JSON, atomically) and skipped when the command is run again; the table is printed at the end.
``--set KEY=VALUE`` overrides a key of the entry as in ``bingrasp_run`` (``env_kwargs.num_stages=25``,
``policy_kwargs="dict(net_arch=[64, 64], cem_samples=256)"``); a run is identified by its stage,
inputs, seed, steps and overrides.

It isolates the question "can QT-Opt learn what one stage asks?" from the curriculum: at stage 13
of 15 the open-loop "lift once, then terminate" succeeds on 97% of starts
(``benchmarks/probe_bingrasp_stages.py``), so a learner that stays far below that has a problem
of its own, not of exploration depth.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

import dgql_envs  # noqa: F401
from dgql_sb3 import QTOpt
from dgql_sb3.experiments.bingrasp_run import true_start_success, write_json_atomically
from dgql_sb3.experiments.hyperparams import apply_overrides, model_kwargs, normalize_kwargs, read_hyperparams

ENV_ID = "DGQL/BinGraspStateReplay-v0"
VARIANTS = ("raw", "normalized")
EVAL_SEED_START = 5000


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", type=int, default=13, help="the curriculum stage every reset goes to")
    parser.add_argument("--steps", type=int, default=8000, help="policy steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of the runs")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS), help="which inputs")
    parser.add_argument("--eval-every", type=int, default=1000, help="policy steps between evaluations")
    parser.add_argument("--episodes", type=int, default=20, help="fixed starts per evaluation")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a key of the qtopt.yml entry (env_kwargs.KEY=VALUE for an env kwarg); repeatable",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("docs/bingrasp_run/fixed_stage.json"), help="results file")
    return parser.parse_args(argv)


class StageEvaluation(BaseCallback):
    """Greedy success at the stage every ``every`` steps, on the same starts every time."""

    def __init__(self, eval_env: gym.Env, every: int, episodes: int) -> None:
        super().__init__()
        self.eval_env, self.every, self.episodes = eval_env, every, episodes
        self.curve: list[list[float]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            seeds = [EVAL_SEED_START + i for i in range(self.episodes)]
            success, _ = true_start_success(self.model, self.eval_env, seeds)  # type: ignore[arg-type]
            self.curve.append([self.num_timesteps, success])
        return True


def run(stage: int, variant: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    th.set_num_threads(1)
    entry = apply_overrides(read_hyperparams("qtopt", ENV_ID), args.set)
    env_kwargs = {**entry.get("env_kwargs", {}), "curriculum_stage": stage}
    env = make_vec_env(ENV_ID, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    normalize = normalize_kwargs(entry)
    if variant == "normalized":
        if normalize is None:
            raise ValueError(f"{ENV_ID}'s qtopt.yml entry has no normalize setting to switch on")
        env = VecNormalize(env, **normalize)
    eval_env = gym.make(ENV_ID, **{**env_kwargs, "start_pool_size": 0})
    model = QTOpt(entry["policy"], env, seed=seed, device="cpu", **model_kwargs(entry, n_actions=6))
    evaluation = StageEvaluation(eval_env, args.eval_every, args.episodes)
    start = time.perf_counter()
    model.learn(args.steps, callback=evaluation)
    env.close()
    eval_env.close()
    cem = [model.policy.cem_samples, model.policy.cem_elites, model.policy.cem_iterations]
    return {"stage": stage, "variant": variant, "seed": seed, "steps": args.steps, "overrides": args.set,
            "num_stages": eval_env.get_wrapper_attr("num_stages"), "cem": cem, "gamma": model.gamma,
            "curve": evaluation.curve, "wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    runs: list[dict[str, Any]] = json.loads(args.out.read_text())["runs"] if args.out.is_file() else []
    for seed in args.seeds:
        for variant in args.variants:
            key = (args.stage, variant, seed, args.steps, args.set)
            if any((r["stage"], r["variant"], r["seed"], r["steps"], r.get("overrides", [])) == key for r in runs):
                continue
            runs.append(run(args.stage, variant, seed, args))
            write_json_atomically(args.out, {"env_id": ENV_ID, "eval_seed_start": EVAL_SEED_START, "runs": runs})
    print(f"| stage | inputs | overrides | seed | greedy success at the stage every {args.eval_every} policy steps |")
    print("|---|---|---|---|---|")
    for r in sorted(runs, key=lambda r: (r["stage"], r["variant"], r.get("overrides", []), r["seed"])):
        curve = " ".join(f"{success:.2f}" for _, success in r["curve"])
        overrides = ", ".join(r.get("overrides", [])) or "-"
        print(f"| {r['stage']} | {r['variant']} | {overrides} | {r['seed']} | {curve} |")
    return runs


if __name__ == "__main__":
    main()
