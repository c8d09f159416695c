"""Import robosuite quietly, with a headless GL backend chosen before MuJoCo is loaded.

Every module of this package that needs robosuite or MuJoCo imports them through here, so that:

- ``MUJOCO_GL`` defaults to ``egl`` (set it to ``osmesa`` before importing to use OSMesa; both run
  at the same speed on a CPU rasteriser). If mujoco was imported earlier without it, its renderer
  is pointed at that backend anyway.
- triton (torch's compiler, if installed) is imported before any GL context exists: Mesa's
  llvmpipe and triton each load an LLVM, and loading triton's second (as ``import
  stable_baselines3`` does) after a frame has been rendered segfaults.
- robosuite's import-time warnings (no private macro file, no ``robosuite_models``, no mink IK) are
  silenced without touching site-packages: a ``robosuite.macros_private`` module is placed in
  ``sys.modules`` first; ``robosuite.macros`` star-imports it and takes its logging level.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types

os.environ.setdefault("MUJOCO_GL", "egl")

if importlib.util.find_spec("triton") is not None:
    import triton  # noqa: F401

if "robosuite.macros_private" not in sys.modules:
    _private = types.ModuleType("robosuite.macros_private")
    _private.CONSOLE_LOGGING_LEVEL = "ERROR"  # type: ignore[attr-defined]
    sys.modules["robosuite.macros_private"] = _private

import mujoco  # noqa: E402
import robosuite  # noqa: E402
from mujoco.rendering.classic import gl_context as _gl_context  # noqa: E402

# mujoco picks its GL backend once, when first imported. If something imported it before
# MUJOCO_GL was set (a bare `import robosuite` does), it fell back to GLFW, which needs a display;
# point its renderer at the headless backend MUJOCO_GL names now.
_BACKEND = os.environ["MUJOCO_GL"].lower().strip()
if _BACKEND in ("egl", "osmesa") and _gl_context._MUJOCO_GL != _BACKEND:
    _gl_context.GLContext = importlib.import_module(f"mujoco.{_BACKEND}").GLContext

if robosuite.__version__ != "1.5.2":
    raise ImportError(
        f"dgql's BinGrasp env is written against robosuite 1.5.2 (it restores controller state that "
        f"lives in robosuite's internals), found {robosuite.__version__}; `pip install 'dgql[robot]'`"
    )

__all__ = ["mujoco", "robosuite"]
