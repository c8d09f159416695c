"""Would an operational-space controller of our own, in numpy on MuJoCo's functions, meet 1.5x physics?

    OMP_NUM_THREADS=1 python benchmarks/bench_osc_cost.py | tee benchmarks/results/osc_cost.txt

Times, on BinGrasp's model, one OSC evaluation as a per-substep controller would run it (site
Jacobian with ``mj_jacSite``, the arm's mass matrix from ``mj_fullM``, the 6x6 operational-space
inertia, a PD wrench, gravity and Coriolis terms from ``qfrc_bias``; nullspace term left out, so
this is a lower bound) against one ``mj_step`` of the same model, interleaved. The weld drive
(``docs/bingrasp.md``) was chosen because this overhead alone is a large fraction of the physics.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dgql_envs.bingrasp._robosuite import mujoco  # noqa: E402
from dgql_envs.bingrasp.env import BinGraspEnv  # noqa: E402


def main(rounds: int = 20, per_round: int = 250) -> None:
    env = BinGraspEnv(observation="state", arm_drive="robosuite_osc")
    env.reset(seed=0)
    model, data, site = env._model, env._data, env._grip_site
    arm = np.array([model.jnt_dofadr[model.joint(name).id] for name in env._robot.robot_joints])
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    full = np.zeros((model.nv, model.nv))
    target = data.site_xpos[site].copy()
    kp = 300.0

    def osc_torques() -> np.ndarray:
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        jac = np.vstack([jacp, jacr])[:, arm]
        mujoco.mj_fullM(model, full, data.qM)
        inverse_mass = np.linalg.inv(full[np.ix_(arm, arm)])
        inertia = np.linalg.inv(jac @ inverse_mass @ jac.T + 1e-6 * np.eye(6))
        error = np.concatenate([target - data.site_xpos[site], np.zeros(3)])
        wrench = inertia @ (kp * error - 2 * np.sqrt(kp) * (jac @ data.qvel[arm]))
        return jac.T @ wrench + data.qfrc_bias[arm]

    controller = physics = 0.0
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(per_round):
            osc_torques()
        controller += time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(per_round):
            mujoco.mj_step(model, data)
        physics += time.perf_counter() - start
    n = rounds * per_round
    print(f"numpy OSC per substep {1e6 * controller / n:6.1f} us   mj_step {1e6 * physics / n:6.1f} us   "
          f"control step >= {1 + controller / physics:.2f}x physics (target <= 1.5x)")  # fmt: skip
    print(f"# load average: {os.getloadavg()}")


if __name__ == "__main__":
    main()
