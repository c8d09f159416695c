"""Does start reuse slow DGQL's learning per policy step? With and without it, same everything else.

``python -m dgql_sb3.experiments.start_reuse_ablation`` runs DGQL on ``DGQL/LineGridReplay-v0`` and
``DGQL/MazeGridReplay-v0`` (DQN, 5 seeds) and on ``DGQL/BinGraspStateReplay-v0`` (QT-Opt, 2 seeds,
``--bingrasp-steps`` policy steps), each without start reuse (``start_pool_size=0``, the paper) and
with it (on BinGrasp the ``start_pool_size``/``fresh_replay_share`` of ``hyperparams/qtopt.yml``'s
recommended entry; on the gridworlds a pool of 4, see ``GRIDWORLD_REUSE``). Hyperparameters and
curriculum callbacks come from ``hyperparams/{dqn,qtopt}.yml``.

For every run it records the policy steps and wall time at which each curriculum stage was first
reached. Each run is a job that writes ``<out>/runs/<env>__<mode>__<seed>.json`` when it ends;
rerunning skips finished jobs. The summary (median and [min, max] over seeds) goes to
``<out>/start_reuse.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env

import dgql_envs
from dgql_sb3 import QTOpt
from dgql_sb3.callbacks import CurriculumCallback
from dgql_sb3.experiments.bingrasp_run import build_callbacks, write_json_atomically
from dgql_sb3.experiments.hyperparams import model_kwargs, read_hyperparams

BINGRASP = "DGQL/BinGraspStateReplay-v0"
#: env id -> (algorithm name in hyperparams/, its class, seeds)
RUNS: dict[str, tuple[str, type, int]] = {
    "DGQL/LineGridReplay-v0": ("dqn", DQN, 5),
    "DGQL/MazeGridReplay-v0": ("dqn", DQN, 5),
    BINGRASP: ("qtopt", QTOpt, 2),
}


@dataclass
class Args:
    out: Path = Path("docs/start_reuse")
    bingrasp_steps: int = 4000
    envs: tuple[str, ...] = tuple(RUNS)


#: Start reuse on the gridworlds: their curriculum moves a stage every few episodes (an evaluation
#: after every episode), so a pool as large as BinGrasp's would never fill and never be used.
GRIDWORLD_REUSE = {"start_pool_size": 4, "fresh_replay_share": 0.1}


def reuse_settings(env_id: str) -> dict[str, Any]:
    """The start-reuse settings of a run: the recommended BinGrasp entry's, or GRIDWORLD_REUSE."""
    if env_id != BINGRASP:
        return dict(GRIDWORLD_REUSE)
    kwargs = read_hyperparams("qtopt", BINGRASP)["env_kwargs"]
    return {key: kwargs[key] for key in ("start_pool_size", "fresh_replay_share")}


class StageClock(BaseCallback):
    """Policy steps and wall seconds at which each stage is first reached."""

    def __init__(self, curriculum: CurriculumCallback) -> None:
        super().__init__()
        self.curriculum = curriculum
        self.start = time.perf_counter()
        self.reached: dict[int, tuple[int, float]] = {}

    def _on_step(self) -> bool:
        stage = self.curriculum.stage
        if stage not in self.reached:
            self.reached[stage] = (self.num_timesteps, round(time.perf_counter() - self.start, 2))
        return stage > 0  # the curriculum is done at stage 0


def run_one(env_id: str, reuse: bool, seed: int, args: Args) -> dict[str, Any]:
    algo, cls, _ = RUNS[env_id]
    entry = read_hyperparams(algo, env_id)
    env_kwargs = {**entry.get("env_kwargs", {}), **(reuse_settings(env_id) if reuse else {"start_pool_size": 0})}
    budget = args.bingrasp_steps if env_id == BINGRASP else int(entry["n_timesteps"])
    env = make_vec_env(dgql_envs.EnvMaker(env_id, **env_kwargs), n_envs=1, seed=seed)
    model = cls(entry["policy"], env, seed=seed, device="cpu", **model_kwargs(entry))
    (curriculum,) = [c for c in build_callbacks(entry) if isinstance(c, CurriculumCallback)]
    clock = StageClock(curriculum)
    model.learn(budget, callback=CallbackList([curriculum, clock]))
    result = {
        "env_id": env_id, "reuse": reuse, "seed": seed, "env_kwargs": env_kwargs, "budget": budget,
        "num_stages": curriculum.num_stages, "final_stage": curriculum.stage, "policy_steps": model.num_timesteps,
        "replay_steps": curriculum.replay_steps(), "restored_starts": curriculum.restored_starts(),
        "eval_steps": curriculum.eval_steps, "wall_s": round(time.perf_counter() - clock.start, 1),
        "reached": {str(stage): list(value) for stage, value in sorted(clock.reached.items(), reverse=True)},
    }  # fmt: skip
    env.close()
    return result


