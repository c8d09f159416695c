"""The study's DQN runs (``make study``): SB3's ``DQN`` against the study's lean subclass, side by side.

``dgql_sb3.experiments.value_propagation`` trains DQN through a subclass of SB3's ``DQN`` for one-hot
gridworld observations (a cached greedy action, the gradient step without SB3's preprocessing and
per-step mode switches, the Polyak step as two ``_foreach`` ops). This benchmark runs the same study
jobs both ways in one process, one after the other, and prints each run's CPU seconds and whether
the two runs' measurements (Q-error and true-start success at every measurement, policy, replay and
evaluation steps) are equal bit for bit.

Run on one core:

    OMP_NUM_THREADS=1 python benchmarks/bench_study_dqn.py | tee benchmarks/results/study_dqn.txt
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from dgql_sb3.experiments import value_propagation as vp  # noqa: E402

JOBS = [("DGQL/LineGrid-v0", "none"), ("DGQL/LineGrid-v0", "training"), ("DGQL/MazeGrid-v0", "evaluation")]


def run(job: vp.Job, reference: bool) -> tuple[vp.RunResult, float]:
    args = vp.parse_args(["--workers", "1", *(["--reference-dqn"] if reference else [])])
    start = time.process_time()
    result = vp.train_one(job, args)
    return result, time.process_time() - start


def same(a: vp.RunResult, b: vp.RunResult) -> bool:
    fields = ("timesteps", "replay_steps", "eval_steps", "q_error", "success", "stage")
    return all(getattr(a, name) == getattr(b, name) for name in fields)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    seed = parser.parse_args().seed
    torch.set_num_threads(1)
    print(f"# bench_study_dqn on {platform.node()}: {os.cpu_count()} cores, torch {torch.__version__}, "
          f"torch threads {torch.get_num_threads()}, seed {seed}")  # fmt: skip
    print(f"{'layout':<20} {'stage checks':<12} {'policy steps':>12} {'SB3 DQN CPU s':>14} {'lean CPU s':>11} "
          f"{'speed-up':>9}  identical")  # fmt: skip
    totals = [0.0, 0.0]
    for layout, checks in JOBS:
        job = vp.Job(layout, "dqn", checks, seed)
        reference, reference_s = run(job, reference=True)
        lean, lean_s = run(job, reference=False)
        totals[0] += reference_s
        totals[1] += lean_s
        print(f"{layout:<20} {checks:<12} {reference.timesteps[-1]:>12,} {reference_s:>14.1f} {lean_s:>11.1f} "
              f"{reference_s / lean_s:>8.2f}x  {same(reference, lean)}", flush=True)  # fmt: skip
    print(f"all three: SB3 DQN {totals[0]:.1f} CPU s, lean {totals[1]:.1f} CPU s: lean / SB3 time "
          f"{totals[1] / totals[0]:.2f}, speed-up {totals[0] / totals[1]:.2f}x")  # fmt: skip
    print(f"# load average at the end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
