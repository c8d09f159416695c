"""The demonstration format: what a demo holds, how a set is saved, loaded and checked.

A *demo set* is one ``.npz`` file (numpy's zip of arrays, read with ``allow_pickle=False``):

========================  =====================  ==================================================
array                     shape / dtype          meaning
========================  =====================  ==================================================
``meta``                  0-d ``str``            JSON: ``format`` ("dgql-demos"), ``format_version``,
                                                 ``env_id``, ``env_kwargs``, ``package_version``,
                                                 ``num_demos``, ``extras`` (str -> str),
                                                 ``dynamics_version`` (str or null, format 2)
``lengths``               (N,) int64             number of actions of each demo, all >= 1
``reset_seeds``           (N,) int64             seed for ``env.reset(seed=...)`` that rebuilds the
                                                 demo's initial scene
``successes``             (N,) bool              whether the demo reached the goal
``actions``               (sum T, *A)            all demos' actions, concatenated in order
``rewards``               (sum T,) float64       rewards, concatenated like ``actions``
``initial_states``        (N, S) float64         optional: exact simulator state at the demo's start
``observations``          (sum (T+1), *O)        optional: observations, initial one included
``expert_actions``        like ``actions``       optional (format 3): the expert's own action at each
                                                 step, where it differs from the executed one
========================  =====================  ==================================================

Version history: 1 is the first format. 2 adds ``meta.dynamics_version``: the env's
``dynamics_version`` attribute when the set was recorded (``null`` for envs without one). A set
whose dynamics version differs from the env's is refused, so a set recorded with other dynamics
(another arm drive, an older physics model) can never replay silently somewhere else; a format-1
file, which has none, is refused by an env that has one. 3 adds the optional ``expert_actions``:
demos recorded with noise injected into the expert's execution (DART, Laskey et al. 2017) store
what the env executed as ``actions`` (so replay, the curriculum and the RL buffers stay exact) and
the expert's labels beside them (behaviour cloning learns those; :class:`dgql_sb3.bc.BC`). This
reader loads formats 1 to 3.

Writing is atomic (a temporary file in the same folder, fsync, then rename), so an interrupted
save never leaves a half-written set behind. Loading validates everything it reads and raises
:class:`DemoFormatError` (a ``ValueError``) naming what is wrong; :meth:`DemoSet.check_compatible`
raises :class:`DemoMismatchError` when a set does not fit an environment.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

FORMAT_NAME = "dgql-demos"
FORMAT_VERSION = 3

_REQUIRED_ARRAYS = ("meta", "lengths", "reset_seeds", "successes", "actions", "rewards")
_OPTIONAL_ARRAYS = ("initial_states", "observations", "expert_actions")


class DemoFormatError(ValueError):
    """A demo file or demo set is malformed: missing, corrupt, inconsistent or empty."""


class DemoMismatchError(ValueError):
    """A well-formed demo set does not belong to the environment it is used with."""


@dataclass(frozen=True)
class Demo:
    """One demonstration.

    Attributes:
        actions: ``(T, *action_shape)`` actions, in the order they were taken.
        rewards: ``(T,)`` rewards received after each action.
        success: whether the demo reached the goal.
        reset_seed: the seed that ``env.reset(seed=...)`` needs to rebuild the demo's initial scene.
        initial_state: exact flat simulator state at the start, for envs that can restore one.
        observations: optional ``(T + 1, *obs_shape)`` observations, the initial one first.
        expert_actions: optional labels, the shape and dtype kind of ``actions``: the expert's own
            action at each step, where the executed ``actions`` were perturbed while recording.
    """

    actions: np.ndarray
    rewards: np.ndarray
    success: bool
    reset_seed: int
    initial_state: np.ndarray | None = None
    observations: np.ndarray | None = None
    expert_actions: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.actions.ndim < 1 or len(self.actions) < 1:
            raise DemoFormatError("a demo needs at least one action; got an empty action array")
        if self.rewards.shape != (len(self.actions),):
            raise DemoFormatError(
                f"a demo's rewards must have shape ({len(self.actions)},) to match its actions, "
                f"got {self.rewards.shape}"
            )
        if self.observations is not None and len(self.observations) != len(self.actions) + 1:
            raise DemoFormatError(
                f"a demo with {len(self.actions)} actions needs {len(self.actions) + 1} observations "
                f"(initial one included), got {len(self.observations)}"
            )
        if self.initial_state is not None and self.initial_state.ndim != 1:
            raise DemoFormatError(
                f"initial_state must be a flat vector, got shape {self.initial_state.shape}"
            )
        if self.expert_actions is not None:
            check_labels(self.expert_actions, self.actions, "a demo's expert_actions")

    def __len__(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class DemoSet:
    """A set of demonstrations for one environment id and its constructor kwargs.

    Attributes:
        env_id: the registered id the demos were recorded on, e.g. ``"DGQL/LineGrid-v0"``.
        env_kwargs: JSON-serialisable constructor kwargs of the recording env (without the
            curriculum kwargs); loading checks them against the env the set is used with.
        demos: the demonstrations, at least one.
        package_version: ``dgql_envs.__version__`` that wrote the set.
        extras: free-form strings stored with the set (e.g. a simulator model XML).
        dynamics_version: the recording env's ``dynamics_version`` (``None``: it had none).
    """

    env_id: str
    env_kwargs: Mapping[str, Any]
    demos: tuple[Demo, ...]
    package_version: str
    extras: Mapping[str, str] = field(default_factory=dict)
    dynamics_version: str | None = None

    def __post_init__(self) -> None:
        if len(self.demos) == 0:
            raise DemoFormatError(f"a demo set needs at least one demo; the set for {self.env_id!r} is empty")
        states = [d.initial_state is not None for d in self.demos]
        if any(states) and not all(states):
            raise DemoFormatError("either every demo in a set has an initial_state or none has")
        observations = [d.observations is not None for d in self.demos]
        if any(observations) and not all(observations):
            raise DemoFormatError("either every demo in a set has observations or none has")
        labels = [d.expert_actions is not None for d in self.demos]
        if any(labels) and not all(labels):
            raise DemoFormatError("either every demo in a set has expert_actions or none has")
        shapes = {d.actions.shape[1:] for d in self.demos}
        if len(shapes) != 1:
            raise DemoFormatError(f"all demos of a set need the same action shape, got {sorted(shapes)}")
        if any(states) and len({d.initial_state.shape for d in self.demos if d.initial_state is not None}) != 1:
            raise DemoFormatError("all initial states of a set need the same length")
        try:
            json.dumps(dict(self.env_kwargs))
        except TypeError as error:
            raise DemoFormatError(f"env_kwargs must be JSON-serialisable: {error}") from None

    def __len__(self) -> int:
        return len(self.demos)

    def __iter__(self) -> Iterator[Demo]:
        return iter(self.demos)

    def __getitem__(self, index: int) -> Demo:
        return self.demos[index]

    @property
    def lengths(self) -> np.ndarray:
        """Number of actions of each demo."""
        return np.array([len(d) for d in self.demos], dtype=np.int64)

    @property
    def has_expert_actions(self) -> bool:
        """Whether the set stores the expert's labels beside the executed actions (format 3)."""
        return self.demos[0].expert_actions is not None

    def expert_actions(self) -> np.ndarray | None:
        """All demos' labels concatenated in order (like their actions), or ``None`` without labels."""
        if not self.has_expert_actions:
            return None
        return np.concatenate([d.expert_actions for d in self.demos])  # type: ignore[misc]

    @property
    def success_rate(self) -> float:
        """Fraction of demos that reached the goal."""
        return float(np.mean([d.success for d in self.demos]))

    def check_compatible(
        self,
        env_id: str | None,
        action_space: spaces.Space,
        env_kwargs: Mapping[str, Any] | None = None,
        ignored_kwargs: Sequence[str] = (),
        dynamics_version: str | None = None,
    ) -> None:
        """Raise :class:`DemoMismatchError` unless this set can be replayed in the given env.

        Args:
            env_id: id of the env the set is used with; ``None`` skips the id check (an env made
                without ``gym.make``).
            action_space: the env's action space; every demo action must be a valid member.
            env_kwargs: the env's constructor kwargs; a recorded kwarg with another value here
                is a mismatch (the demo was made in another world).
            ignored_kwargs: kwargs that do not change the dynamics (render mode, image size).
            dynamics_version: the env's ``dynamics_version``; ``None`` (an env without one) skips
                the check.
        """
        if env_id is not None and env_id != self.env_id:
            raise DemoMismatchError(
                f"these demos were recorded on {self.env_id!r} but the env is {env_id!r}; "
                "record demos for this env (see `python -m dgql_envs.make_demos --help`)"
            )
        if dynamics_version is not None and self.dynamics_version != dynamics_version:
            recorded = "no dynamics version (a format-1 file)" if self.dynamics_version is None else (
                f"dynamics {self.dynamics_version!r}"
            )
            raise DemoMismatchError(
                f"these demos were recorded with {recorded} but the env has dynamics {dynamics_version!r}: "
                "replayed there they would land elsewhere; record them again "
                "(see `python -m dgql_envs.make_demos --help`)"
            )
        if env_kwargs is not None:
            for key, recorded in self.env_kwargs.items():
                if key in ignored_kwargs or key not in env_kwargs:
                    continue
                if _jsonable(env_kwargs[key]) != recorded:
                    raise DemoMismatchError(
                        f"these demos were recorded with {key}={recorded!r} but the env has "
                        f"{key}={env_kwargs[key]!r}"
                    )
        _check_actions_fit(np.concatenate([d.actions for d in self.demos]), action_space)
        labels = self.expert_actions()
        if labels is not None:
            _check_actions_fit(labels, action_space, "expert_actions")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the set to ``path`` atomically; return the path. See :func:`save_demos`."""
        return save_demos(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DemoSet:
        """Read and validate a set. See :func:`load_demos`."""
        return load_demos(path)


def check_labels(labels: np.ndarray, actions: np.ndarray, name: str) -> None:
    """Raise :class:`DemoFormatError` unless ``labels`` can stand in for ``actions``.

    They need the same shape (one label per step, the action's own shape), a dtype of the same
    kind (floating for float actions, integer for integer ones) and finite values.
    """
    if not isinstance(labels, np.ndarray):
        raise DemoFormatError(f"{name} must be a numpy array, got {type(labels).__name__}")
    if labels.shape != actions.shape:
        raise DemoFormatError(
            f"{name} must have the shape of the actions, {actions.shape} (one label per step), got {labels.shape}"
        )
    same_kind = (np.issubdtype(actions.dtype, np.floating) and np.issubdtype(labels.dtype, np.floating)) or (
        np.issubdtype(actions.dtype, np.integer) and np.issubdtype(labels.dtype, np.integer)
    )
    if not same_kind:
        raise DemoFormatError(f"{name} has dtype {labels.dtype} but the actions have dtype {actions.dtype}: "
                              "labels need the actions' kind (float or integer)")  # fmt: skip
    if np.issubdtype(labels.dtype, np.floating) and not np.all(np.isfinite(labels)):
        raise DemoFormatError(f"{name} contains NaN or infinite values")


def _check_actions_fit(actions: np.ndarray, action_space: spaces.Space, name: str = "actions") -> None:
    """Raise :class:`DemoMismatchError` unless every row of ``actions`` is a member of ``action_space``."""
    what = "demo actions" if name == "actions" else f"demo {name}"
    if isinstance(action_space, spaces.Discrete):
        if actions.ndim != 1 or not np.issubdtype(actions.dtype, np.integer):
            raise DemoMismatchError(
                f"a Discrete action space needs integer {name} of shape (T,), got dtype "
                f"{actions.dtype} and per-step shape {actions.shape[1:]}"
            )
        low, high = action_space.start, action_space.start + action_space.n - 1
        if actions.min() < low or actions.max() > high:
            raise DemoMismatchError(
                f"{what} range over [{actions.min()}, {actions.max()}] but the action space allows [{low}, {high}]"
            )
    elif isinstance(action_space, spaces.Box):
        if actions.shape[1:] != action_space.shape:
            raise DemoMismatchError(
                f"{what} have per-step shape {actions.shape[1:]} but the action space has shape {action_space.shape}"
            )
        if not np.issubdtype(actions.dtype, np.floating):
            raise DemoMismatchError(f"a Box action space needs float {name}, got dtype {actions.dtype}")
        tolerance = 1e-6
        if np.any(actions < action_space.low - tolerance) or np.any(actions > action_space.high + tolerance):
            raise DemoMismatchError(f"some {what} lie outside the action space bounds")
    else:
        raise DemoMismatchError(
            f"demo replay supports Discrete and Box action spaces, not {type(action_space).__name__}"
        )


def _jsonable(value: Any) -> Any:
    """The value as it reads back from JSON (tuples become lists), for comparing kwargs."""
    return json.loads(json.dumps(value))


def save_demos(demo_set: DemoSet, path: str | os.PathLike[str]) -> Path:
    """Write ``demo_set`` to ``path`` (a ``.npz`` file) atomically.

    The data goes to a temporary file in the same folder, is flushed to disk, then renamed over
    ``path``: readers see the old file or the new one, never a partial one.
    """
    from dgql_envs import __version__  # late: dgql_envs imports this module

    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"demo sets are .npz files; got {str(path)!r}")
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "env_id": demo_set.env_id,
        "env_kwargs": _jsonable(dict(demo_set.env_kwargs)),
        "package_version": demo_set.package_version or __version__,
        "num_demos": len(demo_set),
        "extras": dict(demo_set.extras),
        "dynamics_version": demo_set.dynamics_version,
    }
    arrays: dict[str, np.ndarray] = {
        "meta": np.array(json.dumps(meta)),
        "lengths": demo_set.lengths,
        "reset_seeds": np.array([d.reset_seed for d in demo_set], dtype=np.int64),
        "successes": np.array([d.success for d in demo_set], dtype=bool),
        "actions": np.concatenate([d.actions for d in demo_set]),
        "rewards": np.concatenate([d.rewards for d in demo_set]).astype(np.float64),
    }
    if demo_set[0].initial_state is not None:
        arrays["initial_states"] = np.stack([np.asarray(d.initial_state, np.float64) for d in demo_set])
    if demo_set[0].observations is not None:
        arrays["observations"] = np.concatenate([d.observations for d in demo_set])  # type: ignore[misc]
    labels = demo_set.expert_actions()
    if labels is not None:
        arrays["expert_actions"] = labels
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez_compressed(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp_name, 0o644)  # mkstemp creates 0600; a demo set is meant to be shared
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def load_demos(source: str | os.PathLike[str] | DemoSet) -> DemoSet:
    """Read a demo set from a ``.npz`` file and validate it; a loaded set is returned as is.

    Raises:
        FileNotFoundError: the file does not exist.
        DemoFormatError: the file is not a demo set, is corrupt, is from a newer format version,
            or its arrays are inconsistent (lengths that do not add up, an empty set, ...).
    """
    if isinstance(source, DemoSet):
        return source
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(
            f"no demo file at {str(path)!r}; make one with `python -m dgql_envs.make_demos --help`"
        )
    if not zipfile.is_zipfile(path):
        # np.load would try the file as a pickle and complain about "pickled data".
        raise DemoFormatError(
            f"{str(path)!r} is not a demo file: dgql demo sets are .npz (zip) archives written by save_demos "
            "or `python -m dgql_envs.make_demos`"
        )
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in _REQUIRED_ARRAYS if name not in data.files]
            if missing:
                raise DemoFormatError(f"{str(path)!r} is not a dgql demo set: it lacks arrays {missing}")
            arrays = {name: data[name] for name in data.files}
    except DemoFormatError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as error:
        raise DemoFormatError(f"{str(path)!r} is not a readable .npz demo file ({error})") from None
    return _from_arrays(arrays, str(path))


def _from_arrays(arrays: dict[str, np.ndarray], where: str) -> DemoSet:
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as error:
        raise DemoFormatError(f"{where}: the 'meta' record is not valid JSON ({error})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise DemoFormatError(f"{where}: not a {FORMAT_NAME} file (meta.format = {meta!r:.80})")
    version = meta.get("format_version")
    if not isinstance(version, int) or version < 1 or version > FORMAT_VERSION:
        raise DemoFormatError(
            f"{where}: format_version {version!r} is not supported by this dgql (reads 1..{FORMAT_VERSION})"
        )
    for key, kind in (("env_id", str), ("env_kwargs", dict), ("package_version", str), ("extras", dict)):
        if not isinstance(meta.get(key), kind):
            raise DemoFormatError(f"{where}: meta.{key} must be a {kind.__name__}, got {meta.get(key)!r}")
    dynamics = meta.get("dynamics_version")
    if dynamics is not None and not isinstance(dynamics, str):
        raise DemoFormatError(f"{where}: meta.dynamics_version must be a string or null, got {dynamics!r}")
    lengths = arrays["lengths"]
    n = len(lengths)
    if lengths.ndim != 1 or not np.issubdtype(lengths.dtype, np.integer):
        raise DemoFormatError(f"{where}: 'lengths' must be a 1-d integer array")
    if n == 0:
        raise DemoFormatError(f"{where}: the demo set is empty")
    if meta.get("num_demos") != n:
        raise DemoFormatError(f"{where}: meta says {meta.get('num_demos')} demos but 'lengths' has {n}")
    if np.any(lengths < 1):
        raise DemoFormatError(f"{where}: every demo needs at least one action (lengths {lengths.min()})")
    total = int(lengths.sum())
    expected = {
        "reset_seeds": (n,),
        "successes": (n,),
        "rewards": (total,),
    }
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise DemoFormatError(f"{where}: {name!r} has shape {arrays[name].shape}, expected {shape}")
    if len(arrays["actions"]) != total:
        raise DemoFormatError(
            f"{where}: 'actions' holds {len(arrays['actions'])} steps but the lengths add up to {total}"
        )
    if "initial_states" in arrays and (arrays["initial_states"].ndim != 2 or len(arrays["initial_states"]) != n):
        raise DemoFormatError(f"{where}: 'initial_states' must have shape (N={n}, state_size)")
    if "observations" in arrays and len(arrays["observations"]) != total + n:
        raise DemoFormatError(
            f"{where}: 'observations' holds {len(arrays['observations'])} entries, expected {total + n}"
        )
    for name in ("rewards", "actions", "initial_states"):
        if name in arrays and np.issubdtype(arrays[name].dtype, np.floating) and not np.all(np.isfinite(arrays[name])):
            raise DemoFormatError(f"{where}: {name!r} contains NaN or infinite values")
    if "expert_actions" in arrays:
        if version < 3:
            raise DemoFormatError(f"{where}: 'expert_actions' needs format_version 3, the file says {version}")
        check_labels(arrays["expert_actions"], arrays["actions"], f"{where}: 'expert_actions'")
    ends = np.cumsum(lengths)
    starts = ends - lengths
    demos = []
    for i in range(n):
        s, e = int(starts[i]), int(ends[i])
        observations = None
        if "observations" in arrays:
            observations = arrays["observations"][s + i : e + i + 1]
        demos.append(
            Demo(
                actions=arrays["actions"][s:e],
                rewards=arrays["rewards"][s:e],
                success=bool(arrays["successes"][i]),
                reset_seed=int(arrays["reset_seeds"][i]),
                initial_state=arrays["initial_states"][i] if "initial_states" in arrays else None,
                observations=observations,
                expert_actions=arrays["expert_actions"][s:e] if "expert_actions" in arrays else None,
            )
        )
    return DemoSet(
        env_id=meta["env_id"],
        env_kwargs=meta["env_kwargs"],
        demos=tuple(demos),
        package_version=meta["package_version"],
        extras=meta["extras"],
        dynamics_version=dynamics,
    )
