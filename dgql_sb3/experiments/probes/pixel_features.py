"""Pixel probe: what a 64 px frame of ``DGQL/BinGrasp-v0`` tells an encoder about the grasp.

``python -m dgql_sb3.experiments.probes.pixel_features [--scenes 100] [--rollouts 3] [--steps 4000]
[--encoders default finer] [--out docs/grasping/pixels/probes]``

The pixel DGQL job moves its curriculum several times slower than the state one. A grasp needs the
object's position relative to the gripper to ~1 cm and the gripper's state (open, closed, closing);
from the over-the-shoulder camera an object is a few pixels wide and the hand hides it at the grasp.
This probe asks, without RL, whether the learner's encoder *can* read those inputs from a frame:

1. **Frames**: on the scenes of the shipped 100-demo set, each demo's actions are executed from its
   scene with Gaussian noise (std ``0, 0.3, 0.6`` on ``dx, dy, dz, dyaw``, one rollout per level, the
   grip flipped on 10% of the noisy steps), so the frames cover the demos' states and states near
   them. Each frame is stored with the state id's features of that moment (grip position, finger
   opening, grip command, the nearest object's position relative to the grip point, its height)
   and with every object's position, so that the offset of the object the noiseless demo lifts (one
   per scene: the nearest object's block switches objects as the grip moves) is a target too.
2. **Regression**: the QT-Opt pixel encoder (:class:`dgql_sb3.qtopt.encoders.PixelEncoder`, with
   the recommended entry's random shifts) plus a linear head is trained to predict the standardized
   features (MSE, Adam) on the frames of the first 80% of scenes and tested on the rest.

The table gives, per feature, the test RMSE in the feature's units and ``R^2`` (1 = read exactly,
0 = no better than the mean), and ``R^2`` on as many training frames (as low as the test's: the
encoder cannot fit it at all; far higher: it memorised the training scenes). Frames are cached in
``OUT/pixel_features_frames_<scenes>x<rollouts>.npz`` (the scenes of the shipped sets are prefixes of
each other, so the set does not enter the name); the table goes to stdout and
``OUT/pixel_features_<scenes>x<rollouts>_<encoders>_steps<N>_pad<P>[_<S>px].md`` (``_<S>px`` for
``--image-size S`` other than 64), the numbers to the ``.json`` beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

import dgql_envs
from dgql_envs.bingrasp import BinGraspEnv
from dgql_envs.bingrasp.task import BIN_CENTERS_XY, CAMERA_FOVY, CAMERA_POS, CAMERA_TARGET, TABLE_TOP_Z, look_at_xyaxes
from dgql_envs.demos import load_demos
from dgql_sb3.qtopt.encoders import DEFAULT_CONV_LAYERS, KEYPOINT_CONV_LAYERS, PixelEncoder, RandomShiftsAug

#: Feature names and their slice of the object-centric state vector (``BinGraspEnv.state_vector``).
FEATURES: tuple[tuple[str, int, str], ...] = (
    ("grip x", 0, "m"), ("grip y", 1, "m"), ("grip z", 2, "m"),
    ("finger joint", 5, "m"), ("grip command", 7, "+-1"),
    ("object dx", 50, "m"), ("object dy", 51, "m"), ("object dz", 52, "m"),
)  # fmt: skip
#: Targets of the object the scene's noiseless demo lifts (one object per scene, so unlike the nearest
#: object's block they never jump to another object mid-episode): its offset from the grip point and
#: its own position on the table. Computed from the frames' object positions by :func:`grasped_targets`.
GRASPED_FEATURES: tuple[tuple[str, str], ...] = (
    ("grasped dx", "m"),
    ("grasped dy", "m"),
    ("grasped dz", "m"),
    ("grasped x", "m"),
    ("grasped y", "m"),
)
#: Encoder variants: ``(conv_layers, trunk_dim, spatial_softmax)``.
ENCODERS: dict[str, tuple[tuple[tuple[int, int, int], ...], int, bool]] = {
    "default": (DEFAULT_CONV_LAYERS, 64, False),
    "finer": (((32, 3, 2), (32, 3, 2), (32, 3, 1)), 64, False),
    # keypoints (x, y per channel) of a 12x12 map instead of a flattened 5x5 one
    "keypoints": (KEYPOINT_CONV_LAYERS, 64, True),
}
NOISES = (0.0, 0.3, 0.6)
#: Column of ``object dz`` in the targets (the nearest object's height relative to the grip point).
OBJECT_DZ = [name for name, _, _ in FEATURES].index("object dz")
#: Every target's name and unit, in the targets' column order.
TARGETS: tuple[tuple[str, str], ...] = (*((name, unit) for name, _, unit in FEATURES), *GRASPED_FEATURES)
#: Features reported per height third.
OFFSET_FEATURES = ("object dx", "object dy", "grasped dx", "grasped dy")


@dataclass
class Args:
    scenes: int
    demo_set: str
    rollouts: int
    steps: int
    batch_size: int
    learning_rate: float
    pad: int
    encoders: list[str]
    seed: int
    out: Path
    image_size: int = 64


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=100, help="demo scenes used (the set's first)")
    parser.add_argument("--demo-set", default="bingrasp_100.npz", help="a shipped BinGrasp demo set")
    parser.add_argument("--rollouts", type=int, default=3, choices=(1, 2, 3), help="noise levels per scene")
    parser.add_argument("--steps", type=int, default=4000, help="gradient steps per encoder")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--pad", type=int, default=4, help="random-shift pad during training (0: none)")
    parser.add_argument("--encoders", nargs="+", default=["default"], choices=sorted(ENCODERS))
    parser.add_argument("--image-size", type=int, default=64,
                        help="side of the camera frames in pixels (the env's image_size; the ids' is 64)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/grasping/pixels/probes"))
    ns = parser.parse_args(argv)
    if ns.scenes < 5:
        parser.error(f"--scenes must be >= 5, got {ns.scenes}")
    if ns.image_size < 16:
        parser.error(f"--image-size must be >= 16 pixels, got {ns.image_size}")
    return Args(**vars(ns))


def features(env: BinGraspEnv) -> np.ndarray:
    """The probe's targets at this moment: the object-centric state features listed in ``FEATURES``."""
    object_centric, env.object_centric = env.object_centric, True
    try:
        state = env.state_vector()
    finally:
        env.object_centric = object_centric
    return state[[index for _, index, _ in FEATURES]]


