"""DART probe: how noise injected into the expert's execution while recording changes BC on BinGrasp.

``python -m dgql_sb3.experiments.probes.dart_noise [--noises 0 0.1 0.2 0.3] [--variants mse sign]
[--seeds 0] [--demos 200] [--scenes 200] [--expert-target clearance] [--out dart_noise]``

For each noise level ``sigma`` (the std, in action units, of the Gaussian added to the executed
``dx, dy, dz, dyaw``; :class:`dgql_envs.bingrasp.expert.ExecutionNoise`) the probe records a set
of ``--demos`` successful demos from scene 0 on (``sigma = 0``: the shipped ``bingrasp_N.npz`` when
there is one, the same scenes), trains BC with the ``hyperparams/bc.yml`` entry of
``DGQL/BinGraspState-v0`` on it (the observation of every grasping method: ``qtopt.yml``'s env
kwargs), and measures the clone:

* **closed loop**: greedy success from the true start on ``--scenes`` held-out scenes from
  3,000,000 (:func:`dgql_sb3.evaluation.final_evaluation`, the suite's final evaluation);
* **open loop**: on the states of ``--error-demos`` noiseless expert demos of scenes from 4,000,000
  (in no set), the RMS error of the clone's action against the expert's per dimension, how often
  its grip sign agrees, and how often it closes at the expert's close step. DART's rule sets the
  execution noise near this error of the clone trained without noise.

``--expert-target nearest`` records every set (also at ``sigma = 0``) and the open-loop demos with
the expert that grasps the object nearest the grip point at the reset, the one the observation's
object block shows (:class:`dgql_envs.bingrasp.expert.ScriptedGraspExpert`), instead of the one
with the most finger clearance.

Variants: ``mse`` (the entry as it is, learning the expert's labels), ``sign`` (grip and terminate
learnt as classification: ``policy_kwargs.sign_dims=[4, 5]``), ``executed`` (learning the executed,
perturbed actions instead of the labels: what DART's labels add). Every run is one JSON file in
``OUT/runs/``, written atomically and skipped when present, so an interrupted probe resumes; the
recorded sets are kept in ``OUT/sets/`` (recorded in chunks of 100, resumable too). The table goes
to stdout and ``OUT/dart_noise.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import dgql_envs
from dgql_envs.demos import load_demos
from dgql_envs.make_demos import remove_chunks
from dgql_sb3.bc import BC
from dgql_sb3.buffers import demo_transitions
from dgql_sb3.evaluation import final_evaluation
from dgql_sb3.experiments.hyperparams import model_kwargs, normalize_kwargs, read_hyperparams

PLAIN_ID = "DGQL/BinGraspState-v0"
VARIANTS = ("mse", "sign", "executed")
#: Action dimensions read by sign: grip and terminate.
SIGN_DIMS = [4, 5]
DIM_NAMES = ("dx", "dy", "dz", "dyaw", "grip", "terminate")


@dataclass
class Args:
    noises: list[float]
    variants: list[str]
    seeds: list[int]
    demos: int = 200
    scenes: int = 200
    first_seed: int = 3_000_000
    error_demos: int = 50
    error_seed: int = 4_000_000
    offline_steps: int | None = None  # None: the entry's n_timesteps x gradient_steps
    expert_target: str = "clearance"
    out: Path = Path("dart_noise")


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--noises", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3])
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["mse"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="BC seeds")
    parser.add_argument("--demos", type=int, default=Args.demos, help="successful demos per set")
    parser.add_argument("--scenes", type=int, default=Args.scenes, help="held-out scenes of the final evaluation")
    parser.add_argument("--first-seed", type=int, default=Args.first_seed, help="first held-out scene")
    parser.add_argument("--error-demos", type=int, default=Args.error_demos, help="expert demos of the open-loop error")
    parser.add_argument("--error-seed", type=int, default=Args.error_seed, help="their first scene")
    parser.add_argument("--offline-steps", type=int, default=None, help="BC updates (default: the entry's)")
    parser.add_argument("--expert-target", choices=("clearance", "nearest"), default=Args.expert_target,
                        help="how the expert picks its object (ScriptedGraspExpert's target)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Args.out)
    args = Args(**vars(parser.parse_args(argv)))
    if any(sigma < 0 for sigma in args.noises):
        parser.error(f"--noises must be >= 0, got {args.noises}")
    return args


def write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        json.dump(payload, handle, indent=1)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def target_suffix(args: Args) -> str:
    """The file-name suffix of a set, run or row of ``args.expert_target`` (none for the default)."""
    return "" if args.expert_target == "clearance" else f"_{args.expert_target}"


def observation_kwargs() -> dict[str, Any]:
    """The env kwargs every grasping method sees (``qtopt.yml``'s plain entry, as the suite reads them)."""
    return dict(read_hyperparams("qtopt", PLAIN_ID).get("env_kwargs", {}))


def demo_set_for(sigma: float, args: Args) -> tuple[Path, dict[str, Any]]:
    """The set of ``args.demos`` demos at noise ``sigma`` (recorded once), and how its recording went."""
    from dgql_envs.bingrasp.expert import ExecutionNoise, record_demo_set

    shipped = Path(dgql_envs.DEMOS_DIR) / f"bingrasp_{args.demos}.npz"
    if sigma == 0 and shipped.is_file() and args.expert_target == "clearance":
        return shipped, {"recorded": "shipped"}
    path = args.out / "sets" / f"bingrasp_{args.demos}_dart{sigma:g}{target_suffix(args)}.npz"
    info_path = path.with_suffix(".json")
    if not path.is_file():
        wall, cpu = time.perf_counter(), time.process_time()
        noise = ExecutionNoise(sigma) if sigma > 0 else None
        chunks = path.with_name(path.name + ".chunks")
        demo_set = record_demo_set(args.demos, seed=0, noise=noise, chunk_dir=chunks, chunk_size=100,
                                   target=args.expert_target)  # fmt: skip
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        demo_set.save(path)
        remove_chunks(chunks)
        write_json(info_path, {"wall_s": wall, "cpu_s": cpu, "demos_per_wall_s": args.demos / wall,
                               "cpu_s_per_demo": cpu / args.demos, **dict(demo_set.extras)})  # fmt: skip
    return path, json.loads(info_path.read_text())


def error_transitions(args: Args, observation: dict[str, Any]) -> Any:
    """Transitions of ``args.error_demos`` noiseless expert demos of scenes in no set (their states and actions)."""
    from dgql_envs.bingrasp.expert import record_demo_set

    path = args.out / "sets" / f"expert_{args.error_demos}_from{args.error_seed}{target_suffix(args)}.npz"
    if not path.is_file():
        record_demo_set(args.error_demos, seed=args.error_seed, progress=False, target=args.expert_target).save(path)
    return demo_transitions(path, PLAIN_ID, observation)


def open_loop_errors(model: BC, transitions: Any) -> dict[str, Any]:
    """The clone's action against the expert's on the expert's own states (normalized as the clone sees them)."""
    vec_normalize = model.get_vec_normalize_env()
    obs = transitions.observations if vec_normalize is None else vec_normalize.normalize_obs(transitions.observations)
    predicted, _ = model.predict(obs, deterministic=True)
    expert = transitions.actions
    rms = np.sqrt(np.mean((predicted - expert) ** 2, axis=0))
    # The step where the expert starts to close: grip command > 0 after a step with it <= 0.
    starts = np.zeros(len(expert), dtype=bool)
    for index in range(1, len(expert)):
        same_demo = transitions.demo_index[index] == transitions.demo_index[index - 1]
        starts[index] = same_demo and expert[index, 4] > 0 and expert[index - 1, 4] <= 0
    return {
        "rms_error": {name: round(float(value), 4) for name, value in zip(DIM_NAMES, rms, strict=True)},
        "grip_sign_agrees": round(float(np.mean((predicted[:, 4] > 0) == (expert[:, 4] > 0))), 4),
        "closes_at_expert_close": round(float(np.mean(predicted[starts, 4] > 0)), 4),
        "steps": len(expert),
    }


def make_bc(entry: dict[str, Any], env: gym.Env, demos: Path, seed: int, observation: dict[str, Any],
            variant: str) -> BC:  # fmt: skip
    """The BC of the ``bc.yml`` entry as the grasping suite builds it (``make_bc``), with the variant's change."""
    kwargs = model_kwargs(entry, drop=("demos", "gradient_steps", "demo_env_id"))
    if variant == "sign":
        kwargs["policy_kwargs"] = {**kwargs.get("policy_kwargs", {}), "sign_dims": SIGN_DIMS}
    bc_env: Any = env
    normalize = normalize_kwargs(entry)
    if normalize is not None:
        bc_env = VecNormalize(DummyVecEnv([lambda: env]), **normalize)
    return BC(entry["policy"], bc_env, demos=demos, seed=seed, device="cpu", demo_env_id=PLAIN_ID,
              demo_env_kwargs=observation, labels="executed" if variant == "executed" else "expert",
              **kwargs)  # fmt: skip


def run_one(sigma: float, variant: str, seed: int, args: Args, observation: dict[str, Any],
            errors_of: Any) -> dict[str, Any]:  # fmt: skip
    """Train and measure one clone; the result as stored in ``OUT/runs/``."""
    path, recording = demo_set_for(sigma, args)
    demo_set = load_demos(path)
    entry = read_hyperparams("bc", PLAIN_ID)
    steps = args.offline_steps or int(entry["n_timesteps"]) * int(entry["gradient_steps"])
    cpu = time.process_time()
    model = make_bc(entry, gym.make(PLAIN_ID, **observation), path, seed, observation, variant)
    model.pretrain(steps)
    train_cpu = time.process_time() - cpu
    errors = open_loop_errors(model, errors_of)
    cpu = time.process_time()
    result = final_evaluation(model, gym.make(PLAIN_ID, **observation), scenes=args.scenes,
                              first_seed=args.first_seed, demo_seeds=[d.reset_seed for d in demo_set])  # fmt: skip
    return {
        "sigma": sigma, "variant": variant, "seed": seed, "expert_target": args.expert_target,
        "demos": len(demo_set), "demo_file": str(path),
        "labels": "expert_actions" if demo_set.has_expert_actions and variant != "executed" else "actions",
        "offline_steps": steps, "final_eval": result.record(), "open_loop": errors,
        "train_cpu_s": round(train_cpu, 1), "eval_cpu_s": round(time.process_time() - cpu, 1),
        "recording": {key: recording.get(key) for key in ("expert_success_rate", "demos_per_wall_s",
                                                          "cpu_s_per_demo", "recorded") if key in recording},
        "mean_demo_length": float(demo_set.lengths.mean()),
    }  # fmt: skip


def table(results: list[dict[str, Any]]) -> str:
    """One row per (demos, expert target, noise, variant): success per seed and mean, the open-loop error,
    the recording."""
    rows = [
        "| demos | expert target | execution noise sigma | BC variant | BC updates | seeds | "
        "held-out success per seed (mean ± std) | scenes | expert success while recording | mean demo length | "
        "clone RMS error dx/dy/dz/dyaw (expert states) | "
        "grip sign agrees | closes at the expert's close | CPU-s per run (train + eval) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[int, str, float, str, int], list[dict[str, Any]]] = {}
    for result in results:
        key = (result["demos"], result.get("expert_target", "clearance"), result["sigma"], result["variant"],
               result["offline_steps"])  # fmt: skip
        groups.setdefault(key, []).append(result)
    for (demos, target, sigma, variant, updates), runs in sorted(groups.items()):
        runs.sort(key=lambda r: r["seed"])
        success = [r["final_eval"]["success"] for r in runs]
        rms = np.mean([[r["open_loop"]["rms_error"][n] for n in DIM_NAMES[:4]] for r in runs], axis=0)
        rate = runs[0]["recording"].get("expert_success_rate", "shipped")
        cpu = np.mean([r["train_cpu_s"] + r["eval_cpu_s"] for r in runs])
        rows.append(
            f"| {demos} | {target} | {sigma:g} | {variant} | {updates:,} | {len(runs)} | "
            f"{', '.join(f'{s:.3f}' for s in success)} "
            f"({np.mean(success):.3f} ± {np.std(success):.3f}) | {runs[0]['final_eval']['scenes']} | {rate} | "
            f"{runs[0]['mean_demo_length']:.1f} | {' / '.join(f'{x:.3f}' for x in rms)} | "
            f"{np.mean([r['open_loop']['grip_sign_agrees'] for r in runs]):.3f} | "
            f"{np.mean([r['open_loop']['closes_at_expert_close'] for r in runs]):.3f} | {cpu:.0f} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(1)
    observation = observation_kwargs()
    errors_of = error_transitions(args, observation)
    runs = args.out / "runs"
    for seed in args.seeds:
        for variant in args.variants:
            for sigma in args.noises:
                demos = "" if args.demos == Args.demos else f"__demos{args.demos}"  # the first runs' names
                steps = "" if args.offline_steps is None else f"__updates{args.offline_steps}"
                path = runs / f"sigma{sigma:g}__{variant}__seed{seed}{demos}{steps}{target_suffix(args)}.json"
                if path.is_file():
                    continue
                result = run_one(sigma, variant, seed, args, observation, errors_of)
                write_json(path, result)
                success, train, evaluation = (
                    result["final_eval"]["success"],
                    result["train_cpu_s"],
                    result["eval_cpu_s"],
                )
                print(
                    f"sigma {sigma:g} {variant} seed {seed}: success {success:.3f} "
                    f"(train {train} CPU-s, eval {evaluation} CPU-s)",
                    flush=True,
                )
    results = [json.loads(p.read_text()) for p in sorted(runs.glob("*.json"))]
    text = table(results)
    (args.out / "dart_noise.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
