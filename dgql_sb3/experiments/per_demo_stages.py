"""Per-demo stages against the global stage on the gridworlds: env steps to solve from the true start.

Tabular Q-learning (:class:`dgql_sb3.QLearning`, the settings of ``hyperparams/qlearning.yml``'s
``...Replay-v0`` entries, as in :mod:`dgql_sb3.experiments.value_propagation`) with DGQL's
curriculum decided from training episodes, three ways:

- ``global``: one stage for all demos, moved back once the last ``window`` (10) training episodes
  started at it succeed >= 0.8 (``CurriculumCallback(stage_check="training")``, the YAML's);
- ``global-streak``: one stage, moved back after ``m`` (3) successes in a row of training episodes
  started at it (``window=m, threshold=1``): per-demo's rule without the per-demo state, so that
  the two rows apart tell what keeping a stage per demo adds;
- ``per-demo``: a stage per demo, moved back after ``m`` (3) successes in a row of training
  episodes started at it; demos drawn by work left (``CurriculumCallback(per_demo=True)``).

Two demo sets per layout: ``shipped`` (its one shortest-path demo: every curriculum keeps one stage,
and per-demo equals global-streak) and ``noisy-expert`` (``--demos`` demos from the true start,
each a rollout of the optimal policy taking a random action with probability ``--demo-noise``, so
the demos differ in length and path; the first is the shortest path). Success is measured from the
true start (no replay) by one greedy episode every ``--measure-every`` policy steps; a run stops once
solved at three measurements in a row. Reported: the env steps (policy + replayed; no stage
evaluations exist in any of them) at the first measurement with success >= 0.8, medians over seeds.

Run: ``python -m dgql_sb3.experiments.per_demo_stages`` (3 layouts x 2 demo sets x 3 curricula x 5
seeds, one process); writes ``--out``/``per_demo_stages.json`` and ``per_demo_stages.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import dgql_envs
from dgql_envs.demos import Demo, DemoSet
from dgql_envs.gridworld.base import GridWorldEnv
from dgql_envs.wrappers import effective_kwargs

SOLVED = 0.8
LAYOUTS = ("DGQL/LineGrid-v0", "DGQL/RoomsGrid-v0", "DGQL/MazeGrid-v0")
METHODS = ("global", "global-streak", "per-demo")
DEMO_SETS = ("shipped", "noisy-expert")


@dataclass
class Args:
    """Settings of the comparison; every field is a command-line flag, its docstring the help."""

    layouts: tuple[str, ...] = LAYOUTS
    """gridworld ids"""
    demo_sets: tuple[str, ...] = DEMO_SETS
    """shipped (one shortest-path demo), noisy-expert (--demos demos of differing lengths)"""
    methods: tuple[str, ...] = METHODS
    """curricula to compare: global, global-streak, per-demo"""
    seeds: int = 5
    """seeds per layout, demo set and method (0 .. n-1)"""
    demos: int = 4
    """demos of a noisy-expert set"""
    demo_noise: float = 0.3
    """noisy-expert demos: the chance of a random action at each step"""
    per_demo_successes: int = 3
    """per-demo: successes in a row at a demo's stage that move it back (RFCL's m)"""
    budget: int = 60_000
    """policy steps at most of every run"""
    measure_every: int = 250
    """policy steps between true-start measurements"""
    out: Path = Path("docs")
    """folder for per_demo_stages.json and per_demo_stages.md"""
    quick: bool = False
    """a smoke run: the line grid, 1 seed, a small budget (for tests)"""


def noisy_expert_demo_set(
    env_id: str, n_demos: int, noise: float, seed: int = 0, env_kwargs: dict[str, Any] | None = None
) -> DemoSet:
    """``n_demos`` successful demos of gridworld ``env_id`` from its true start: the shortest path, then
    rollouts of the optimal policy that take a uniformly random action with probability ``noise``.

    Raises:
        ValueError: ``n_demos`` < 1 or ``noise`` outside [0, 1).
    """
    if n_demos < 1 or not 0 <= noise < 1:
        raise ValueError(f"need n_demos >= 1 and noise in [0, 1), got {n_demos}, {noise}")
    env_kwargs = dict(env_kwargs or {})
    env = gym.make(env_id, **env_kwargs)
    base = env.unwrapped
    if not isinstance(base, GridWorldEnv):
        raise ValueError(f"{env_id} is not a DGQL gridworld")
    best_action = base.optimal_q(0.99).argmax(axis=1)
    rng = np.random.default_rng(seed)
    demos: list[Demo] = []
    while len(demos) < n_demos:
        obs, _ = env.reset(seed=seed + len(demos))
        initial_state = base.capture_state()
        shortest = base.shortest_path_actions() if not demos else None
        observations, actions = [obs], []  # type: list[Any], list[int]
        terminated = truncated = False
        while not (terminated or truncated):
            if shortest is not None:
                action = int(shortest[len(actions)])
            else:
                random_action = int(rng.integers(4))
                action = random_action if rng.random() < noise else int(best_action[int(obs)])
            obs, _, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
        if not terminated:  # ran out of time: draw another
            continue
        rewards = np.zeros(len(actions))
        rewards[-1] = 1.0
        demos.append(Demo(np.asarray(actions, dtype=np.int64), rewards, True, seed + len(demos), initial_state,
                          np.asarray(observations, dtype=np.int64)))  # fmt: skip
    env_cls = dgql_envs.GRIDWORLDS[env_id][0]
    return DemoSet(
        env_id=env_id,
        env_kwargs={k: v for k, v in effective_kwargs(env_cls, env_kwargs).items() if k != "render_mode"},
        demos=tuple(demos),
        package_version=dgql_envs.__version__,
    )


@dataclass
class Run:
    """One training run's measurements (one entry per true-start measurement)."""

    layout: str
    demo_set: str
    method: str
    seed: int
    demo_lengths: list[int]
    timesteps: list[int] = field(default_factory=list)
    replay_steps: list[int] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    stage: list[int] = field(default_factory=list)
    start_reached_at: int | None = None
    """env steps (policy + replay) when every demo was at stage 0, if it happened"""
    seconds: float = 0.0

    def steps_to_solve(self) -> int | None:
        """Policy + replay steps at the first measurement with success >= 0.8, or ``None``."""
        for t, r, s in zip(self.timesteps, self.replay_steps, self.success):
            if s >= SOLVED:
                return t + r
        return None


