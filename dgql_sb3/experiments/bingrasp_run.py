"""One DGQL run on BinGrasp with the recommended settings, for as long as a wall-clock budget allows.

``python -m dgql_sb3.experiments.bingrasp_run --minutes 45`` trains QT-Opt on
``DGQL/BinGraspStateReplay-v0`` (the shipped 100-demo set) with the hyperparameters, env settings,
``n_envs`` and curriculum callback of ``hyperparams/qtopt.yml`` (read, not copied), and records:

* after every curriculum evaluation: wall time, policy steps, replayed steps, evaluation steps,
  restored starts, the stage evaluated, its success and the stage after it;
* every ``--true-start-every`` policy steps: success from the true start (``DGQL/BinGraspState-v0``,
  no replay) on a fixed set of held-out scenes (seeds from 1,000,000 on; no shipped demo uses them),
  the steps of which are counted apart (they are a measurement, not part of the method).

Results are written atomically after every record (``<out>.json``), so an interrupted run keeps
what it measured; the plot (``<out>.png``: stage against wall time, true-start success against env
steps) and the model (``<out>.zip``) are written at the end. Env steps = policy + replayed +
curriculum-evaluation steps.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

import dgql_envs
from dgql_sb3 import QTOpt
from dgql_sb3.callbacks import CurriculumCallback
from dgql_sb3.experiments.hyperparams import apply_overrides, model_kwargs, normalize_kwargs, read_hyperparams

#: Scene seeds of the true-start evaluation: far above every shipped demo's reset seed.
HELD_OUT_SEED_START = 1_000_000


@dataclass
class Args:
    env_id: str = "DGQL/BinGraspStateReplay-v0"
    seed: int = 0
    minutes: float = 45.0
    true_start_every: int = 5000
    true_start_episodes: int = 20
    out: Path = Path("docs/bingrasp_run/dgql_seed0")
    set: list[str] = field(default_factory=list)


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    parser.add_argument("--env-id", default=defaults.env_id, help="a ...Replay-v0 id with an entry in qtopt.yml")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the model and the envs")
    parser.add_argument("--minutes", type=float, default=defaults.minutes, help="wall-clock budget of the training")
    parser.add_argument(
        "--true-start-every", type=int, default=defaults.true_start_every,
        help="policy steps between true-start evaluations on the held-out scenes",
    )  # fmt: skip
    parser.add_argument(
        "--true-start-episodes", type=int, default=defaults.true_start_episodes,
        help="held-out scenes per true-start evaluation (the same scenes every time)",
    )  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a key of the qtopt.yml entry (env_kwargs.KEY=VALUE for an env kwarg); repeatable",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=defaults.out, help="output prefix: writes <out>.json and <out>.png")
    return Args(**vars(parser.parse_args(argv)))


def write_json_atomically(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        json.dump(payload, handle, indent=1)
    os.replace(tmp, path)


def true_start_success(model: QTOpt, env: Any, seeds: list[int]) -> tuple[float, int]:
    """Greedy success from the true start on the given scenes, and the env steps it took.

    ``env`` is a plain Gymnasium env; when the model trained behind ``VecNormalize``, its current
    statistics normalize the observations the model sees (they are not updated here).
    """
    get_vec_normalize = getattr(model, "get_vec_normalize_env", None)
    vec_normalize = get_vec_normalize() if get_vec_normalize is not None else None
    successes, steps = [], 0
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            seen = obs if vec_normalize is None else vec_normalize.normalize_obs(obs)
            action, _ = model.predict(seen, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
        successes.append(bool(info["is_success"]))
    return float(np.mean(successes)), steps


class RunRecorder(BaseCallback):
    """Writes the curriculum's records and true-start evaluations as they come; stops at the wall budget."""

    def __init__(self, curriculum: CurriculumCallback, args: Args, settings: dict[str, Any]) -> None:
        super().__init__()
        self.curriculum, self.args, self.settings = curriculum, args, settings
        self.start = time.perf_counter()
        self.records: list[dict[str, Any]] = []
        self.true_start: list[dict[str, Any]] = []
        self.true_start_steps = 0
        self.seeds = [HELD_OUT_SEED_START + i for i in range(args.true_start_episodes)]
        import gymnasium as gym

        self.eval_env = gym.make("DGQL/BinGraspState-v0")
        self._next_true_start = 0

    def _env_steps(self) -> int:
        return self.num_timesteps + self.curriculum.replay_steps() + self.curriculum.eval_steps

    def _on_step(self) -> bool:
        wall = time.perf_counter() - self.start
        changed = False
        while len(self.records) < len(self.curriculum.history):
            record = self.curriculum.history[len(self.records)]
            self.records.append(
                {**asdict(record), "wall_s": round(wall, 1), "restored_starts": self.curriculum.restored_starts()}
            )
            changed = True
        if self.num_timesteps >= self._next_true_start:
            self._next_true_start += self.args.true_start_every
            success, steps = true_start_success(self.model, self.eval_env, self.seeds)  # type: ignore[arg-type]
            self.true_start_steps += steps
            self.true_start.append(
                {"wall_s": round(wall, 1), "policy_steps": self.num_timesteps, "env_steps": self._env_steps(),
                 "success": success, "stage": self.curriculum.stage}
            )  # fmt: skip
            changed = True
        if changed:
            self.save(wall)
        return wall < 60 * self.args.minutes

    def save(self, wall: float) -> None:
        write_json_atomically(
            self.args.out.with_suffix(".json"),
            {
                "settings": self.settings,
                "wall_s": round(wall, 1),
                "policy_steps": self.num_timesteps,
                "replay_steps": self.curriculum.replay_steps(),
                "eval_steps": self.curriculum.eval_steps,
                "restored_starts": self.curriculum.restored_starts(),
                "true_start_eval_steps": self.true_start_steps,
                "stage": self.curriculum.stage,
                "num_stages": self.curriculum.num_stages,
                "curriculum": self.records,
                "true_start": self.true_start,
            },
        )


