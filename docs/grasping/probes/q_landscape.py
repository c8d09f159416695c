"""The critic's landscape over the action box at true-start states (an analysis record, not a package tool).

For each model: at the first ``--states`` validation scenes (seeds from 2,000,000, true start, no
replay) compare Q_1 at the model's CEM-greedy action with Q_1 at ``--samples`` uniform actions of the
[-1, 1]^6 box. Returns on BinGrasp lie in [0, 1] (reward 1 once, at a successful terminate), so a
critic above 1 anywhere overestimates. Run from the repository root:

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python docs/grasping/probes/q_landscape.py \
        docs/grasping/models/cql__demos100__seed0.zip docs/grasping/models/dgql__demos100__seed1.zip
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

import dgql_envs  # noqa: F401 (registers the ids)
from dgql_sb3.experiments.hyperparams import read_hyperparams
from dgql_sb3.experiments.probes.stage_probe import ALGOS, NormalizedObservations, algo_of
from dgql_sb3.qtopt import QTOpt

ROWS = (
    "Q(CEM greedy)", "max over the uniform samples", "99th percentile", "median", "fraction with Q > 1",
    "fraction with Q < 0", "max, terminate half (a[5] > 0)", "median, terminate half", "median, other half",
)  # fmt: skip


def landscape(path: Path, states: int, samples: int, scene_start: int) -> np.ndarray:
    model = ALGOS[algo_of(path)].load(path, device="cpu")
    if not isinstance(model, QTOpt):
        raise SystemExit(f"{path} is not a QT-Opt / CQL-QT-Opt model")
    kwargs = read_hyperparams("qtopt", "DGQL/BinGraspState-v0").get("env_kwargs", {})
    env = NormalizedObservations(gym.make("DGQL/BinGraspState-v0", **kwargs), path.with_suffix(".vecnormalize.pkl"))
    actions = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, size=(samples, 6)), dtype=th.float32)
    terminate = actions[:, 5].numpy() > 0
    rows = []
    for i in range(states):
        obs, _ = env.reset(seed=scene_start + i)
        obs_tensor, _ = model.policy.obs_to_tensor(obs)
        greedy, _ = model.predict(obs, deterministic=True)
        with th.no_grad():
            q = model.q_net(obs_tensor.repeat(samples, 1), actions)[0].numpy()
            q_greedy = float(model.q_net(obs_tensor, th.as_tensor(greedy[None], dtype=th.float32))[0, 0])
        rows.append([
            q_greedy, q.max(), np.quantile(q, 0.99), np.median(q), (q > 1).mean(), (q < 0).mean(),
            q[terminate].max(), np.median(q[terminate]), np.median(q[~terminate]),
        ])  # fmt: skip
    return np.array(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", type=Path, help="saved QT-Opt / CQL-QT-Opt models (.zip)")
    parser.add_argument("--states", type=int, default=10, help="true-start states (validation scenes)")
    parser.add_argument("--samples", type=int, default=20000, help="uniform actions per state")
    parser.add_argument("--scene-start", type=int, default=2_000_000, help="first validation scene seed")
    args = parser.parse_args()
    th.set_num_threads(1)
    for path in args.models:
        values = landscape(path, args.states, args.samples, args.scene_start)
        print(f"{path}: {args.states} true starts from scene {args.scene_start:,}, "
              f"{args.samples:,} uniform actions each")
        for name, column in zip(ROWS, values.T):
            print(f"  {name:32s} {column.mean():8.3f}  (std over states {column.std():.3f})")


if __name__ == "__main__":
    main()
