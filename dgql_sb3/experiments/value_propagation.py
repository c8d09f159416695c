"""The value-propagation study (paper Figures 1 and 4a): DGQL+DQN versus plain DQN on every gridworld.

Run: ``python -m dgql_sb3.experiments.value_propagation`` (defaults: all layouts, 5 seeds, about
15-25 minutes on 2 cores). ``--quick`` runs a tiny smoke version. Writes, under ``--out``:

- ``value_propagation.png``: per layout, (a) mean |Q - Q*| over non-terminal states and (b) success
  from the true start, both against env steps (DGQL's replayed steps included), median over
  seeds with an interquartile band;
- ``value_propagation.md``: the table of env steps to reach success >= 0.8 from the true start,
  with replayed steps shown separately, and Q-error at equal env steps;
- ``value_propagation.json``: every measurement of every run.

Both methods use the same DQN hyperparameters (`hyperparams/dqn.yml`, gridworld entries); DGQL adds
the demo curriculum (one shortest-path demo, K = shortest path + 1, beta = 0.8, paper A.1.1).
Env steps are policy steps plus replayed steps; the env steps spent in curriculum evaluations are
counted and reported in their own column (the success-from-the-true-start measurements that draw the
curves are not part of either method and are not counted).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SOLVED = 0.8


@dataclass
class Args:
    """Settings of the study; every field is a command-line flag (``--dqn-budget 50000``)."""

    layouts: tuple[str, ...] = ("DGQL/RoomsGrid-v0", "DGQL/LineGrid-v0", "DGQL/MazeGrid-v0")
    """gridworld ids; ``id:key=value`` makes a variant, e.g. ``DGQL/LineGrid-v0:length=40``"""
    seeds: int = 5
    dgql_budget: int = 10_000
    """policy steps of each DGQL run"""
    dqn_budget: int = 150_000
    """policy steps of each plain DQN run (also the lower bound reported when DQN never solves)"""
    measure_every: int = 250
    """policy steps between Q-error and true-start success measurements, up to the DGQL budget
    (10x sparser after it)"""
    curriculum_eval_every_episodes: int = 1
    """DGQL evaluates its stage after every this many training episodes (Algorithm 1: 1); 0 = use
    --curriculum-eval-freq instead"""
    curriculum_eval_freq: int = 100
    """policy steps between stage evaluations when not per episode, and at stage 0"""
    n_eval_episodes: int = 10
    """episodes per curriculum evaluation"""
    true_start_episodes: int = 1
    """episodes per true-start measurement: the gridworlds and the greedy policy are deterministic,
    so one episode from the fixed start decides success"""
    threshold: float = SOLVED
    replay_noise: float = 0.1
    exploration_steps: int = 10_000
    """steps over which epsilon decays from 1 to 0.1, equal for both methods whatever their budget"""
    workers: int = 2
    out: Path = Path("docs")
    quick: bool = False
    """a smoke run: 1 layout, 2 seeds, tiny budgets (for tests)"""


# The DQN settings shared by both methods (kept equal to hyperparams/dqn.yml's gridworld entries).
DQN_KWARGS: dict[str, Any] = dict(
    learning_rate=1e-3,
    buffer_size=50_000,
    learning_starts=200,
    batch_size=64,
    gamma=0.99,
    train_freq=1,
    gradient_steps=1,
    # Polyak target updates every step: value moves one cell back per few hundred steps, without the
    # instability of frequent hard copies.
    target_update_interval=1,
    tau=0.02,
    exploration_initial_eps=1.0,
    exploration_final_eps=0.1,
    policy_kwargs=dict(net_arch=[64, 64]),
)


@dataclass
class RunResult:
    """The measurements of one training run."""

    layout: str
    method: str
    seed: int
    timesteps: list[int] = field(default_factory=list)
    replay_steps: list[int] = field(default_factory=list)
    eval_steps: list[int] = field(default_factory=list)
    q_error: list[float] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    stage: list[int] = field(default_factory=list)
    seconds: float = 0.0
    stopped_solved: bool = False
    """stopped before its budget because it stayed solved (its curves are held at the last value)"""

    @property
    def env_steps(self) -> np.ndarray:
        return np.asarray(self.timesteps) + np.asarray(self.replay_steps)


def parse_layout(layout: str) -> tuple[str, dict[str, int]]:
    """``"DGQL/LineGrid-v0:length=40"`` -> ``("DGQL/LineGrid-v0", {"length": 40})`` (integer kwargs)."""
    env_id, _, rest = layout.partition(":")
    kwargs = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not value.lstrip("-").isdigit():
            raise ValueError(f"layout kwargs are written key=integer, e.g. DGQL/LineGrid-v0:length=40; got {item!r}")
        kwargs[key] = int(value)
    return env_id, kwargs


def train_one(layout: str, method: str, seed: int, budget: int, args: Args) -> RunResult:
    """Train DQN (``method="dqn"``) or DGQL+DQN (``"dgql"``) on ``layout`` and measure it."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

    import dgql_envs
    from dgql_envs.make_demos import gridworld_demo_set
    from dgql_sb3.callbacks import CurriculumCallback, QErrorCallback, evaluate_success

    torch.set_num_threads(1)
    env_id, layout_kwargs = parse_layout(layout)
    env_kwargs: dict[str, Any] = dict(layout_kwargs)
    if env_kwargs:  # a variant (e.g. a longer line grid): its own demo and time limit
        demos: Any = gridworld_demo_set(env_id, env_kwargs=env_kwargs)
        limit = gym.make(env_id, **env_kwargs).unwrapped.default_max_episode_steps  # type: ignore[attr-defined]
        env_kwargs = {**env_kwargs, "max_episode_steps": limit}
    else:
        demos = dgql_envs.shipped_demos(dgql_envs.GRIDWORLDS[env_id][2])
    if method == "dgql":
        env = gym.make(env_id, demos=demos, replay_noise=args.replay_noise, **env_kwargs)
    else:
        env = gym.make(env_id, **env_kwargs)
    kwargs = dict(DQN_KWARGS, exploration_fraction=min(1.0, args.exploration_steps / budget))
    model = DQN("MlpPolicy", env, seed=seed, **kwargs)
    true_start = BaseAlgorithm._wrap_env(gym.make(env_id, **env_kwargs))  # no demos: the true start
    true_start.seed(seed + 20_000)
    result = RunResult(layout, method, seed)
    curriculum = (
        CurriculumCallback(
            args.threshold, args.curriculum_eval_freq, args.n_eval_episodes,
            eval_every_episodes=args.curriculum_eval_every_episodes or None,
        )
        if method == "dgql"
        else None
    )
    q_callback = QErrorCallback(eval_freq=budget + 1)  # measured by the recorder below

    class Recorder(BaseCallback):
        def _on_step(self) -> bool:
            every = args.measure_every * (1 if self.num_timesteps <= args.dgql_budget else 10)
            if self.n_calls % every == 0:
                result.timesteps.append(self.num_timesteps)
                result.replay_steps.append(curriculum.replay_steps() if curriculum else 0)
                result.eval_steps.append(curriculum.eval_steps if curriculum else 0)
                result.stage.append(curriculum.stage if curriculum else 0)
                result.q_error.append(q_callback.measure())
                result.success.append(evaluate_success(self.model, true_start, args.true_start_episodes)[0])
                # Past the DGQL horizon a run that stays solved has nothing left to show: stop it.
                if self.num_timesteps > args.dgql_budget and min(result.success[-3:]) >= SOLVED:
                    result.stopped_solved = True
                    return False
            return True

    callbacks: list[BaseCallback] = [c for c in (curriculum, q_callback, Recorder()) if c is not None]
    start = time.perf_counter()
    model.learn(budget, callback=callbacks)
    result.seconds = time.perf_counter() - start
    return result


