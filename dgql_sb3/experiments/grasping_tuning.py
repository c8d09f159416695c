"""Tuning a method of the grasping comparison on validation scenes, one variant of its YAML at a time.

``python -m dgql_sb3.experiments.grasping_tuning --method bc --variant lr1e-3 --set learning_rate=0.001``
runs the method as the suite does (:func:`dgql_sb3.experiments.grasping.run_job`: the same preset,
budget, demos and accounting), with its ``hyperparams/<algo>.yml`` entry changed by the ``--set``
items (the method's own entry: ``dgql`` and ``sac`` their Replay-id entry, ``guide`` its clone's
``bc.yml`` entry), and measures true-start success on **validation scenes** (seeds from 2,000,000 on), never on
the held-out scenes the suite reports (from 1,000,000). So every method can get the same tuning
budget, chosen without looking at the reported scenes.

Files under ``--out`` (default ``docs/grasping/tuning``):

* ``<method>/<variant>/hyperparams/*.yml``: the YAML files the variant ran with (the method's
  entry changed, everything else as in ``hyperparams/``), ``variant.json`` (its ``--set`` items),
  ``jobs/<job>.json`` (the suite's job files, with ``true_start_scenes``: [first seed, count]).
* ``tuning.md``: every variant of every method, its validation success (mean ± std over seeds).

Like the suite, a rerun skips finished jobs; a variant name stands for one set of ``--set`` items
(rerunning it with others is refused). ``--set`` takes ``KEY=VALUE`` and ``env_kwargs.KEY=VALUE`` items,
values read as YAML (``normalize="{'norm_obs': True}"``, ``policy_kwargs="dict(net_arch=[64])"``), and,
for the methods with a curriculum, ``curriculum.KEY=VALUE`` for its ``CurriculumCallback`` (``dgql`` and
``sac``: in their own entry; ``guide``: in ``qtopt.yml``'s ``DGQL/Guided-v0`` entry, which its curriculum
reads): ``--method guide --variant gate-absolute --set curriculum.gate=absolute`` runs the guide with
DGQL's absolute gate (the entry has JSRL's relative one). ``--observation KEY=VALUE`` items change the
observation of *every* method (an env kwarg in each entry the suite reads; a variant's ``--set`` may not),
e.g. ``--preset pixels --method dgql --variant proprio --observation proprioception=true --set
policy=MultiInputPolicy``. The guide also takes ``learner.KEY=VALUE`` items for its learner (QT-Opt, whose
entry is ``qtopt.yml``'s plain one): ``--method guide --variant learner-gamma0.95 --set
learner.gamma=0.95``. ``curriculum.env_kwargs.KEY=VALUE`` sets an env kwarg of the curriculum's entry
(for the guide ``DGQL/Guided-v0``'s, e.g. its number of stages: ``--set curriculum.env_kwargs.num_stages=5``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dgql_sb3.demo_cache import ENV_VARIABLE
from dgql_sb3.experiments import grasping
from dgql_sb3.experiments.bingrasp_run import write_json_atomically
from dgql_sb3.experiments.hyperparams import HYPERPARAMS_DIR, apply_overrides

#: Validation scenes start here: past the held-out scenes (from 1,000,000) and every demo's scene.
VALIDATION_SEED_START = 2_000_000
#: The YAML entry whose ``CurriculumCallback`` a method's curriculum runs with (``curriculum.KEY=VALUE``
#: items): the guide's curriculum is ``qtopt.yml``'s ``DGQL/Guided-v0`` entry, its own entry is its clone's.
CURRICULUM_ENTRIES = {"dgql": ("qtopt", "replay"), "sac": ("sac_dgql", "replay"), "guide": ("qtopt", "guided")}
#: The YAML entry of a method's RL learner where it is not the method's own entry (``learner.KEY=VALUE``
#: items): the guide's own entry is its clone's (``bc.yml``), its learner is QT-Opt's plain entry.
LEARNER_ENTRIES = {"guide": ("qtopt", "plain")}


@dataclasses.dataclass
class Args:
    method: str = "bc"
    variant: str = "default"
    set: tuple[str, ...] = ()
    observation: tuple[str, ...] = ()
    preset: str = "cpu"
    quick: bool = False
    condition: str = "demos100"
    seeds: int = 1
    seed_list: tuple[int, ...] | None = None  # None: seeds 0..seeds-1
    scenes: int | None = None  # None: the preset's true-start scene count
    scene_start: int = VALIDATION_SEED_START
    budget: int | None = None
    workers: int = 1
    out: Path = Path("docs/grasping/tuning")
    report_only: bool = False
    save_models: bool = False
    checkpoint_every: int = grasping.CHECKPOINT_EVERY


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    parser.add_argument("--method", choices=grasping.METHODS, default=defaults.method, help="the method to tune")
    parser.add_argument("--variant", default=defaults.variant,
                        help="name of this variant (a folder name; 'default': no --set items)")  # fmt: skip
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="changes to the method's YAML entry (env_kwargs.KEY=VALUE for env kwargs, "
                             "curriculum.KEY=VALUE for its curriculum callback, curriculum.env_kwargs.KEY=VALUE "
                             "for its curriculum's env kwargs, learner.KEY=VALUE for the guide's QT-Opt "
                             "learner)")  # fmt: skip
    parser.add_argument("--observation", nargs="*", default=[], metavar="KEY=VALUE",
                        help="env kwargs of the observation, set in every method's entry (the comparison's "
                             "observation changes with them: all methods see the same)")  # fmt: skip
    parser.add_argument("--preset", choices=("cpu", "pixels", "paper"), default=defaults.preset,
                        help="the suite's preset")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="the suite's tiny test preset (needs --out)")
    parser.add_argument("--condition", choices=grasping.CONDITIONS, default=defaults.condition,
                        help="the demo set (condition of the suite) to tune on")  # fmt: skip
    grasping.add_seed_arguments(parser, defaults.seeds, "the variant")
    parser.add_argument("--scenes", type=int, default=None,
                        help="validation scenes per true-start check (default: the preset's count)")  # fmt: skip
    parser.add_argument("--scene-start", type=int, default=defaults.scene_start,
                        help="first validation scene seed (must miss the held-out and the demo scenes)")  # fmt: skip
    parser.add_argument("--budget", type=int, default=None,
                        help="env steps per job instead of the preset's (a screening budget: say so)")  # fmt: skip
    parser.add_argument("--workers", type=int, default=defaults.workers, help="local worker processes")
    parser.add_argument("--out", type=Path, default=defaults.out, help="tuning folder (default docs/grasping/tuning)")
    parser.add_argument("--report-only", action="store_true", help="rebuild tuning.md without running jobs")
    parser.add_argument("--save-models", action="store_true",
                        help="also save each job's final model (<variant>/models/), for the stage probe")  # fmt: skip
    grasping.add_checkpoint_argument(parser, defaults.checkpoint_every)
    parsed = vars(parser.parse_args(argv))
    seed_list = grasping.checked_seed_list(parser, parsed["seed_list"])
    args = Args(**{**parsed, "set": tuple(parsed["set"]), "observation": tuple(parsed["observation"]),
                   "seed_list": seed_list})  # fmt: skip
    if args.quick and parsed["out"] == defaults.out:
        parser.error("--quick needs --out (its numbers are not results to keep in docs/)")
    if args.seeds < 1 or args.workers < 1 or (args.scenes is not None and args.scenes < 1):
        parser.error("--seeds, --workers and --scenes must be >= 1")
    if args.budget is not None and args.budget < 1:
        parser.error("--budget must be >= 1")
    if args.variant == "default" and (args.set or args.observation):
        parser.error("the variant 'default' is the YAML as it is: name a variant for --set items")
    if not args.variant or "/" in args.variant or args.variant.startswith("."):
        parser.error(f"--variant must be a plain folder name, got {args.variant!r}")
    return args


def validation_seeds(preset: grasping.Preset, start: int, count: int) -> list[int]:
    """``count`` scene seeds from ``start``; raises if one is a held-out scene or a shipped demo's scene."""
    seeds = list(range(start, start + count))
    shared = sorted((set(grasping.held_out_seeds(preset)) | grasping.demo_seeds()).intersection(seeds))
    if shared:
        raise ValueError(f"validation scenes {shared[:5]} are held-out or demo scenes; choose another --scene-start")
    return seeds