def job_path(args: Args, env_id: str, reuse: bool, seed: int) -> Path:
    name = env_id.split("/")[1].replace("-v0", "")
    return args.out / "runs" / f"{name}__{'reuse' if reuse else 'fresh'}__{seed}.json"


def _spread(values: list[float]) -> str:
    if not values:
        return "not reached"
    return f"{np.median(values):,.0f} [{min(values):,.0f}, {max(values):,.0f}]"


def summarise(args: Args) -> str:
    lines = [
        "# Start reuse ablation: DGQL with and without start reuse",
        "",
        f"`python -m dgql_sb3.experiments.start_reuse_ablation`; reuse = {GRIDWORLD_REUSE} on the gridworlds,",
        f"{reuse_settings(BINGRASP)} on BinGrasp (the recommended entry). Policy steps and wall",
        "seconds when the stage was first reached, median [min, max] over seeds; a seed that did not reach a",
        "stage in its budget is left out of that cell and counted in 'reached'.",
        "",
        "| env | stage | mode | reached | policy steps | wall s | replayed steps (run) | restored starts (run) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id in RUNS:  # every env with finished jobs, whichever this invocation ran
        runs: dict[bool, list[Any]] = {reuse: [] for reuse in (False, True)}
        for reuse in (False, True):
            for seed in range(RUNS[env_id][2]):
                path = job_path(args, env_id, reuse, seed)
                if path.is_file():
                    runs[reuse].append(json.loads(path.read_text()))
        if not runs[False] and not runs[True]:
            continue
        num_stages = (runs[False] or runs[True])[0]["num_stages"]
        lowest = min(r["final_stage"] for r in runs[False] + runs[True])  # the furthest any run got
        stages = {num_stages - 1, (3 * num_stages) // 4, num_stages // 2, num_stages // 4, 0, lowest}
        for stage in sorted(stages, reverse=True):
            for reuse in (False, True):
                done = [r["reached"][str(stage)] for r in runs[reuse] if str(stage) in r["reached"]]
                replay = _spread([r["replay_steps"] for r in runs[reuse]])
                restored = _spread([r["restored_starts"] for r in runs[reuse]])
                lines.append(
                    f"| {env_id} | {stage} | {'reuse' if reuse else 'fresh'} | {len(done)}/{len(runs[reuse])} | "
                    f"{_spread([d[0] for d in done])} | {_spread([d[1] for d in done])} | {replay} | {restored} |"
                )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Args.out, help="output folder (runs/ and start_reuse.md)")
    parser.add_argument(
        "--bingrasp-steps", type=int, default=Args.bingrasp_steps, help="policy-step budget of each BinGrasp run"
    )
    parser.add_argument("--envs", nargs="+", default=list(RUNS), choices=list(RUNS), help="which envs to run")
    parsed = parser.parse_args(argv)
    args = Args(out=parsed.out, bingrasp_steps=parsed.bingrasp_steps, envs=tuple(parsed.envs))
    th.set_num_threads(1)
    for env_id in args.envs:
        for seed in range(RUNS[env_id][2]):
            for reuse in (False, True):
                path = job_path(args, env_id, reuse, seed)
                if path.is_file():
                    continue
                result = run_one(env_id, reuse, seed, args)
                write_json_atomically(path, result)
                print(f"{path.name}: stage {result['final_stage']} after {result['policy_steps']} policy steps, "
                      f"{result['wall_s']} s", flush=True)  # fmt: skip
    summary = summarise(args)
    (args.out / "start_reuse.md").write_text(summary)
    print(summary)


if __name__ == "__main__":
    main()
