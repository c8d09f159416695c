"""BinGrasp (paper A.1.2): visual bin grasping with a robosuite Panda, its scripted expert and demos.

Importing this package does not import robosuite or MuJoCo (``import dgql_envs`` registers the
ids without them); :func:`make_bingrasp` and the attributes ``BinGraspEnv``,
``ScriptedGraspExpert`` import them on first use. See ``docs/bingrasp.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import gymnasium as gym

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


def make_bingrasp(
    demos: Any = None,
    curriculum_stage: int | None = None,
    num_stages: int | None = None,
    replay_noise: float = 0.0,
    max_replay_attempts: int = 10,
    start_pool_size: int = 0,
    fresh_replay_share: float = 0.25,
    shipped_demos: str | None = None,
    **env_kwargs: Any,
) -> gym.Env[Any, Any]:
    """Entry point of the BinGrasp ids: :class:`BinGraspEnv`, wrapped for demo replay when given demos.

    Args:
        demos: a demo set or file; ``None`` uses ``shipped_demos`` (the ``...Replay-v0`` ids) or none.
        curriculum_stage, num_stages, replay_noise, max_replay_attempts, start_pool_size,
            fresh_replay_share: see :class:`dgql_envs.wrappers.DemoReplayCurriculum`.
        shipped_demos: name of a shipped demo set (:mod:`dgql_envs.shipped`) used when ``demos`` is ``None``.
        **env_kwargs: forwarded to :class:`BinGraspEnv` (``observation``, ``image_size``, ...).
    """
    from dgql_envs.bingrasp.env import BinGraspEnv
    from dgql_envs.wrappers import make_curriculum_env

    return make_curriculum_env(
        BinGraspEnv,
        DEMO_ENV_ID,
        demos=demos,
        shipped_demos=shipped_demos,
        curriculum_stage=curriculum_stage,
        num_stages=num_stages,
        replay_noise=replay_noise,
        max_replay_attempts=max_replay_attempts,
        start_pool_size=start_pool_size,
        fresh_replay_share=fresh_replay_share,
        **env_kwargs,
    )


def __getattr__(name: str) -> Any:
    if name == "BinGraspEnv":
        from dgql_envs.bingrasp.env import BinGraspEnv

        return BinGraspEnv
    if name == "ScriptedGraspExpert":
        from dgql_envs.bingrasp.expert import ScriptedGraspExpert

        return ScriptedGraspExpert
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["BINGRASP_IDS", "DEMO_ENV_ID", "BinGraspEnv", "ScriptedGraspExpert", "make_bingrasp"]
