"""Import robosuite quietly, with a headless GL backend chosen before MuJoCo is loaded.

Every module of this package that needs robosuite or MuJoCo imports them through here, so that:

- ``MUJOCO_GL`` defaults to ``egl`` (set it to ``osmesa`` before importing to use OSMesa; both run
  at the same speed on a CPU rasteriser). It must be set before ``mujoco`` is first imported.
- robosuite's import-time warnings (no private macro file, no ``robosuite_models``, no mink IK) are
  silenced without touching site-packages: a ``robosuite.macros_private`` module is placed in
  ``sys.modules`` first; ``robosuite.macros`` star-imports it and takes its logging level.
"""

from __future__ import annotations

import os
import sys
import types

os.environ.setdefault("MUJOCO_GL", "egl")

if "robosuite.macros_private" not in sys.modules:
    _private = types.ModuleType("robosuite.macros_private")
    _private.CONSOLE_LOGGING_LEVEL = "ERROR"  # type: ignore[attr-defined]
    sys.modules["robosuite.macros_private"] = _private

import mujoco  # noqa: E402
import robosuite  # noqa: E402

if robosuite.__version__ != "1.5.2":
    raise ImportError(
        f"dgql's BinGrasp env is written against robosuite 1.5.2 (it restores controller state that "
        f"lives in robosuite's internals), found {robosuite.__version__}; `pip install 'dgql[robot]'`"
    )

__all__ = ["mujoco", "robosuite"]
