"""The grasping comparison (paper Figures 2a-d and 5): one resumable command of jobs.

``python -m dgql_sb3.experiments.grasping --preset cpu`` trains every (method, condition, seed) of
the comparison on BinGrasp as one job, each writing ``<out>/jobs/<method>__<condition>__seed<k>.json``
when it ends. Rerunning the command skips finished jobs, so the suite can be completed over
several sittings and a crash loses one job only. A running job also writes a checkpoint every
50,000 env steps (``--checkpoint-every``; :mod:`dgql_sb3.experiments.grasping.checkpoint`): a job cut off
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
into ``<out>/jobs/.demos/`` before the first job that needs it). ``nearest100`` ... ``nearest20000``:
the same demo counts recorded by the expert that grasps the object the observation describes
(``ScriptedGraspExpert(target="nearest")``; 100 to 2,000 shipped, 20,000 recorded on demand, in the
cpu preset too): BC beside Figure 2's conditions, and Figure 5 again.

Budget and accounting: one env-step budget for every method, where env steps = policy steps +
replayed (or guide) steps + curriculum-evaluation steps; each is recorded apart, with the offline
gradient steps. Success is measured from the true start (the plain id, no replay) on a fixed set
of held-out scenes (seeds from 1,000,000 on, checked disjoint from every shipped demo's seed);
those evaluation steps are a measurement, recorded apart and not charged to the budget.
"""

# The docstring above is also the command's --help. The package, top to bottom: presets (methods,
# conditions, presets, jobs, demo sets, held-out scenes, YAML entries), jobs (one job: run_job),
# checkpoint (a job's checkpoints), runners (local processes, Ray), report (job files to table and
# plot), cli (arguments and main).

from dgql_sb3.experiments.grasping.checkpoint import CHECKPOINT_EVERY, RESUME_SEED_STRIDE, JobCheckpoint
from dgql_sb3.experiments.grasping.cli import (
    Args,
    add_checkpoint_argument,
    add_seed_arguments,
    checked_seed_list,
    main,
    parse_args,
)
from dgql_sb3.experiments.grasping.jobs import (
    RESULT_VERSION,
    JobRecorder,
    check_finished_job,
    checkpoint_folder,
    make_bc,
    portable_folder,
    run_job,
    skip_finished_job,
)
from dgql_sb3.experiments.grasping.presets import (
    CONDITIONS,
    DEMO_FILES,
    FIGURE5_METHODS,
    GUIDED_ID,
    HELD_OUT_SEED_START,
    HYPERPARAMS_DIR,
    METHOD_ENTRIES,
    METHODS,
    NEAREST_CONDITIONS,
    PRESET_OUT,
    PRESETS,
    SUITE,
    Job,
    Preset,
    demo_path,
    demo_seeds,
    entry_id,
    full_demo_path,
    held_out_seeds,
    hyperparams,
    is_shipped,
    job_hyperparams,
    observation_kwargs,
    preset_record,
    record_missing_demo_set,
    suite_jobs,
)
from dgql_sb3.experiments.grasping.report import (
    LAST_CHECKS,
    RUN_KEYS,
    cost_estimate,
    load_job_result,
    plot,
    steps_to_success,
    write_report,
)
from dgql_sb3.experiments.grasping.runners import exit_when_orphaned, run_local, run_ray

__all__ = [
    "CHECKPOINT_EVERY", "CONDITIONS", "DEMO_FILES", "FIGURE5_METHODS", "GUIDED_ID", "HELD_OUT_SEED_START",
    "HYPERPARAMS_DIR", "LAST_CHECKS", "METHODS", "METHOD_ENTRIES", "NEAREST_CONDITIONS", "PRESET_OUT", "PRESETS",
    "RESULT_VERSION", "RESUME_SEED_STRIDE", "RUN_KEYS", "SUITE", "Args", "Job", "JobCheckpoint", "JobRecorder",
    "Preset", "add_checkpoint_argument", "add_seed_arguments", "check_finished_job", "checked_seed_list",
    "checkpoint_folder", "cost_estimate", "demo_path", "demo_seeds", "entry_id", "exit_when_orphaned",
    "full_demo_path", "held_out_seeds", "hyperparams", "is_shipped", "job_hyperparams", "load_job_result", "main",
    "make_bc", "observation_kwargs", "parse_args", "plot", "portable_folder", "preset_record",
    "record_missing_demo_set", "run_job", "run_local", "run_ray", "skip_finished_job", "steps_to_success",
    "suite_jobs", "write_report",
]  # fmt: skip
