"""dgql_envs: Gymnasium environments with noisy partial demo replay (Demonstration-Guided Q-Learning).

Importing this package registers every ``DGQL/...`` id. Where the noisy replay happens:
:mod:`dgql_envs.wrappers` (the reset logic) and :mod:`dgql_envs.replay` (stage arithmetic, noise).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from dgql_envs.demos import Demo, DemoFormatError, DemoMismatchError, DemoSet, load_demos, save_demos
from dgql_envs.gridworld import LineGridEnv, MazeGridEnv, RoomsGridEnv
from dgql_envs.replay import default_num_stages, noisy_action, replay_length
from dgql_envs.shipped import resolve_demo_path, shipped_demos, shipped_demos_dir
from dgql_envs.wrappers import (
    DemoReplayCurriculum,
    ReplaySettings,
    SuccessFromReturn,
    make_curriculum_env,
    make_replay_env,
)

__version__ = "0.1.0"

#: Where the shipped demo sets live (package resource; the checkout's ``demos/`` folder in a checkout).
DEMOS_DIR = shipped_demos_dir()


class EnvMaker:
    """A picklable ``() -> gym.Env`` for vectorised envs: ``EnvMaker("DGQL/LineGrid-v0", demos=...)``.

    Unpickling it in a worker process imports ``dgql_envs``, which registers the ids there too.
    """

    def __init__(self, env_id: str, **make_kwargs: Any) -> None:
        self.env_id = env_id
        self.make_kwargs = make_kwargs

    def __call__(self) -> gym.Env[Any, Any]:
        return gym.make(self.env_id, **self.make_kwargs)


# Gridworlds (paper A.1.1), in rising difficulty. Time limit: twice the number of free cells.
# Each has a plain id and a `...Replay-v0` id that loads its shipped shortest-path demo by default
# (rl_zoo3 keys hyperparameters by id, so plain DQN and DGQL need one id each).
GRIDWORLDS: dict[str, tuple[type[gym.Env[Any, Any]], int, str]] = {
    "DGQL/RoomsGrid-v0": (RoomsGridEnv, 82, "roomsgrid.npz"),
    "DGQL/LineGrid-v0": (LineGridEnv, 40, "linegrid.npz"),
    "DGQL/MazeGrid-v0": (MazeGridEnv, 120, "mazegrid.npz"),
}

# One entry point for every id, a string with JSON kwargs, so that specs serialise (a Minari dataset
# stores its env's spec) and the env class is imported only when the id is made.
_ENTRY_POINT = "dgql_envs.wrappers:make_curriculum_env"

for _env_id, (_env_cls, _limit, _demo_file) in GRIDWORLDS.items():
    _kwargs = {"env_cls": f"{_env_cls.__module__}:{_env_cls.__name__}", "demo_env_id": _env_id}
    gym.register(_env_id, _ENTRY_POINT, kwargs=_kwargs, max_episode_steps=_limit)
    gym.register(
        _env_id.replace("-v0", "Replay-v0"),
        _ENTRY_POINT,
        kwargs={**_kwargs, "shipped_demos": _demo_file},
        max_episode_steps=_limit,
    )

# Guide-policy curriculum (paper A.2, JSRL) on any id: gym.make("DGQL/Guided-v0", env_id=..., guide="bc.zip").
# As an id, the eval env of CurriculumCallback and rl_zoo3 can rebuild it from its spec.
gym.register(id="DGQL/Guided-v0", entry_point="dgql_envs.guide:make_guide_env", max_episode_steps=None)

# BinGrasp (paper A.1.2): robosuite + MuJoCo, imported only when one of these ids is made, so the
# gridworlds work without the robot extra. The env counts its own time limit (the sparse reward is
# given on the last step), hence no TimeLimit here; pass `time_limit=` to change it. The image and
# state ids share dynamics and demo sets; `...Replay-v0` load demos/bingrasp_100.npz by default.
from dgql_envs.bingrasp import BINGRASP_IDS, DEMO_ENV_ID, REPLAY_DEFAULTS  # noqa: E402  (no robosuite import)

for _env_id, (_observation, _shipped) in BINGRASP_IDS.items():
    _kwargs = {"env_cls": "dgql_envs.bingrasp.env:BinGraspEnv", "demo_env_id": DEMO_ENV_ID, "observation": _observation}
    gym.register(
        _env_id, _ENTRY_POINT,
        kwargs={**_kwargs, "shipped_demos": _shipped, **REPLAY_DEFAULTS} if _shipped else _kwargs,
        max_episode_steps=None,
    )  # fmt: skip

__all__ = [
    "DEMOS_DIR",
    "GRIDWORLDS",
    "Demo",
    "DemoFormatError",
    "DemoMismatchError",
    "DemoReplayCurriculum",
    "DemoSet",
    "EnvMaker",
    "ReplaySettings",
    "SuccessFromReturn",
    "__version__",
    "default_num_stages",
    "load_demos",
    "make_curriculum_env",
    "make_replay_env",
    "noisy_action",
    "replay_length",
    "resolve_demo_path",
    "save_demos",
    "shipped_demos",
]