def pixel_scale(image_size: int) -> list[tuple[float, float]]:
    """Centimetres per pixel at each bin's centre (just above its floor) along world x and y.

    A pinhole projection through the env's camera (:data:`~dgql_envs.bingrasp.task.CAMERA_POS`,
    its target and vertical field of view) of the bin centre and points 1 cm from it.
    """
    right_up = look_at_xyaxes(CAMERA_POS, CAMERA_TARGET)
    right, up = right_up[:3], right_up[3:]
    forward = np.cross(up, right)
    focal = (image_size / 2) / np.tan(np.radians(CAMERA_FOVY / 2))

    def project(point: np.ndarray) -> np.ndarray:
        offset = point - np.asarray(CAMERA_POS)
        return focal * np.array([offset @ right, offset @ up]) / (offset @ forward)

    scales = []
    for x, y in BIN_CENTERS_XY:
        centre = np.array([x, y, TABLE_TOP_Z + 0.02])
        scales.append(tuple(float(0.01 * 100 / np.linalg.norm(project(centre + step) - project(centre)))
                            for step in (np.array([0.01, 0, 0]), np.array([0, 0.01, 0]))))  # fmt: skip
    return scales  # type: ignore[return-value]


def _size_tag(args: Args) -> str:
    """``""`` for the ids' 64 px frames (the names of the first tables), ``"_96px"`` otherwise."""
    return "" if args.image_size == 64 else f"_{args.image_size}px"


