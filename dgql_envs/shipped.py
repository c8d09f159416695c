"""The data that comes with dgql: shipped demo sets, found with :mod:`importlib.resources`.

The demo sets live in the repository's top-level ``demos/`` folder; the package resource
``dgql_envs/demo_sets`` is a symlink to it in a checkout and a copy of it in the wheel, so the same
code finds them in an editable checkout and in an installed wheel.

Relative demo paths (``demos="demos/linegrid.npz"`` in env kwargs, ``demos: demos/linegrid.npz`` in
a hyperparameter file, an algorithm's ``demos=``) resolve in one way, :func:`resolve_demo_path`:
from the working folder if the file is there, else ``demos/NAME`` names the shipped set ``NAME``.
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path, PurePath
from typing import TypeVar

#: The package resource folder holding the shipped demo sets.
DEMO_RESOURCE = "demo_sets"

_Source = TypeVar("_Source")


def shipped_demos_dir() -> Path:
    """The folder of the shipped demo sets (inside the installed package, or the checkout's ``demos/``)."""
    return Path(str(files("dgql_envs").joinpath(DEMO_RESOURCE)))


def shipped_demos(name: str) -> Path:
    """Path of a shipped demo set, e.g. ``shipped_demos("linegrid.npz")``.

    Raises:
        FileNotFoundError: no shipped set has that name (the message lists those that exist).
    """
    path = shipped_demos_dir() / name
    if not path.is_file():
        raise FileNotFoundError(
            f"shipped demo set {name!r} not found in {shipped_demos_dir()} "
            f"(shipped: {', '.join(shipped_demo_names())}); "
            "regenerate the gridworld sets with `dgql-make-demos gridworld`"
        )
    return path


def shipped_demo_names() -> list[str]:
    """File names of the shipped demo sets."""
    folder = shipped_demos_dir()
    return sorted(p.name for p in folder.glob("*.npz")) if folder.is_dir() else []


def checkout_demos_dir() -> Path | None:
    """The source tree's ``demos/`` folder when dgql runs from a checkout (editable install), else ``None``.

    In a checkout the resource folder is a symlink into the source tree; in a wheel it is a copy.
    """
    folder = shipped_demos_dir()
    return folder.resolve() if folder.is_symlink() else None


def default_demo_output_dir() -> Path:
    """Where new demo sets go by default: the checkout's ``demos/`` in a checkout, else the working folder."""
    return checkout_demos_dir() or Path.cwd()


def resolve_demo_path(demos: _Source) -> _Source | Path:
    """A demo source with a relative path resolved: the working folder first, then the shipped sets.

    A relative path that does not exist from the working folder and reads ``demos/NAME`` (or just
    ``NAME``) where ``NAME`` is a shipped set resolves to that set. Anything else (a loaded set, an
    absolute path, a path that exists) is returned unchanged.

    >>> resolve_demo_path("linegrid.npz") == shipped_demos("linegrid.npz")  # no such file in the working folder
    True
    """
    if not isinstance(demos, (str, os.PathLike)):
        return demos
    path = Path(demos)
    if path.is_absolute() or path.exists():
        return demos
    parts = PurePath(path).parts
    if len(parts) == 1 or (len(parts) == 2 and parts[0] == "demos"):
        candidate = shipped_demos_dir() / parts[-1]
        if candidate.is_file():
            return candidate
    return demos
