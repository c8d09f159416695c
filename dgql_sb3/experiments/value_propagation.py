"""The value-propagation study (paper Figures 1 and 4a): DGQL against its base algorithm on every gridworld.

Two base algorithms, each with and without DGQL: tabular Q-learning (the paper's "standard
Q-learning", :class:`dgql_sb3.QLearning`) and DQN. DGQL runs twice, once per way of deciding a
curriculum stage: ``evaluation`` (greedy evaluation episodes after every training episode,
Algorithm 1) and ``training`` (the last 10 training episodes that started at the stage, no extra
episodes). Every hyperparameter comes from ``hyperparams/qlearning.yml`` and ``hyperparams/dqn.yml``
(plain ids for the baselines, ``...Replay-v0`` ids for DGQL, whose ``CurriculumCallback`` entry
gives beta, the evaluation schedule and the window); the script adds only the study's budgets.

Run: ``python -m dgql_sb3.experiments.value_propagation`` (``make study``: the paper's Figure 1, Q-learning
on all four layouts, 5 seeds; the Q-learning baselines' 200,000 steps run through
:mod:`dgql_sb3.qlearning.fast`, which gives the same numbers as :class:`dgql_sb3.QLearning` stepping the
env, ``--reference-qlearning``). ``--algorithms dqn --out docs/value_propagation_dqn`` (``make study-dqn``)
runs DQN on the three shipped layouts, whose gradient steps take most of its ~25 minutes here; ``--full``
adds DQN on the 40-cell line grid; ``--algorithms qlearning dqn`` runs both into one table. ``--quick``
is a smoke run. Writes, under ``--out``:

- ``value_propagation.md``: env steps to success >= 0.8 from the true start, every env step
  counted in one total (policy steps + replayed steps + stage-evaluation steps) with its parts, and
  Q-error at equal env steps;
- ``value_propagation.png``: per layout and algorithm, mean |Q - Q*| and true-start success against
  env steps, median and interquartile band over seeds;
- ``value_propagation.json``: every measurement of every run;
- ``value_propagation_summary.json``: one entry per layout x method x stage check (see :func:`summary_entries`).

Success from the true start is measured by one greedy episode (the envs and the greedy policies
are deterministic) every ``--measure-every`` policy steps; those measurements draw the curves and
are not counted as any method's env steps. A run stops early once it has been solved at three
measurements in a row after ``--min-steps`` policy steps.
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
import yaml

SOLVED = 0.8
ALGORITHMS = ("qlearning", "dqn")
ALGORITHM_NAMES = {"qlearning": "Q-learning", "dqn": "DQN"}
STAGE_CHECKS = ("evaluation", "training")
SHIPPED_LAYOUTS = ("DGQL/RoomsGrid-v0", "DGQL/LineGrid-v0", "DGQL/MazeGrid-v0")


@dataclass
class Args:
    """Settings of the study; every field is a command-line flag (``--dqn-budget 50000``), its docstring the help."""

    layouts: tuple[str, ...] = (*SHIPPED_LAYOUTS, "DGQL/LineGrid-v0:length=40")
    """gridworld ids; ``id:key=value`` makes a variant, e.g. ``DGQL/LineGrid-v0:length=40`` (its own
    shortest-path demo and a time limit of twice its cells)"""
    algorithms: tuple[str, ...] = ("qlearning",)
    """base algorithms, each run plain and with DGQL: qlearning (the paper's "standard Q-learning", Figure 1;
    `make study`), dqn (DQN on the shipped layouts, ~25 minutes here; `make study-dqn` writes
    docs/value_propagation_dqn/)"""
    full: bool = False
    """run DQN on every layout too (by default DQN runs on the shipped layouts only, which keeps
    `make study` short; the 40-cell line grid adds about 15 minutes of DQN)"""
    seeds: int = 5
    """seeds per method, layout and stage check (seeds 0 .. n-1)"""
    qlearning_budget: int = 200_000
    """policy steps at most of every Q-learning run (the bound reported when a run never solves)"""
    dqn_budget: int = 150_000
    """policy steps at most of every DQN run (the bound reported when a run never solves)"""
    min_steps: int = 10_000
    """policy steps every run makes before it may stop early (the horizon of the Q-error table)"""
    measure_every: int = 250
    """policy steps between Q-error and true-start success measurements"""
    exploration_steps: int = 0
    """DQN only: steps over which epsilon decays from 1 to its final value; 0 takes them from the YAML
    (exploration_fraction * n_timesteps), whatever the budget"""
    workers: int = 2
    """parallel processes (one run each)"""
    reference_qlearning: bool = False
    """run the Q-learning baselines through dgql_sb3.QLearning and the gym env, step by step (by default
    they run through dgql_sb3.qlearning.fast, the same run on the gridworld's transition table: the same
    numbers, about 50 times faster)"""
    reference_dqn: bool = False
    """run DQN as SB3's DQN class (by default a subclass with a leaner greedy action, gradient step and
    target update for one-hot gridworld observations: the same numbers, bit for bit, in less time)"""
    out: Path = Path("docs")
    """folder for the table, plot and JSON files"""
    quick: bool = False
    """a smoke run: the first layout, 2 seeds, tiny budgets (for tests)"""
    from_json: str = ""
    """train nothing: rebuild the tables, plot and summary under --out from the runs in this
    value_propagation.json (written by an earlier run of the study)"""


@dataclass(frozen=True)
class Job:
    """One training run: ``algorithm`` on ``layout``, with DGQL when ``stage_checks`` is not ``"none"``."""

    layout: str
    algorithm: str
    stage_checks: str
    seed: int


@dataclass
class RunResult:
    """The measurements of one training run, one entry per measurement."""

    layout: str
    algorithm: str
    stage_checks: str
    """"evaluation" or "training" for DGQL, "none" for the base algorithm"""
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
    def method(self) -> str:
        """``"DGQL+DQN"``, ``"DQN"``, ``"DGQL+Q-learning"`` or ``"Q-learning"``."""
        name = ALGORITHM_NAMES[self.algorithm]
        return name if self.stage_checks == "none" else f"DGQL+{name}"

    @property
    def env_steps(self) -> np.ndarray:
        """Policy steps + replayed steps at every measurement."""
        return np.asarray(self.timesteps) + np.asarray(self.replay_steps)

    @property
    def total_steps(self) -> np.ndarray:
        """Every env step: policy + replayed + stage-evaluation steps at every measurement."""
        return self.env_steps + np.asarray(self.eval_steps)


# -- hyperparameters ----------------------------------------------------------------------------------------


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


def yaml_entry(algorithm: str, env_id: str) -> dict[str, Any]:
    """The ``hyperparams/<algorithm>.yml`` entry of ``env_id``; raises ``KeyError`` naming the file if absent."""
    from dgql_sb3.zoo import HYPERPARAMS_DIR

    path = HYPERPARAMS_DIR / f"{algorithm}.yml"
    config = yaml.safe_load(path.read_text())
    if env_id not in config:
        raise KeyError(f"{path} has no entry for {env_id!r}")
    return dict(config[env_id])


@dataclass(frozen=True)
class Hyperparameters:
    """What one run takes from the YAML: algorithm kwargs, env kwargs and the curriculum's kwargs."""

    policy: str
    algorithm_kwargs: dict[str, Any]
    env_kwargs: dict[str, Any]
    curriculum_kwargs: dict[str, Any] | None
    exploration_steps: float


