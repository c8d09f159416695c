"""What a wider critic costs: QT-Opt policy steps per CPU-second with hidden layers 64, 128 and 256 wide.

A policy step here is what DGQL's training loop spends per transition on the state task: the env step,
acting (CEM on the online critic) and one gradient step (batch 64, two critics, the TD target's CEM
argmax over 64 samples per next observation), with the learner keys of ``hyperparams/qtopt.yml``'s
``DGQL/BinGraspState-v0`` entry and only ``net_arch`` changed. Each width gets its own model on its own
env, 300 warm-up steps (random actions, not timed), then ``steps`` timed policy steps; the widths are
measured side by side in one run and one process (one torch thread), so the ratios hold on a busy
machine (CPU time counts only this process).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/bench_critic_width.py | tee benchmarks/results/critic_width.txt

``--quick`` measures fewer steps (a smoke run, not for the results file).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import torch as th  # noqa: E402

import dgql_envs  # noqa: E402,F401  (registers the ids)
from dgql_sb3 import QTOpt  # noqa: E402

WIDTHS = (64, 128, 256)
WARM_UP = 300
#: the learner keys of qtopt.yml's DGQL/BinGraspState-v0 entry (the buffer smaller: it never fills here)
LEARNER: dict[str, Any] = dict(learning_rate=3e-4, batch_size=64, gamma=0.97, tau=0.005, exploration_fraction=0.1,
               exploration_initial_eps=0.5, exploration_final_eps=0.1, buffer_size=20_000)  # fmt: skip


def steps_per_cpu_second(width: int, steps: int) -> float:
    """Policy steps per CPU-second of QT-Opt with ``[width, width]`` heads, after ``WARM_UP`` untimed steps."""
    env = gym.make("DGQL/BinGraspState-v0", object_centric=True)
    model = QTOpt("MlpPolicy", env, learning_starts=WARM_UP, policy_kwargs=dict(net_arch=[width, width]),
                  seed=0, device="cpu", **LEARNER)  # fmt: skip
    model.learn(WARM_UP + 20)  # the warm-up and the first gradient steps
    start = time.process_time()
    model.learn(steps, reset_num_timesteps=False)
    elapsed = time.process_time() - start
    env.close()
    return steps / elapsed


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    steps = 60 if args.quick else 2000
    print(f"# {platform.processor() or platform.machine()}, torch {th.__version__}, one thread; "
          f"DGQL/BinGraspState-v0 (object-centric), QT-Opt batch 64, {steps} timed policy steps per width")  # fmt: skip
    rates = {width: steps_per_cpu_second(width, steps) for width in WIDTHS}
    print("| critic hidden layers | policy steps per CPU-second | / [64, 64]'s |")
    print("|---|---|---|")
    for width, rate in rates.items():
        print(f"| [{width}, {width}] | {rate:.1f} | {rate / rates[64]:.2f}x |")
    for width in WIDTHS[1:]:
        print(f"[{width}, {width}] / [64, 64] policy steps per CPU-second: {rates[width] / rates[64]:.2f}x")


if __name__ == "__main__":
    main()