def train_one(layout: str, demo_set: str, method: str, seed: int, args: Args) -> Run:
    """Q-learning + the curriculum (``method``) on ``layout`` with ``demo_set``; measured as it trains."""
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

    from dgql_sb3.callbacks import CurriculumCallback, SuccessEvalCallback
    from dgql_sb3.experiments.value_propagation import hyperparameters
    from dgql_sb3.qlearning import QLearning

    params = hyperparameters("qlearning", layout, dgql=True)
    if demo_set == "shipped":
        demos: Any = dgql_envs.shipped_demos(dgql_envs.GRIDWORLDS[layout][2])
    else:
        demos = noisy_expert_demo_set(layout, args.demos, args.demo_noise, seed=1000 * (seed + 1))
    env = gym.make(layout, demos=demos, **params.env_kwargs)
    model = QLearning(params.policy, env, seed=seed, **params.algorithm_kwargs)
    if method == "per-demo":
        curriculum = CurriculumCallback(per_demo=True, per_demo_successes=args.per_demo_successes)
    elif method == "global-streak":
        curriculum = CurriculumCallback(stage_check="training", window=args.per_demo_successes, threshold=1.0)
    else:
        kwargs = {k: v for k, v in (params.curriculum_kwargs or {}).items() if k in ("threshold", "window")}
        curriculum = CurriculumCallback(stage_check="training", **kwargs)
    true_start = BaseAlgorithm._wrap_env(gym.make(layout))  # no demos: the true start
    true_start.seed(seed + 20_000)
    run = Run(layout, demo_set, method, seed, env.get_wrapper_attr("demo_lengths"))

    class Recorder(BaseCallback):
        """After every true-start measurement: record, and stop once solved three times in a row."""

        def _on_step(self) -> bool:
            assert self.parent is not None
            run.timesteps.append(self.num_timesteps)
            run.replay_steps.append(curriculum.replay_steps())
            run.success.append(float(self.parent.last_success))  # type: ignore[attr-defined]
            run.stage.append(curriculum.stage)
            if run.start_reached_at is None and curriculum.stage == 0:
                run.start_reached_at = self.num_timesteps + curriculum.replay_steps()
            return not (len(run.success) >= 3 and min(run.success[-3:]) >= SOLVED)

    measure = SuccessEvalCallback(true_start, args.measure_every, n_eval_episodes=1, callback_after_eval=Recorder())
    start = time.perf_counter()
    model.learn(args.budget, callback=[curriculum, measure])
    run.seconds = time.perf_counter() - start
    return run