def hyperparameters(algorithm: str, env_id: str, dgql: bool) -> Hyperparameters:
    """Split the YAML entry (``...Replay-v0`` id for DGQL) into what the study passes where."""
    entry = yaml_entry(algorithm, env_id.replace("-v0", "Replay-v0") if dgql else env_id)
    policy = entry.pop("policy")
    n_timesteps = float(entry.pop("n_timesteps"))
    env_kwargs = dict(entry.pop("env_kwargs", {}) or {})
    callbacks = entry.pop("callback", []) or []
    curriculum = None
    for item in callbacks:
        (name, kwargs), = item.items()
        if name.endswith("CurriculumCallback"):
            curriculum = dict(kwargs)
    if dgql and curriculum is None:
        raise ValueError(f"hyperparams/{algorithm}.yml: the DGQL entry of {env_id} names no CurriculumCallback")
    exploration_steps = float(entry.get("exploration_fraction", 0.0)) * n_timesteps
    return Hyperparameters(policy, entry, env_kwargs, curriculum, exploration_steps)


# -- one run ------------------------------------------------------------------------------------------------


def _algorithm_kwargs(params: Hyperparameters, budget: int, args: Args) -> dict[str, Any]:
    """The YAML's algorithm kwargs, with epsilon's decay kept at the YAML's steps whatever the budget."""
    algorithm_kwargs = dict(params.algorithm_kwargs)
    exploration_steps = args.exploration_steps or params.exploration_steps
    if "exploration_fraction" in algorithm_kwargs:
        algorithm_kwargs["exploration_fraction"] = min(1.0, exploration_steps / budget)
    return algorithm_kwargs


def _record(
    result: RunResult, args: Args, timesteps: int, replay: int, evals: int, stage: int, error: float, success: float
) -> bool:
    """Append one measurement to ``result``; False once the run may stop (solved at 3 measurements in a row)."""
    result.timesteps.append(timesteps)
    result.replay_steps.append(replay)
    result.eval_steps.append(evals)
    result.stage.append(stage)
    result.q_error.append(error)
    result.success.append(success)
    if timesteps >= args.min_steps and min(result.success[-3:]) >= SOLVED:
        result.stopped_solved = True
        return False
    return True


