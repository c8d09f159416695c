"""Final evaluations of finished grasping jobs from their saved models, without retraining.

``python -m dgql_sb3.experiments.final_eval --out docs/grasping`` loads every job's saved final
model (``<out>/models/<job>.zip`` and its ``.vecnormalize.pkl``), runs it greedily from the true
start on 200 held-out scenes (:func:`dgql_sb3.evaluation.final_evaluation`: seeds from 3,000,000,
used by nothing else) and writes the result into the job file as ``"final_eval"`` (atomically, one
job at a time, so a cut-off run loses one job at most). Jobs that already have a final evaluation
of the same scenes are skipped; ``--report`` rebuilds ``grasping.{json,md,png}`` afterwards.

New jobs of :mod:`dgql_sb3.experiments.grasping` end with the same evaluation; this script is for
the jobs that finished before it existed, and for re-evaluating on more scenes (``--scenes``).

``--key validation_eval --first-seed 2000000`` stores an evaluation on other scenes (here the tuning
tool's validation scenes) under another key of the job file, leaving its ``final_eval`` as it is: a
suite job measured on the scenes a tuning variant was, to compare the two without touching the
held-out scenes.

``--greedy-cem 256,16,3`` evaluates the QT-Opt-based jobs (DGQL, QT-Opt, the guide's learner,
CQL-QT-Opt) with another CEM behind their greedy actions (``QTOptPolicy.greedy_cem``: samples, elites,
iterations; training used 64, 6, 2) and stores it under ``greedy_cem_eval`` (or ``--key``) with the
setting; the other methods have no argmax search and are skipped.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm

import dgql_envs  # noqa: F401  (registers the DGQL/... ids)
from dgql_envs.wrappers import CURRICULUM_KWARGS
from dgql_sb3 import AWAC, BC, CQLQTOpt, QTOpt
from dgql_sb3.cem import validate_cem_settings
from dgql_sb3.evaluation import FINAL_EVAL_SCENES, FINAL_EVAL_SEED_START, FinalEval, final_evaluation
from dgql_sb3.experiments.bingrasp_run import write_json_atomically

#: The class each method's saved model loads with (the guide's model is its QT-Opt learner).
MODEL_CLASSES: dict[str, type[BaseAlgorithm]] = {
    "dgql": QTOpt, "qtopt": QTOpt, "guide": QTOpt, "cql": CQLQTOpt, "awac": AWAC, "bc": BC, "sac": SAC,
}  # fmt: skip


#: The order jobs are evaluated in: the suite's conditions, headline first.
CONDITION_ORDER = ("demos100", "demos1000", "scenes100", "demos200", "demos2000", "demos20000")


@dataclass
class Args:
    out: Path = Path("docs/grasping")
    scenes: int = FINAL_EVAL_SCENES
    first_seed: int = FINAL_EVAL_SEED_START
    jobs: tuple[str, ...] = ()
    report: bool = False
    key: str = "final_eval"
    greedy_cem: tuple[int, int, int] | None = None


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    parser.add_argument("--out", type=Path, default=defaults.out, help="a suite folder with jobs/ and models/")
    parser.add_argument("--scenes", type=int, default=defaults.scenes, help="held-out scenes per job")
    parser.add_argument("--first-seed", type=int, default=defaults.first_seed, help="the first scene seed")
    parser.add_argument("--jobs", nargs="+", default=[], metavar="NAME",
                        help="only these jobs (e.g. dgql__demos100__seed0); default: every job file")  # fmt: skip
    parser.add_argument("--report", action="store_true", help="rebuild grasping.{json,md,png} at the end")
    parser.add_argument("--key", default=None,
                        help="the job file's key to store the evaluation under (another than final_eval: "
                             "e.g. validation_eval with --first-seed 2000000)")  # fmt: skip
    parser.add_argument("--greedy-cem", type=cem_setting, default=None, metavar="SAMPLES,ELITES,ITERATIONS",
                        help="evaluate QT-Opt-based jobs with this CEM behind their greedy actions (stored under "
                             "greedy_cem_eval unless --key says another; other methods are skipped)")  # fmt: skip
    parsed = vars(parser.parse_args(argv))
    if parsed["key"] is None:  # with another greedy CEM, final_eval stays the job's own policy's
        parsed["key"] = defaults.key if parsed["greedy_cem"] is None else "greedy_cem_eval"
    args = Args(**{**parsed, "jobs": tuple(parsed["jobs"])})
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1, got {args.scenes}")
    if not args.key.endswith("_eval"):
        parser.error(f"--key must end with _eval (final_eval, validation_eval, ...), got {args.key!r}")
    if args.greedy_cem is not None and args.key == "final_eval":
        parser.error("--greedy-cem evaluates a policy other than the job's: store it under another --key")
    if args.report and args.key != "final_eval":
        parser.error("--report builds the tables from final_eval: it cannot go with another --key")
    if not (args.out / "jobs").is_dir():
        parser.error(f"{args.out / 'jobs'} does not exist: --out must be a suite folder (e.g. docs/grasping)")
    return args


def observation_of(result: dict[str, Any], where: Path) -> dict[str, Any]:
    """The observation env kwargs the job trained with, read from the YAML entries its file records.

    Raises:
        ValueError: the recorded entries disagree about the observation (the suite refuses that too).
    """
    seen = [{k: v for k, v in entry.get("env_kwargs", {}).items() if k not in CURRICULUM_KWARGS}
            for entry in result.get("hyperparams", {}).values()]  # fmt: skip
    if not seen or any(kwargs != seen[0] for kwargs in seen):
        raise ValueError(f"{where}: its recorded YAML entries do not agree on one observation: {seen}")
    return seen[0]


def cem_setting(text: str) -> tuple[int, int, int]:
    """``"256,16,3"`` -> ``(256, 16, 3)``, checked as CEM settings (samples >= elites >= 1, iterations >= 1)."""
    try:
        samples, elites, iterations = (int(part) for part in text.split(","))
        validate_cem_settings(samples, elites, iterations)
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected SAMPLES,ELITES,ITERATIONS (e.g. 256,16,3), got {text!r}: "
                                         f"{error}") from None  # fmt: skip
    return samples, elites, iterations


def is_done(result: dict[str, Any], scenes: int, first_seed: int, key: str = "final_eval",
            greedy_cem: tuple[int, int, int] | None = None) -> bool:  # fmt: skip
    """Whether the job already has an evaluation of exactly these scenes (and greedy CEM) under ``key``."""
    if key not in result:
        return False
    done = FinalEval.from_record(result[key])
    same_cem = (None if greedy_cem is None else list(greedy_cem)) == result[key].get("greedy_cem")
    return done.scenes == scenes and done.first_seed == first_seed and same_cem


def load_model(models: Path, name: str, method: str) -> tuple[BaseAlgorithm, Any]:
    """A job's saved model and its frozen ``VecNormalize`` (or ``None``).

    Raises:
        FileNotFoundError: the job saved no model (it ran without ``--save-models``).
    """
    path = models / f"{name}.zip"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no saved model (the job ran without --save-models); rerun it to evaluate")
    model = MODEL_CLASSES[method].load(path, device="cpu")
    normalizer = None
    statistics = models / f"{name}.vecnormalize.pkl"
    if statistics.is_file():
        with statistics.open("rb") as handle:
            normalizer = pickle.load(handle)  # SB3's VecNormalize.save is a pickle; its venv is not needed here
        normalizer.training = False
    return model, normalizer


def evaluate_job(path: Path, models: Path, scenes: int, first_seed: int, key: str = "final_eval",
                 greedy_cem: tuple[int, int, int] | None = None) -> FinalEval:  # fmt: skip
    """Evaluate one job's saved model and store the result in its job file under ``key``.

    ``greedy_cem``: the CEM behind the greedy actions of a QT-Opt-based model (recorded beside the result).

    Raises:
        ValueError: ``greedy_cem`` for a model without a CEM argmax (AWAC, BC, SAC).
    """
    result = json.loads(path.read_text())
    name = path.stem
    model, normalizer = load_model(models, name, result["method"])
    record: dict[str, Any] = {}
    if greedy_cem is not None:
        if not isinstance(model, QTOpt):
            raise ValueError(f"{name}: {type(model).__name__} has no CEM argmax; --greedy-cem is for QT-Opt-based jobs")
        model.policy.greedy_cem = greedy_cem
        record["greedy_cem"] = list(greedy_cem)
    env = gym.make(result["preset"]["plain_id"], **observation_of(result, path))
    try:
        evaluation = final_evaluation(model, env, scenes, first_seed, normalizer)
    finally:
        env.close()
    write_json_atomically(path, {**json.loads(path.read_text()), key: {**evaluation.record(), **record}})
    return evaluation


def main(argv: list[str] | None = None) -> list[tuple[str, FinalEval]]:
    args = parse_args(argv)
    th.set_num_threads(1)
    # The headline conditions first (Figure 2b, 2d, 2c, then Figure 5), each seed's jobs together.
    order = {condition: i for i, condition in enumerate(CONDITION_ORDER)}
    paths = sorted((args.out / "jobs").glob("*.json"), key=lambda p: (order.get(p.stem.split("__")[1], 99), p.stem))
    if args.jobs:
        wanted = set(args.jobs)
        paths = [p for p in paths if p.stem in wanted]
        missing = wanted - {p.stem for p in paths}
        if missing:
            raise SystemExit(f"no job file for {sorted(missing)} under {args.out / 'jobs'}")
    done: list[tuple[str, FinalEval]] = []
    for path in paths:
        result = json.loads(path.read_text())
        if is_done(result, args.scenes, args.first_seed, args.key, args.greedy_cem):
            continue
        if args.greedy_cem is not None and not issubclass(MODEL_CLASSES[result["method"]], QTOpt):
            print(f"{path.stem}: skipped: {result['method']} has no CEM argmax", flush=True)
            continue
        start = time.process_time()
        try:
            evaluation = evaluate_job(path, args.out / "models", args.scenes, args.first_seed, args.key,
                                      args.greedy_cem)
        except FileNotFoundError as error:
            print(f"{path.stem}: skipped: {error}", flush=True)
            continue
        done.append((path.stem, evaluation))
        print(f"{path.stem}: {evaluation.success:.3f} ± {evaluation.stderr:.3f} on {evaluation.scenes} scenes "
              f"({evaluation.steps:,} steps, {time.process_time() - start:.0f} CPU-s)", flush=True)  # fmt: skip
    if args.report:
        from dgql_sb3.experiments.grasping import PRESETS, write_report

        preset = next(p for p in PRESETS.values()
                      if json.loads(paths[0].read_text())["preset"]["name"] == p.name)  # fmt: skip
        write_report(args.out, preset)
    return done


if __name__ == "__main__":
    main()