def grasped_targets(features: np.ndarray, objects: np.ndarray, grasped: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """``(N, 5)`` :data:`GRASPED_FEATURES` of each frame: the lifted object's offset from the grip point, its x, y.

    ``features`` are the frames' :data:`FEATURES` (the grip position first), ``objects`` ``(N, O, 3)``
    the objects' positions, ``grasped`` ``(scenes,)`` the object each scene's noiseless demo lifts.
    """
    target = objects[np.arange(len(objects)), grasped[scene]]
    return np.concatenate([target - features[:, :3], target[:, :2]], axis=1).astype(np.float32)


def _all_targets(raw: Any) -> np.ndarray:
    """The targets of a collection (``raw``: the cache's arrays): :data:`FEATURES` then :data:`GRASPED_FEATURES`."""
    grasped = grasped_targets(raw["features"], raw["objects"], raw["grasped"], raw["scene"])
    return np.concatenate([raw["features"], grasped], axis=1)


def collect(args: Args) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames ``(N, S, S, 3) uint8``, their targets ``(N, F)`` (:data:`FEATURES` then :data:`GRASPED_FEATURES`)
    and scene index ``(N,)``, cached."""
    cache = args.out / f"pixel_features_frames_v2_{args.scenes}x{args.rollouts}{_size_tag(args)}.npz"
    if cache.exists():
        with np.load(cache) as data:
            return data["frames"], _all_targets(data), data["scene"]
    demos = load_demos(dgql_envs.shipped_demos(args.demo_set)).demos
    if len(demos) < args.scenes:
        raise SystemExit(f"{args.demo_set} has {len(demos)} demos; --scenes {args.scenes} needs a larger set")
    demos = demos[: args.scenes]
    env = BinGraspEnv(observation="image", image_size=args.image_size)
    rng = np.random.default_rng(args.seed)
    frames: list[np.ndarray] = []
    targets: list[np.ndarray] = []
    objects: list[np.ndarray] = []
    scene: list[int] = []
    grasped = np.zeros(len(demos), dtype=np.int64)

    def keep(obs: np.ndarray, index: int) -> None:
        frames.append(obs)
        targets.append(features(env))
        objects.append(env.task.object_positions())
        scene.append(index)

    for index, demo in enumerate(demos):
        for sigma in NOISES[: args.rollouts]:
            obs, _ = env.reset(seed=demo.reset_seed)
            keep(obs, index)
            for action in demo.actions:
                executed = np.array(action, dtype=np.float32)
                if sigma > 0:
                    executed[:4] += rng.normal(0.0, sigma, 4)
                    if rng.random() < 0.1:
                        executed[4] = -executed[4]
                executed[5] = -1.0  # never terminate: the frames after the demo's end are kept too
                obs, _, terminated, truncated, _ = env.step(np.clip(executed, -1, 1))
                if terminated or truncated:
                    break
                keep(obs, index)
            if sigma == 0:  # the exact replay ends holding the demo's object: the highest one
                grasped[index] = int(np.argmax(env.task.object_positions()[:, 2]))
    env.close()
    raw = {"frames": np.stack(frames), "features": np.stack(targets).astype(np.float32), "scene": np.array(scene),
           "objects": np.stack(objects).astype(np.float32), "grasped": grasped}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=args.out, suffix=".npz", delete=False) as handle:
        np.savez_compressed(handle, **raw)  # type: ignore[arg-type]
    os.replace(handle.name, cache)
    return raw["frames"], _all_targets(raw), raw["scene"]


def regress(name: str, frames: np.ndarray, targets: np.ndarray, train: np.ndarray, args: Args) -> dict[str, Any]:
    """Train encoder ``name`` + a linear head on the ``train`` rows; test RMSE and R^2 per feature on the rest."""
    th.manual_seed(args.seed)
    conv_layers, trunk_dim, spatial_softmax = ENCODERS[name]
    size = frames.shape[1]
    encoder = PixelEncoder(spaces.Box(0, 255, (3, size, size), np.uint8), conv_layers=conv_layers, trunk_dim=trunk_dim,
                           spatial_softmax=spatial_softmax)  # fmt: skip
    model = nn.Sequential(encoder, nn.Linear(encoder.features_dim, targets.shape[1]))
    optimizer = th.optim.Adam(model.parameters(), lr=args.learning_rate)
    mean, std = targets[train].mean(0), targets[train].std(0) + 1e-6
    images = th.from_numpy(frames).permute(0, 3, 1, 2)  # (N, C, H, W) uint8, channels-last memory
    scaled = th.from_numpy((targets - mean) / std)
    aug = RandomShiftsAug(args.pad)
    train_rows = np.flatnonzero(train)
    rng = np.random.default_rng(args.seed)
    start = time.process_time()
    for _ in range(args.steps):
        rows = th.from_numpy(rng.choice(train_rows, args.batch_size))
        loss = ((model(aug(images[rows])) - scaled[rows]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    cpu_s = time.process_time() - start

    def scores(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with th.no_grad():
            predicted = th.cat([model(images[chunk]) for chunk in th.from_numpy(rows).split(512)]).numpy()
        truth = targets[rows]
        squared = ((predicted * std + mean - truth) ** 2).mean(0)
        return np.sqrt(squared), 1.0 - squared / truth.var(0), truth.std(0)

    test_rows = np.flatnonzero(~train)
    rmse, r2, spread = scores(test_rows)
    # the test frames in thirds by the grip's height above the object: where the hand is at the object
    # (lowest third), the over-the-shoulder camera sees the hand on top of it
    height = np.abs(targets[test_rows, OBJECT_DZ])
    edges = np.quantile(height, [1 / 3, 2 / 3])
    by_height = []
    for part, (low, high) in enumerate(zip([-np.inf, *edges], [*edges, np.inf])):
        inside = (height > low) & (height <= high)
        part_rmse, part_r2, part_std = scores(test_rows[inside])
        entry: dict[str, Any] = {"third": part, "height_m": [float(height[inside].min()), float(height[inside].max())],
                                 "frames": int(inside.sum())}  # fmt: skip
        for i, (feature, _) in enumerate(TARGETS):
            if feature in OFFSET_FEATURES:
                entry[feature] = {"rmse": float(part_rmse[i]), "r2": float(part_r2[i]), "std": float(part_std[i])}
        by_height.append(entry)
    # R^2 on as many training frames: far above the test's = memorised scenes; as low = the frame lacks it
    _, train_r2, _ = scores(rng.choice(train_rows, min(len(train_rows), int((~train).sum())), replace=False))
    result: dict[str, Any] = {"encoder": name, "cpu_s": round(cpu_s, 1), "train_loss": loss.item(), "steps": args.steps,
                              "pad": args.pad}  # fmt: skip
    for (feature, _), *values in zip(TARGETS, rmse, r2, spread, train_r2):
        result[feature] = dict(zip(("rmse", "r2", "std", "train_r2"), map(float, values)))
    result["by_height"] = by_height
    return result


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(1)
    start = time.perf_counter()
    frames, targets, scene = collect(args)
    print(f"{len(frames)} frames from {args.scenes} scenes in {time.perf_counter() - start:.0f} s")
    train = scene < int(round(0.8 * args.scenes))
    results = [regress(name, frames, targets, train, args) for name in args.encoders]
    lines = [f"{len(frames)} frames ({int(train.sum())} train / {int((~train).sum())} test, split by scene); "
             f"{args.steps} steps of batch {args.batch_size}, lr {args.learning_rate}, shift pad {args.pad}, "
             f"{frames.shape[1]} px frames", "",
             "| feature | unit | std | "
             + " | ".join(f"{r['encoder']} RMSE | R^2 | R^2 on training frames" for r in results) + " |",
             "|---|---|---|" + "---|---|---|" * len(results)]  # fmt: skip
    for feature, unit in TARGETS:
        cells = " | ".join(f"{r[feature]['rmse']:.4f} | {r[feature]['r2']:.2f} | {r[feature]['train_r2']:.2f}"
                           for r in results)  # fmt: skip
        lines.append(f"| {feature} | {unit} | {results[0][feature]['std']:.4f} | {cells} |")
    lines += ["", "The object's offset on the test frames by the grip's height above the object (thirds; "
              "RMSE in m, the offset's own std, R^2):", "",
              "| encoder | height (m) | frames | "
              + " | ".join(f"{f} RMSE | std | R^2" for f in OFFSET_FEATURES) + " |",
              "|---|---|---|" + "---|---|---|" * len(OFFSET_FEATURES)]  # fmt: skip
    for r in results:
        for part in r["by_height"]:
            cells = " | ".join(f"{part[f]['rmse']:.4f} | {part[f]['std']:.4f} | {part[f]['r2']:.2f}"
                               for f in OFFSET_FEATURES)  # fmt: skip
            low, high = part["height_m"]
            lines.append(f"| {r['encoder']} | {low:.3f}-{high:.3f} | {part['frames']} | {cells} |")
    scales = ", ".join(f"{sx:.2f} / {sy:.2f}" for sx, sy in pixel_scale(frames.shape[1]))
    lines += ["", f"One pixel of these frames at the three bins' centres (x / y, cm): {scales}."]
    lines.append("")
    lines.append("CPU-s per encoder: " + ", ".join(f"{r['encoder']} {r['cpu_s']}" for r in results))
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = (f"pixel_features_{args.scenes}x{args.rollouts}_{'-'.join(args.encoders)}_steps{args.steps}"
            f"_pad{args.pad}{_size_tag(args)}")  # fmt: skip
    (args.out / f"{stem}.md").write_text(table + "\n")
    (args.out / f"{stem}.json").write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
