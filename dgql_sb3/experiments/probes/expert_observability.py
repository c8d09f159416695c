"""Can a clone read the scripted expert's action from what it observes? Fits with and without its hidden state.

``python -m dgql_sb3.experiments.probes.expert_observability [--train 300] [--test 100] [--steps 8000]
[--seeds 0 1 2] [--noise 0] [--expert-target clearance] [--out docs/grasping/probes/expert_observability]``

BC on BinGrasp fits the expert's motion on the expert's own states with an RMS error of 0.2-0.4
action units (``dart_noise``'s table), and its clones arrive at the grasp pose in a third of the
scenes at best. The expert (:class:`dgql_envs.bingrasp.expert.ScriptedGraspExpert`) acts on more
than the observation holds: the arm controller's target (it moves the target, not the grip point;
the two differ by the tracking lag, a velocity the observation does not carry), its phase and the
steps spent in it (above, descend, close, lift, terminate), and the plan it chose at the reset (the
object and the yaw with the most finger clearance). This probe records expert episodes, keeps those
hidden quantities beside each observation, and fits the same small regressor to the expert's action
from the observation alone and from the observation plus each hidden quantity, on the expert's
states of scenes ``0 .. train-1``, measured on scenes ``train .. train+test-1``:

* ``obs``: the observation every grasping method sees (the object-centric state of ``qtopt.yml``);
* ``+ previous action``: what a clone with a one-step history has (BC-RNN's short history, the
  frame stack's last action);
* ``+ previous obs and action``: a two-step history;
* ``+ controller target``: the target's offset from the grip point (position and yaw);
* ``+ phase``: the phase one-hot and its step count;
* ``+ plan``: the planned object's offset, the planned yaw's, the grasp height's;
* ``+ all hidden``: controller target, phase and plan.

A quantity whose row falls far below ``obs`` is one the expert acts on and the observation does
not show: a clone cannot learn that part of the expert from single observations, however many demos
it is given. Inputs are standardized on the training states; the regressor is a ``[256, 256]``
ReLU MLP with Adam (lr 1e-3, batch 256) on the MSE of all six action dimensions, ``--steps`` updates;
each fit is repeated for ``--seeds``. The table (test RMS error per motion dimension, grip-sign
agreement, and the grip sign at the expert's close steps) goes to stdout and ``OUT/table_noise<N>[_nearest].md``,
the numbers to ``OUT/results_noise<N>[_nearest].json``; the recorded episodes are cached in ``OUT/episodes_*.npz``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from dgql_envs.bingrasp.env import MAX_TRANSLATION, MAX_YAW
from dgql_envs.bingrasp.expert import EXPERT_TARGETS, ExecutionNoise, ScriptedGraspExpert
from dgql_sb3.experiments.hyperparams import read_hyperparams
from dgql_sb3.experiments.probes.dart_noise import DIM_NAMES, PLAIN_ID, write_json

PHASES = ("above", "descend", "close", "lift", "terminate")
#: The hidden quantities kept beside each observation, and their widths.
HIDDEN = {"controller": 4, "phase": len(PHASES) + 1, "plan": 5}
#: Input sets of the fits: name -> the parts joined to the observation.
INPUT_SETS = {
    "obs": (),
    "+ previous action": ("previous_action",),
    "+ previous obs and action": ("previous_obs", "previous_action"),
    "+ controller target": ("controller",),
    "+ phase": ("phase",),
    "+ plan": ("plan",),
    "+ all hidden": ("controller", "phase", "plan"),
}


@dataclass
class Args:
    train: int = 300
    test: int = 100
    steps: int = 8000
    seeds: tuple[int, ...] = (0, 1, 2)
    noise: float = 0.0
    target: str = "clearance"
    out: Path = Path("docs/grasping/probes/expert_observability")


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=int, default=Args.train, help="expert episodes to fit on (scenes 0 on)")
    parser.add_argument("--test", type=int, default=Args.test, help="expert episodes to measure on (the next scenes)")
    parser.add_argument("--steps", type=int, default=Args.steps, help="regressor updates per fit")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(Args.seeds), help="regressor seeds")
    parser.add_argument("--noise", type=float, default=Args.noise, help="DART execution noise while recording")
    parser.add_argument("--expert-target", choices=EXPERT_TARGETS, default=Args.target,
                        help="how the expert picks its object (ScriptedGraspExpert's target)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Args.out)
    ns = parser.parse_args(argv)
    if ns.train < 1 or ns.test < 1 or ns.steps < 1:
        parser.error(f"--train, --test and --steps must be >= 1, got {ns.train}, {ns.test}, {ns.steps}")
    if ns.noise < 0:
        parser.error(f"--noise must be >= 0, got {ns.noise}")
    return Args(ns.train, ns.test, ns.steps, tuple(ns.seeds), ns.noise, ns.expert_target, ns.out)


def hidden_state(env: Any, expert: ScriptedGraspExpert) -> dict[str, np.ndarray]:
    """What the expert's next action depends on beyond the observation (read before it acts)."""
    plan = expert._plan
    assert plan is not None
    grip = env.grip_position
    controller = np.r_[(env.target_position - grip) / MAX_TRANSLATION, (env.target_yaw - env.grip_yaw) / MAX_YAW]
    phase = np.zeros(len(PHASES) + 1)
    phase[PHASES.index(expert._phase)] = 1.0
    phase[-1] = expert._phase_steps / 40.0
    target = env.task.object_positions()[plan.index]
    height = (plan.grasp_z - grip[2]) / MAX_TRANSLATION
    plan_features = np.r_[(target - grip) / MAX_TRANSLATION, plan.yaw - env.grip_yaw, height]
    return {"controller": controller, "phase": phase, "plan": plan_features}


