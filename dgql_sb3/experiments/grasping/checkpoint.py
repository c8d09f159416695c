"""Checkpoints of a grasping job: a job cut off (a crash, a machine shut down) resumes from its last one.

Every ``every`` env steps a running job of :mod:`dgql_sb3.experiments.grasping` writes a checkpoint
under ``<out>/jobs/.checkpoints/<job>/<policy steps>/``:

* ``model.zip``: weights, optimizers, the step count, and the curriculum's stage, best success and
  window (the :class:`~dgql_sb3.callbacks.CurriculumCallback` keeps them on the model);
* ``vecnormalize.pkl`` where the entry normalizes; ``buffer.pkl``, the replay buffer (with the demo
  part of a demo-mix buffer); for the guide, its clone (``guide.zip``, ``guide.vecnormalize.pkl``),
  which a resumed job loads instead of training it again;
* ``state.json``, written last: what is not on the model (replayed and curriculum-evaluation steps,
  the true-start curve, the curriculum's history, CPU and wall time so far) and the job's identity
  (its preset and YAML entries), so a checkpoint of other settings is refused.

Rerunning the job resumes from the newest complete checkpoint; its result file lists each resume
under ``"resumes"`` and the checkpoints are removed when it ends. A resumed job is not bit-identical
to an uninterrupted one: its envs and random streams restart from new seeds (so the training
scenes do not repeat), and what happened after the checkpoint (at most ``every`` env steps) is done
again. A checkpoint is the size of the replay buffer (~100 MB for 200,000 state transitions; ~12 KB
per 64 px frame written so far for a pixel job), so ``.checkpoints/`` is ignored by git.

**Portable copies**: each checkpoint is also copied, without its buffer, to
``<out>/jobs/portable/<job>/<policy steps>/`` (model, statistics and ``state.json``: ~0.5 MB for a
state job, a few MB for a pixel one), which can be committed. A fresh clone, which has no
``.checkpoints/``, resumes from the portable copy: the model, its optimizer, the curriculum and the
counters are where they were, the replay buffer starts empty (the demos of a demo-buffer method are
added again) and the loaded policy, exploring as it was, collects ``REFILL_LEARNING_STARTS x
learning_starts`` policy steps before it trains again (:class:`RefillBuffer`). Its ``"resumes"``
entry says ``"buffer": false``. Until 2026-12-24 it collected ``learning_starts`` steps at random
instead, as at a job's start; the guide's learner at stage 0 fell from 0.8-1.0 to 0.05-0.3 after
such a resume at 250,000 env steps (docs/log.md, 2026-12-24).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from dgql_sb3.experiments.bingrasp_run import replace_atomically
from dgql_sb3.experiments.grasping.presets import Job, job_identity

#: Env steps between a job's checkpoints (``--checkpoint-every``; 0 turns them off).
CHECKPOINT_EVERY = 50_000
#: A resumed job's envs and random streams are seeded ``job seed + RESUME_SEED_STRIDE x resumes``:
#: new scenes, still far below the held-out (1,000,000 on) and validation (2,000,000 on) scene seeds.
RESUME_SEED_STRIDE = 100_000


#: The guide's clone in a guide job's checkpoints (its ``VecNormalize`` statistics beside it): a resumed job
#: follows the same clone on any machine, without training it again.
GUIDE_FILES = ("guide.zip", "guide.vecnormalize.pkl")
#: Files of a checkpoint that its portable copy keeps (all but the replay buffer).
PORTABLE_FILES = ("model.zip", "vecnormalize.pkl", *GUIDE_FILES, "state.json")
#: Resumed from a portable copy, a job's policy refills the empty buffer for this many times the entry's
#: ``learning_starts`` policy steps (10,000 for the cpu preset's 1,000) before it trains again.
REFILL_LEARNING_STARTS = 10


class RefillBuffer(BaseCallback):
    """Holds training while a model resumed without its buffer refills it with its own policy's steps.

    Until the model's ``refill_until`` policy steps (set by :meth:`JobCheckpoint.restore`; kept in its
    ``model.zip``, so a checkpoint written while refilling resumes the refill) the model takes no
    gradient step and acts with its loaded policy and exploration (its ``learning_starts`` is long past,
    so not at random); from then on it takes ``gradient_steps`` per rollout, the entry's.
    """

    def __init__(self, gradient_steps: int) -> None:
        super().__init__()
        self.gradient_steps = gradient_steps

    def _hold(self) -> None:
        refilling = self.model.num_timesteps < int(getattr(self.model, "refill_until", 0))
        self.model.gradient_steps = 0 if refilling else self.gradient_steps  # type: ignore[attr-defined]

    def _on_training_start(self) -> None:
        self._hold()

    def _on_step(self) -> bool:
        self._hold()
        return True


def complete_checkpoints(folder: Path) -> list[Path]:
    """The checkpoints in ``folder`` whose ``state.json`` was written (the last file of one), oldest first."""
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and (p / "state.json").is_file()]
    return sorted(found, key=lambda p: int(p.name))


def checkpoint_folder(out: Path, job: Job) -> Path:
    """Where a running job of ``out`` keeps its checkpoints (with their buffers; ignored by git)."""
    return out / "jobs" / ".checkpoints" / job.name


def portable_folder(out: Path, job: Job) -> Path:
    """Where a running job of ``out`` keeps the portable copies of its checkpoints (no buffer; committable)."""
    return out / "jobs" / "portable" / job.name


def newest_checkpoint(folder: Path, portable: Path | None = None) -> Path | None:
    """The newest complete checkpoint in ``folder`` or portable copy in ``portable`` (at equal steps the
    checkpoint, which has the buffer), or ``None`` where there is neither."""
    candidates = complete_checkpoints(folder)[-1:] + ([] if portable is None else complete_checkpoints(portable)[-1:])
    if not candidates:
        return None
    return max(candidates, key=lambda p: (int(p.name), (p / "buffer.pkl").is_file()))


def write_step_folder(folder: Path, step: int | str, files: Mapping[str, Callable[[Path], Any]]) -> Path:
    """One checkpoint's files into ``folder/<step>/``: ``files[name](tmp)`` writes each, atomically,
    ``state.json`` last (what makes the checkpoint complete); the older step folders in ``folder`` are
    removed after it. Returns the step's folder.

    The one writer of the job checkpoints, their portable copies and the ones a Ray task ships.
    """
    target = folder / str(step)
    target.mkdir(parents=True, exist_ok=True)
    for name in sorted(files, key=lambda name: name == "state.json"):
        replace_atomically(target / name, files[name])
    for old in folder.iterdir():
        if old.is_dir() and old.name.isdigit() and int(old.name) < int(step):
            shutil.rmtree(old, ignore_errors=True)
    return target


def write_portable_copy(checkpoint: Path, portable: Path) -> Path:
    """Copy the complete checkpoint at ``checkpoint`` without its buffer to ``portable/<its name>/``
    (:func:`write_step_folder`: an interrupted copy is not complete, older copies are removed)."""
    files = {name: partial(shutil.copyfile, checkpoint / name) for name in PORTABLE_FILES
             if (checkpoint / name).is_file()}  # fmt: skip
    return write_step_folder(portable, checkpoint.name, files)


class JobCheckpoint:
    """The checkpoints of one job in ``folder``; ``identity`` is what a checkpoint must match to resume
    (but for the preset's suite fields: :func:`~dgql_sb3.experiments.grasping.presets.job_identity`).

    ``extra_files`` (name: path) are copied into each checkpoint (the guide's clone, :data:`GUIDE_FILES`).
    ``on_save`` is called with each new checkpoint's folder once it is complete (a Ray task ships it
    to the driver with it: :func:`dgql_sb3.experiments.grasping.runners.run_ray`). With ``portable``,
    each checkpoint is also copied there without its buffer (:func:`write_portable_copy`), and
    :meth:`latest` takes the newest copy where it is newer than ``folder``'s checkpoints (a fresh clone
    has none of them).
    """

    def __init__(self, folder: Path, identity: dict[str, Any], on_save: Callable[[Path], None] | None = None,
                 portable: Path | None = None, extra_files: Mapping[str, Path] | None = None) -> None:  # fmt: skip
        self.folder, self.on_save, self.portable = folder, on_save, portable
        #: Files copied into every checkpoint under their names (:data:`GUIDE_FILES`: the guide's clone).
        self.extra_files = dict(extra_files or {})
        self.identity = json.loads(json.dumps(identity, default=str))  # as it reads back from state.json

    def latest(self) -> tuple[Path, dict[str, Any]] | None:
        """The newest complete checkpoint or portable copy (the checkpoint, with its buffer, at equal
        steps) and its state, or ``None``.

        Raises:
            ValueError: the checkpoint was written with another preset or other YAML entries.
        """
        path = newest_checkpoint(self.folder, self.portable)
        if path is None:
            return None
        state: dict[str, Any] = json.loads((path / "state.json").read_text())
        if job_identity(state.get("identity") or {}) != job_identity(self.identity):
            raise ValueError(
                f"{path} is a checkpoint of this job with another preset or other YAML entries than now; "
                f"delete {self.folder} to start the job anew"
            )
        return path, state

    def save(self, model: OffPolicyAlgorithm, state: dict[str, Any]) -> Path:
        """Model, statistics and buffer, then ``state.json``; older checkpoints are removed after it."""
        files: dict[str, Callable[[Path], Any]] = {"model.zip": model.save, "buffer.pkl": model.save_replay_buffer}
        files.update({name: partial(shutil.copyfile, source) for name, source in self.extra_files.items()
                      if source.is_file()})  # fmt: skip
        statistics = model.get_vec_normalize_env()
        if statistics is not None:
            files["vecnormalize.pkl"] = lambda tmp: statistics.save(str(tmp))
        payload = {"identity": self.identity, "policy_steps": model.num_timesteps, **state}
        files["state.json"] = lambda tmp: tmp.write_text(json.dumps(payload, indent=1))
        path = write_step_folder(self.folder, model.num_timesteps, files)
        if self.portable is not None:
            write_portable_copy(path, self.portable)
        if self.on_save is not None:
            self.on_save(path)
        return path

    @staticmethod
    def restore(
        path: Path, state: dict[str, Any], algo_cls: type[OffPolicyAlgorithm], env: VecEnv, device: str, seed: int,
        learning_starts: int = 100, gradient_steps: int = 1,
    ) -> tuple[OffPolicyAlgorithm, VecEnv]:
        """The model of the checkpoint at ``path`` on ``env`` behind its saved statistics (the env returned
        beside it), its buffer loaded.

        ``seed`` reseeds the model's random streams (torch, numpy, its action space); ``gradient_steps``
        (the entry's) replaces the saved one, which is 0 in a checkpoint written while refilling. A
        portable copy (no ``buffer.pkl``) gives an empty buffer: the model's ``refill_until`` is set
        ``REFILL_LEARNING_STARTS x learning_starts`` (the entry's) policy steps ahead, and the job's
        :class:`RefillBuffer` holds training until then while the loaded policy acts.
        """
        if (path / "vecnormalize.pkl").is_file():
            env = VecNormalize.load(str(path / "vecnormalize.pkl"), env)
        model = algo_cls.load(path / "model.zip", env=env, device=device)
        if model.num_timesteps != state["policy_steps"]:
            raise ValueError(f"{path / 'model.zip'} holds {model.num_timesteps} policy steps, its state.json "
                             f"{state['policy_steps']}: a damaged checkpoint; delete it")  # fmt: skip
        if (path / "buffer.pkl").is_file():
            model.load_replay_buffer(path / "buffer.pkl")
            if hasattr(model, "_demos_added"):  # the buffer holds the demos already (DemoLearnerMixin)
                model._demos_added = True
        else:  # a portable copy: the policy refills the buffer before it learns again (the demos go in at learn())
            model.refill_until = model.num_timesteps + REFILL_LEARNING_STARTS * learning_starts  # type: ignore[attr-defined]
        model.gradient_steps = gradient_steps
        model.seed = seed
        model.set_random_seed(seed)
        model._last_obs = None  # type: ignore[assignment]  # learn() resets the new envs
        return model, env

    def remove(self) -> None:
        """Remove the checkpoints and the portable copies (the job's result file replaces them)."""
        shutil.rmtree(self.folder, ignore_errors=True)
        if self.portable is not None:
            shutil.rmtree(self.portable, ignore_errors=True)