def write_variant_hyperparams(folder: Path, method: str, preset: grasping.Preset, items: tuple[str, ...],
                              observation: tuple[str, ...] = ()) -> None:  # fmt: skip
    """``hyperparams/*.yml`` copied into ``folder``, the method's own entry changed by ``items`` (all or nothing).

    ``observation``: ``KEY=VALUE`` env kwargs set in every entry the suite reads for ``preset`` first.

    Raises:
        ValueError: an item is not ``KEY=VALUE``, or the variant changes the observation of the comparison.
    """
    tmp = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(HYPERPARAMS_DIR, tmp, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    try:
        curriculum = [item for item in items if item.startswith("curriculum.")]
        if curriculum and method not in CURRICULUM_ENTRIES:
            raise ValueError(f"{curriculum[0]!r}: {method} has no curriculum (only {sorted(CURRICULUM_ENTRIES)} do)")
        learner = [item for item in items if item.startswith("learner.")]
        if learner and method not in LEARNER_ENTRIES:
            raise ValueError(f"{learner[0]!r}: only {sorted(LEARNER_ENTRIES)} have a learner apart from their own "
                             f"entry; give {method}'s learner items without 'learner.'")  # fmt: skip
        targets: dict[tuple[str, str], list[str]] = {grasping.METHOD_ENTRIES[method][0]: []}
        for item in items:  # dgql's and sac's curriculum lives in their own entry: one write of it
            if item in learner:
                targets.setdefault(LEARNER_ENTRIES[method], []).append(item.removeprefix("learner."))
                continue
            if item.startswith("curriculum.env_kwargs."):  # an env kwarg of the curriculum's entry (K)
                targets.setdefault(CURRICULUM_ENTRIES[method], []).append(item.removeprefix("curriculum."))
                continue
            target = CURRICULUM_ENTRIES[method] if item in curriculum else grasping.METHOD_ENTRIES[method][0]
            targets.setdefault(target, []).append(item)
        entries_read = sorted({entry for entries in grasping.METHOD_ENTRIES.values() for entry in entries})
        for algo, which in entries_read if observation else ():
            path, env_id = tmp / f"{algo}.yml", grasping.entry_id(preset, which)
            entries = yaml.safe_load(path.read_text()) if path.is_file() else {}
            if env_id in entries:
                entries[env_id] = apply_overrides(entries[env_id], [f"env_kwargs.{item}" for item in observation])
                path.write_text(yaml.safe_dump(entries, sort_keys=False))
        for (algo, which), changes in targets.items():
            env_id = grasping.entry_id(preset, which)
            path = tmp / f"{algo}.yml"
            entries = yaml.safe_load(path.read_text())
            if env_id not in entries:
                raise KeyError(f"{path.name} has no entry for {env_id!r}")
            entries[env_id] = apply_overrides(entries[env_id], changes)
            path.write_text(yaml.safe_dump(entries, sort_keys=False))
        grasping.observation_kwargs(preset, tmp)  # a variant must not change what the methods see
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)