def build_callbacks(entry: dict[str, Any]) -> list[BaseCallback]:
    """The ``callback:`` list of a YAML entry (``{dotted.Class: kwargs}`` items), built."""
    callbacks = []
    for item in entry.get("callback", []):
        ((dotted, kwargs),) = item.items()
        module, _, name = dotted.rpartition(".")
        callbacks.append(getattr(importlib.import_module(module), name)(**(kwargs or {})))
    return callbacks


def plot(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = json.loads(path.with_suffix(".json").read_text())
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    curriculum = result["curriculum"]
    left.step([r["wall_s"] / 60 for r in curriculum], [r["stage"] for r in curriculum], where="post")
    left.set(xlabel="wall time (min)", ylabel="curriculum stage", title=f"stage (K = {result['num_stages']})")
    left.set_ylim(-0.5, result["num_stages"] - 0.5)
    true_start = result["true_start"]
    right.plot([r["env_steps"] for r in true_start], [r["success"] for r in true_start], marker="o")
    right.set(
        xlabel="env steps (policy + replay + curriculum eval)", ylabel="success", title="true start, held-out scenes"
    )
    right.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=110)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(1)
    entry = apply_overrides(read_hyperparams("qtopt", args.env_id), args.set)
    env_kwargs = dict(entry.get("env_kwargs", {}))
    n_envs = int(entry.get("n_envs", 1))
    demo_seeds = {d.reset_seed for name in ("bingrasp_100.npz", "bingrasp_1000.npz")
                  for d in dgql_envs.load_demos(dgql_envs.shipped_demos(name))}  # fmt: skip
    assert HELD_OUT_SEED_START > max(demo_seeds), "held-out scenes must differ from every demo scene"
    env = make_vec_env(
        dgql_envs.EnvMaker(args.env_id, **env_kwargs), n_envs=n_envs, seed=args.seed,
        vec_env_cls=SubprocVecEnv if n_envs > 1 else None,
    )  # fmt: skip
    normalize = normalize_kwargs(entry)
    vec_normalize = None if normalize is None else VecNormalize(env, **normalize)
    env = vec_normalize or env
    kwargs = model_kwargs(entry, n_actions=int(np.prod(env.action_space.shape or ())))
    model = QTOpt(entry["policy"], env, seed=args.seed, device="cpu", **kwargs)
    callbacks = build_callbacks(entry)
    curricula = [c for c in callbacks if isinstance(c, CurriculumCallback)]
    if len(curricula) != 1:
        raise ValueError(f"{args.env_id}'s entry in qtopt.yml must name one CurriculumCallback")
    held_out = [HELD_OUT_SEED_START, HELD_OUT_SEED_START + args.true_start_episodes - 1]
    settings = {"env_id": args.env_id, "seed": args.seed, "n_envs": n_envs, "env_kwargs": env_kwargs,
                "model": {k: str(v) for k, v in kwargs.items()}, "minutes": args.minutes,
                "held_out_seeds": held_out, "overrides": args.set, "normalize": normalize}  # fmt: skip
    recorder = RunRecorder(curricula[0], args, settings)
    model.learn(int(entry["n_timesteps"]), callback=CallbackList([*callbacks, recorder]))
    recorder.save(time.perf_counter() - recorder.start)
    model.save(args.out.with_suffix(".zip"))  # for looking at its Q-values afterwards
    if vec_normalize is not None:  # the statistics the model's inputs need (stage_probe reads them)
        vec_normalize.save(str(args.out.with_suffix(".vecnormalize.pkl")))
    env.close()
    plot(args.out)
    print(f"stage {curricula[0].stage} of {curricula[0].num_stages - 1}..0 after {model.num_timesteps} policy steps; "
          f"wrote {args.out.with_suffix('.json')} and .png")  # fmt: skip


if __name__ == "__main__":
    main()
