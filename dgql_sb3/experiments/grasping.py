"""The grasping comparison (paper Figures 2a-d and 5): one resumable command of jobs.

``python -m dgql_sb3.experiments.grasping --preset cpu`` trains every (method, condition, seed) of
the comparison on BinGrasp as one job, each writing ``<out>/jobs/<method>__<condition>__seed<k>.json``
when it ends. Rerunning the command skips finished jobs, so the suite can be completed over
several sittings and a crash loses one job only. A running job also writes a checkpoint every
50,000 env steps (``--checkpoint-every``; :mod:`dgql_sb3.experiments.job_checkpoint`): a job cut off
resumes from its newest one when the command is run again. ``grasping.json``, ``grasping.md`` and
``grasping.png`` are rebuilt from the job files at the end of every run (a partial suite gives a
partial table); ``--report-only`` rebuilds them without running anything.

Methods (hyperparameters read from ``hyperparams/<algo>.yml``, not copied):

* ``dgql``: QT-Opt on the noisy-replay curriculum (``qtopt.yml``, ``...Replay-v0`` entry: K, noise,
  start reuse and the ``CurriculumCallback``).
* ``qtopt``: QT-Opt without demos (``qtopt.yml``, plain id).
* ``bc``: behaviour cloning, offline only (``bc.yml``: ``n_timesteps * gradient_steps`` updates).
* ``cql``: CQL-QT-Opt on demos plus online data (``cql_qtopt.yml``).
* ``awac``: AWAC, offline pre-training then online fine-tuning (``awac.yml``).
* ``guide``: the BC-guide curriculum (JSRL, paper A.2, ``DGQL/Guided-v0``): a BC clone (as ``bc``)
  rolls out the first steps, QT-Opt (``qtopt.yml``, plain id) learns the rest, driven by the
  ``CurriculumCallback`` and K of DGQL's entry.
* ``sac``: SB3's SAC on DGQL's curriculum (``sac_dgql.yml``): does DGQL need QT-Opt?

Conditions: ``demos100`` (Figure 2b; 2a is read from its DGQL jobs), ``demos1000`` (2d),
``scenes100`` (2c: the baselines reset only to the 100 demo scenes, ``curriculum_stage=0`` of the
replay id); Figure 5: the guide at 100 demos (beside DGQL in 2b), then the guide against the
offline-online methods (BC, CQL, AWAC) at 200 and 2,000 demos (``demos200``, ``demos2000``, shipped
sets) and, in the paper preset, 20,000 (``demos20000``: not shipped, recorded by the scripted expert
into ``<out>/jobs/.demos/`` before the first job that needs it).

Budget and accounting: one env-step budget for every method, where env steps = policy steps +
replayed (or guide) steps + curriculum-evaluation steps; each is recorded apart, with the offline
gradient steps. Success is measured from the true start (the plain id, no replay) on a fixed set
of held-out scenes (seeds from 1,000,000 on, checked disjoint from every shipped demo's seed);
those evaluation steps are a measurement, recorded apart and not charged to the budget.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import threading
import time
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from tqdm import tqdm

import dgql_envs
from dgql_envs.wrappers import CURRICULUM_KWARGS
from dgql_sb3 import AWAC, BC, CQLQTOpt, QTOpt
from dgql_sb3.callbacks import CurriculumCallback, CurriculumRecord
from dgql_sb3.experiments.bingrasp_run import (
    HELD_OUT_SEED_START,
    build_callbacks,
    true_start_success,
    write_json_atomically,
)
from dgql_sb3.experiments.hyperparams import HYPERPARAMS_DIR, model_kwargs, normalize_kwargs, read_hyperparams
from dgql_sb3.experiments.job_checkpoint import CHECKPOINT_EVERY, RESUME_SEED_STRIDE, JobCheckpoint

METHODS = ("dgql", "qtopt", "bc", "cql", "awac", "guide", "sac")
CONDITIONS = ("demos100", "demos1000", "scenes100", "demos200", "demos2000", "demos20000")
#: Figure 5's offline-online comparison: the BC guide against the methods that learn from demos directly.
FIGURE5_METHODS = ("guide", "bc", "cql", "awac")
#: Which methods run in which condition, in the issue's order (2b and 2a, 2d, 2c, then Figure 5).
SUITE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("demos100", ("dgql", "qtopt", "bc", "cql", "awac", "sac")),
    ("demos1000", ("dgql", "bc", "cql", "awac")),
    ("scenes100", ("qtopt", "cql", "awac")),
    ("demos100", ("guide",)),
    ("demos200", FIGURE5_METHODS),
    ("demos2000", FIGURE5_METHODS),
    ("demos20000", FIGURE5_METHODS),
)
#: Scripted-expert demo sets from scene seeds 0, 1, 2, ...: each is a prefix of the larger ones.
DEMO_FILES = {"demos100": "bingrasp_100.npz", "demos1000": "bingrasp_1000.npz", "scenes100": "bingrasp_100.npz",
              "demos200": "bingrasp_200.npz", "demos2000": "bingrasp_2000.npz",
              "demos20000": "bingrasp_20000.npz"}  # fmt: skip
#: The keys every run of grasping.json has (the issue's schema); job files add accounting extras.
RUN_KEYS = ("method", "condition", "demos", "seed", "env_steps", "policy_steps", "replay_steps", "eval_steps",
            "final_success", "curve")  # fmt: skip
RESULT_VERSION = 1
#: The report's steadier reading of the end: the mean of a run's last this many true-start evaluations.
LAST_CHECKS = 5


@dataclass(frozen=True)
class Preset:
    """Everything that sizes a suite; stored in every job file, so jobs of another preset are refused."""

    name: str
    plain_id: str
    replay_id: str
    budget: int  # env steps (policy + replay + curriculum evaluation) per job
    true_start_every: int  # env steps between true-start evaluations
    true_start_episodes: int  # held-out scenes per evaluation (the same scenes every time)
    device: str = "cpu"
    demo_limit: int | None = None  # use only the first this many demos of each set (tests)
    net_arch: tuple[int, ...] | None = None  # replaces every entry's net_arch (tests)
    batch_size: int | None = None
    learning_starts: int | None = None
    buffer_size: int | None = None
    offline_steps: int | None = None  # AWAC's offline steps and BC's gradient steps
    curriculum_eval_freq: int | None = None
    curriculum_eval_episodes: int | None = None
    #: The conditions the preset runs (the 20,000-demo set is recorded on demand: the paper preset only).
    conditions: tuple[str, ...] = tuple(c for c in CONDITIONS if c != "demos20000")


PRESETS = {
    # State observations; DGQL needs ~400k env steps here (docs/grasping/README.md: sizing, CPU-hours).
    "cpu": Preset("cpu", "DGQL/BinGraspState-v0", "DGQL/BinGraspStateReplay-v0", budget=400_000,
                  true_start_every=5_000, true_start_episodes=20),
    # Images and CNN heads, the paper's scale, for a GPU or a cluster.
    "paper": Preset("paper", "DGQL/BinGrasp-v0", "DGQL/BinGraspReplay-v0", budget=500_000,
                    true_start_every=20_000, true_start_episodes=50, device="auto", conditions=CONDITIONS),
    # Tiny budgets and nets: the suite end to end in a test.
    "quick": Preset("quick", "DGQL/BinGraspState-v0", "DGQL/BinGraspStateReplay-v0", budget=400,
                    true_start_every=200, true_start_episodes=1, demo_limit=4, net_arch=(8,), batch_size=16,
                    learning_starts=40, buffer_size=2_000, offline_steps=10, curriculum_eval_freq=10,
                    curriculum_eval_episodes=1),
}  # fmt: skip


@dataclass(frozen=True)
class Job:
    method: str
    condition: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.method}__{self.condition}__seed{self.seed}"


@dataclass
class Args:
    preset: str = "cpu"
    quick: bool = False
    seeds: int = 3
    seed_list: tuple[int, ...] | None = None  # None: seeds 0..seeds-1
    methods: tuple[str, ...] = METHODS
    conditions: tuple[str, ...] | None = None  # None: every condition of the preset
    budget: int | None = None
    workers: int = 1
    ray_address: str | None = None
    out: Path | None = None
    progress: bool = True
    report_only: bool = False
    dry_run: bool = False
    save_models: bool = False
    checkpoint_every: int = CHECKPOINT_EVERY


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    parser.add_argument(
        "--preset",
        choices=("cpu", "paper"),
        default=defaults.preset,
        help="cpu: state ids, MLP heads, 400,000 env steps per job (~1 CPU-hour per RL job); "
        "paper: image ids, CNN heads, 500,000 env steps per job",
    )
    parser.add_argument("--quick", action="store_true", help="tiny budgets and nets, for tests (needs --out)")
    add_seed_arguments(parser, defaults.seeds, "every job")
    parser.add_argument(
        "--methods",
        nargs="+",
        choices=METHODS,
        default=list(defaults.methods),
        help="run only these methods (the jobs run in the suite's order, not the order given here: "
        "condition by condition, every method of a condition for seed 0, then for seed 1, ...)",
    )
    parser.add_argument(
        "--conditions",
        nargs="+",
        choices=CONDITIONS,
        default=None,
        help="run only these conditions (default: all of the preset's; demos20000: paper preset only)",
    )
    parser.add_argument(
        "--budget",
        type=int,
        default=None,
        help="env steps per job instead of the preset's (a new budget needs a new --out)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=defaults.workers,
        help="local worker processes (one torch thread each); with --ray-address local: Ray CPUs",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        help="run the jobs as Ray tasks: a cluster address, 'auto', or 'local' (a local Ray "
        "with --workers CPUs); one CPU per job (paper preset: and one GPU, where the cluster has them)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default docs/grasping, docs/grasping/paper for --preset paper)",
    )
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=defaults.progress,
        help="progress bars per job and overall",
    )
    parser.add_argument(
        "--save-models",
        action="store_true",
        help="also save each job's final model (OUT/models/JOB.zip, and JOB.vecnormalize.pkl where the "
        "entry normalizes), e.g. for python -m dgql_sb3.experiments.stage_probe; not part of the results",
    )
    add_checkpoint_argument(parser, defaults.checkpoint_every)
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="rebuild grasping.json/.md/.png from the job files without running jobs",
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="list the jobs still to run, each with the CPU-seconds that finished jobs of its method took; "
        "run nothing, write nothing",
    )
    parsed = vars(parser.parse_args(argv))
    conditions = None if parsed["conditions"] is None else tuple(parsed["conditions"])
    seed_list = checked_seed_list(parser, parsed["seed_list"])
    args = Args(**{**parsed, "methods": tuple(parsed["methods"]), "conditions": conditions, "seed_list": seed_list})
    if args.dry_run and args.report_only:
        parser.error("--dry-run lists jobs to run, --report-only runs none: give one")
    if args.quick and args.out is None:
        parser.error("--quick needs --out (its numbers are not results to keep in docs/)")
    if args.seeds < 1 or args.workers < 1 or (args.budget is not None and args.budget < 1):
        parser.error("--seeds, --workers and --budget must be >= 1")
    return args  # fmt: skip


def _checkpoint_interval(text: str) -> int:
    every = int(text)
    if every < 0:
        raise argparse.ArgumentTypeError("must be >= 0 (0: no checkpoints)")
    return every


def add_checkpoint_argument(parser: argparse.ArgumentParser, default: int) -> None:
    """``--checkpoint-every ENV_STEPS`` (>= 0), shared by this command and ``grasping_tuning``."""
    parser.add_argument(
        "--checkpoint-every", type=_checkpoint_interval, default=default, metavar="ENV_STEPS",
        help="env steps between a job's checkpoints (OUT/jobs/.checkpoints/; a job cut off resumes from its "
        "newest when run again; 0: none)",
    )  # fmt: skip


def add_seed_arguments(parser: argparse.ArgumentParser, default: int, of: str) -> None:
    """``--seeds N`` (seeds 0..N-1 of ``of``) or ``--seed-list SEED ...``, not both; read back with
    :func:`checked_seed_list`. Shared by this command and ``grasping_tuning``."""
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, default=default, help=f"seeds 0..N-1 of {of}")
    seeds.add_argument(
        "--seed-list",
        type=int,
        nargs="+",
        default=None,
        metavar="SEED",
        help="only these seeds instead of 0..N-1, e.g. --seed-list 2 to run seed 2 in one process while "
        "seed 1 runs in another (two processes with the same --seeds would both start the same missing job)",
    )


def checked_seed_list(parser: argparse.ArgumentParser, seed_list: list[int] | None) -> tuple[int, ...] | None:
    """The parsed ``--seed-list`` as a tuple (None without it); a parser error unless distinct seeds >= 0."""
    if seed_list is not None and (min(seed_list) < 0 or len(set(seed_list)) < len(seed_list)):
        parser.error(f"--seed-list must be distinct seeds >= 0, got {seed_list}")
    return None if seed_list is None else tuple(seed_list)


def suite_jobs(methods: Iterable[str], conditions: Iterable[str], seeds: int | Iterable[int]) -> list[Job]:
    """The jobs of a suite, in the order they run (every seed of a block before the next block).

    ``seeds``: a count N (seeds 0..N-1) or the seeds themselves.
    """
    methods, conditions = set(methods), set(conditions)
    seed_list = sorted(range(seeds) if isinstance(seeds, int) else set(seeds))
    return [Job(method, condition, seed) for condition, block in SUITE if condition in conditions
            for seed in seed_list for method in block if method in methods]  # fmt: skip


def held_out_seeds(preset: Preset, extra_sets: Iterable[Path] = ()) -> list[int]:
    """The true-start scenes; raises if any of them is a scene of a shipped demo (or of ``extra_sets``)."""
    seeds = [HELD_OUT_SEED_START + i for i in range(preset.true_start_episodes)]
    shared = demo_seeds(extra_sets).intersection(seeds)
    if shared:
        raise ValueError(f"held-out scene seeds {sorted(shared)[:5]} are demo scenes; move HELD_OUT_SEED_START")
    return seeds


def demo_seeds(extra_sets: Iterable[Path] = ()) -> set[int]:
    """The scene seeds of every shipped demo set of the suite (and of ``extra_sets``)."""
    shipped = [dgql_envs.shipped_demos(name) for name in sorted(set(DEMO_FILES.values())) if is_shipped(name)]
    return {d.reset_seed for path in [*shipped, *extra_sets] for d in dgql_envs.load_demos(path).demos}


def is_shipped(name: str) -> bool:
    return (Path(dgql_envs.DEMOS_DIR) / name).is_file()


def full_demo_path(condition: str, cache: Path) -> Path:
    """The whole demo set of a condition: shipped, or recorded into ``cache`` by :func:`record_missing_demo_set`."""
    name = DEMO_FILES[condition]
    if is_shipped(name):
        return Path(dgql_envs.shipped_demos(name))
    path = cache / name
    if not path.is_file():
        raise FileNotFoundError(f"{name} (condition {condition}) is not shipped and not recorded in {cache}")
    return path


def record_missing_demo_set(condition: str, cache: Path) -> Path:
    """Record an unshipped set (scene seeds 0, 1, ...: the shipped sets are its prefixes) once, atomically."""
    name = DEMO_FILES[condition]
    if is_shipped(name) or (cache / name).is_file():
        return full_demo_path(condition, cache)
    from dgql_envs.bingrasp.expert import record_demo_set  # imports robosuite

    episodes = int(name.removeprefix("bingrasp_").removesuffix(".npz"))
    print(f"{condition}: recording {episodes:,} scripted-expert demos into {cache / name} (once)", flush=True)
    return Path(record_demo_set(episodes, seed=0).save(cache / name))


def demo_path(preset: Preset, condition: str, cache: Path) -> Path:
    """The demo set of a condition; with ``demo_limit``, its first demos saved under ``cache``."""
    shipped = full_demo_path(condition, cache)
    if preset.demo_limit is None:
        return shipped
    path = cache / f"first{preset.demo_limit}_{shipped.name}"
    if not path.is_file():
        demo_set = dgql_envs.load_demos(shipped)
        dataclasses.replace(demo_set, demos=demo_set.demos[: preset.demo_limit]).save(path)
    return path


def hyperparams(preset: Preset, algo: str, env_id: str, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """The YAML entry (of ``folder``'s files), with the preset's overrides (tests only) applied to the keys it has."""
    entry = read_hyperparams(algo, env_id, folder)
    for key in ("batch_size", "learning_starts", "buffer_size", "offline_steps"):
        if getattr(preset, key) is not None and key in entry:
            entry[key] = getattr(preset, key)
    if preset.net_arch is not None:
        entry["policy_kwargs"] = {**entry.get("policy_kwargs", {}), "net_arch": list(preset.net_arch)}
    for item in entry.get("callback", []):
        for kwargs in item.values():
            if preset.curriculum_eval_freq is not None:
                kwargs["eval_freq"] = preset.curriculum_eval_freq
            if preset.curriculum_eval_episodes is not None:
                kwargs["n_eval_episodes"] = preset.curriculum_eval_episodes
    return entry


#: The YAML entries (algorithm file, which id: plain or replay) a method's jobs read.
METHOD_ENTRIES: dict[str, tuple[tuple[str, str], ...]] = {
    "dgql": (("qtopt", "replay"),),
    "qtopt": (("qtopt", "plain"),),
    "bc": (("bc", "plain"),),
    "cql": (("cql_qtopt", "plain"),),
    "awac": (("awac", "plain"),),
    "guide": (("bc", "plain"), ("qtopt", "plain"), ("qtopt", "replay")),
    "sac": (("sac_dgql", "replay"),),
}


def job_hyperparams(job: Job, preset: Preset, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """Every YAML entry a job reads (with the preset's overrides), as it reads back from a job file.

    Stored in the job file; a finished job whose entries have changed since is not skipped silently.
    """
    entries = {}
    for algo, which in METHOD_ENTRIES[job.method]:
        env_id = preset.plain_id if which == "plain" else preset.replay_id
        entries[f"{algo}.yml {env_id}"] = hyperparams(preset, algo, env_id, folder)
    return json.loads(json.dumps(entries, default=str))  # type: ignore[no-any-return]


def observation_kwargs(preset: Preset, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """The env kwargs of the observation every method gets: those of ``qtopt.yml``'s plain entry.

    Every env a job makes gets them (training, true-start evaluation, the demos' observations, the
    guide's inner env), so methods differ in what they learn, not in what they see.

    Raises:
        ValueError: an entry the suite reads sets other env kwargs (the curriculum's aside).
    """
    reference = dict(hyperparams(preset, "qtopt", preset.plain_id, folder).get("env_kwargs", {}))
    for algo, which in sorted({entry for entries in METHOD_ENTRIES.values() for entry in entries}):
        env_id = preset.plain_id if which == "plain" else preset.replay_id
        kwargs = hyperparams(preset, algo, env_id, folder).get("env_kwargs", {})
        seen = {key: value for key, value in kwargs.items() if key not in CURRICULUM_KWARGS}
        if seen != reference:
            raise ValueError(
                f"hyperparams/{algo}.yml {env_id} sets env_kwargs {seen}, but every method of the comparison must "
                f"see the observation of qtopt.yml {preset.plain_id}: {reference}"
            )
    return reference


def check_finished_job(path: Path, job: Job, preset: Preset, folder: Path = HYPERPARAMS_DIR) -> None:
    """Raise unless the finished job at ``path`` is valid and ran this preset with today's YAML entries."""
    result = load_job_result(path, preset)
    if result.get("hyperparams") != job_hyperparams(job, preset, folder):
        raise ValueError(
            f"{path} was trained with other hyperparameters than hyperparams/*.yml gives now "
            f"(recorded: {result.get('hyperparams', 'none, an older job file')}); delete it to rerun the job "
            "with today's entries, or use another --out"
        )


def checkpoint_folder(out: Path, job: Job) -> Path:
    """Where a running job of ``out`` keeps its checkpoints (:mod:`dgql_sb3.experiments.job_checkpoint`)."""
    return out / "jobs" / ".checkpoints" / job.name


def skip_finished_job(out: Path, job: Job, preset: Preset, folder: Path = HYPERPARAMS_DIR) -> None:
    """Check a finished job of ``out`` (:func:`check_finished_job`) and remove a checkpoint it left behind
    (a job cut off after its result file was written, before its cleanup)."""
    check_finished_job(out / "jobs" / f"{job.name}.json", job, preset, folder)
    shutil.rmtree(checkpoint_folder(out, job), ignore_errors=True)


def preset_record(preset: Preset) -> dict[str, Any]:
    """The preset as it reads back from a job file (JSON: tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(preset)))  # type: ignore[no-any-return]


class JobRecorder(BaseCallback):
    """Charges env steps to the budget, evaluates from the true start on the held-out scenes, stops at the budget.

    With ``checkpoint``, it also writes a checkpoint every ``checkpoint_every`` env steps (its own
    counters, the curriculum's, and ``extra_state()``); ``resumed`` is the state of the checkpoint a
    resumed job starts from (its counters carried on, no second evaluation at the start).
    """

    def __init__(
        self, budget: int, every: int, eval_env: gym.Env[Any, Any], seeds: list[int],
        curriculum: CurriculumCallback | None, bar: tqdm[Any], checkpoint: JobCheckpoint | None = None,
        checkpoint_every: int = CHECKPOINT_EVERY, resumed: dict[str, Any] | None = None,
        extra_state: Callable[[], dict[str, Any]] = dict,
    ) -> None:  # fmt: skip
        super().__init__()
        self.budget, self.every, self.eval_env, self.seeds = budget, every, eval_env, seeds
        self.curriculum, self.bar = curriculum, bar
        self.checkpoint, self.checkpoint_every, self.extra_state = checkpoint, checkpoint_every, extra_state
        self.curve: list[list[float]] = []
        self.true_start_steps = 0
        self._next_eval = 0
        self._next_checkpoint = checkpoint_every
        self.replay_offset = 0
        self.resumed = resumed is not None
        if resumed is not None:
            self.curve = [list(point) for point in resumed["curve"]]
            self.true_start_steps = int(resumed["true_start_steps"])
            self._next_eval, self._next_checkpoint = int(resumed["next_eval"]), int(resumed["next_checkpoint"])
            self.replay_offset = int(resumed["replay_steps"])
            if curriculum is not None:
                curriculum.replay_steps_offset = self.replay_offset
                curriculum.eval_steps = int(resumed["eval_steps"])
                curriculum.history = [CurriculumRecord(**record) for record in resumed["history"]]

    def replay_steps(self) -> int:
        assert self.training_env is not None
        if not self.training_env.has_attr("total_replay_steps"):
            return self.replay_offset
        return self.replay_offset + int(sum(self.training_env.get_attr("total_replay_steps")))

    def eval_steps(self) -> int:
        return 0 if self.curriculum is None else self.curriculum.eval_steps

    def env_steps(self) -> int:
        return self.num_timesteps + self.replay_steps() + self.eval_steps()

    def evaluate(self) -> None:
        success, steps = true_start_success(self.model, self.eval_env, self.seeds)  # type: ignore[arg-type]
        self.true_start_steps += steps
        self.curve.append([self.env_steps(), success])

    def _on_training_start(self) -> None:
        if not self.resumed:
            self.evaluate()
            self._next_eval = self.every

    def _on_step(self) -> bool:
        env_steps = self.env_steps()
        self.bar.update(min(env_steps, self.budget) - self.bar.n)
        if env_steps >= self._next_eval:
            self.evaluate()
            self._next_eval = (env_steps // self.every + 1) * self.every
        due = self.checkpoint is not None and self.checkpoint_every > 0
        if due and self._next_checkpoint <= env_steps < self.budget:
            self._next_checkpoint = (env_steps // self.checkpoint_every + 1) * self.checkpoint_every
            self.save_checkpoint()
        return env_steps < self.budget

    def save_checkpoint(self) -> None:
        assert self.checkpoint is not None
        history = [] if self.curriculum is None else [dataclasses.asdict(r) for r in self.curriculum.history]
        self.checkpoint.save(self.model, {  # type: ignore[arg-type]
            "replay_steps": self.replay_steps(), "eval_steps": self.eval_steps(), "curve": self.curve,
            "true_start_steps": self.true_start_steps, "next_eval": self._next_eval,
            "next_checkpoint": self._next_checkpoint, "history": history, **self.extra_state(),
        })  # fmt: skip


def make_bc(entry: dict[str, Any], env: gym.Env, demos: Any, seed: int, device: str = "cpu", **kwargs: Any) -> BC:
    """The BC of a ``bc.yml`` entry on ``env``, not yet trained (``pretrain`` it).

    Where the entry normalizes, ``env`` goes behind a ``VecNormalize`` whose statistics come from the
    demos' observations (``DemoLearnerMixin``) and then stay frozen. ``demos`` is a demo file or
    ``DemoTransitions``; ``kwargs`` go to ``BC`` (``demo_env_id``, ``demo_env_kwargs``).
    """
    bc_env: Any = env
    normalize = normalize_kwargs(entry)
    if normalize is not None:
        bc_env = VecNormalize(DummyVecEnv([lambda: env]), **normalize)
    return BC(entry["policy"], bc_env, demos=demos, seed=seed, device=device,
              **model_kwargs(entry, drop=("demos", "gradient_steps", "demo_env_id")), **kwargs)  # fmt: skip


def run_job(job: Job, preset: Preset, out: Path, bar_position: int | None = None, save_models: bool = False,
            folder: Path = HYPERPARAMS_DIR, scene_seeds: list[int] | None = None,
            checkpoint_every: int = CHECKPOINT_EVERY) -> dict[str, Any]:  # fmt: skip
    """Train one (method, condition, seed), write its result file and return the result.

    With ``save_models``, the final model also goes to ``out/models/<job>.zip`` (its VecNormalize
    statistics beside it as ``<job>.vecnormalize.pkl``): the policy the last true-start check measured.
    ``folder`` holds the YAML files to read, ``scene_seeds`` the true-start scenes instead of the
    held-out ones (both for tuning: :mod:`dgql_sb3.experiments.grasping_tuning`).

    A job with env steps writes a checkpoint every ``checkpoint_every`` env steps (0: none) under
    ``out/jobs/.checkpoints/<job>/`` and, when run again after it was cut off, resumes from the newest
    one (:mod:`dgql_sb3.experiments.job_checkpoint`; ``"resumes"`` in the result).
    """
    th.set_num_threads(1)
    start, cpu_start = time.perf_counter(), time.process_time()
    seeds = held_out_seeds(preset) if scene_seeds is None else list(scene_seeds)
    demos = demo_path(preset, job.condition, out / "jobs" / ".demos")
    num_demos = len(dgql_envs.load_demos(demos).demos)
    observation = observation_kwargs(preset, folder)
    eval_env = gym.make(preset.plain_id, **observation)
    bar = tqdm(total=preset.budget, desc=job.name, position=bar_position, leave=False,
               disable=bar_position is None, unit="step")  # fmt: skip
    offline_steps = 0
    resumes: list[dict[str, Any]] = []
    algo_cls: type[OffPolicyAlgorithm]
    if job.method in ("bc", "guide"):
        entry = hyperparams(preset, "bc", preset.plain_id, folder)
        bc = make_bc(entry, gym.make(preset.plain_id, **observation), demos, job.seed, preset.device,
                     demo_env_id=preset.plain_id, demo_env_kwargs=observation)  # fmt: skip
        bc_statistics = bc.get_vec_normalize_env()
        offline_steps = preset.offline_steps or int(entry["n_timesteps"]) * int(entry["gradient_steps"])
        bc.pretrain(offline_steps)
    if job.method == "bc":
        # The clone learns from the demos only: nothing of the env budget is spent.
        success, true_start_steps = true_start_success(bc, eval_env, seeds)  # type: ignore[arg-type]
        curve, env_steps, policy_steps, replay_steps, eval_steps = [[0, success]], 0, 0, 0, 0
        stage_curve: list[list[float]] = []
        if save_models:
            bc.save(out / "models" / f"{job.name}.zip")
            if bc_statistics is not None:
                bc_statistics.save(str(out / "models" / f"{job.name}.vecnormalize.pkl"))
    else:
        if job.method == "guide":
            guide_path = out / "jobs" / ".guides" / f"{job.name}.zip"
            bc.save(guide_path)
            guide_statistics = guide_path.with_suffix(".vecnormalize.pkl")
            if bc_statistics is not None:  # the guide sees what the clone learnt from
                bc_statistics.save(str(guide_statistics))
            dgql_entry = hyperparams(preset, "qtopt", preset.replay_id, folder)
            entry = {**hyperparams(preset, "qtopt", preset.plain_id, folder), "callback": dgql_entry["callback"]}
            lengths = [len(d.actions) for d in dgql_envs.load_demos(demos).demos]
            horizon = math.ceil(float(np.mean(lengths)))
            env_kwargs: dict[str, Any] = {"env_id": preset.plain_id, "guide": str(guide_path),
                                          "guide_horizon": horizon, **observation}  # fmt: skip
            if bc_statistics is not None:
                env_kwargs["guide_normalization"] = str(guide_statistics)
            if "num_stages" in dgql_entry.get("env_kwargs", {}):
                env_kwargs["num_stages"] = dgql_entry["env_kwargs"]["num_stages"]
            env_id, algo_cls = "DGQL/Guided-v0", QTOpt
        elif job.method in ("dgql", "sac"):
            entry = hyperparams(preset, "qtopt" if job.method == "dgql" else "sac_dgql", preset.replay_id, folder)
            env_id, env_kwargs = preset.replay_id, {**entry.get("env_kwargs", {}), "demos": str(demos)}
            algo_cls = QTOpt if job.method == "dgql" else SAC
        else:
            algo = {"qtopt": "qtopt", "cql": "cql_qtopt", "awac": "awac"}[job.method]
            entry = hyperparams(preset, algo, preset.plain_id, folder)
            if job.method != "qtopt":
                entry = {**entry, "demos": str(demos), "demo_env_id": preset.plain_id, "demo_env_kwargs": observation}
            env_id, env_kwargs = preset.plain_id, dict(observation)
            if job.condition == "scenes100":
                env_id, env_kwargs = preset.replay_id, {"demos": str(demos), "curriculum_stage": 0, **observation}
            baselines: dict[str, type[OffPolicyAlgorithm]] = {"qtopt": QTOpt, "cql": CQLQTOpt, "awac": AWAC}
            algo_cls = baselines[job.method]
        checkpoint = JobCheckpoint(checkpoint_folder(out, job), {
            "job": job.name, "preset": preset_record(preset), "hyperparams": job_hyperparams(job, preset, folder),
            "true_start_scenes": seeds,
        })  # fmt: skip
        latest = checkpoint.latest() if checkpoint_every > 0 else None
        resumed = None if latest is None else latest[1]
        if resumed is not None:
            resumes = [*resumed["resumes"], {key: resumed[key] for key in ("policy_steps", "env_steps", "cpu_s")}]
            cpu_start -= resumed["cpu_s"]  # CPU and wall time count over all the job's sittings
            start -= resumed["wall_s"]
        # A resumed job's envs and random streams start from new seeds: its training scenes do not repeat.
        env_seed = job.seed + RESUME_SEED_STRIDE * len(resumes)
        env = make_vec_env(env_id, n_envs=1, seed=env_seed, env_kwargs=env_kwargs)
        normalize = normalize_kwargs(entry)
        if latest is not None:
            model, env = JobCheckpoint.restore(latest[0], latest[1], algo_cls, env, preset.device, env_seed)
        else:
            if normalize is not None:  # rl_zoo3's `normalize` key; true-start evaluations use its statistics
                env = VecNormalize(env, **normalize)
            kwargs = model_kwargs(entry, drop=("demos",), n_actions=int(np.prod(env.action_space.shape or ())))
            if "demos" in entry:
                kwargs["demos"] = entry["demos"]
            model = algo_cls(entry["policy"], env, seed=job.seed, device=preset.device, **kwargs)
        offline_steps = offline_steps or int(entry.get("offline_steps", 0))
        callbacks = build_callbacks(entry)
        curricula = [c for c in callbacks if isinstance(c, CurriculumCallback)]
        curriculum = curricula[0] if curricula else None

        def extra_state() -> dict[str, Any]:
            return {"env_steps": recorder.env_steps(), "cpu_s": round(time.process_time() - cpu_start, 1),
                    "wall_s": round(time.perf_counter() - start, 1), "resumes": resumes}  # fmt: skip

        recorder = JobRecorder(preset.budget, preset.true_start_every, eval_env, seeds, curriculum, bar,
                               checkpoint, checkpoint_every, resumed, extra_state)  # fmt: skip
        # The budget caps policy steps too, so exploration schedules run over the budget (a resumed job
        # learns the rest of it, its schedules where they were).
        model.learn(preset.budget - model.num_timesteps, callback=CallbackList([*callbacks, recorder]),
                    reset_num_timesteps=resumed is None)  # fmt: skip
        if recorder.curve[-1][0] != recorder.env_steps():
            recorder.evaluate()
        curve, success, true_start_steps = recorder.curve, recorder.curve[-1][1], recorder.true_start_steps
        policy_steps, replay_steps, eval_steps = model.num_timesteps, recorder.replay_steps(), recorder.eval_steps()
        env_steps = policy_steps + replay_steps + eval_steps
        stage_curve = [] if curriculum is None else [
            [r.timesteps + r.replay_steps + r.eval_steps, r.evaluated_stage, r.success] for r in curriculum.history
        ]  # fmt: skip
        if save_models:
            model.save(out / "models" / f"{job.name}.zip")
            if isinstance(env, VecNormalize):
                env.save(str(out / "models" / f"{job.name}.vecnormalize.pkl"))
        env.close()
        if job.method == "guide":
            guide_path.unlink()  # the guide lived only for this job (its curriculum envs load it)
            guide_statistics.unlink(missing_ok=True)
    bar.close()
    eval_env.close()
    result = {
        "method": job.method, "condition": job.condition, "demos": 0 if job.method == "qtopt" else num_demos,
        "seed": job.seed, "env_steps": env_steps, "policy_steps": policy_steps, "replay_steps": replay_steps,
        "eval_steps": eval_steps, "final_success": success, "curve": curve,
        "offline_gradient_steps": offline_steps, "true_start_eval_steps": true_start_steps,
        "stage_curve": stage_curve, "wall_s": round(time.perf_counter() - start, 1),
        "cpu_s": round(time.process_time() - cpu_start, 1),
        "preset": preset_record(preset), "hyperparams": job_hyperparams(job, preset, folder), "version": RESULT_VERSION,
    }  # fmt: skip
    if scene_seeds is not None:  # not the held-out scenes: say which
        result["true_start_scenes"] = [seeds[0], len(seeds)]
    if resumes:  # [{policy_steps, env_steps, cpu_s}] of each checkpoint the job resumed from
        result["resumes"] = resumes
    write_json_atomically(out / "jobs" / f"{job.name}.json", result)
    if job.method != "bc":
        checkpoint.remove()
    return result


def cost_estimate(todo: list[Job], out: Path) -> str:
    """The jobs still to run, each with the mean CPU-seconds of the finished jobs (any seed) of its method.

    Finished jobs of the same method and condition give the estimate where there are any, otherwise
    those of the method's other conditions (marked so). A job running elsewhere is listed as to run.
    """
    finished: dict[tuple[str, str], list[float]] = {}
    for path in sorted((out / "jobs").glob("*.json")):
        result = load_job_result(path)
        finished.setdefault((result["method"], result["condition"]), []).append(float(result["cpu_s"]))
    lines, total, unknown = [], 0.0, 0
    for job in todo:
        same = finished.get((job.method, job.condition), [])
        other = [s for (method, _), cpu in finished.items() if method == job.method for s in cpu]
        if same or other:
            cpu_s = float(np.mean(same or other))
            source = f"mean of {len(same)} finished" if same else f"mean of {len(other)} of its other conditions"
            total += cpu_s
            lines.append(f"  {job.name:32s} {f'~{cpu_s:,.0f}':>9s} CPU-s ({source})")
        else:
            unknown += 1
            lines.append(f"  {job.name:32s} no finished job of {job.method} to estimate from")
    summary = f"estimated: ~{total:,.0f} CPU-s (~{total / 3600:.1f} CPU-hours) for {len(todo) - unknown} jobs"
    if unknown:
        summary += f", {unknown} without an estimate"
    return "\n".join(["dry run: nothing runs or is written.", *lines, summary])


def load_job_result(path: Path, preset: Preset | None = None) -> dict[str, Any]:
    """A job file, validated: the schema's keys with the right types, and (if given) the same preset."""
    result = json.loads(path.read_text())
    missing = [key for key in (*RUN_KEYS, "offline_gradient_steps", "preset") if key not in result]
    if missing:
        raise ValueError(f"{path}: not a grasping job file, it lacks {missing}")
    if result["method"] not in METHODS or result["condition"] not in CONDITIONS:
        raise ValueError(f"{path}: unknown method {result['method']!r} or condition {result['condition']!r}")
    counts = ("env_steps", "policy_steps", "replay_steps", "eval_steps")
    if any(not isinstance(result[key], int) or result[key] < 0 for key in counts):
        raise ValueError(f"{path}: {counts} must be integers >= 0")
    if result["env_steps"] != result["policy_steps"] + result["replay_steps"] + result["eval_steps"]:
        raise ValueError(f"{path}: env_steps is not policy + replay + eval steps")
    if not result["curve"] or any(len(point) != 2 or not 0 <= point[1] <= 1 for point in result["curve"]):
        raise ValueError(f"{path}: curve must be a non-empty list of [env_steps, success in [0, 1]]")
    if preset is not None and result["preset"] != preset_record(preset):
        raise ValueError(
            f"{path} was made with preset {result['preset']}, not {preset_record(preset)}; "
            "use another --out for another preset or budget (or delete the file)"
        )
    return result  # type: ignore[no-any-return]


def steps_to_success(curve: list[list[float]], level: float = 0.8) -> float | None:
    """Env steps of the first true-start evaluation at or above ``level``, or ``None``.

    >>> steps_to_success([[0, 0.0], [500, 0.85], [900, 1.0]])
    500
    """
    return next((steps for steps, success in curve if success >= level), None)


def write_report(out: Path, preset: Preset) -> list[dict[str, Any]]:
    """grasping.json, grasping.md and grasping.png from every job file under ``out/jobs``."""
    runs = [load_job_result(path, preset) for path in sorted((out / "jobs").glob("*.json"))]
    write_json_atomically(out / "grasping.json", {"preset": preset_record(preset), "runs": runs})
    lines = [
        f"# Grasping comparison (preset {preset.name}, budget {preset.budget:,} env steps per job)", "",
        "True-start success on held-out scenes (seeds from 1,000,000) at the end of the budget, mean and std "
        f"over seeds, and the mean of each seed's last {LAST_CHECKS} true-start evaluations (every "
        f"{preset.true_start_every:,} env steps, {preset.true_start_episodes} scenes each: one evaluation's "
        "standard error is up to 0.5 / sqrt(scenes)); env steps = policy + replayed (or guide) + "
        "curriculum-evaluation steps; first env step "
        "count with true-start success >= 0.8 (median over the seeds that reached it). Built from "
        "`jobs/*.json` by `python -m dgql_sb3.experiments.grasping --report-only`.", "",
        f"| method | condition | demos | seeds | success (mean ± std) | last {LAST_CHECKS} checks (mean ± std) | "
        "env steps to >= 0.8 | env steps | policy | replayed | curriculum eval | offline grad steps |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for condition, block in SUITE:
        for method in block:
            group = [r for r in runs if r["method"] == method and r["condition"] == condition]
            if not group:
                continue
            finals = [r["final_success"] for r in group]
            lasts = [float(np.mean([success for _steps, success in r["curve"][-LAST_CHECKS:]])) for r in group]
            reached = [s for s in (steps_to_success(r["curve"]) for r in group) if s is not None]
            to_target = "not reached" if not reached else f"{np.median(reached):,.0f} ({len(reached)}/{len(group)})"

            def mean(key: str, rows: list[dict[str, Any]] = group) -> str:
                return f"{np.mean([r[key] for r in rows]):,.0f}"

            lines.append(
                f"| {method} | {condition} | {group[0]['demos']} | {len(group)} | "
                f"{np.mean(finals):.2f} ± {np.std(finals):.2f} | {np.mean(lasts):.2f} ± {np.std(lasts):.2f} | "
                f"{to_target} | {mean('env_steps')} | "
                f"{mean('policy_steps')} | {mean('replay_steps')} | {mean('eval_steps')} | "
                f"{mean('offline_gradient_steps')} |"
            )
    finished = {(r["method"], r["condition"]) for r in runs}
    missing = [f"{method} ({condition})" for condition, block in SUITE if condition in preset.conditions
               for method in block if (method, condition) not in finished]  # fmt: skip
    if missing:  # a partial suite says what it lacks instead of leaving rows out silently
        lines += ["", f"Not run yet (no job file under `jobs/`): {', '.join(missing)}."]
    (out / "grasping.md").write_text("\n".join(lines) + "\n")
    if runs:
        plot(out / "grasping.png", runs, preset)
    return runs


def _band(curves: list[list[list[float]]], grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, min and max over seeds of step-interpolated curves (held at their last value, NaN before the first)."""
    values = []
    for curve in curves:
        steps, success = np.array(curve, dtype=float).T
        index = np.clip(np.searchsorted(steps, grid, side="right") - 1, 0, len(steps) - 1)
        values.append(np.where(grid < steps[0], np.nan, success[index]))
    stacked = np.array(values)
    with warnings.catch_warnings():  # grid points before every seed's first evaluation stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(stacked, axis=0), np.nanmin(stacked, axis=0), np.nanmax(stacked, axis=0)


def plot(path: Path, runs: list[dict[str, Any]], preset: Preset) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = [
        ("2b: 100 demos (and the BC guide)", ("demos100",), ("dgql", "qtopt", "bc", "cql", "awac", "sac", "guide")),
        ("2c: baselines from the 100 demo scenes", ("scenes100",), ("qtopt", "cql", "awac")),
        ("2d: 1000 demos", ("demos1000",), ("dgql", "bc", "cql", "awac")),
        ("5a: BC guide (JSRL) vs offline-online, 200 demos", ("demos200",), FIGURE5_METHODS),
        ("5b: the same with more demos", ("demos2000", "demos20000"), FIGURE5_METHODS),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    grid = np.linspace(0, preset.budget, 200)
    colors = dict(zip(METHODS, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    first = axes.flat[0]
    dgql = [r for r in runs if r["method"] == "dgql" and r["condition"] == "demos100"]
    if dgql:
        median, low, high = _band([r["curve"] for r in dgql], grid)
        first.plot(grid, median, color=colors["dgql"], label="true start")
        first.fill_between(grid, low, high, color=colors["dgql"], alpha=0.2)
        staged = [r["stage_curve"] for r in dgql if r["stage_curve"]]
        if staged:
            median, low, high = _band([[[s, ok] for s, _stage, ok in c] for c in staged], grid)
            first.plot(grid, median, color="gray", label="at its current stage")
            first.fill_between(grid, low, high, color="gray", alpha=0.2)
            stage_axis = first.twinx()
            median, low, high = _band([[[s, stage] for s, stage, _ok in c] for c in staged], grid)
            stage_axis.plot(grid, median, color="black", linestyle=":", label="stage (right axis)")
            stage_axis.set(ylabel="curriculum stage (median)", ylim=(-0.5, None))
            stage_axis.legend(fontsize=8, loc="upper right")
    first.set(title="2a: DGQL, 100 demos")
    for axis, (title, conditions, methods) in zip(axes.flat[1:], panels, strict=False):
        for condition, linestyle in zip(conditions, ("-", "--"), strict=False):
            for method in methods:
                group = [r for r in runs if r["method"] == method and r["condition"] == condition]
                if not group:
                    continue
                median, low, high = _band([r["curve"] for r in group], grid)
                label = method if len(conditions) == 1 else f"{method}, {group[0]['demos']:,} demos"
                axis.plot(grid, median, color=colors[method], linestyle=linestyle,
                          label=f"{label} ({len(group)} seed{'' if len(group) == 1 else 's'})")  # fmt: skip
                axis.fill_between(grid, low, high, color=colors[method], alpha=0.15)
        axis.set(title=title)
    thousands = matplotlib.ticker.FuncFormatter(lambda steps, _position: f"{steps / 1000:g}k" if steps else "0")
    for axis in axes.flat:
        axis.set(xlabel="env steps (policy + replay + curriculum eval)", ylabel="success", ylim=(-0.05, 1.05),
                 xlim=(0, preset.budget))  # fmt: skip
        axis.xaxis.set_major_formatter(thousands)
        if axis.get_legend_handles_labels()[0]:
            axis.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"BinGrasp, preset {preset.name}: median over seeds, band min to max")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def exit_when_orphaned(parent: int, poll_s: float = 2.0) -> None:
    """End this process once ``parent`` (the suite that started it) is gone.

    A worker of a killed suite would otherwise finish its job and write its file, beside the rerun
    of the same job. A worker whose suite died before it started (its parent is already another
    process) ends at once.
    """
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-when-orphaned", daemon=True).start()


def _worker_init(parent: int) -> None:
    th.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    exit_when_orphaned(parent)


def run_local(jobs: list[Job], preset: Preset, out: Path, workers: int, progress: bool,
              on_done: Callable[[Job, BaseException | None], None], save_models: bool = False,
              **job_kwargs: Any) -> None:  # fmt: skip
    """The jobs in ``workers`` spawned processes; a job that raises is reported and the rest go on.

    ``job_kwargs`` go to every :func:`run_job` (``folder``, ``scene_seeds``).
    """
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(),))  # fmt: skip
    with pool:
        futures = {pool.submit(run_job, job, preset, out, (i % workers) + 1 if progress else None, save_models,
                               **job_kwargs): job for i, job in enumerate(jobs)}  # fmt: skip
        for future in as_completed(futures):
            on_done(futures[future], future.exception())


def run_ray(jobs: list[Job], preset: Preset, out: Path, address: str, workers: int,
            on_done: Callable[[Job, BaseException | None], None], save_models: bool = False,
            checkpoint_every: int = CHECKPOINT_EVERY) -> None:  # fmt: skip
    """The jobs as Ray tasks, their files written here.

    One CPU per job, and one GPU too where the preset's device is not ``"cpu"`` and the cluster has GPUs.
    Saved models (``save_models``) and checkpoints stay on the node that ran the job (under the same
    ``out`` path): a job resumes from its checkpoint where it runs on that node again (or a shared disk).
    """
    try:
        import ray
    except ImportError:
        raise SystemExit("--ray-address needs Ray: pip install 'dgql[ray]' (or scripts/setup.sh)") from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(num_cpus=workers) if address == "local" else ray.init(address=address)
    gpus = 1 if preset.device != "cpu" and ray.cluster_resources().get("GPU", 0) > 0 else 0
    task = ray.remote(num_cpus=1, num_gpus=gpus)(run_job)
    pending = {task.remote(job, preset, out.resolve(), None, save_models, checkpoint_every=checkpoint_every): job
               for job in jobs}  # fmt: skip
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ref)
            try:
                # Written again here: on a cluster the task's own file lies on the node that ran it.
                write_json_atomically(out / "jobs" / f"{job.name}.json", ray.get(ref))
                on_done(job, None)
            except ray.exceptions.RayError as error:
                on_done(job, error)
    finally:
        if started_here:
            ray.shutdown()


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    preset = PRESETS["quick" if args.quick else args.preset]
    if args.budget is not None:
        preset = dataclasses.replace(preset, budget=args.budget)
    out = args.out or Path("docs/grasping" if preset.name == "cpu" else "docs/grasping/paper")
    conditions = preset.conditions if args.conditions is None else args.conditions
    unknown = [c for c in conditions if c not in preset.conditions]
    if unknown:
        raise SystemExit(f"preset {preset.name} has no condition {unknown}; its conditions: {preset.conditions}")
    seeds = args.seeds if args.seed_list is None else args.seed_list
    jobs = [] if args.report_only else suite_jobs(args.methods, conditions, seeds)
    cache = out / "jobs" / ".demos"
    recorded = [record_missing_demo_set(c, cache) for c in sorted({job.condition for job in jobs})
                if not is_shipped(DEMO_FILES[c])]  # fmt: skip
    held_out_seeds(preset, recorded)  # fail before any job if the held-out scenes were demo scenes
    observation_kwargs(preset)  # and if the methods' entries would see different observations
    done = [job for job in jobs if (out / "jobs" / f"{job.name}.json").is_file()]
    for job in done:  # refuse another preset's files, and jobs of other hyperparameters
        skip_finished_job(out, job, preset)
    todo = [job for job in jobs if job not in done]
    print(f"{len(jobs)} jobs: {len(done)} finished (skipped), {len(todo)} to run; results in {out}")
    if args.dry_run:
        print(cost_estimate(todo, out))
        return []
    failed: list[tuple[Job, BaseException]] = []
    overall = tqdm(total=len(todo), desc="jobs", position=0, disable=not args.progress, unit="job")

    def on_done(job: Job, error: BaseException | None) -> None:
        overall.update(1)
        if error is not None:
            failed.append((job, error))
            tqdm.write(f"{job.name} failed: {error!r}")

    if todo and args.ray_address is not None:
        run_ray(todo, preset, out, args.ray_address, args.workers, on_done, args.save_models, args.checkpoint_every)
    elif todo:
        run_local(todo, preset, out, args.workers, args.progress, on_done, args.save_models,
                  checkpoint_every=args.checkpoint_every)  # fmt: skip
    overall.close()
    runs = write_report(out, preset)
    print(f"wrote {out / 'grasping.md'} ({len(runs)} runs)")
    if failed:
        raise SystemExit(f"{len(failed)} jobs failed: {', '.join(job.name for job, _ in failed)}; rerun to retry them")
    return runs


if __name__ == "__main__":
    main()
