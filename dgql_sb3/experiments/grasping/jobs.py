"""One job of the grasping suite: train a (method, condition, seed), record its accounting, write its file.

:func:`run_job` is the whole of a job; :class:`JobRecorder` charges env steps to the budget,
evaluates from the true start and checkpoints (:mod:`dgql_sb3.experiments.grasping.checkpoint`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import time
from collections.abc import Callable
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
from dgql_envs.guide import NormalizedGuide, guide_horizon_run
from dgql_sb3 import AWAC, BC, CQLQTOpt, QTOpt
from dgql_sb3.callbacks import CurriculumCallback, CurriculumRecord
from dgql_sb3.demo_cache import ENV_VARIABLE, CacheUse, cache_folder, transitions_cache
from dgql_sb3.evaluation import FINAL_EVAL_SEED_START, final_evaluation, true_start_success
from dgql_sb3.experiments.bingrasp_run import build_callbacks, write_json_atomically
from dgql_sb3.experiments.grasping.checkpoint import (
    CHECKPOINT_EVERY,
    GUIDE_FILES,
    RESUME_SEED_STRIDE,
    JobCheckpoint,
    RefillBuffer,
    checkpoint_folder,
    newest_checkpoint,
    portable_folder,
)
from dgql_sb3.experiments.grasping.presets import (
    GUIDED_ID,
    Job,
    Preset,
    demo_path,
    held_out_seeds,
    hyperparams,
    job_hyperparams,
    observation_kwargs,
    preset_record,
)
from dgql_sb3.experiments.grasping.report import load_job_result
from dgql_sb3.experiments.hyperparams import HYPERPARAMS_DIR, model_kwargs, normalize_kwargs

RESULT_VERSION = 1


def check_finished_job(path: Path, job: Job, preset: Preset, folder: Path = HYPERPARAMS_DIR) -> None:
    """Raise unless the finished job at ``path`` is valid and ran this preset with today's YAML entries."""
    result = load_job_result(path, preset)
    if result.get("hyperparams") != job_hyperparams(job, preset, folder):
        raise ValueError(
            f"{path} was trained with other hyperparameters than hyperparams/*.yml gives now "
            f"(recorded: {result.get('hyperparams', 'none, an older job file')}); delete it to rerun the job "
            "with today's entries, or use another --out"
        )


def skip_finished_job(out: Path, job: Job, preset: Preset, folder: Path = HYPERPARAMS_DIR) -> None:
    """Check a finished job of ``out`` (:func:`check_finished_job`) and remove a checkpoint it left behind
    (a job cut off after its result file was written, before its cleanup)."""
    check_finished_job(out / "jobs" / f"{job.name}.json", job, preset, folder)
    shutil.rmtree(checkpoint_folder(out, job), ignore_errors=True)
    shutil.rmtree(portable_folder(out, job), ignore_errors=True)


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
                curriculum.prefix_steps_stored = int(resumed.get("prefix_steps_stored", 0))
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
            "prefix_steps_stored": 0 if self.curriculum is None else self.curriculum.prefix_steps_stored,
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


def guide_horizon(guided_entry: dict[str, Any], demos: Path, guide: Any, env: gym.Env[Any, Any]) -> dict[str, Any]:
    """``h``, the guide's steps at the top stage: how the guide's entry (``qtopt.yml`` ``DGQL/Guided-v0``) says.

    By default the demos' mean length (rounded up; ``{"rule": "demos", "horizon", "steps": 0}``). With
    ``horizon_episodes: N`` in the entry's ``env_kwargs``, the paper's rule (A.2): the clone itself runs
    greedily from the true start of the first ``N`` scenes (seeds ``0 ... N - 1``, the demos' own scenes)
    and ``h`` is its mean steps to success (:func:`dgql_envs.guide.guide_horizon_run`); its env steps are
    in ``"steps"``, and the job charges them to its curriculum's evaluation steps. ``env`` is closed.
    """
    episodes = guided_entry.get("env_kwargs", {}).get("horizon_episodes")
    try:
        if episodes is None:
            lengths = [len(d.actions) for d in dgql_envs.load_demos(demos).demos]
            return {"rule": "demos", "horizon": math.ceil(float(np.mean(lengths))), "steps": 0}
        return {"rule": "measured", **guide_horizon_run(env, guide, n_episodes=int(episodes)).record()}
    finally:
        env.close()


