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
what it measured. Every ``--checkpoint-minutes`` and at the end the run also writes a checkpoint:
the model (``<out>.zip``), its ``VecNormalize`` statistics (``<out>.vecnormalize.pkl``) and its
replay buffer (``<out>.buffer.pkl``, large: git-ignored), each atomically, and the counts they
stand for (``"checkpoint"`` in the JSON). ``--resume`` continues a run from its checkpoint until
``--minutes`` of training in all sittings (same settings, or it refuses); without the buffer file
(a fresh clone) it goes on with an empty buffer and says so in the JSON (``"resumes"``). The plot
(``<out>.png``: stage against wall time, true-start success against env steps) is drawn at the
end. Env steps = policy + replayed + curriculum-evaluation steps.

``--algo sac`` trains SB3's SAC on the same curriculum instead (``hyperparams/sac_dgql.yml``, the
suite's "does DGQL need QT-Opt?" row), with the same records and checkpoints.

``python -m dgql_sb3.experiments.bingrasp_run table RUN.json ...`` prints a markdown table of runs
(what each overrode, the policy steps at which each stage was passed, where it ended).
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
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

import dgql_envs
from dgql_envs.wrappers import CURRICULUM_KWARGS
from dgql_sb3 import QTOpt
from dgql_sb3.callbacks import CurriculumCallback
from dgql_sb3.evaluation import true_start_success
from dgql_sb3.experiments.hyperparams import apply_overrides, model_kwargs, normalize_kwargs, read_hyperparams

#: Scene seeds of the true-start evaluation: far above every shipped demo's reset seed.
HELD_OUT_SEED_START = 1_000_000


@dataclass
class Args:
    algo: str = "qtopt"
    env_id: str = "DGQL/BinGraspStateReplay-v0"
    seed: int = 0
    minutes: float = 45.0
    true_start_every: int = 5000
    true_start_episodes: int = 20
    out: Path = Path("docs/bingrasp_run/dgql_seed0")
    set: list[str] = field(default_factory=list)
    checkpoint_minutes: float = 5.0
    resume: bool = False


#: The learners a run can put on the curriculum: (hyperparameter file, class).
ALGOS: dict[str, tuple[str, Any]] = {"qtopt": ("qtopt", QTOpt), "sac": ("sac_dgql", SAC)}


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    parser.add_argument(
        "--algo", choices=sorted(ALGOS), default=defaults.algo,
        help="the learner on the curriculum: qtopt (DGQL, qtopt.yml) or sac (SB3's SAC, sac_dgql.yml)",
    )  # fmt: skip
    parser.add_argument("--env-id", default=defaults.env_id, help="a ...Replay-v0 id with an entry in the algo's YAML")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the model and the envs")
    parser.add_argument(
        "--minutes", type=float, default=defaults.minutes,
        help="wall-clock budget of the training (all sittings together when resumed)",
    )  # fmt: skip
    parser.add_argument(
        "--checkpoint-minutes", type=float, default=defaults.checkpoint_minutes,
        help="wall minutes between checkpoints (model, statistics, replay buffer)",
    )  # fmt: skip
    parser.add_argument("--resume", action="store_true", help="continue the run at --out from its checkpoint")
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
        help="override a key of the YAML entry (env_kwargs.KEY=VALUE for an env kwarg); repeatable",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=defaults.out, help="output prefix: writes <out>.json and <out>.png")
    return Args(**vars(parser.parse_args(argv)))


