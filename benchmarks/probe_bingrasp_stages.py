"""What each BinGrasp curriculum stage asks of the policy: fixed open-loop policies after the replay.

    OMP_NUM_THREADS=1 python benchmarks/probe_bingrasp_stages.py

At each stage (K = 15, replay noise 0.05, the shipped 100 demos, 30 starts from seeds 1000+), the
success of: terminating at once, and of N steps up with the gripper closed followed by terminate.
The table is in docs/bingrasp.md ("Training DGQL on it").
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import dgql_envs  # noqa: F401

LIFT_CLOSED = np.array([0, 0, 1, 0, 1, -1], dtype=np.float32)
TERMINATE = np.array([0, 0, 0, 0, 1, 1], dtype=np.float32)


def success_after_lifts(env: gym.Env, lifts: int, starts: int) -> float:
    successes = 0.0
    for i in range(starts):
        env.reset(seed=1000 + i)
        ended = False
        for _ in range(lifts):
            _, _, terminated, truncated, _ = env.step(LIFT_CLOSED)
            if terminated or truncated:
                ended = True
                break
        if not ended:
            successes += float(env.step(TERMINATE)[1])
    return successes / starts


def main() -> None:
    lifts = (0, 1, 2, 3, 5, 8)
    print("| stage | terminate now | " + " | ".join(f"lift x{n}" for n in lifts[1:]) + " |")
    for stage in (14, 13, 12, 11, 10, 8):
        env = gym.make("DGQL/BinGraspStateReplay-v0", num_stages=15, curriculum_stage=stage, replay_noise=0.05)
        rates = [success_after_lifts(env, n, 30) for n in lifts]
        print(f"| {stage} | " + " | ".join(f"{rate:.2f}" for rate in rates) + " |", flush=True)
        env.close()


if __name__ == "__main__":
    main()