def _run(job: tuple[str, str, int, int, Args]) -> RunResult:
    return train_one(*job)


def steps_to_solve(run: RunResult) -> tuple[int, int, int] | None:
    """(policy steps, replay steps, curriculum-eval steps) at the first measurement with success >= 0.8."""
    for t, r, e, s in zip(run.timesteps, run.replay_steps, run.eval_steps, run.success):
        if s >= SOLVED:
            return t, r, e
    return None


def _median_or_bound(values: list[int | None], bounds: list[int]) -> tuple[float, bool]:
    """Median where an unsolved run counts as its total env steps; True when the median is a lower bound."""
    filled = [bound if v is None else v for v, bound in zip(values, bounds)]
    median = float(np.median(filled))
    unsolved = sum(v is None for v in values)
    return median, unsolved > len(values) / 2


def summarise(runs: list[RunResult], args: Args) -> str:
    """The markdown report: steps-to-solve table and Q-error at equal env steps."""
    lines = [
        "# Value propagation: DGQL+DQN vs DQN on the gridworlds",
        "",
        f"Seeds: {args.seeds} per method and layout. DQN budget {args.dqn_budget:,} policy steps, DGQL budget "
        f"{args.dgql_budget:,} policy steps. Success is measured from the true start (no replay), "
        f"{args.true_start_episodes} greedy episode(s) every {args.measure_every} policy steps up to "
        f"{args.dgql_budget:,}, then every {10 * args.measure_every} (the envs and the greedy policy are "
        "deterministic, so one episode decides). "
        "*Env steps* = policy steps + replayed steps. Curriculum-evaluation steps (DGQL's stage checks, "
        f"{args.n_eval_episodes} episodes after every "
        + (f"{args.curriculum_eval_every_episodes} training episode(s)" if args.curriculum_eval_every_episodes
           else f"{args.curriculum_eval_freq} steps")
        + ", as in Algorithm 1) are shown apart, and the last column also gives the ratio with them counted "
        "as DGQL's cost.",
        "",
        "## Env steps to reach success >= 0.8 from the true start (median [min, max] over seeds)",
        "",
        "| layout | method | solved | env steps (incl. replay) | of which replay | curriculum-eval steps "
        "| DQN / DGQL | same, eval steps counted |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for layout in args.layouts:
        medians = {}
        dgql_with_eval = float("nan")
        for method in ("dgql", "dqn"):
            group = [r for r in runs if r.layout == layout and r.method == method]
            solved = [steps_to_solve(r) for r in group]
            totals = [None if s is None else s[0] + s[1] for s in solved]
            median, is_bound = _median_or_bound(totals, [int(r.env_steps[-1]) for r in group])
            medians[method] = (median, is_bound)
            got = [t for t in totals if t is not None]
            spread = f" [{min(got):,}, {max(got):,}]" if got else ""
            replay = [s[1] for s in solved if s is not None]
            evals = [s[2] for s in solved if s is not None]
            cell = f">= {median:,.0f} (budget)" if is_bound else f"{median:,.0f}{spread}"
            if not is_bound and len(got) < len(group):
                cell += f" ({len(group) - len(got)} unsolved counted at their budget)"
            if method == "dgql":
                with_eval = [None if s is None else s[0] + s[1] + s[2] for s in solved]
                ends = [int(r.env_steps[-1] + r.eval_steps[-1]) for r in group]
                dgql_with_eval = _median_or_bound(with_eval, ends)[0]
            lines.append(
                f"| {layout} | {'DGQL+DQN' if method == 'dgql' else 'DQN'} | {len(got)}/{len(group)} | {cell} | "
                f"{np.median(replay) if replay else 0:,.0f} | {np.median(evals) if evals else 0:,.0f} | | |"
            )
        dgql_median, dgql_bound = medians["dgql"]
        dqn_median, dqn_bound = medians["dqn"]
        bound = ">= " if dqn_bound else ""
        ratio = "n/a" if dgql_bound else f"{bound}{dqn_median / dgql_median:.1f}x"
        ratio_eval = "n/a" if dgql_bound else f"{bound}{dqn_median / dgql_with_eval:.2f}x"
        lines[-1] = lines[-1][: -len(" | |")] + f" {ratio} | {ratio_eval} |"
    lines += [
        "",
        "Where DQN is marked *(budget)*, more than half of its seeds never reached 0.8 within the budget, so "
        "the budget is a lower bound on its steps and the ratio a lower bound too.",
        "",
        "## Mean |Q(s,a) - Q*(s,a)| over non-terminal states at equal env steps (median over seeds)",
        "",
    ]
    checkpoints = [c for c in (1_000, 2_500, 5_000, 10_000, 20_000) if c <= args.dgql_budget]
    lines.append("| layout | method | " + " | ".join(f"{c:,} steps" for c in checkpoints) + " |")
    lines.append("|---|---|" + "---|" * len(checkpoints))
    for layout in args.layouts:
        for method in ("dgql", "dqn"):
            group = [r for r in runs if r.layout == layout and r.method == method]
            cells = []
            for c in checkpoints:
                values = [float(np.interp(c, r.env_steps, r.q_error)) for r in group if r.env_steps[-1] >= c]
                cells.append(f"{np.median(values):.4f}" if values else "-")
            lines.append(
                f"| {layout} | {'DGQL+DQN' if method == 'dgql' else 'DQN'} | " + " | ".join(cells) + " |"
            )
    seconds = sum(r.seconds for r in runs)
    lines += ["", f"Training time, all runs: {seconds / 60:.1f} CPU-minutes."]
    return "\n".join(lines) + "\n"


def plot(runs: list[RunResult], args: Args, path: Path) -> None:
    """Q-error (top) and true-start success (bottom) against env steps, median and IQR over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(args.layouts), figsize=(4.5 * len(args.layouts), 7), squeeze=False)
    horizon = max(max(r.env_steps[-1] for r in runs), args.measure_every)
    grid = np.geomspace(args.measure_every, horizon, 300)
    for col, layout in enumerate(args.layouts):
        for method, colour in (("dgql", "tab:blue"), ("dqn", "tab:orange")):
            group = [r for r in runs if r.layout == layout and r.method == method]
            for row, key in enumerate(("q_error", "success")):
                curves = np.array(
                    [
                        np.interp(
                            grid, r.env_steps, getattr(r, key), right=None if r.stopped_solved else np.nan
                        )
                        for r in group
                    ]
                )
                ok = ~np.any(np.isnan(curves), axis=0)  # only where every seed has data
                if not ok.any():
                    continue
                low, median, high = np.percentile(curves[:, ok], [25, 50, 75], axis=0)
                ax = axes[row, col]
                ax.plot(grid[ok], median, color=colour, label="DGQL+DQN" if method == "dgql" else "DQN")
                ax.fill_between(grid[ok], low, high, color=colour, alpha=0.25)
        axes[0, col].set_title(layout.removeprefix("DGQL/"))
        axes[0, col].set_ylabel("mean |Q - Q*|")
        axes[1, col].set_ylabel("success from true start")
        axes[1, col].set_ylim(-0.05, 1.05)
        for row in range(2):
            axes[row, col].set_xscale("log")
            axes[row, col].set_xlabel("env steps (replay included)")
        axes[0, col].legend()
    fig.suptitle(f"DGQL vs DQN, median and interquartile range over {args.seeds} seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv: Sequence[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(
        prog="python -m dgql_sb3.experiments.value_propagation",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true")
        elif f.name == "layouts":
            parser.add_argument(flag, nargs="+", default=list(Args.layouts))
        else:
            kind = {"int": int, "float": float, "Path": Path}[str(f.type)]
            parser.add_argument(flag, type=kind, default=f.default)
    namespace = parser.parse_args(argv)
    args = Args(**{**vars(namespace), "layouts": tuple(namespace.layouts)})
    if args.quick:
        args = dataclasses.replace(
            args,
            layouts=args.layouts[:1],
            seeds=2,
            dgql_budget=1_000,
            dqn_budget=1_000,
            measure_every=250,
            curriculum_eval_freq=100,
            n_eval_episodes=3, curriculum_eval_every_episodes=0,
        )
    return args


def main(argv: Sequence[str] | None = None) -> list[RunResult]:
    args = parse_args(argv)
    jobs = [
        (layout, method, seed, args.dgql_budget if method == "dgql" else args.dqn_budget, args)
        for layout in args.layouts
        for method in ("dgql", "dqn")
        for seed in range(args.seeds)
    ]
    jobs.sort(key=lambda job: -job[3])  # longest first, for a balanced pool
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    start = time.perf_counter()
    if args.workers > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            runs = []
            for run in pool.imap_unordered(_run, jobs):
                runs.append(run)
                print(f"done {run.layout} {run.method} seed {run.seed} in {run.seconds:.0f}s", flush=True)
    else:
        runs = [_run(job) for job in jobs]
    args.out.mkdir(parents=True, exist_ok=True)
    report = summarise(runs, args)
    command = "python -m dgql_sb3.experiments.value_propagation " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    report += f"\nReproduce: `{command.strip()}` (wall time here {time.perf_counter() - start:.0f} s).\n"
    (args.out / "value_propagation.md").write_text(report)
    plot(runs, args, args.out / "value_propagation.png")
    (args.out / "value_propagation.json").write_text(
        json.dumps(
            {
                "args": {k: str(v) for k, v in vars(args).items()},
                "runs": [dataclasses.asdict(r) for r in runs],
            }
        )
    )
    print(report)
    return runs


def cli() -> None:
    """Console script ``dgql-study`` (the runs are written to ``--out``, not returned)."""
    main()


if __name__ == "__main__":
    main()