def write_json_atomically(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(payload, handle, indent=1)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; result files are meant to be read by others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def replace_atomically(path: Path, write: Any) -> None:
    """``write(tmp)`` then rename over ``path``: a reader never sees half a file."""
    tmp = path.with_name(f".{path.stem}.tmp{''.join(path.suffixes[-1:])}")
    write(tmp)
    os.replace(tmp, path)


#: Settings that may differ between the sittings of one run.
RESUMABLE_SETTINGS = ("minutes",)


class RunRecorder(BaseCallback):
    """Writes the curriculum's records and true-start evaluations as they come, checkpoints, stops at the budget.

    ``previous``: the JSON of the run being resumed (its records up to the checkpoint are kept and
    its counts carried on), or ``None``.
    """

    def __init__(
        self, curriculum: CurriculumCallback, args: Args, settings: dict[str, Any],
        previous: dict[str, Any] | None = None,
    ) -> None:  # fmt: skip
        super().__init__()
        self.curriculum, self.args, self.settings = curriculum, args, settings
        self.start = time.perf_counter()
        checkpoint = (previous or {}).get("checkpoint", {})
        self.offset = {key: int(checkpoint.get(key, 0)) for key in ("replay_steps", "eval_steps", "restored_starts")}
        self.wall_offset = float(checkpoint.get("wall_s", 0.0))
        kept = previous or {}
        self.records: list[dict[str, Any]] = list(kept.get("curriculum", []))[: checkpoint.get("records", 0)]
        self.true_start: list[dict[str, Any]] = list(kept.get("true_start", []))[: checkpoint.get("true_start", 0)]
        self.true_start_steps = int(checkpoint.get("true_start_eval_steps", 0))
        self.resumes: list[dict[str, Any]] = list((previous or {}).get("resumes", []))
        self.seeds = [HELD_OUT_SEED_START + i for i in range(args.true_start_episodes)]
        import gymnasium as gym

        # The true start: the plain id of the run's env, with the run's env kwargs less the curriculum's.
        base_kwargs = {k: v for k, v in settings["env_kwargs"].items() if k not in CURRICULUM_KWARGS}
        self.eval_env = gym.make(args.env_id.replace("Replay-v0", "-v0"), **base_kwargs)
        self._next_true_start = self.true_start[-1]["policy_steps"] + args.true_start_every if self.true_start else 0
        self._history_seen = 0
        self._checkpoint_block: dict[str, Any] | None = checkpoint or None
        self._last_checkpoint = self.wall_offset

    def wall(self) -> float:
        return self.wall_offset + time.perf_counter() - self.start

    def replay_steps(self) -> int:
        return self.offset["replay_steps"] + self.curriculum.replay_steps()

    def eval_steps(self) -> int:
        return self.offset["eval_steps"] + self.curriculum.eval_steps

    def restored_starts(self) -> int:
        return self.offset["restored_starts"] + self.curriculum.restored_starts()

    def _env_steps(self) -> int:
        return self.num_timesteps + self.replay_steps() + self.eval_steps()

    def _on_step(self) -> bool:
        wall = self.wall()
        changed = False
        while self._history_seen < len(self.curriculum.history):
            record = asdict(self.curriculum.history[self._history_seen])
            self._history_seen += 1
            record["replay_steps"] += self.offset["replay_steps"]
            record["eval_steps"] += self.offset["eval_steps"]
            self.records.append({**record, "wall_s": round(wall, 1), "restored_starts": self.restored_starts()})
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
        if wall - self._last_checkpoint >= 60 * self.args.checkpoint_minutes:
            self.checkpoint()
        elif changed:
            self.save()
        return wall < 60 * self.args.minutes

    def summary(self) -> dict[str, Any]:
        return {
            "settings": self.settings,
            "wall_s": round(self.wall(), 1),
            "policy_steps": self.num_timesteps,
            "replay_steps": self.replay_steps(),
            "eval_steps": self.eval_steps(),
            "restored_starts": self.restored_starts(),
            "true_start_eval_steps": self.true_start_steps,
            "stage": self.curriculum.stage,
            "num_stages": self.curriculum.num_stages,
            "curriculum": self.records,
            "true_start": self.true_start,
            "resumes": self.resumes,
        }

    def save(self, checkpoint: dict[str, Any] | None = None) -> None:
        path = self.args.out.with_suffix(".json")
        if checkpoint is None:  # keep the last checkpoint's block
            checkpoint = self._checkpoint_block
        self._checkpoint_block = checkpoint
        write_json_atomically(path, {**self.summary(), **({"checkpoint": checkpoint} if checkpoint else {})})

    def checkpoint(self) -> None:
        """Model, statistics and buffer (each written atomically), then the JSON that names their counts."""
        out, model = self.args.out, self.model
        replace_atomically(out.with_suffix(".zip"), model.save)
        vec_normalize = model.get_vec_normalize_env()
        if vec_normalize is not None:
            replace_atomically(out.with_suffix(".vecnormalize.pkl"), lambda tmp: vec_normalize.save(str(tmp)))
        replace_atomically(out.with_suffix(".buffer.pkl"), model.save_replay_buffer)  # type: ignore[attr-defined]
        wall = self.wall()
        self._last_checkpoint = wall
        self.save({
            "policy_steps": self.num_timesteps, "replay_steps": self.replay_steps(), "eval_steps": self.eval_steps(),
            "restored_starts": self.restored_starts(), "true_start_eval_steps": self.true_start_steps,
            "wall_s": round(wall, 1), "records": len(self.records), "true_start": len(self.true_start),
        })  # fmt: skip


def resume_record(json_path: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """The JSON of the run to resume; raises unless it has a checkpoint and the same settings."""
    if not json_path.is_file():
        raise FileNotFoundError(f"--resume: there is no run at {json_path}")
    previous: dict[str, Any] = json.loads(json_path.read_text())
    previous["settings"].setdefault("algo", "qtopt")  # runs recorded before --algo existed
    if "checkpoint" not in previous:
        raise ValueError(f"--resume: {json_path} has no checkpoint yet (it ended before its first)")
    differ = sorted(key for key in {*settings, *previous["settings"]} - set(RESUMABLE_SETTINGS)
                    if settings.get(key) != previous["settings"].get(key))  # fmt: skip
    if differ:
        raise ValueError(
            f"--resume: {json_path} was run with other settings ({', '.join(differ)}): "
            + "; ".join(f"{key}: {previous['settings'].get(key)!r} then, {settings.get(key)!r} now" for key in differ)
        )
    return previous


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


def stage_table(paths: list[Path]) -> str:
    """A markdown table of runs: what each changed, the policy steps at which each stage was passed, how far it got."""
    lines = ["| run | K | observations | overrides of qtopt.yml at the time | stages passed at policy steps "
             "(stage: steps) | at the end | policy / replayed / eval steps | true-start success (last) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for path in paths:
        run = json.loads(Path(path).read_text())
        passed = [f"{r['evaluated_stage']}: {r['timesteps']:,}" for r in run["curriculum"]
                  if r["stage"] < r["evaluated_stage"]]  # fmt: skip
        overrides = ", ".join(o for o in run["settings"].get("overrides", []) if not o.startswith("normalize")) or "-"
        inputs = "normalized" if run["settings"].get("normalize") else "raw"
        last = run["true_start"][-1]["success"] if run["true_start"] else float("nan")
        lines.append(
            f"| {Path(path).stem} | {run['num_stages']} | {inputs} | {overrides} | {'; '.join(passed) or '-'} | stage "
            f"{run['stage']} after {run['policy_steps']:,} steps, {run['wall_s'] / 60:.0f} min | "
            f"{run['policy_steps']:,} / {run['replay_steps']:,} / {run['eval_steps']:,} | {last:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    if argv is None:
        import sys

        argv = sys.argv[1:]
    if argv[:1] == ["table"]:  # python -m dgql_sb3.experiments.bingrasp_run table RUN.json ...
        print(stage_table([Path(a) for a in argv[1:]]))
        return
    args = parse_args(argv)
    th.set_num_threads(1)
    algo_file, algo_cls = ALGOS[args.algo]
    entry = apply_overrides(read_hyperparams(algo_file, args.env_id), args.set)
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
    kwargs = model_kwargs(entry, n_actions=int(np.prod(env.action_space.shape or ())))
    callbacks = build_callbacks(entry)
    curricula = [c for c in callbacks if isinstance(c, CurriculumCallback)]
    if len(curricula) != 1:
        raise ValueError(f"{args.env_id}'s entry in {algo_file}.yml must name one CurriculumCallback")
    held_out = [HELD_OUT_SEED_START, HELD_OUT_SEED_START + args.true_start_episodes - 1]
    settings = {"algo": args.algo, "env_id": args.env_id, "seed": args.seed, "n_envs": n_envs, "env_kwargs": env_kwargs,
                "model": {k: str(v) for k, v in kwargs.items()}, "minutes": args.minutes,
                "held_out_seeds": held_out, "overrides": args.set, "normalize": normalize}  # fmt: skip
    json_path, previous = args.out.with_suffix(".json"), None
    if args.resume:
        previous = resume_record(json_path, settings)
        if normalize is not None:
            env = VecNormalize.load(str(args.out.with_suffix(".vecnormalize.pkl")), env)
        model = algo_cls.load(args.out.with_suffix(".zip"), env=env, device="cpu")
        if model.num_timesteps != previous["checkpoint"]["policy_steps"]:
            raise ValueError(
                f"{args.out.with_suffix('.zip')} holds {model.num_timesteps} policy steps but the checkpoint in "
                f"{json_path} names {previous['checkpoint']['policy_steps']}: the files are of different checkpoints"
            )
        buffer = args.out.with_suffix(".buffer.pkl")
        if buffer.is_file():
            model.load_replay_buffer(buffer)
        else:  # e.g. a fresh clone: the buffer is not committed; collect anew before learning again
            model.learning_starts = model.num_timesteps + int(entry.get("learning_starts", 100))
        previous["resumes"] = [*previous.get("resumes", []), {"policy_steps": model.num_timesteps,
                               "wall_s": previous["checkpoint"]["wall_s"], "buffer": buffer.is_file()}]  # fmt: skip
    else:
        if json_path.is_file() and "checkpoint" in json.loads(json_path.read_text()):
            raise FileExistsError(f"{json_path} is a run with a checkpoint: --resume it, or pick another --out")
        if normalize is not None:
            env = VecNormalize(env, **normalize)
        model = algo_cls(entry["policy"], env, seed=args.seed, device="cpu", **kwargs)
    recorder = RunRecorder(curricula[0], args, settings, previous)
    remaining = int(entry["n_timesteps"]) - model.num_timesteps
    if remaining <= 0 or recorder.wall() >= 60 * args.minutes:
        env.close()
        print(f"{json_path}: the run has used its budget already ({model.num_timesteps} policy steps, "
              f"{recorder.wall() / 60:.1f} of {args.minutes} minutes); nothing to do")  # fmt: skip
        return
    model.learn(remaining, callback=CallbackList([*callbacks, recorder]), reset_num_timesteps=not args.resume)
    recorder.checkpoint()  # the model (for stage_probe and --resume), its statistics and its buffer
    env.close()
    plot(args.out)
    print(f"stage {curricula[0].stage} of {curricula[0].num_stages - 1}..0 after {model.num_timesteps} policy steps; "
          f"wrote {args.out.with_suffix('.json')} and .png")  # fmt: skip


if __name__ == "__main__":
    main()
