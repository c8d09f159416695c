"""QT-Opt and DGQL from pixels on BinGrasp: cost per gradient step, policy steps per CPU second, buffer memory.

Everything is measured side by side in one run, on this machine:

1. the CPU time of one QT-Opt gradient step (batch, two heads, the target's CEM argmax) per image
   encoder: SB3's ``NatureCNN`` (the image entries before), DrQ-v2's stem, and
   :class:`dgql_sb3.qtopt.encoders.PixelEncoder` with and without random shifts, at batch 64 and 32;
2. policy steps per CPU second of the recommended entries of ``hyperparams/qtopt.yml``: plain
   QT-Opt on ``DGQL/BinGraspState-v0`` and ``DGQL/BinGrasp-v0``, DGQL (QT-Opt on the ``...Replay-v0``
   ids, stage K-1 throughout, start reuse as the entries say) on both, and the image entries as
   they were (``NatureCNN``, ``[256]``, SB3's replay buffer); then the ratios image / state;
3. the resident memory (RSS) of a full 200,000-transition pixel replay buffer of 64 px frames.

A policy step is one transition the learner sees; its cost includes the env step (rendering for
the image ids), the replay or restore in resets, acting (CEM on the online critic) and one
gradient step (``train_freq=1``). As the issue's measurement: 300 warm-up steps (random actions,
not timed), then ``policy_steps`` timed steps, one process, one torch thread; no curriculum
evaluations. CPU time counts only this process (renderer threads included), so ratios of rows
hold on a busy machine.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_pixels.py | tee benchmarks/results/pixels.txt

``--quick`` shortens every measurement (a smoke run, not for the results file); ``--memory-only``
measures only section 3 (``| tee benchmarks/results/pixels_memory.txt``).
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import time
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from gymnasium import spaces  # noqa: E402
from stable_baselines3.common.buffers import ReplayBuffer  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.torch_layers import NatureCNN  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize  # noqa: E402

import dgql_envs  # noqa: E402
from dgql_envs.bingrasp._robosuite import mujoco  # noqa: E402
from dgql_sb3 import QTOpt  # noqa: E402
from dgql_sb3.buffers import DemoTransitions, PixelDemoMixReplayBuffer  # noqa: E402
from dgql_sb3.experiments.hyperparams import model_kwargs, normalize_kwargs, read_hyperparams  # noqa: E402
from dgql_sb3.pixel_buffer import PixelReplayBuffer  # noqa: E402

STATE_ID, IMAGE_ID = "DGQL/BinGraspState-v0", "DGQL/BinGrasp-v0"
STATE_REPLAY_ID, IMAGE_REPLAY_ID = "DGQL/BinGraspStateReplay-v0", "DGQL/BinGraspReplay-v0"
#: The image entries before this benchmark's encoder: NatureCNN (1.7M parameters with [256]), SB3's buffer.
BEFORE: dict[str, Any] = {
    "policy_kwargs": {"net_arch": [256], "features_extractor_class": NatureCNN},
    "replay_buffer_class": ReplayBuffer,
    "augmentation_pad": 0,
    "buffer_size": 50_000,
}


@dataclass
class Args:
    policy_steps: int = 500  # timed policy steps per loop row (after the warm-up)
    before_steps: int = 150  # timed policy steps of the rows of the entries before (slow: ~6 per CPU second)
    warmup: int = 300  # random steps before learning starts (not timed)
    gradient_steps: int = 20  # timed gradient steps per encoder row
    buffer_transitions: int = 200_000  # transitions in the memory measurement
    quick: bool = False


# -- 1. cost of a gradient step ----------------------------------------------------------------------
def gradient_step_ms(env_id: str, policy: str, policy_kwargs: dict, batch: int, pad: int, steps: int) -> float:
    """CPU ms of one QT-Opt gradient step on a buffer of 200 real transitions."""
    env = DummyVecEnv([dgql_envs.EnvMaker(env_id, **({"object_centric": True} if "State" in env_id else {}))])
    model = QTOpt(
        policy, env, learning_starts=10**9, batch_size=batch, buffer_size=1000, augmentation_pad=pad,
        policy_kwargs=policy_kwargs, seed=0,
    )  # fmt: skip
    model.learn(200)
    model.train(2, batch)
    start = time.process_time()
    model.train(steps, batch)
    cost = (time.process_time() - start) / steps * 1000
    env.close()
    return cost


# -- 2. the learning loop ------------------------------------------------------------------------------
class _Clock(BaseCallback):
    """Times policy steps after the warm-up: this process's CPU time and the wall clock."""

    def __init__(self, warmup: int) -> None:
        super().__init__()
        self.warmup = warmup
        self.start: float | None = None
        self.start_cpu = 0.0
        self.start_steps = 0
        self.seconds = self.cpu_seconds = 0.0
        self.steps = 0

    def _on_step(self) -> bool:
        if self.start is None:
            if self.num_timesteps >= self.warmup:
                self.start, self.start_cpu = time.perf_counter(), time.process_time()
                self.start_steps = self.num_timesteps
            return True
        self.seconds = time.perf_counter() - self.start
        self.cpu_seconds = time.process_time() - self.start_cpu
        self.steps = self.num_timesteps - self.start_steps
        return True


