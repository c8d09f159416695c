"""BinGrasp (paper A.1.2): visual bin grasping with a robosuite Panda, its scripted expert and demos.

Importing this package does not import robosuite or MuJoCo (``import dgql_envs`` registers the
ids without them: they name ``"dgql_envs.bingrasp.env:BinGraspEnv"`` for
:func:`dgql_envs.wrappers.make_curriculum_env`); the attributes ``BinGraspEnv`` and
``ScriptedGraspExpert`` import them on first use. See ``docs/bingrasp.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dgql_envs.bingrasp.env import BinGraspEnv
    from dgql_envs.bingrasp.expert import ScriptedGraspExpert

#: The id every BinGrasp demo set is recorded under: the image and state ids share dynamics, so a
#: set replays in either (the observation kwargs are in ``BinGraspEnv.DEMO_IGNORED_KWARGS``).
DEMO_ENV_ID = "DGQL/BinGrasp-v0"

#: Registered ids: id -> (observation, shipped demo file or None).
BINGRASP_IDS: dict[str, tuple[str, str | None]] = {
    "DGQL/BinGrasp-v0": ("image", None),
    "DGQL/BinGraspState-v0": ("state", None),
    "DGQL/BinGraspReplay-v0": ("image", "bingrasp_100.npz"),
    "DGQL/BinGraspStateReplay-v0": ("state", "bingrasp_100.npz"),
}

#: The curriculum shape the ``...Replay-v0`` ids default to (``gym.make`` kwargs override them):
#: K = 25 stages (the shipped demos have 20-28 steps, about one demo step per stage; the gridworld
#: rule |tau| + 1 would give 29). K = 15 descended as fast at first, but every DGQL run that reached
#: stage 0 used K = 25 (docs/results.md 2.2, items 5-7). Replay noise 0.05 (Gaussian, per action unit: 1.5 mm
#: of grip motion per step), with which every stage of the second half of the descent has an
#: open-loop plan that succeeds on >= 97% of starts (benchmarks/probe_bingrasp_stages.py, at K = 15).
REPLAY_DEFAULTS: dict[str, Any] = {"num_stages": 25, "replay_noise": 0.05}


def __getattr__(name: str) -> Any:
    if name == "BinGraspEnv":
        from dgql_envs.bingrasp.env import BinGraspEnv

        return BinGraspEnv
    if name == "ScriptedGraspExpert":
        from dgql_envs.bingrasp.expert import ScriptedGraspExpert

        return ScriptedGraspExpert
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["BINGRASP_IDS", "DEMO_ENV_ID", "BinGraspEnv", "ScriptedGraspExpert"]