def _make_dqn_class() -> type:
    """SB3's DQN, leaner for one-hot (``Discrete``) observations: the same actions and updates, bit for bit.

    ``DQN.predict`` goes through ``policy.predict``, which switches every module to eval mode, converts
    and one-hot encodes the observation and checks its shape on every call: most of the time of the
    study's 10-episode stage evaluations. This ``predict`` draws the same epsilon-greedy random numbers,
    feeds the Q-network the same one-hot row (a row of an identity matrix, the same float32 values as
    ``F.one_hot(...).float()``) and takes the same argmax; between gradient steps (the parameters'
    versions unchanged) a state's greedy action is looked up instead of recomputed. Anything else (a
    batch of observations, other spaces) goes to ``DQN.predict``. The gradient step (``train``) and the
    target's Polyak step (``_on_step``) do SB3's arithmetic without its per-step overheads, and the policy
    skips SB3's train/eval mode switches, which change nothing in an MLP (``--reference-dqn`` runs SB3's
    ``DQN`` itself; ``benchmarks/bench_study_dqn.py`` compares the two).
    """
    import torch as th
    from gymnasium import spaces
    from stable_baselines3 import DQN
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.dqn.policies import DQNPolicy, QNetwork

    modeless = (th.nn.Linear, th.nn.ReLU, th.nn.Tanh, th.nn.Sequential, th.nn.Flatten, FlattenExtractor, QNetwork,
                DQNPolicy)  # fmt: skip

    class ModelessPolicy(DQNPolicy):
        """SB3's DQN ``MlpPolicy``, whose train/eval mode switch is skipped when no module depends on it.

        SB3 switches the mode twice per env step (eval to act, train to learn), walking every module each
        time; linear layers and ReLUs compute the same in both modes (no dropout, no batch norm).
        """

        def set_training_mode(self, mode: bool) -> None:
            if getattr(self, "_modeless", False):
                return  # every module computes the same in either mode
            super().set_training_mode(mode)
            self._modeless = all(isinstance(module, modeless) for module in self.modules())

    class DiscreteObservationDQN(DQN):
        policy_aliases = {**DQN.policy_aliases, "MlpPolicy": ModelessPolicy}

        def _setup_model(self) -> None:
            super()._setup_model()
            self._one_hot = (
                th.eye(int(self.observation_space.n)) if isinstance(self.observation_space, spaces.Discrete) else None
            )
            self._greedy_cache: dict[int, np.ndarray] = {}
            self._greedy_cache_key: tuple[int, ...] = ()
            # the parameters, listed once (``Module.parameters()`` walks every module on each call); the
            # optimizer and ``load_state_dict`` update these tensors in place
            self._q_parameters = list(self.q_net.parameters())
            self._all_parameters = list(self.policy.parameters())
            self._polyak_pairs = ([p.data for p in self._q_parameters],
                                  [p.data for p in self.q_net_target.parameters()])  # fmt: skip

        def _excluded_save_params(self) -> list[str]:
            return [*super()._excluded_save_params(), "_one_hot", "_greedy_cache", "_greedy_cache_key",
                    "_polyak_pairs", "_q_parameters", "_all_parameters"]  # fmt: skip

        def predict(  # type: ignore[override]
            self,
            observation: np.ndarray,
            state: tuple[np.ndarray, ...] | None = None,
            episode_start: np.ndarray | None = None,
            deterministic: bool = False,
        ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
            if self._one_hot is None or not isinstance(observation, np.ndarray) or observation.shape != (1,):
                return super().predict(observation, state, episode_start, deterministic)
            # DQN.predict draws from the global generator: the same draw keeps the same run.
            if not deterministic and np.random.rand() < self.exploration_rate:  # noqa: NPY002
                return np.array([self.action_space.sample()]), state
            key = tuple(p._version for p in self._q_parameters)
            if key != self._greedy_cache_key:
                self._greedy_cache, self._greedy_cache_key = {}, key
            cell = int(observation[0])
            action = self._greedy_cache.get(cell)
            if action is None:
                with th.no_grad():
                    action = self.q_net.q_net(self._one_hot[cell : cell + 1]).argmax(dim=1).numpy()
                self._greedy_cache[cell] = action
            return action.copy(), state

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            """``DQN.train``'s gradient steps, op for op (the same samples, targets, loss, clipping and Adam
            step), without its per-call overheads: the observation preprocessing (a row of the identity
            matrix is the one-hot vector) and the features extractor's flatten."""
            if self._one_hot is None or self._vec_normalize_env is not None:
                return super().train(gradient_steps, batch_size)
            self.policy.set_training_mode(True)
            self._update_learning_rate(self.policy.optimizer)
            q_net, q_target, optimizer = self.q_net.q_net, self.q_net_target.q_net, self.policy.optimizer
            parameters = self._all_parameters
            losses = []
            for _ in range(gradient_steps):
                data = self.replay_buffer.sample(batch_size)  # type: ignore[union-attr]
                discounts = data.discounts if data.discounts is not None else self.gamma
                with th.no_grad():
                    next_q = q_target(self._one_hot[data.next_observations.long().flatten()]).max(dim=1)[0]
                    target = data.rewards + (1 - data.dones) * discounts * next_q.reshape(-1, 1)
                current = th.gather(q_net(self._one_hot[data.observations.long().flatten()]), dim=1,
                                    index=data.actions.long())  # fmt: skip
                loss = th.nn.functional.smooth_l1_loss(current, target)
                losses.append(loss.item())
                optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(parameters, self.max_grad_norm)
                optimizer.step()
            self._n_updates += gradient_steps
            self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
            self.logger.record("train/loss", np.mean(losses))

        def _on_step(self) -> None:
            """``DQN._on_step`` with the target's Polyak update as two ``_foreach`` ops (the same arithmetic,
            element by element, as ``polyak_update``'s per-tensor ``mul_`` and ``add``)."""
            if self._one_hot is None or self.batch_norm_stats:
                return super()._on_step()
            self._n_calls += 1
            if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
                online, target = self._polyak_pairs
                with th.no_grad():
                    th._foreach_mul_(target, 1 - self.tau)
                    th._foreach_add_(target, online, alpha=self.tau)
            self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
            self.logger.record("rollout/exploration_rate", self.exploration_rate)

    return DiscreteObservationDQN


def train_one(job: Job, args: Args) -> RunResult:
    """Train ``job`` and measure it every ``args.measure_every`` policy steps."""
    if job.algorithm == "qlearning" and job.stage_checks == "none" and not args.reference_qlearning:
        return train_qlearning_baseline_on_table(job, args)
    import gymnasium as gym
    import torch
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

    import dgql_envs
    from dgql_envs.make_demos import gridworld_demo_set
    from dgql_sb3.callbacks import CurriculumCallback, SuccessEvalCallback, q_error, q_values
    from dgql_sb3.qlearning import QLearning

    torch.set_num_threads(1)
    dgql = job.stage_checks != "none"
    env_id, layout_kwargs = parse_layout(job.layout)
    params = hyperparameters(job.algorithm, env_id, dgql)
    env_kwargs: dict[str, Any] = dict(layout_kwargs)
    if env_kwargs:  # a variant (e.g. a longer line grid): its own demo and time limit
        demos: Any = gridworld_demo_set(env_id, env_kwargs=env_kwargs)
        limit = gym.make(env_id, **env_kwargs).unwrapped.default_max_episode_steps  # type: ignore[attr-defined]
        env_kwargs["max_episode_steps"] = limit
    else:
        demos = dgql_envs.shipped_demos(dgql_envs.GRIDWORLDS[env_id][2])
    env = gym.make(env_id, demos=demos, **params.env_kwargs, **env_kwargs) if dgql else gym.make(env_id, **env_kwargs)
    budget = args.qlearning_budget if job.algorithm == "qlearning" else args.dqn_budget
    algorithm_kwargs = _algorithm_kwargs(params, budget, args)
    if job.algorithm == "qlearning":
        algorithm_class: type = QLearning
    else:
        from stable_baselines3 import DQN

        algorithm_class = DQN if args.reference_dqn else _make_dqn_class()
    model = algorithm_class(params.policy, env, seed=job.seed, **algorithm_kwargs)
    curriculum = (
        CurriculumCallback(**{**(params.curriculum_kwargs or {}), "stage_check": job.stage_checks})
        if dgql
        else None
    )
    true_start = BaseAlgorithm._wrap_env(gym.make(env_id, **env_kwargs))  # no demos: the true start
    true_start.seed(job.seed + 20_000)
    result = RunResult(job.layout, job.algorithm, job.stage_checks, job.seed)
    base = env.unwrapped
    states = base.non_terminal_states()  # type: ignore[attr-defined]
    q_star = base.optimal_q(model.gamma)[states]  # type: ignore[attr-defined]

    class Recorder(BaseCallback):
        """Called after every true-start evaluation (``SuccessEvalCallback(callback_after_eval=...)``)."""

        def _on_step(self) -> bool:
            assert self.parent is not None and self.training_env is not None
            return _record(
                result, args, self.num_timesteps,
                curriculum.replay_steps() if curriculum else 0,
                curriculum.eval_steps if curriculum else 0,
                curriculum.stage if curriculum else 0,
                q_error(q_values(self.model, states), q_star),
                self.parent.last_success,  # type: ignore[attr-defined]
            )  # fmt: skip

    measure = SuccessEvalCallback(true_start, args.measure_every, n_eval_episodes=1, callback_after_eval=Recorder())
    start = time.perf_counter()
    model.learn(budget, callback=[c for c in (curriculum, measure) if c is not None])
    result.seconds = time.perf_counter() - start
    return result


def train_qlearning_baseline_on_table(job: Job, args: Args) -> RunResult:
    """A plain Q-learning run of :func:`train_one` through :func:`dgql_sb3.qlearning.fast.q_learning_on_table`.

    The same run and measurements as ``train_one`` with ``--reference-qlearning`` (the same seed, draws,
    updates and stopping rule, so the same numbers; ``tests/test_fast_qlearning.py`` compares them):
    every ``measure_every`` steps, before that step's update, the greedy policy's one episode from the
    true start (deterministic, so it is the success rate) and the Q-error.
    """
    import gymnasium as gym

    import dgql_envs  # noqa: F401  (registers the ids)
    from dgql_sb3.callbacks import q_error
    from dgql_sb3.qlearning.fast import greedy_reaches_goal, q_learning_on_table

    env_id, layout_kwargs = parse_layout(job.layout)
    params = hyperparameters(job.algorithm, env_id, dgql=False)
    base: Any = gym.make(env_id, **layout_kwargs).unwrapped  # type: ignore[arg-type]
    registered = gym.spec(env_id).max_episode_steps  # every gridworld id has one
    limit: int = base.default_max_episode_steps if layout_kwargs or registered is None else registered
    algorithm_kwargs = _algorithm_kwargs(params, args.qlearning_budget, args)
    states = base.non_terminal_states()
    q_star = base.optimal_q(algorithm_kwargs.get("gamma", 0.99))[states]
    transitions, start_state, goal = base.transitions, base.start_state, base.goal_state
    result = RunResult(job.layout, job.algorithm, job.stage_checks, job.seed)

    def measure(timesteps: int, q_table: np.ndarray) -> bool:
        success = float(greedy_reaches_goal(q_table, transitions, start_state, goal, limit))
        return _record(result, args, timesteps, 0, 0, 0, q_error(q_table[states], q_star), success)

    start = time.perf_counter()
    q_learning_on_table(
        transitions, start_state, goal, limit, args.qlearning_budget, seed=job.seed, callback=measure,
        callback_every=args.measure_every, **algorithm_kwargs,
    )  # fmt: skip
    result.seconds = time.perf_counter() - start
    return result


def _run(job_and_args: tuple[Job, Args]) -> RunResult:
    return train_one(*job_and_args)


def jobs(args: Args) -> list[Job]:
    """Every run of the study: per algorithm and layout, the baseline and DGQL with each stage check."""
    return [
        Job(layout, algorithm, checks, seed)
        for algorithm in args.algorithms
        for layout in args.layouts
        if algorithm != "dqn" or args.full or args.quick or layout in SHIPPED_LAYOUTS
        for checks in ("none", *STAGE_CHECKS)
        for seed in range(args.seeds)
    ]


# -- tables -------------------------------------------------------------------------------------------------


def steps_to_solve(run: RunResult, held: int = 1) -> tuple[int, int, int] | None:
    """(policy steps, replay steps, stage-evaluation steps) at the first measurement with success >= 0.8.

    With ``held > 1``: the first of ``held`` measurements in a row with success >= 0.8 (a transient
    success does not count).
    """
    for i in range(len(run.success) - held + 1):
        if min(run.success[i : i + held]) >= SOLVED:
            return run.timesteps[i], run.replay_steps[i], run.eval_steps[i]
    return None


@dataclass(frozen=True)
class GroupCost:
    """The env steps a group of runs (one layout, method, stage check) needed to solve, medians over seeds.

    A run that never solved counts at its last measurement (its budget), so where more than half did
    not solve (``is_bound``) the medians are lower bounds.
    """

    solved: int
    seeds: int
    total: float
    """policy + replay + stage-evaluation steps"""
    env_steps: float
    """policy + replay steps"""
    replay: float
    evals: float
    low: float
    high: float
    """min and max of the total over the solved seeds (nan where none solved)"""
    held_total: float
    """the total to the first of three measurements in a row with success >= 0.8"""
    held_solved: int

    @property
    def is_bound(self) -> bool:
        return self.seeds - self.solved > self.seeds / 2


def group_cost(group: list[RunResult]) -> GroupCost:
    """Medians of the env steps to solve over ``group``'s seeds (see :class:`GroupCost`)."""
    parts = []
    for run in group:
        solved = steps_to_solve(run)
        t, r, e = solved if solved else (run.timesteps[-1], run.replay_steps[-1], run.eval_steps[-1])
        parts.append((t + r + e, t + r, r, e, solved is not None))
    table = np.array(parts, dtype=np.float64)
    solved_totals = table[table[:, 4] == 1, 0]
    low, high = (solved_totals.min(), solved_totals.max()) if len(solved_totals) else (np.nan, np.nan)
    total, env_steps, replay, evals = np.median(table[:, :4], axis=0)
    held = [steps_to_solve(run, held=3) for run in group]
    held_totals = [sum(h) if h else run.total_steps[-1] for h, run in zip(held, group)]
    return GroupCost(
        int(table[:, 4].sum()), len(group), total, env_steps, replay, evals, low, high,
        float(np.median(held_totals)), sum(h is not None for h in held),
    )  # fmt: skip


def _groups(runs: list[RunResult]) -> dict[tuple[str, str, str], list[RunResult]]:
    """Runs keyed by (layout, algorithm, stage check), in the order they first appear."""
    groups: dict[tuple[str, str, str], list[RunResult]] = {}
    for run in sorted(runs, key=lambda r: (r.algorithm != "qlearning", r.stage_checks != "none", r.seed)):
        groups.setdefault((run.layout, run.algorithm, run.stage_checks), []).append(run)
    return groups


def _steps_cell(cost: GroupCost) -> str:
    if cost.is_bound:
        return f">= {cost.total:,.0f} (budget)"
    cell = f"{cost.total:,.0f} [{cost.low:,.0f}, {cost.high:,.0f}]"
    unsolved = cost.seeds - cost.solved
    return cell + (f" ({unsolved} unsolved counted at their budget)" if unsolved else "")


def _ratio_cell(baseline: GroupCost, dgql: GroupCost, held: bool = False) -> str:
    def bound(cost: GroupCost) -> bool:
        return cost.seeds - (cost.held_solved if held else cost.solved) > cost.seeds / 2

    if bound(dgql):
        return "n/a (DGQL unsolved)"
    ratio = baseline.held_total / dgql.held_total if held else baseline.total / dgql.total
    return f"{'>= ' if bound(baseline) else ''}{ratio:.1f}x"


def cost_table(runs: list[RunResult], args: Args) -> list[str]:
    """The markdown table of env steps to solve, one row per layout x method x stage check."""
    lines = [
        "| layout | method | stage checks | solved | all env steps | policy + replay | of which replay "
        "| stage evals | baseline / DGQL | all env steps, held | baseline / DGQL, held |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups = _groups(runs)
    for (layout, algorithm, checks), group in groups.items():
        cost = group_cost(group)
        baseline = group_cost(groups[(layout, algorithm, "none")]) if (layout, algorithm, "none") in groups else None
        ratio = _ratio_cell(baseline, cost) if checks != "none" and baseline else ""
        held_ratio = _ratio_cell(baseline, cost, held=True) if checks != "none" and baseline else ""
        lines.append(
            f"| {layout} | {group[0].method} | {checks} | {cost.solved}/{cost.seeds} | {_steps_cell(cost)} "
            f"| {cost.env_steps:,.0f} | {cost.replay:,.0f} | {cost.evals:,.0f} | {ratio} "
            f"| {cost.held_total:,.0f} ({cost.held_solved}/{cost.seeds}) | {held_ratio} |"
        )
    return lines


def q_error_table(runs: list[RunResult], args: Args) -> list[str]:
    """Median Q-error at equal env steps (policy + replay), one row per layout x method x stage check."""
    checkpoints = [c for c in (1_000, 2_500, 5_000, 10_000) if c <= args.min_steps]
    lines = [
        "| layout | method | stage checks | " + " | ".join(f"{c:,} env steps" for c in checkpoints) + " |",
        "|---|---|---|" + "---|" * len(checkpoints),
    ]
    for (layout, _, checks), group in _groups(runs).items():
        cells = []
        for c in checkpoints:
            values = [float(np.interp(c, r.env_steps, r.q_error)) for r in group if r.env_steps[-1] >= c]
            cells.append(f"{np.median(values):.4f}" if values else "-")
        lines.append(f"| {layout} | {group[0].method} | {checks} | " + " | ".join(cells) + " |")
    return lines


def summarise(runs: list[RunResult], args: Args) -> str:
    """The markdown report."""
    budgets = ", ".join(f"{ALGORITHM_NAMES[a]} {getattr(args, a + '_budget'):,}" for a in args.algorithms)
    names = " and ".join(ALGORITHM_NAMES[a] for a in args.algorithms)
    files = " and ".join(f"`hyperparams/{a}.yml`" for a in args.algorithms)
    lines = [
        f"# Value propagation: DGQL against {names} on the gridworlds",
        "",
        f"Seeds: {args.seeds} per layout, method and stage check. Budgets (policy steps per run): {budgets}. "
        f"Hyperparameters: {files} (plain ids for the baselines, "
        "`...Replay-v0` ids for DGQL). Success is measured from the true start (no replay), one greedy episode "
        f"every {args.measure_every} policy steps (the envs and greedy policies are deterministic); a run stops "
        f"once solved at three measurements in a row after {args.min_steps:,} policy steps.",
        "",
        "*All env steps* = policy steps + replayed steps + stage-evaluation steps (DGQL's greedy episodes at "
        "its stage; 0 with training-episode checks), up to the first measurement with success >= 0.8 from "
        "the true start. Stage checks: *evaluation* = 10 greedy episodes after every training episode "
        "(Algorithm 1); *training* = the last 10 training episodes that started at the stage, exploration "
        "included. *Policy + replay* leaves the stage evaluations out (medians of each column over seeds). "
        "*Baseline / DGQL* divides the baseline's all env steps by DGQL's. *Held*: the same to the first of "
        "three measurements in a row with success >= 0.8, so that a transient success does not count "
        "(seeds that never held it count at their end; in brackets the seeds that held it).",
        "",
        "## Env steps to reach success >= 0.8 from the true start (median [min, max] over seeds)",
        "",
        *cost_table(runs, args),
        "",
        "*(budget)*: more than half of the seeds never reached 0.8 within the budget; unsolved seeds count "
        "at their budget, so the median is a lower bound and so is a ratio marked >=.",
        "",
        "## Mean |Q(s,a) - Q*(s,a)| over non-terminal states at equal env steps (policy + replay; median over seeds)",
        "",
        *q_error_table(runs, args),
        "",
        f"Run time summed over runs: {sum(r.seconds for r in runs) / 60:.1f} minutes (each run's wall clock, "
        "longer than its CPU time when the machine is shared).",
    ]
    return "\n".join(lines) + "\n"


def summary_entries(runs: list[RunResult]) -> list[dict[str, Any]]:
    """``value_propagation_summary.json``: one entry per layout x method x stage check.

    Keys: ``layout``, ``method`` (``"DGQL+Q-learning"``, ``"Q-learning"``, ``"DGQL+DQN"``, ``"DQN"``),
    ``stage_checks`` (``"evaluation"``, ``"training"``, or ``"none"`` for a baseline), ``solved_seeds``,
    ``seeds``, ``median_env_steps`` (policy + replay steps to success >= 0.8 from the true start),
    ``median_replay_steps``, ``median_eval_steps`` (stage-evaluation steps, apart). Unsolved seeds
    count at their budget, so with ``solved_seeds < seeds / 2`` the medians are lower bounds.
    """
    entries = []
    for (layout, _, checks), group in _groups(runs).items():
        cost = group_cost(group)
        entries.append(
            {
                "layout": layout,
                "method": group[0].method,
                "stage_checks": checks,
                "solved_seeds": cost.solved,
                "seeds": cost.seeds,
                "median_env_steps": cost.env_steps,
                "median_replay_steps": cost.replay,
                "median_eval_steps": cost.evals,
            }
        )
    return entries


# -- plot ---------------------------------------------------------------------------------------------------


def plot(runs: list[RunResult], args: Args, path: Path) -> None:
    """Per layout and algorithm: Q-error (top) and true-start success (bottom) against all env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(r.layout, r.algorithm) for r in runs}, key=lambda p: (p[1] != "qlearning", p[0]))
    fig, axes = plt.subplots(2, len(panels), figsize=(max(4 * len(panels), 8), 7), squeeze=False)
    colours = {"none": "tab:orange", "evaluation": "tab:blue", "training": "tab:green"}
    groups = _groups(runs)
    for col, (layout, algorithm) in enumerate(panels):
        for checks, colour in colours.items():
            group = groups.get((layout, algorithm, checks), [])
            if not group:
                continue
            horizon = max(max(r.total_steps[-1] for r in group), args.measure_every + 1)
            grid = np.geomspace(args.measure_every, horizon, 200)
            for row, key in enumerate(("q_error", "success")):
                curves = np.array(
                    [
                        np.interp(grid, r.total_steps, getattr(r, key), right=None if r.stopped_solved else np.nan)
                        for r in group
                    ]
                )
                ok = ~np.any(np.isnan(curves), axis=0)  # only where every seed has data
                if not ok.any():
                    continue
                low, median, high = np.percentile(curves[:, ok], [25, 50, 75], axis=0)
                label = group[0].method + ("" if checks == "none" else f" ({checks} checks)")
                axes[row, col].plot(grid[ok], median, color=colour, label=label)
                axes[row, col].fill_between(grid[ok], low, high, color=colour, alpha=0.2)
        axes[0, col].set_title(f"{layout.removeprefix('DGQL/')}, {ALGORITHM_NAMES[algorithm]}", fontsize=9)
        axes[0, col].set_ylabel("mean |Q - Q*|")
        axes[1, col].set_ylabel("success from true start")
        axes[1, col].set_ylim(-0.05, 1.05)
        for row in range(2):
            axes[row, col].set_xscale("log")
            axes[row, col].set_xlabel("all env steps (replay and stage evals included)")
        axes[0, col].legend(fontsize=7)
    fig.suptitle(f"DGQL vs its base algorithm, median and interquartile range over {args.seeds} seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- command line -------------------------------------------------------------------------------------------


def _field_help() -> dict[str, str]:
    """Each ``Args`` field's docstring (the string right after it in the class body), for ``--help``."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(Args)).body[0].body  # type: ignore[attr-defined]
    helps = {}
    for node, following in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(following, ast.Expr):
            helps[node.target.id] = " ".join(str(following.value.value).split())  # type: ignore[attr-defined]
    return helps


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """The study's ``Args`` from the command line (every field of :class:`Args` is a flag)."""
    parser = argparse.ArgumentParser(
        prog="python -m dgql_sb3.experiments.value_propagation",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    helps = _field_help()
    for f in dataclasses.fields(Args):
        flag, text = "--" + f.name.replace("_", "-"), helps[f.name]
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", help=text)
        elif f.name in ("layouts", "algorithms"):
            choices = ALGORITHMS if f.name == "algorithms" else None
            parser.add_argument(flag, nargs="+", default=list(f.default), choices=choices, help=text)  # type: ignore[arg-type]
        else:
            kind = {"int": int, "float": float, "Path": Path, "str": str}[str(f.type)]
            parser.add_argument(flag, type=kind, default=f.default, help=f"{text} (default: {f.default})")
    namespace = parser.parse_args(argv)
    args = Args(**{**vars(namespace), "layouts": tuple(namespace.layouts), "algorithms": tuple(namespace.algorithms)})
    if args.quick:
        args = dataclasses.replace(
            args, layouts=args.layouts[:1], seeds=2, qlearning_budget=1_000, dqn_budget=1_000, min_steps=1_000,
            measure_every=250,
        )  # fmt: skip
    return args


def main(argv: Sequence[str] | None = None) -> list[RunResult]:
    """Run the study and write its files."""
    args = parse_args(argv)
    command = "python -m dgql_sb3.experiments.value_propagation " + " ".join(sys.argv[1:] if argv is None else argv)
    start = time.perf_counter()
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text())
        runs = [RunResult(**run) for run in saved["runs"]]
        args = dataclasses.replace(args, seeds=max(r.seed for r in runs) + 1, algorithms=tuple(
            a for a in ALGORITHMS if any(r.algorithm == a for r in runs)))  # fmt: skip
        for name in ("qlearning_budget", "dqn_budget", "min_steps", "measure_every"):
            setattr(args, name, int(saved["args"][name]))
        footer = f"\nRebuilt from the runs in `{args.from_json}` by `{command.strip()}`.\n"
    else:
        runs = train_all(args)
        footer = f"\nReproduce: `{command.strip()}` (wall time here {time.perf_counter() - start:.0f} s).\n"
    args.out.mkdir(parents=True, exist_ok=True)
    report = summarise(runs, args) + footer
    _write_atomically(args.out / "value_propagation.md", report)
    plot(runs, args, args.out / "value_propagation.png")
    data = {"args": {k: str(v) for k, v in vars(args).items()}, "runs": [dataclasses.asdict(r) for r in runs]}
    if not args.from_json:
        _write_atomically(args.out / "value_propagation.json", json.dumps(data))
    _write_atomically(args.out / "value_propagation_summary.json", json.dumps(summary_entries(runs), indent=1) + "\n")
    print(report)
    return runs


def cli() -> None:
    """Console script ``dgql-study`` (the runs are written to ``--out``, not returned)."""
    main()


def train_all(args: Args) -> list[RunResult]:
    """Every run of :func:`jobs`, ``args.workers`` at a time, longest first (``--workers 1``: in this process)."""
    todo = sorted(jobs(args), key=lambda job: (job.algorithm != "dqn", job.stage_checks != "evaluation"))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    runs: list[RunResult] = []

    def report(run: RunResult) -> None:
        runs.append(run)
        print(f"done {run.layout} {run.method} {run.stage_checks} {run.seed} in {run.seconds:.0f}s", flush=True)

    if args.workers <= 1:  # every run seeds its own generators, so it runs the same here as in a worker
        for job in todo:
            report(train_one(job, args))
        return runs
    from dgql_sb3.experiments.pool import exit_when_orphaned

    # a worker ends with the study: one of a killed study would go on training its run for nothing
    with multiprocessing.get_context("spawn").Pool(args.workers, exit_when_orphaned, (os.getpid(),)) as pool:
        for run in pool.imap_unordered(_run, [(job, args) for job in todo]):
            report(run)
    return runs


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


if __name__ == "__main__":
    main()