def entry_env(env_id: str, entry: dict[str, Any]) -> VecEnv:
    """One env of the entry, normalized as the entry says (rl_zoo3's ``normalize``)."""
    env: VecEnv = DummyVecEnv([dgql_envs.EnvMaker(env_id, **dict(entry.get("env_kwargs") or {}))])
    normalize = normalize_kwargs(entry)
    return env if normalize is None else VecNormalize(env, **normalize)


def loop_speed(
    env_id: str, args: Args, overrides: dict[str, Any] | None = None, steps: int | None = None
) -> dict[str, Any]:
    """Policy steps per CPU second of the ``qtopt.yml`` entry of ``env_id`` (with ``overrides``)."""
    entry = read_hyperparams("qtopt", env_id)
    env = entry_env(env_id, entry)
    kwargs = {**model_kwargs(entry), **(overrides or {}), "learning_starts": args.warmup}
    model = QTOpt(entry["policy"], env, seed=0, **kwargs)
    clock = _Clock(args.warmup)
    model.learn(args.warmup + (args.policy_steps if steps is None else steps), callback=clock)
    replayed = sum(env.get_attr("total_replay_steps")) if "Replay" in env_id else 0
    result = {
        "per_cpu_s": clock.steps / clock.cpu_seconds,
        "per_s": clock.steps / clock.seconds,
        "replayed_per_step": replayed / model.num_timesteps,
        "buffer": type(model.replay_buffer).__name__,
        "batch": model.batch_size,
        "encoder": type(model.q_net.features_extractor).__name__,
        "params": sum(p.numel() for p in model.q_net.parameters()),
    }
    env.close()
    return result


# -- 3. memory of a full pixel buffer --------------------------------------------------------------------
def rss_bytes(field: str = "VmRSS") -> int:
    """This process's resident memory, ``field`` of ``/proc/self/status``: ``VmRSS`` (all of it),
    ``RssAnon`` (its private memory: arrays, the heap) or ``RssFile`` (pages of mapped files: the
    shared libraries, which the kernel shares between processes and can drop and reread)."""
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def buffer_memory(transitions: int, seed: int = 0, demo_transitions: int = 0) -> dict[str, float]:
    """RSS of a :class:`PixelReplayBuffer` filled with ``transitions`` 64 px transitions.

    Episodes of 1-100 steps (the env's time limit), a tenth of them ending by time-out (their last
    frame is stored beside), the rest terminated, all frames distinct rows of a pool of 512 random
    frames, so every page of the buffer is written as in training. With ``demo_transitions`` the
    buffer is AWAC's and CQL-QT-Opt's :class:`PixelDemoMixReplayBuffer` (``demo_ratio`` 0.5) and its
    demo part gets that many transitions of 40-step demos (the scripted expert's length) too.
    """
    rng = np.random.default_rng(seed)
    image = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    action_space = spaces.Box(-1, 1, (6,), np.float32)
    pool = rng.integers(0, 256, size=(512, 3, 64, 64), dtype=np.uint8)
    before = rss_bytes()
    buffer: PixelReplayBuffer
    if demo_transitions:
        buffer = PixelDemoMixReplayBuffer(transitions, image, action_space, device="cpu", demo_ratio=0.5)
        rows = np.arange(demo_transitions)
        ends = rows % 40 == 39
        demos = DemoTransitions(  # the env's channel-last frames, as demos replay them
            observations=pool[rows % 512].transpose(0, 2, 3, 1), actions=np.zeros((demo_transitions, 6), np.float32),
            rewards=ends.astype(np.float32), next_observations=pool[(rows + 1) % 512].transpose(0, 2, 3, 1),
            terminated=ends, demo_end=ends, demo_index=rows // 40,
        )  # fmt: skip
        buffer.add_demos(demos)
        del demos  # the demos' arrays are the caller's in training, not the buffer's
    else:
        buffer = PixelReplayBuffer(transitions, image, action_space, device="cpu")
    step, index = 0, 0
    action = np.zeros((1, 6), np.float32)
    while step < transitions:
        length = int(rng.integers(1, 101))
        timeout = rng.random() < 0.1
        for t in range(min(length, transitions - step)):
            last = t == length - 1
            obs, index = pool[index % 512], index + 1
            next_obs = pool[index % 512]
            info = {"TimeLimit.truncated": bool(last and timeout)}
            buffer.add(obs[None], next_obs[None], action, np.zeros(1), np.array([last]), [info])
            step += 1
        index += 1  # the reset frame of the next episode is another frame
    after = rss_bytes()
    batch = buffer.sample(64)
    assert batch.observations.dtype == th.uint8
    return {
        "transitions": buffer.size(),
        "demo_transitions": demo_transitions,
        "side_frames": buffer.side_frame_count(),
        "buffer_rss": after - before,
        "total_rss": after,
        "anon_rss": rss_bytes("RssAnon"),
        "file_rss": rss_bytes("RssFile"),
        "frame_bytes": buffer.frame_bytes,
        "estimate": buffer.estimated_bytes() + (buffer.demo_buffer.estimated_bytes() if demo_transitions else 0),  # type: ignore[attr-defined]
    }