def curriculum_summary(stage_curve: list[list[float]]) -> str:
    """A job's curriculum in a few numbers: the stage of its last check, the lowest stage it checked, and
    the mean success over its checks (each at the stage it was then at).

    >>> curriculum_summary([[500, 24, 0.1], [1000, 23, 0.0], [1500, 23, 0.5]])
    'stage 23, lowest 23, mean 0.20'
    """
    stages = [int(stage) for _steps, stage, _success in stage_curve]
    mean = float(np.mean([success for _steps, _stage, success in stage_curve]))
    return f"stage {stages[-1]}, lowest {min(stages)}, mean {mean:.2f}"


def budget_summary(rows: list[dict[str, Any]]) -> list[str]:
    """The tuning budget each method got, summed over its variants (rows of :func:`write_report`): how many
    variants and jobs, how many variants ran on 2 or more seeds and at the preset's full budget, and the env
    steps and CPU time of all its jobs together."""
    lines = [
        "## Tuning budget per method", "",
        "| method | variants | jobs | variants on >= 2 seeds | variants at the full budget | env steps, all jobs | "
        "CPU-hours, all jobs |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for method in sorted({row["method"] for row in rows}):
        mine = [row for row in rows if row["method"] == method]
        cpu_hours = sum(row["cpu_s"] * row["seeds"] for row in mine) / 3600  # cpu_s: the mean over its seeds
        lines.append(
            f"| **{method}** | {len(mine)} | {sum(row['seeds'] for row in mine)} | "
            f"{sum(row['seeds'] >= 2 for row in mine)} | {sum(row['full_budget'] for row in mine)} | "
            f"{sum(row['env_steps_total'] for row in mine):,} | {cpu_hours:.1f} |"
        )
    return lines


def write_report(out: Path) -> list[dict[str, Any]]:
    """``out/tuning.md``: a row per (method, variant) with its validation success over seeds."""
    rows = []
    for record in sorted(out.glob("*/*/variant.json")):
        variant = json.loads(record.read_text())
        runs = [grasping.load_job_result(p) for p in sorted((record.parent / "jobs").glob("*.json"))]
        if not runs:
            continue
        finals = [r["final_success"] for r in runs]
        evals = [r["final_eval"] for r in runs if r.get("final_eval")]
        lasts = [float(np.mean([s for _steps, s in r["curve"][-grasping.LAST_CHECKS :]])) for r in runs]
        rows.append({**variant, "seeds": len(runs), "final": finals, "last": lasts,
                     "final_eval": [e["success"] for e in evals] if len(evals) == len(runs) else None,
                     "final_eval_scenes": min((e["scenes"] for e in evals), default=None),
                     "budget": runs[0]["preset"]["budget"], "scenes": runs[0].get("true_start_scenes"),
                     "cpu_s": float(np.mean([r.get("cpu_s", 0) for r in runs])),
                     "env_steps_total": int(sum(r["env_steps"] for r in runs)),
                     "full_budget": runs[0]["preset"]["budget"] == grasping.PRESETS[runs[0]["preset"]["name"]].budget,
                     "curriculum": [curriculum_summary(r["stage_curve"]) for r in runs
                                    if r.get("stage_curve")]})  # fmt: skip
    lines = [
        "# Tuning on validation scenes", "",
        "True-start success on validation scenes (seeds from 2,000,000: neither the held-out scenes the suite "
        "reports nor demo scenes), mean ± std over seeds: each job's final evaluation (its last policy on >= 200 "
        "scenes, the number to compare variants by), its last check and the mean of its last "
        f"{grasping.LAST_CHECKS} checks (on the checks' fewer scenes). "
        "Built by `python -m dgql_sb3.experiments.grasping_tuning --report-only`; "
        "each variant's YAML is in `<method>/<variant>/hyperparams/`. (DGQL's own tuning ran before this tool, "
        "with `bingrasp_run`: docs/grasping/README.md, \"Tuning budget\".)", "",
        *budget_summary(rows), "",
        "## Every variant", "",
        "| method | variant | changes | condition | seeds | preset budget (env steps) | final evaluation (scenes) | "
        f"checks' scenes | last check | last {grasping.LAST_CHECKS} checks | curriculum: stage at the end, lowest, "
        "mean stage success | CPU-s/job |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for row in rows:
        items = [*(f"observation {item}" for item in row.get("observation", [])), *row["set"]]
        changes = ", ".join(f"`{item}`" for item in items) or "(the YAML as it is)"
        scenes = "-" if row["scenes"] is None else f"{row['scenes'][1]} from {row['scenes'][0]:,}"
        final_eval = "-" if row["final_eval"] is None else (
            f"{np.mean(row['final_eval']):.3f} ± {np.std(row['final_eval']):.3f} ({row['final_eval_scenes']})")
        lines.append(
            f"| {row['method']} | {row['variant']} | {changes} | {row['condition']} | {row['seeds']} | "
            f"{row['budget']:,} | {final_eval} | {scenes} | {np.mean(row['final']):.2f} ± {np.std(row['final']):.2f} | "
            f"{np.mean(row['last']):.2f} ± {np.std(row['last']):.2f} | "
            f"{'; '.join(row['curriculum']) or '-'} | {row['cpu_s']:,.0f} |"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "tuning.md").write_text("\n".join(lines) + "\n")
    return rows


def link_demo_set(condition: str, cache: Path, shared: Path) -> None:
    """An unshipped demo set (``nearest20000``, ...) for a variant's jobs: the suite's copy in ``shared``.

    Recorded there first if the suite has not (once, as the suite does), then hard-linked (copied where a
    link cannot be made) into the variant's ``cache``, so the suite and every variant use one recording.
    """
    name = grasping.DEMO_FILES[condition]
    if grasping.is_shipped(name) or (cache / name).is_file():
        return
    source = grasping.record_missing_demo_set(condition, shared)
    cache.mkdir(parents=True, exist_ok=True)
    partial = cache / f".{name}.partial"
    partial.unlink(missing_ok=True)
    try:
        partial.hardlink_to(source)
    except OSError:
        shutil.copyfile(source, partial)
    partial.replace(cache / name)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    preset = grasping.PRESETS["quick" if args.quick else args.preset]
    if args.budget is not None:
        preset = dataclasses.replace(preset, budget=args.budget)
    if args.report_only:
        return write_report(args.out)
    if args.condition not in preset.conditions:
        raise SystemExit(f"preset {preset.name} has no condition {args.condition}; its conditions: {preset.conditions}")
    seeds = validation_seeds(preset, args.scene_start, args.scenes or preset.true_start_episodes)
    folder = args.out / args.method / args.variant
    variant = {"method": args.method, "variant": args.variant, "set": list(args.set), "condition": args.condition}
    if args.observation:
        variant["observation"] = list(args.observation)
    record = folder / "variant.json"
    if record.is_file() and json.loads(record.read_text()) != variant:
        raise SystemExit(f"{record} is the variant {json.loads(record.read_text())}, not {variant}: "
                         "give these --set items another --variant name (or delete the folder)")  # fmt: skip
    if not record.is_file():
        write_variant_hyperparams(folder / "hyperparams", args.method, preset, args.set, args.observation)
        write_json_atomically(record, variant)
    yaml_folder = folder / "hyperparams"
    seed_list = range(args.seeds) if args.seed_list is None else sorted(args.seed_list)
    jobs = [grasping.Job(args.method, args.condition, seed) for seed in seed_list]
    done = [job for job in jobs if (folder / "jobs" / f"{job.name}.json").is_file()]
    for job in done:
        grasping.skip_finished_job(folder, job, preset, yaml_folder)
    todo = [job for job in jobs if job not in done]
    print(f"{args.method} {args.variant}: {len(done)} of {len(jobs)} jobs finished (skipped), {len(todo)} to run")
    failed = []

    def on_done(job: grasping.Job, error: BaseException | None) -> None:
        if error is not None:
            failed.append(job)
            print(f"{job.name} failed: {error!r}", file=sys.stderr, flush=True)

    shared_cache = grasping.PRESET_OUT.get(preset.name, args.out) / "jobs" / ".demos"  # the suite's recordings
    # The suite's replayed demos too, unless DGQL_DEMO_CACHE says where (or "off").
    demo_cache = None if ENV_VARIABLE in os.environ else shared_cache / "transitions"
    for condition in sorted({job.condition for job in todo}):
        link_demo_set(condition, folder / "jobs" / ".demos", shared_cache)
    if todo:
        grasping.run_local(todo, preset, folder, args.workers, False, on_done, args.save_models,
                           folder=yaml_folder, scene_seeds=seeds, checkpoint_every=args.checkpoint_every,
                           demo_cache=demo_cache)  # fmt: skip
    rows = write_report(args.out)
    print(f"wrote {args.out / 'tuning.md'} ({len(rows)} variants)")
    if failed:
        raise SystemExit(f"{len(failed)} jobs failed: {', '.join(job.name for job in failed)}; rerun to retry them")
    return rows


if __name__ == "__main__":
    main()