def record(first_seed: int, episodes: int, noise: float, target: str, cache: Path) -> dict[str, np.ndarray]:
    """Steps of ``episodes`` expert episodes from scene ``first_seed`` on (cached in ``cache``), successful or not."""
    if cache.is_file():
        with np.load(cache) as data:
            return dict(data)
    env = gym.make(PLAIN_ID, **dict(read_hyperparams("qtopt", PLAIN_ID).get("env_kwargs", {})))
    base: Any = env.unwrapped
    execution = ExecutionNoise(noise) if noise > 0 else None
    rows: dict[str, list[Any]] = {"obs": [], "previous_obs": [], "previous_action": [], "label": [],
                                         "episode": [], "success": [], **{name: [] for name in HIDDEN}}  # fmt: skip
    for offset in range(episodes):
        seed = first_seed + offset
        obs, _ = env.reset(seed=seed)
        expert = ScriptedGraspExpert(base, target)
        expert.reset()
        rng = execution.rng(seed) if execution is not None else None
        previous_obs, previous_action = obs, np.zeros(6, dtype=np.float32)
        done, start = False, len(rows["obs"])
        reward: Any = 0.0
        while not done:
            hidden = hidden_state(base, expert)
            label = expert.act()
            action = label if rng is None else execution.perturb(label, rng)  # type: ignore[union-attr]
            for name, value in (("obs", obs), ("previous_obs", previous_obs), ("previous_action", previous_action),
                                ("label", label), *hidden.items()):  # fmt: skip
                rows[name].append(np.asarray(value, dtype=np.float32))
            rows["episode"].append(np.int64(seed))
            previous_obs, previous_action = obs, np.asarray(action, dtype=np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        rows["success"].extend([np.float32(reward > 0)] * (len(rows["obs"]) - start))
    env.close()
    data = {name: np.stack(values) for name, values in rows.items()}
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(f".{cache.stem}.tmp.npz")
    np.savez_compressed(tmp, **data)
    tmp.replace(cache)
    return data


def inputs(data: dict[str, np.ndarray], parts: tuple[str, ...]) -> np.ndarray:
    return np.concatenate([data["obs"], *(data[part] for part in parts)], axis=1)


def close_starts(data: dict[str, np.ndarray]) -> np.ndarray:
    """Steps where the expert starts to close (its grip label turns positive within an episode)."""
    label, episode = data["label"], data["episode"]
    starts = np.zeros(len(label), dtype=bool)
    starts[1:] = (episode[1:] == episode[:-1]) & (label[1:, 4] > 0) & (label[:-1, 4] <= 0)
    return starts


def fit(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, steps: int, seed: int) -> np.ndarray:
    """A ``[256, 256]`` MLP fitted to ``train_y`` by MSE; its predictions on ``test_x``."""
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    mean, std = train_x.mean(axis=0), train_x.std(axis=0) + 1e-6
    x = th.as_tensor((train_x - mean) / std, dtype=th.float32)
    y = th.as_tensor(train_y, dtype=th.float32)
    net = th.nn.Sequential(th.nn.Linear(x.shape[1], 256), th.nn.ReLU(), th.nn.Linear(256, 256), th.nn.ReLU(),
                           th.nn.Linear(256, y.shape[1]))  # fmt: skip
    optimizer = th.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        batch = th.as_tensor(rng.integers(0, len(x), 256))
        loss = th.nn.functional.mse_loss(net(x[batch]), y[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        return net(th.as_tensor((test_x - mean) / std, dtype=th.float32)).numpy()


def measure(predicted: np.ndarray, data: dict[str, np.ndarray]) -> dict[str, Any]:
    label = data["label"]
    predicted = np.clip(predicted, -1.0, 1.0)  # the action space, as a clone's policy clips
    rms = np.sqrt(np.mean((predicted - label) ** 2, axis=0))
    starts = close_starts(data)
    return {
        "rms": {name: float(value) for name, value in zip(DIM_NAMES, rms, strict=True)},
        "grip_sign_agrees": float(np.mean((predicted[:, 4] > 0) == (label[:, 4] > 0))),
        "closes_at_expert_close": float(np.mean(predicted[starts, 4] > 0)),
    }


def table(results: dict[str, list[dict[str, Any]]], steps: dict[str, int], args: Args) -> str:
    rows = [
        f"Expert episodes: {args.train} to fit ({steps['train']} steps), {args.test} to measure ({steps['test']} "
        f"steps), expert target {args.target}, execution noise {args.noise:g}; {args.steps} updates per fit, "
        f"seeds {list(args.seeds)} "
        "(mean ± std over seeds).",
        "",
        "| regressor input | test RMS error dx | dy | dz | dyaw | grip sign agrees | grip > 0 at the expert's close |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, runs in results.items():
        cells = []
        for dim in DIM_NAMES[:4]:
            values = [run["rms"][dim] for run in runs]
            cells.append(f"{np.mean(values):.3f} ± {np.std(values):.3f}")
        for key in ("grip_sign_agrees", "closes_at_expert_close"):
            values = [run[key] for run in runs]
            cells.append(f"{np.mean(values):.3f} ± {np.std(values):.3f}")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(1)
    cpu = time.process_time()
    expert = "" if args.target == "clearance" else f"_{args.target}"
    tag = f"noise{args.noise:g}{expert}"
    train = record(0, args.train, args.noise, args.target, args.out / f"episodes_{tag}_0_{args.train}.npz")
    # The measured episodes are the expert's own (noiseless), on scenes the fit never saw.
    test = record(args.train, args.test, 0.0, args.target,
                  args.out / f"episodes_noise0{expert}_{args.train}_{args.test}.npz")  # fmt: skip
    record_cpu = time.process_time() - cpu
    results: dict[str, list[dict[str, Any]]] = {}
    for name, parts in INPUT_SETS.items():
        results[name] = []
        for seed in args.seeds:
            predicted = fit(inputs(train, parts), train["label"], inputs(test, parts), args.steps, seed)
            results[name].append(measure(predicted, test))
        print(f"{name}: dx RMS {np.mean([r['rms']['dx'] for r in results[name]]):.3f}", flush=True)
    steps = {"train": len(train["obs"]), "test": len(test["obs"])}
    text = table(results, steps, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"table_{tag}.md").write_text(text + "\n")
    write_json(args.out / f"results_{tag}.json", {
        "args": {"train": args.train, "test": args.test, "steps": args.steps, "seeds": list(args.seeds),
                 "noise": args.noise, "expert_target": args.target},
        "steps": steps, "train_success": float(train["success"].mean()), "results": results,
        "record_cpu_s": round(record_cpu, 1), "cpu_s": round(time.process_time() - cpu, 1),
    })  # fmt: skip
    print(text)


if __name__ == "__main__":
    main()
