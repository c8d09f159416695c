"""What a more thorough greedy CEM costs: a greedy env step of a trained DGQL model with three CEM settings.

A greedy step (``predict(obs, deterministic=True)`` plus ``env.step``) is what a curriculum check, a
true-start check, a final evaluation and a deployed policy spend per env step. ``QTOptPolicy.greedy_cem``
changes only its search; exploration steps and the TD target's argmax keep the training CEM (64, 6, 2),
so the gradient steps cost the same. Measured side by side in one run, on the same observations:

1. the greedy action alone, one observation, per CEM setting;
2. a whole greedy episode step on ``DGQL/BinGraspState-v0`` (object-centric, the model's
   ``VecNormalize``), per setting, and its ratio to the training CEM's.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/bench_greedy_cem.py | tee benchmarks/results/greedy_cem.txt

``--quick`` measures fewer steps (a smoke run, not for the results file).
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import torch as th  # noqa: E402

import dgql_envs  # noqa: E402,F401  (registers the ids)
from dgql_sb3 import QTOpt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "docs" / "grasping" / "models" / "dgql__demos100__seed0"
SETTINGS = ((64, 6, 2), (256, 16, 3), (1024, 64, 4))


def greedy_steps(model: QTOpt, normalizer: Any, env: gym.Env[Any, Any], steps: int, seed: int) -> tuple[float, float]:
    """CPU-seconds per greedy env step and per greedy action alone, over ``steps`` steps from scene ``seed`` on."""
    obs, _ = env.reset(seed=seed)
    acting = 0.0
    start = time.process_time()
    for _ in range(steps):
        before = time.process_time()
        action, _ = model.predict(normalizer.normalize_obs(obs), deterministic=True)
        acting += time.process_time() - before
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            seed += 1
            obs, _ = env.reset(seed=seed)
    return (time.process_time() - start) / steps, acting / steps


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    steps = 40 if args.quick else 1500
    model = QTOpt.load(MODEL.with_suffix(".zip"), device="cpu")
    with MODEL.with_suffix(".vecnormalize.pkl").open("rb") as handle:
        normalizer = pickle.load(handle)
    env = gym.make("DGQL/BinGraspState-v0", object_centric=True)
    print(f"# {platform.processor() or platform.machine()}, torch {th.__version__}, one thread; model {MODEL.name} "
          f"([64, 64] heads, 2 critics); {steps} greedy steps per setting, scenes from 2,000,000")  # fmt: skip
    greedy_steps(model, normalizer, env, 20, 2_000_000)  # warm-up
    rows = []
    for setting in SETTINGS:
        model.policy.greedy_cem = setting
        rows.append((setting, *greedy_steps(model, normalizer, env, steps, 2_000_000)))
    env.close()
    base = rows[0][1]
    print("| greedy CEM (samples, elites, iterations) | action alone, ms | greedy env step, ms | step / (64, 6, 2)'s |")
    print("|---|---|---|---|")
    for setting, step, acting in rows:
        print(f"| {setting} | {1000 * acting:.2f} | {1000 * step:.2f} | {step / base:.2f}x |")
    for setting, step, _ in rows[1:]:
        print(f"greedy env step with CEM {setting} / with (64, 6, 2): {step / base:.2f}x")


if __name__ == "__main__":
    main()