#: Transitions in the demo part of the demo-mix measurement: 100 demos of the expert's ~40 steps.
DEMO_MIX_TRANSITIONS = 4_000


def print_memory(args: Args, memory: dict[str, float], mix: dict[str, float]) -> None:
    """Section 3: the pixel buffer's and the pixel demo mix's RSS."""
    print(f"\n## 3. memory of a {args.buffer_transitions:,}-transition pixel replay buffer (64 px RGB, uint8)")
    print("(measured first, in this process: RSS after the imports and the filled buffer)")
    two_frames = args.buffer_transitions * 2 * memory["frame_bytes"]
    print(
        f"transitions {memory['transitions']:,}, frames stored beside (time-outs) {memory['side_frames']:,}: "
        f"buffer RSS {memory['buffer_rss'] / 1e9:.2f} GB (estimate {memory['estimate'] / 1e9:.2f} GB), "
        f"process RSS {memory['total_rss'] / 1e9:.2f} GB; SB3's ReplayBuffer stores two frames per "
        f"transition: {two_frames / 1e9:.2f} GB of frames"
    )
    print(
        f"process RSS {memory['total_rss'] / 1e9:.2f} GB = private (RssAnon) {memory['anon_rss'] / 1e9:.2f} GB "
        f"+ mapped library pages (RssFile; torch's CUDA build most of them) {memory['file_rss'] / 1e9:.2f} GB"
    )
    per_transition = memory["buffer_rss"] / memory["transitions"]
    print(f"bytes per transition: {per_transition:,.0f} (one frame: {memory['frame_bytes']:,})")
    both = mix["transitions"] + mix["demo_transitions"]
    print(
        f"PixelDemoMixReplayBuffer (AWAC, CQL-QT-Opt), {mix['transitions']:,} online + {mix['demo_transitions']:,} "
        f"demo transitions, measured after the buffer above was freed: buffer RSS {mix['buffer_rss'] / 1e9:.2f} GB "
        f"(estimate {mix['estimate'] / 1e9:.2f} GB), {mix['buffer_rss'] / both:,.0f} bytes per transition; "
        f"SB3's two frames a transition in both parts: {both * 2 * mix['frame_bytes'] / 1e9:.2f} GB of frames"
    )