def table(runs: list[Run], args: Args) -> list[str]:
    """One markdown row per layout x demo set x method: medians over seeds of the env steps to solve."""
    lines = [
        "| layout | demos (lengths) | curriculum | solved | env steps to success >= 0.8, median [min, max] "
        "| of which replay | every demo at stage 0 (median env steps) |",
        "|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.layout, run.demo_set, run.method), []).append(run)
    for (layout, demo_set, method), group in groups.items():
        solved = [r.steps_to_solve() for r in group]
        totals = [s if s is not None else r.timesteps[-1] + r.replay_steps[-1] for s, r in zip(solved, group)]
        replay = [r.replay_steps[next((i for i, s in enumerate(r.success) if s >= SOLVED), -1)] for r in group]
        reached = [r.start_reached_at for r in group if r.start_reached_at is not None]
        n_solved = sum(s is not None for s in solved)
        bound = ">= " if len(group) - n_solved > len(group) / 2 else ""
        lengths = sorted({n for r in group for n in r.demo_lengths})
        demos = f"{demo_set} ({len(group[0].demo_lengths)}: {lengths[0]}-{lengths[-1]})" if len(lengths) > 1 else (
            f"{demo_set} (1: {lengths[0]})")  # fmt: skip
        lines.append(
            f"| {layout} | {demos} | {method} | {n_solved}/{len(group)} | {bound}{np.median(totals):,.0f} "
            f"[{min(totals):,}, {max(totals):,}] | {np.median(replay):,.0f} "
            f"| {f'{np.median(reached):,.0f} ({len(reached)}/{len(group)})' if reached else '-'} |"
        )
    return lines


def report(runs: list[Run], args: Args) -> str:
    """The markdown page."""
    return "\n".join([
        "# Per-demo stages against the global stage (gridworlds, tabular Q-learning)",
        "",
        "Command: `python -m dgql_sb3.experiments.per_demo_stages` "
        f"(seeds: {args.seeds}, budget {args.budget:,} policy steps, noisy-expert sets of {args.demos} demos "
        f"with action noise {args.demo_noise}). Q-learning and replay settings: `hyperparams/qlearning.yml`'s "
        "`...Replay-v0` entries (replay_noise 0.1, epsilon 0.1, step size 0.5). *global*: "
        "`CurriculumCallback(stage_check=\"training\", threshold=0.8, window=10)`; *global-streak*: "
        f"`CurriculumCallback(stage_check=\"training\", threshold=1.0, window={args.per_demo_successes})` "
        "(per-demo's rule, one stage); *per-demo*: "
        f"`CurriculumCallback(per_demo=True, per_demo_successes={args.per_demo_successes})`. None runs "
        "stage evaluations, so env steps = policy steps + replayed steps. Success: one greedy episode from "
        f"the true start every {args.measure_every} policy steps (not counted). A seed that never solved "
        "counts at its end; `>=` marks a median that is then a bound.",
        "",
        *table(runs, args),
        "",
    ])


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """The :class:`Args` of a command line."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        if isinstance(default, bool):
            parser.add_argument(flag, action="store_true")
        elif isinstance(default, tuple):
            parser.add_argument(flag, nargs="+", default=list(default))
        else:
            parser.add_argument(flag, type=type(default), default=default)
    namespace: dict[str, Any] = vars(parser.parse_args(argv))
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in namespace.items()}
    args = Args(**values)
    if args.quick:
        args = dataclasses.replace(args, layouts=args.layouts[:1], seeds=1, budget=min(args.budget, 1_000))
    return args


def main(argv: Sequence[str] | None = None) -> list[Run]:
    """Run every (layout, demo set, method, seed), print the table, write the JSON and markdown files."""
    import torch

    torch.set_num_threads(1)
    args = parse_args(argv)
    runs = []
    for layout in args.layouts:
        for demo_set in args.demo_sets:
            for method in args.methods:
                for seed in range(args.seeds):
                    run = train_one(layout, demo_set, method, seed, args)
                    runs.append(run)
                    print(f"{layout} {demo_set} {method} seed {seed}: solved at {run.steps_to_solve()} env steps "
                          f"({run.seconds:.0f} s)", file=sys.stderr, flush=True)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(args).items()}
    (args.out / "per_demo_stages.json").write_text(
        json.dumps({"settings": settings, "runs": [dataclasses.asdict(r) for r in runs]}, indent=1) + "\n"
    )
    page = report(runs, args)
    (args.out / "per_demo_stages.md").write_text(page)
    print(page)
    return runs


if __name__ == "__main__":
    main()
