"""What the demo transitions cache saves: replaying a demo set into observations against loading it.

Every BC, AWAC, CQL and guide job replays its demo set through the env to regenerate the observations
(:func:`dgql_sb3.buffers.demo_transitions`); with a cache folder (:mod:`dgql_sb3.demo_cache`) the first
job stores them and the others load. This measures both on one set, side by side in one process (one
torch thread): the replay that stores (CPU-seconds of this process), then a load of the stored file,
checked equal to the replay. The observation is the suite's (``DGQL/BinGraspState-v0``, object-centric).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/bench_demo_cache.py | tee benchmarks/results/demo_cache.txt

``--demos`` picks the set (default the shipped 2,000 nearest-object demos); ``--quick`` its first 20 demos.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import dgql_envs  # noqa: E402
from dgql_sb3 import demo_cache  # noqa: E402
from dgql_sb3.buffers import demo_transitions  # noqa: E402

STATE_ID = "DGQL/BinGraspState-v0"
OBSERVATION = {"object_centric": True}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", default="demos/bingrasp_2000_nearest.npz", help="the demo set")
    parser.add_argument("--quick", action="store_true", help="the set's first 20 demos (a smoke run)")
    args = parser.parse_args(argv)
    demo_set = dgql_envs.load_demos(dgql_envs.shipped.resolve_demo_path(args.demos))
    if args.quick:
        demo_set = dataclasses.replace(demo_set, demos=demo_set.demos[:20])
    which = f"{args.demos}{' (first 20)' if args.quick else ''}"
    print(f"# {platform.processor() or platform.machine()}; {which}: {len(demo_set)} demos, "
          f"{int(demo_set.lengths.sum())} transitions, replayed in {STATE_ID} {OBSERVATION}")  # fmt: skip
    with tempfile.TemporaryDirectory() as folder, demo_cache.transitions_cache(folder) as use:
        start, wall = time.process_time(), time.perf_counter()
        replayed = demo_transitions(demo_set, STATE_ID, OBSERVATION)
        replay_cpu, replay_wall = time.process_time() - start, time.perf_counter() - wall
        size = sum(path.stat().st_size for path in Path(folder).glob("*.npz"))
        start, wall = time.process_time(), time.perf_counter()
        loaded = demo_transitions(demo_set, STATE_ID, OBSERVATION)
        load_cpu, load_wall = time.process_time() - start, time.perf_counter() - wall
        assert (use.stored, use.loaded) == (1, 1), use
    for field in demo_cache.FIELDS:
        np.testing.assert_array_equal(getattr(loaded, field), getattr(replayed, field), err_msg=field)
    print(f"replay and store: {replay_cpu:8.2f} CPU-s ({replay_wall:.2f} s wall); file {size / 2**20:.1f} MiB")
    print(f"load:             {load_cpu:8.2f} CPU-s ({load_wall:.2f} s wall), equal to the replay in every field")
    print(f"load / replay CPU-seconds: {load_cpu / replay_cpu:.4f}x")


if __name__ == "__main__":
    main()
