"""A folder of replayed demo transitions, so a demo set is replayed through its env once per machine.

:func:`dgql_sb3.buffers.demo_transitions` replays every demo through the real env to regenerate its
observations; for 20,000 BinGrasp demos that is ~900 CPU-s, paid again by every BC, AWAC, CQL and guide
job on the set. With a cache folder set, a replay that passed its checks is stored as
``<folder>/<key>.npz`` and a later call with the same key loads it instead of replaying.

The key is a SHA-256 of everything the replay depends on: the demo set's content (env id and kwargs,
dynamics version, every demo's actions, rewards, success, reset seed and initial state), the env id and
kwargs it is replayed in, the reward tolerance, the source files of ``dgql_envs`` and of
:mod:`dgql_sb3.buffers` (an edit of either is a new key), and the installed versions of the simulator
packages. Nothing else goes into a replay, so a hit gives the arrays the replay would.

The folder is ``DGQL_DEMO_CACHE`` (unset, empty or ``off``: no cache), or the one a ``with transitions_cache(...)``
block sets (the grasping suite uses ``<out>/jobs/.demos/transitions/``). Files are written atomically; one
that does not read back as this key's transitions (a truncated file, other keys, other lengths) is
replayed again and replaced, with a warning.

    >>> import tempfile
    >>> from dgql_sb3.buffers import demo_transitions
    >>> with tempfile.TemporaryDirectory() as folder, transitions_cache(folder):
    ...     first = demo_transitions("demos/linegrid.npz")  # replays, then stores
    ...     again = demo_transitions("demos/linegrid.npz")  # loads
    ...     stored = len(list(Path(folder).glob("*.npz")))
    >>> bool((first.observations == again.observations).all()), stored
    (True, 1)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Iterator, Mapping
from contextvars import ContextVar
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from dgql_envs.demos import DemoSet

ENV_VARIABLE = "DGQL_DEMO_CACHE"
CACHE_FORMAT = 1
# The fields of dgql_sb3.buffers.DemoTransitions; observations may be a dict of arrays (Dict spaces).
FIELDS = ("observations", "actions", "rewards", "next_observations", "terminated", "demo_end", "demo_index")
_DICT_SEPARATOR = "::"
_PACKAGES = ("mujoco", "robosuite", "gymnasium", "numpy")
_UNSET = object()
_folder: ContextVar[Any] = ContextVar("dgql_demo_cache_folder", default=_UNSET)


@dataclass
class CacheUse:
    """What the replays of one :func:`transitions_cache` block did: sets loaded from the folder, sets stored."""

    folder: Path | None
    loaded: int = 0
    stored: int = 0

    def record(self) -> dict[str, Any]:
        """As a job file keeps it (a job that loaded its demos did not spend the replay's CPU)."""
        return {"loaded": self.loaded, "stored": self.stored}


_use: ContextVar[CacheUse | None] = ContextVar("dgql_demo_cache_use", default=None)

Fields = dict[str, Any]  # field name -> array, or key -> array for dict observations


def cache_folder() -> Path | None:
    """The folder in use: the innermost :func:`transitions_cache` block's, else ``$DGQL_DEMO_CACHE``, else ``None``.

    ``DGQL_DEMO_CACHE=off`` (or empty) is ``None``: no cache.
    """
    chosen = _folder.get()
    if chosen is not _UNSET:
        return chosen  # type: ignore[no-any-return]
    value = os.environ.get(ENV_VARIABLE, "")
    return Path(value) if value and value != "off" else None


@contextlib.contextmanager
def transitions_cache(folder: str | os.PathLike[str] | None) -> Iterator[CacheUse]:
    """Use ``folder`` (``None``: no cache, whatever ``DGQL_DEMO_CACHE`` says) for the replays in the block.

    Yields the block's :class:`CacheUse` (how many sets were loaded and stored).
    """
    use = CacheUse(None if folder is None else Path(folder))
    token, use_token = _folder.set(use.folder), _use.set(use)
    try:
        yield use
    finally:
        _folder.reset(token)
        _use.reset(use_token)


def _count(what: str) -> None:
    use = _use.get()
    if use is not None:
        setattr(use, what, getattr(use, what) + 1)


@lru_cache(maxsize=1)
def _code_digest() -> str:
    """SHA-256 of the source the replay runs: every ``dgql_envs`` module and :mod:`dgql_sb3.buffers`."""
    import dgql_envs
    from dgql_sb3 import buffers

    digest = hashlib.sha256()
    package = Path(dgql_envs.__file__).parent
    for path in sorted(package.rglob("*.py")):
        digest.update(str(path.relative_to(package)).encode() + b"\0" + path.read_bytes() + b"\0")
    digest.update(Path(buffers.__file__).read_bytes())
    for name in _PACKAGES:
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            version = "absent"
        digest.update(f"{name}={version};".encode())
    return digest.hexdigest()


def cache_key(demo_set: DemoSet, env_id: str, env_kwargs: Mapping[str, Any], reward_tolerance: float) -> str:
    """The file name (without ``.npz``) of the transitions of replaying ``demo_set`` in ``env_id(**env_kwargs)``."""
    digest = hashlib.sha256()
    head = {
        "cache_format": CACHE_FORMAT,
        "set": [demo_set.env_id, demo_set.env_kwargs, demo_set.dynamics_version],
        "replay": [env_id, dict(env_kwargs), float(reward_tolerance)],
        "code": _code_digest(),
    }
    digest.update(json.dumps(head, sort_keys=True, default=repr).encode())
    for demo in demo_set:
        digest.update(f"|{demo.reset_seed}|{bool(demo.success)}|{demo.actions.dtype}{demo.actions.shape}|".encode())
        digest.update(np.ascontiguousarray(demo.actions).tobytes())
        digest.update(np.ascontiguousarray(demo.rewards, dtype=np.float64).tobytes())
        if demo.initial_state is not None:
            digest.update(np.ascontiguousarray(demo.initial_state, dtype=np.float64).tobytes())
    return digest.hexdigest()


def load_cached(folder: Path, key: str) -> Fields | None:
    """The stored transitions of ``key`` as fields, or ``None`` (no file; a file that does not read back, warned)."""
    path = folder / f"{key}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as stored:
            meta = json.loads(str(stored["meta"]))
            if meta.get("key") != key or meta.get("cache_format") != CACHE_FORMAT:
                raise ValueError(f"it holds key {meta.get('key')!r} (format {meta.get('cache_format')!r})")
            fields: Fields = {}
            for name in FIELDS:
                keys = meta["dict_keys"].get(name)
                if keys is None:
                    fields[name] = stored[name]
                else:
                    fields[name] = {part: stored[f"{name}{_DICT_SEPARATOR}{part}"] for part in keys}
        count = len(fields["actions"])
        for name, value in fields.items():
            for array in value.values() if isinstance(value, dict) else [value]:
                if len(array) != count:
                    raise ValueError(f"{name} has {len(array)} rows but actions have {count}")
        if count != meta.get("transitions"):
            raise ValueError(f"{count} transitions, its record says {meta.get('transitions')}")
        _count("loaded")
        return fields
    except Exception as error:  # a cache is derived data: replay again rather than fail the job
        warnings.warn(
            f"the cached demo transitions {path} do not read back ({type(error).__name__}: {error}); "
            "replaying the demos again and replacing the file",
            UserWarning,
            stacklevel=3,
        )
        return None


def store(folder: Path, key: str, fields: Mapping[str, Any]) -> Path:
    """Write ``fields`` (the :data:`FIELDS`) as ``<folder>/<key>.npz`` atomically; return the path."""
    arrays: dict[str, np.ndarray] = {}
    dict_keys: dict[str, list[str]] = {}
    for name in FIELDS:
        value = fields[name]
        if isinstance(value, Mapping):
            dict_keys[name] = sorted(value)
            arrays.update({f"{name}{_DICT_SEPARATOR}{part}": np.asarray(value[part]) for part in dict_keys[name]})
        else:
            arrays[name] = np.asarray(value)
    meta = {"cache_format": CACHE_FORMAT, "key": key, "transitions": len(fields["actions"]), "dict_keys": dict_keys}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{key}.npz"
    fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=f".{key}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, meta=np.array(json.dumps(meta)), **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp_name, 0o644)  # mkstemp creates 0600; a cache is shared like the demo sets
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    _count("stored")
    return path