def print_memory_targets(args: Args, memory: dict[str, float]) -> None:
    """The 3 GB target read three ways: the buffer alone, the process's private memory, all of the process."""
    for label, key in (("buffer RSS", "buffer_rss"), ("process private RSS", "anon_rss"), ("process RSS", "total_rss")):
        print(
            f"{args.buffer_transitions:,}-transition pixel buffer, {label}: {memory[key] / 1e9:.2f} GB "
            f"(target <= 3 GB: {'met' if memory[key] <= 3e9 else 'not met'})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short measurements (smoke run)")
    parser.add_argument("--memory-only", action="store_true",
                        help="only section 3, the buffers' memory (its numbers do not depend on load)")  # fmt: skip
    parsed = parser.parse_args()
    args = Args(quick=parsed.quick)
    if args.quick:
        args.policy_steps, args.warmup, args.gradient_steps, args.buffer_transitions = 40, 64, 3, 5_000
        args.before_steps = 20
    th.set_num_threads(1)
    print(f"# bench_pixels on {platform.node()}: {os.cpu_count()} cores, torch threads 1, mujoco {mujoco.__version__}")
    # First, so that the process's RSS is the imports and the buffer only (envs hold ~0.7 GB each).
    memory = buffer_memory(args.buffer_transitions)
    gc.collect()  # the first buffer is gone; the demo mix's RSS is measured from what is left
    mix = buffer_memory(args.buffer_transitions, demo_transitions=DEMO_MIX_TRANSITIONS)
    if parsed.memory_only:
        print_memory(args, memory, mix)
        print_memory_targets(args, memory)
        return
    image_entry = read_hyperparams("qtopt", IMAGE_ID)
    print(f"# recommended image entry (hyperparams/qtopt.yml {IMAGE_ID}): {model_kwargs(image_entry)}")

    print("\n## 1. CPU ms per QT-Opt gradient step (two heads, target CEM 64 x 2), by image encoder")
    drq_stem = {"conv_layers": ((32, 3, 2), (32, 3, 1), (32, 3, 1), (32, 3, 1)), "trunk_dim": 50}
    encoder_rows: list[tuple[str, str, str, dict[str, Any], int, int]] = [
        ("state, MlpPolicy [64, 64] (the state entry)", STATE_ID, "MlpPolicy", {"net_arch": [64, 64]}, 64, 0),
        ("NatureCNN, [256] (the image entries before)", IMAGE_ID, "CnnPolicy",
         {"net_arch": [256], "features_extractor_class": NatureCNN}, 64, 0),
        ("DrQ-v2 stem (4 x 3x3 conv 32, strides 2,1,1,1), [64, 64]", IMAGE_ID, "CnnPolicy",
         {"net_arch": [64, 64], "features_extractor_kwargs": drq_stem}, 64, 0),
        ("PixelEncoder, [256]", IMAGE_ID, "CnnPolicy", {"net_arch": [256]}, 64, 0),
        ("PixelEncoder, [64, 64]", IMAGE_ID, "CnnPolicy", {"net_arch": [64, 64]}, 64, 0),
        ("PixelEncoder, [64, 64], shifts pad 4", IMAGE_ID, "CnnPolicy", {"net_arch": [64, 64]}, 64, 4),
        ("PixelEncoder, [64, 64], shifts pad 4, batch 32", IMAGE_ID, "CnnPolicy", {"net_arch": [64, 64]}, 32, 4),
    ]  # fmt: skip
    for label, env_id, policy, policy_kwargs, batch, pad in encoder_rows:
        steps = max(2, args.gradient_steps // 6) if "DrQ-v2" in label else args.gradient_steps
        cost = gradient_step_ms(env_id, policy, policy_kwargs, batch, pad, steps)
        print(f"{label:62s} batch {batch:3d}  {cost:7.1f} ms", flush=True)

    print(
        f"\n## 2. policy steps per CPU second ({args.warmup} warm-up steps, {args.policy_steps} timed; "
        f"{args.before_steps} for the entries before)"
    )
    rows: dict[str, dict[str, float]] = {}

    def row(label: str, env_id: str, overrides: dict[str, Any] | None = None, steps: int | None = None) -> dict:
        result = rows[label] = loop_speed(env_id, args, overrides, steps)
        print(
            f"{label:44s} {result['per_cpu_s']:6.1f} per CPU s  {result['per_s']:6.1f} per s   "
            f"replayed/step {result['replayed_per_step']:4.1f}   {result['encoder']}, batch {result['batch']}, "
            f"{result['params'] / 1e3:.0f}k params, {result['buffer']}",
            flush=True,
        )
        return result

    qtopt_state = row(f"QT-Opt {STATE_ID}", STATE_ID)
    qtopt_image = row(f"QT-Opt {IMAGE_ID}", IMAGE_ID)
    dgql_state = row(f"DGQL {STATE_REPLAY_ID}", STATE_REPLAY_ID)
    dgql_image = row(f"DGQL {IMAGE_REPLAY_ID}", IMAGE_REPLAY_ID)
    before_qtopt = row(f"QT-Opt {IMAGE_ID}, entry before", IMAGE_ID, BEFORE, args.before_steps)
    before_dgql = row(f"DGQL {IMAGE_REPLAY_ID}, entry before", IMAGE_REPLAY_ID, BEFORE, args.before_steps)

    print_memory(args, memory, mix)

    print("\n## targets")
    qtopt_ratio = qtopt_image["per_cpu_s"] / qtopt_state["per_cpu_s"]
    dgql_ratio = dgql_image["per_cpu_s"] / dgql_state["per_cpu_s"]
    print(f"QT-Opt image / state policy steps per CPU-second: {qtopt_ratio:.2f}x   (target >= 0.5x)")
    print(f"DGQL   image / state policy steps per CPU-second: {dgql_ratio:.2f}x   (target >= 0.5x)")
    print(f"image / state policy steps per CPU-second: {min(qtopt_ratio, dgql_ratio):.2f}x   (the lower of the two)")
    print(
        f"image entries now / before: QT-Opt {qtopt_image['per_cpu_s'] / before_qtopt['per_cpu_s']:.2f}x, "
        f"DGQL {dgql_image['per_cpu_s'] / before_dgql['per_cpu_s']:.2f}x"
    )
    print_memory_targets(args, memory)
    print(f"# load average at the end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