def run_job(job: Job, preset: Preset, out: Path, bar_position: int | None = None, save_models: bool = False,
            folder: Path = HYPERPARAMS_DIR, scene_seeds: list[int] | None = None,
            checkpoint_every: int = CHECKPOINT_EVERY,
            on_checkpoint: Callable[[Path], None] | None = None,
            demo_cache: Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Train one (method, condition, seed), write its result file and return the result.

    The job ends with a final evaluation of its last policy on ``preset.final_eval_scenes`` held-out
    scenes (:func:`dgql_sb3.evaluation.final_evaluation`, seeds from 3,000,000), stored as ``"final_eval"``.

    With ``save_models``, the final model also goes to ``out/models/<job>.zip`` (its VecNormalize
    statistics beside it as ``<job>.vecnormalize.pkl``): the policy the last true-start check measured.
    ``folder`` holds the YAML files to read, ``scene_seeds`` the true-start scenes instead of the
    held-out ones (both for tuning: :mod:`dgql_sb3.experiments.grasping_tuning`).

    A job with env steps writes a checkpoint every ``checkpoint_every`` env steps (0: none) under
    ``out/jobs/.checkpoints/<job>/`` (a copy without the buffer under ``out/jobs/portable/<job>/``) and,
    when run again after it was cut off, resumes from the newest one, else from the newest portable
    copy (:mod:`dgql_sb3.experiments.grasping.checkpoint`; ``"resumes"`` in the result).
    ``on_checkpoint`` is called with each checkpoint's folder once it is written.

    A DGQL entry with ``demo_ratio`` trains :class:`~dgql_sb3.CQLQTOpt` (``cql_alpha`` 0 unless the entry sets
    it: plain QT-Opt) on the curriculum env with that share of each batch from the demos' transitions; a
    guide whose learner entry has ``demo_ratio`` (``--set learner.demo_ratio=...`` in tuning) gets the same mix
    (:class:`~dgql_sb3.QTOpt`'s ``demos``).

    The demos' replayed transitions are cached (:mod:`dgql_sb3.demo_cache`) in ``demo_cache``, by default
    ``$DGQL_DEMO_CACHE`` where it is set (``off``: no cache), else ``out/jobs/.demos/transitions/``.
    """
    if demo_cache is None:
        demo_cache = out / "jobs" / ".demos" / "transitions" if ENV_VARIABLE not in os.environ else cache_folder()
    with transitions_cache(demo_cache) as cache_use:
        return _run_job(job, preset, out, bar_position, save_models, folder, scene_seeds, checkpoint_every,
                        on_checkpoint, cache_use)  # fmt: skip


def _run_job(job: Job, preset: Preset, out: Path, bar_position: int | None, save_models: bool, folder: Path,
             scene_seeds: list[int] | None, checkpoint_every: int,
             on_checkpoint: Callable[[Path], None] | None, cache_use: CacheUse) -> dict[str, Any]:  # fmt: skip
    """:func:`run_job` within its demo cache."""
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
    # The guide's clone lives in these files for the job's curriculum envs to load; its checkpoints keep a copy.
    guide_path = out / "jobs" / ".guides" / f"{job.name}.zip"
    guide_statistics = guide_path.with_suffix(".vecnormalize.pkl")
    clone_from = None  # a checkpoint holding the clone a cut-off guide job followed: it resumes with that one
    if job.method == "guide" and checkpoint_every > 0:
        found = newest_checkpoint(checkpoint_folder(out, job), portable_folder(out, job))
        clone_from = found if found is not None and (found / GUIDE_FILES[0]).is_file() else None
    if job.method in ("bc", "guide"):
        entry = hyperparams(preset, "bc", preset.plain_id, folder)
        offline_steps = preset.offline_steps or int(entry["n_timesteps"]) * int(entry["gradient_steps"])
        if clone_from is None:
            bc = make_bc(entry, gym.make(preset.plain_id, **observation), demos, job.seed, preset.device,
                         demo_env_id=preset.plain_id, demo_env_kwargs=observation)  # fmt: skip
            bc_statistics = bc.get_vec_normalize_env()
            bc.pretrain(offline_steps)
        else:  # the same clone on any machine, and not its offline steps again
            guide_path.parent.mkdir(parents=True, exist_ok=True)
            guide_statistics.unlink(missing_ok=True)
            for name, target in zip(GUIDE_FILES, (guide_path, guide_statistics)):
                if (clone_from / name).is_file():
                    shutil.copyfile(clone_from / name, target)
            bc, bc_statistics = BC.load(guide_path, device=preset.device), None
    if job.method == "bc":
        # The clone learns from the demos only: nothing of the env budget is spent.
        success, true_start_steps = true_start_success(bc, eval_env, seeds)  # type: ignore[arg-type]
        curve, env_steps, policy_steps, replay_steps, eval_steps = [[0, success]], 0, 0, 0, 0
        stage_curve: list[list[float]] = []
        curriculum = None
        if save_models:
            bc.save(out / "models" / f"{job.name}.zip")
            if bc_statistics is not None:
                bc_statistics.save(str(out / "models" / f"{job.name}.vecnormalize.pkl"))
    else:
        if job.method == "guide":
            if clone_from is None:
                bc.save(guide_path)
                guide_statistics.unlink(missing_ok=True)
                if bc_statistics is not None:  # the guide sees what the clone learnt from
                    bc_statistics.save(str(guide_statistics))
            guided_entry = hyperparams(preset, "qtopt", GUIDED_ID, folder)  # the curriculum; the learner: plain
            entry = {**hyperparams(preset, "qtopt", preset.plain_id, folder), "callback": guided_entry["callback"]}
            guide_policy: Any = NormalizedGuide(bc, guide_statistics) if guide_statistics.is_file() else bc
            horizon = guide_horizon(guided_entry, demos, guide_policy, gym.make(preset.plain_id, **observation))
            env_kwargs: dict[str, Any] = {"env_id": preset.plain_id, "guide": str(guide_path),
                                          "guide_horizon": horizon["horizon"], **observation}  # fmt: skip
            if guide_statistics.is_file():
                env_kwargs["guide_normalization"] = str(guide_statistics)
            if "num_stages" in guided_entry.get("env_kwargs", {}):
                env_kwargs["num_stages"] = guided_entry["env_kwargs"]["num_stages"]
            if "demo_ratio" in entry:  # the learner's batches draw that share from the demos' transitions too
                entry = {**entry, "demos": str(demos), "demo_env_id": preset.plain_id, "demo_env_kwargs": observation}
            env_id, algo_cls = "DGQL/Guided-v0", QTOpt
        elif job.method in ("dgql", "sac"):
            entry = hyperparams(preset, "qtopt" if job.method == "dgql" else "sac_dgql", preset.replay_id, folder)
            env_id, env_kwargs = preset.replay_id, {**entry.get("env_kwargs", {}), "demos": str(demos)}
            algo_cls = QTOpt if job.method == "dgql" else SAC
            if job.method == "dgql" and "demo_ratio" in entry:
                # DGQL with the demos' transitions in its buffer too (RLPD's mix; the paper's DGQL only replays
                # them): CQL-QT-Opt's demo buffer, its penalty off unless the entry sets cql_alpha.
                entry = {"cql_alpha": 0.0, **entry, "demos": str(demos), "demo_env_id": preset.plain_id,
                         "demo_env_kwargs": observation}  # fmt: skip
                algo_cls = CQLQTOpt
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
        }, on_save=on_checkpoint, portable=portable_folder(out, job),
            extra_files=dict(zip(GUIDE_FILES, (guide_path, guide_statistics))) if job.method == "guide" else None,
        )  # fmt: skip
        latest = checkpoint.latest() if checkpoint_every > 0 else None
        resumed = None if latest is None else latest[1]
        if latest is not None and resumed is not None:
            resume = {**{key: resumed[key] for key in ("policy_steps", "env_steps", "cpu_s")},
                      "buffer": (latest[0] / "buffer.pkl").is_file()}  # fmt: skip
            if job.method == "guide":  # older checkpoints hold no clone: the job trained its clone again
                resume["clone"] = "from the checkpoint" if clone_from == latest[0] else "trained again"
            resumes = [*resumed["resumes"], resume]
            cpu_start -= resumed["cpu_s"]  # CPU and wall time count over all the job's sittings
            start -= resumed["wall_s"]
        # A resumed job's envs and random streams start from new seeds: its training scenes do not repeat.
        env_seed = job.seed + RESUME_SEED_STRIDE * len(resumes)
        env = make_vec_env(env_id, n_envs=1, seed=env_seed, env_kwargs=env_kwargs)
        normalize = normalize_kwargs(entry)
        if latest is not None:
            model, env = JobCheckpoint.restore(latest[0], latest[1], algo_cls, env, preset.device, env_seed,
                                               learning_starts=int(entry.get("learning_starts", 100)),
                                               gradient_steps=int(entry.get("gradient_steps", 1)))  # fmt: skip
        else:
            if normalize is not None:  # rl_zoo3's `normalize` key; true-start evaluations use its statistics
                env = VecNormalize(env, **normalize)
            kwargs = model_kwargs(entry, drop=("demos",), n_actions=int(np.prod(env.action_space.shape or ())))
            if "demos" in entry:
                kwargs["demos"] = entry["demos"]
            model = algo_cls(entry["policy"], env, seed=job.seed, device=preset.device, **kwargs)
        offline_steps = offline_steps or int(entry.get("offline_steps", 0))
        callbacks = build_callbacks(entry)
        if latest is not None:  # resumed without its buffer, the policy refills it before training again
            callbacks.append(RefillBuffer(int(entry.get("gradient_steps", 1))))
        curricula = [c for c in callbacks if isinstance(c, CurriculumCallback)]
        curriculum = curricula[0] if curricula else None

        def extra_state() -> dict[str, Any]:
            return {"env_steps": recorder.env_steps(), "cpu_s": round(time.process_time() - cpu_start, 1),
                    "wall_s": round(time.perf_counter() - start, 1), "resumes": resumes}  # fmt: skip

        recorder = JobRecorder(preset.budget, preset.true_start_every, eval_env, seeds, curriculum, bar,
                               checkpoint, checkpoint_every, resumed, extra_state)  # fmt: skip
        if job.method == "guide" and resumed is None and curriculum is not None:
            curriculum.eval_steps += horizon["steps"]  # measuring the guide's h ran it in the env (a resumed job's
            # counters already hold them)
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
    # The headline number: the last policy on many more held-out scenes than a check (dgql_sb3.evaluation).
    # Tuning jobs (scene_seeds given) stay on their validation scenes.
    final = final_evaluation(
        bc if job.method == "bc" else model, eval_env, preset.final_eval_scenes,
        FINAL_EVAL_SEED_START if scene_seeds is None else seeds[0],
        demo_seeds=[d.reset_seed for d in dgql_envs.load_demos(demos).demos],
    )  # fmt: skip
    bar.close()
    eval_env.close()
    result = {
        "method": job.method, "condition": job.condition, "demos": 0 if job.method == "qtopt" else num_demos,
        "seed": job.seed, "env_steps": env_steps, "policy_steps": policy_steps, "replay_steps": replay_steps,
        "eval_steps": eval_steps, "final_success": success, "final_eval": final.record(), "curve": curve,
        "offline_gradient_steps": offline_steps, "true_start_eval_steps": true_start_steps,
        "stage_curve": stage_curve, "wall_s": round(time.perf_counter() - start, 1),
        "cpu_s": round(time.process_time() - cpu_start, 1),
        "preset": preset_record(preset), "hyperparams": job_hyperparams(job, preset, folder), "version": RESULT_VERSION,
    }  # fmt: skip
    if scene_seeds is not None:  # not the held-out scenes: say which
        result["true_start_scenes"] = [seeds[0], len(seeds)]
    if job.method == "guide":  # h, and how it was chosen
        result["guide_horizon"] = horizon
    if curriculum is not None and curriculum.store_prefix:  # the guide's steps the learner trained on too
        result["prefix_steps_stored"] = curriculum.prefix_steps_stored
    if resumes:  # [{policy_steps, env_steps, cpu_s}] of each checkpoint the job resumed from
        result["resumes"] = resumes
    if cache_use.loaded or cache_use.stored:  # cpu_s without the demos' replay where they were loaded
        result["demo_cache"] = cache_use.record()
    write_json_atomically(out / "jobs" / f"{job.name}.json", result)
    if job.method != "bc":
        checkpoint.remove()
    return result
