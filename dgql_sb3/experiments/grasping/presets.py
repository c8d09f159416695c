"""What sizes and identifies the grasping suite: methods, conditions, presets, jobs, demo sets, scenes.

The YAML entries a method reads (:data:`METHOD_ENTRIES`, :func:`hyperparams`), the observation
every method sees (:func:`observation_kwargs`) and the held-out true-start scenes
(:func:`held_out_seeds`) are here, so that everything a job is defined by reads in one place.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import dgql_envs
from dgql_envs.wrappers import CURRICULUM_KWARGS
from dgql_sb3.evaluation import FINAL_EVAL_SCENES
from dgql_sb3.experiments.bingrasp_run import HELD_OUT_SEED_START
from dgql_sb3.experiments.hyperparams import HYPERPARAMS_DIR, read_hyperparams

METHODS = ("dgql", "qtopt", "bc", "cql", "awac", "guide", "sac")
#: The conditions of the first suite, whose sets the clearance expert recorded (the shipped ``bingrasp_N.npz``).
CLEARANCE_CONDITIONS = ("demos100", "demos1000", "scenes100", "demos200", "demos2000", "demos20000")
#: The same demo counts recorded by the expert that grasps the object the observation shows
#: (``ScriptedGraspExpert(target="nearest")``, ``bingrasp_N_nearest.npz``): a BC worth following (issue 42).
NEAREST_CONDITIONS = ("nearest100", "nearest1000", "nearest200", "nearest2000", "nearest20000")
CONDITIONS = CLEARANCE_CONDITIONS + NEAREST_CONDITIONS
#: Figure 5's offline-online comparison: the BC guide against the methods that learn from demos directly.
FIGURE5_METHODS = ("guide", "bc", "cql", "awac")
#: Which methods run in which condition, in the issue's order (2b and 2a, 2d, 2c, then Figure 5).
SUITE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("demos100", ("dgql", "qtopt", "bc", "cql", "awac", "sac")),
    ("demos1000", ("dgql", "bc", "cql", "awac")),
    ("scenes100", ("qtopt", "cql", "awac")),
    ("demos100", ("guide",)),
    ("demos200", FIGURE5_METHODS),
    ("demos2000", FIGURE5_METHODS),
    ("demos20000", FIGURE5_METHODS),
    # BC beside Figure 2's conditions, then Figure 5 again, with the nearest-target expert's demos.
    ("nearest100", ("bc",)),
    ("nearest1000", ("bc",)),
    ("nearest200", FIGURE5_METHODS),
    ("nearest2000", FIGURE5_METHODS),
    ("nearest20000", FIGURE5_METHODS),
)
#: The pixel suite (issue 41): does DGQL learn from the camera? DGQL first, then QT-Opt, AWAC and BC at
#: 100 demos; DGQL at 1,000 demos; BC from the frame at 2,000 nearest-object demos (state BC there: 0.94).
PIXEL_SUITE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("demos100", ("dgql", "qtopt", "awac", "bc")),
    ("demos1000", ("dgql",)),
    ("nearest2000", ("bc",)),
)
#: Scripted-expert demo sets from scene seeds 0, 1, 2, ...: each is a prefix of the larger ones of its expert.
DEMO_FILES = {"demos100": "bingrasp_100.npz", "demos1000": "bingrasp_1000.npz", "scenes100": "bingrasp_100.npz",
              "demos200": "bingrasp_200.npz", "demos2000": "bingrasp_2000.npz",
              "demos20000": "bingrasp_20000.npz",
              **{c: f"bingrasp_{c.removeprefix('nearest')}_nearest.npz" for c in NEAREST_CONDITIONS}}  # fmt: skip


@dataclass(frozen=True)
class Preset:
    """Everything that sizes a suite; stored in every job file, so jobs of another preset are refused."""

    name: str
    plain_id: str
    replay_id: str
    budget: int  # env steps (policy + replay + curriculum evaluation) per job
    true_start_every: int  # env steps between true-start evaluations
    true_start_episodes: int  # held-out scenes per evaluation (the same scenes every time)
    device: str = "cpu"
    demo_limit: int | None = None  # use only the first this many demos of each set (tests)
    net_arch: tuple[int, ...] | None = None  # replaces every entry's net_arch (tests)
    batch_size: int | None = None
    learning_starts: int | None = None
    buffer_size: int | None = None
    offline_steps: int | None = None  # AWAC's offline steps and BC's gradient steps
    curriculum_eval_freq: int | None = None
    curriculum_eval_episodes: int | None = None
    #: The conditions the preset runs (the clearance expert's 20,000-demo set is recorded on demand: the
    #: paper preset only; the nearest-target expert's, ~2,000 CPU-s, in the cpu preset too).
    conditions: tuple[str, ...] = tuple(c for c in CONDITIONS if c != "demos20000")
    #: Which methods run in which condition, in order.
    suite: tuple[tuple[str, tuple[str, ...]], ...] = SUITE
    #: Held-out scenes of the final evaluation every job ends with (:mod:`dgql_sb3.evaluation`).
    final_eval_scenes: int = FINAL_EVAL_SCENES


PRESETS = {
    # State observations; DGQL needs ~400k env steps here (docs/grasping/README.md: sizing, CPU-hours).
    "cpu": Preset("cpu", "DGQL/BinGraspState-v0", "DGQL/BinGraspStateReplay-v0", budget=400_000,
                  true_start_every=5_000, true_start_episodes=20),
    # Images from the 64 px camera at a CPU-affordable scale (issue 41): the recommended pixel entries of
    # hyperparams/*.yml, DGQL, QT-Opt, AWAC and BC at 100 demos, DGQL at 1,000; device "auto" (a GPU if any).
    "pixels": Preset("pixels", "DGQL/BinGrasp-v0", "DGQL/BinGraspReplay-v0", budget=400_000,
                     true_start_every=10_000, true_start_episodes=20, device="auto",
                     conditions=("demos100", "demos1000", "nearest2000"), suite=PIXEL_SUITE),
    # Images and CNN heads, the paper's scale, for a GPU or a cluster.
    "paper": Preset("paper", "DGQL/BinGrasp-v0", "DGQL/BinGraspReplay-v0", budget=500_000,
                    true_start_every=20_000, true_start_episodes=50, device="auto", conditions=CONDITIONS),
    # Tiny budgets and nets: the suite end to end in a test.
    "quick": Preset("quick", "DGQL/BinGraspState-v0", "DGQL/BinGraspStateReplay-v0", budget=400,
                    true_start_every=200, true_start_episodes=1, demo_limit=4, net_arch=(8,), batch_size=16,
                    learning_starts=40, buffer_size=2_000, offline_steps=10, curriculum_eval_freq=10,
                    curriculum_eval_episodes=1, final_eval_scenes=2,
                    conditions=tuple(c for c in CLEARANCE_CONDITIONS if c != "demos20000")),
}  # fmt: skip
#: Where each preset's suite writes by default.
PRESET_OUT = {"cpu": Path("docs/grasping"), "pixels": Path("docs/grasping/pixels"),
              "paper": Path("docs/grasping/paper")}  # fmt: skip


@dataclass(frozen=True)
class Job:
    method: str
    condition: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.method}__{self.condition}__seed{self.seed}"


def suite_jobs(methods: Iterable[str], conditions: Iterable[str], seeds: int | Iterable[int],
               suite: tuple[tuple[str, tuple[str, ...]], ...] = SUITE) -> list[Job]:  # fmt: skip
    """The jobs of a suite, in the order they run (every seed of a block before the next block).

    ``seeds``: a count N (seeds 0..N-1) or the seeds themselves; ``suite``: a preset's blocks.
    """
    methods, conditions = set(methods), set(conditions)
    seed_list = sorted(range(seeds) if isinstance(seeds, int) else set(seeds))
    return [Job(method, condition, seed) for condition, block in suite if condition in conditions
            for seed in seed_list for method in block if method in methods]  # fmt: skip


def held_out_seeds(preset: Preset, extra_sets: Iterable[Path] = ()) -> list[int]:
    """The true-start scenes; raises if any of them is a scene of a shipped demo (or of ``extra_sets``)."""
    seeds = [HELD_OUT_SEED_START + i for i in range(preset.true_start_episodes)]
    shared = demo_seeds(extra_sets).intersection(seeds)
    if shared:
        raise ValueError(f"held-out scene seeds {sorted(shared)[:5]} are demo scenes; move HELD_OUT_SEED_START")
    return seeds


def demo_seeds(extra_sets: Iterable[Path] = ()) -> set[int]:
    """The scene seeds of every shipped demo set of the suite (and of ``extra_sets``)."""
    shipped = [dgql_envs.shipped_demos(name) for name in sorted(set(DEMO_FILES.values())) if is_shipped(name)]
    return {d.reset_seed for path in [*shipped, *extra_sets] for d in dgql_envs.load_demos(path).demos}


def is_shipped(name: str) -> bool:
    return (Path(dgql_envs.DEMOS_DIR) / name).is_file()


def full_demo_path(condition: str, cache: Path) -> Path:
    """The whole demo set of a condition: shipped, or recorded into ``cache`` by :func:`record_missing_demo_set`."""
    name = DEMO_FILES[condition]
    if is_shipped(name):
        return Path(dgql_envs.shipped_demos(name))
    path = cache / name
    if not path.is_file():
        raise FileNotFoundError(f"{name} (condition {condition}) is not shipped and not recorded in {cache}")
    return path


def record_missing_demo_set(condition: str, cache: Path) -> Path:
    """Record an unshipped set (scene seeds 0, 1, ...: the shipped sets of its expert are its prefixes) once,
    atomically; ``bingrasp_N_nearest.npz`` with the nearest-target expert."""
    name = DEMO_FILES[condition]
    if is_shipped(name) or (cache / name).is_file():
        return full_demo_path(condition, cache)
    from dgql_envs.bingrasp.expert import record_demo_set  # imports robosuite

    count, _, target = name.removeprefix("bingrasp_").removesuffix(".npz").partition("_")
    episodes = int(count)
    print(f"{condition}: recording {episodes:,} scripted-expert demos into {cache / name} (once)", flush=True)
    return Path(record_demo_set(episodes, seed=0, target=target or "clearance").save(cache / name))


def demo_path(preset: Preset, condition: str, cache: Path) -> Path:
    """The demo set of a condition; with ``demo_limit``, its first demos saved under ``cache``."""
    shipped = full_demo_path(condition, cache)
    if preset.demo_limit is None:
        return shipped
    path = cache / f"first{preset.demo_limit}_{shipped.name}"
    if not path.is_file():
        demo_set = dgql_envs.load_demos(shipped)
        dataclasses.replace(demo_set, demos=demo_set.demos[: preset.demo_limit]).save(path)
    return path


def hyperparams(preset: Preset, algo: str, env_id: str, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """The YAML entry (of ``folder``'s files), with the preset's overrides (tests only) applied to the keys it has."""
    entry = read_hyperparams(algo, env_id, folder)
    for key in ("batch_size", "learning_starts", "buffer_size", "offline_steps"):
        if getattr(preset, key) is not None and key in entry:
            entry[key] = getattr(preset, key)
    if preset.net_arch is not None:
        entry["policy_kwargs"] = {**entry.get("policy_kwargs", {}), "net_arch": list(preset.net_arch)}
    for item in entry.get("callback", []):
        for kwargs in item.values():
            if preset.curriculum_eval_freq is not None:
                kwargs["eval_freq"] = preset.curriculum_eval_freq
            if preset.curriculum_eval_episodes is not None:
                kwargs["n_eval_episodes"] = preset.curriculum_eval_episodes
    return entry


#: The id of the BC guide's curriculum entry (``qtopt.yml``), the same for every preset: the suite takes
#: its curriculum (callback, ``num_stages``) and the task's plain entry for the learner.
GUIDED_ID = "DGQL/Guided-v0"


def entry_id(preset: Preset, which: str) -> str:
    """The env id of a :data:`METHOD_ENTRIES` entry: the preset's ``plain`` or ``replay`` id, or ``guided``'s."""
    ids = {"plain": preset.plain_id, "replay": preset.replay_id, "guided": GUIDED_ID}
    if which not in ids:
        raise ValueError(f"which entry: one of {sorted(ids)}, got {which!r}")
    return ids[which]


#: The YAML entries (algorithm file, which id: plain, replay or guided) a method's jobs read.
METHOD_ENTRIES: dict[str, tuple[tuple[str, str], ...]] = {
    "dgql": (("qtopt", "replay"),),
    "qtopt": (("qtopt", "plain"),),
    "bc": (("bc", "plain"),),
    "cql": (("cql_qtopt", "plain"),),
    "awac": (("awac", "plain"),),
    "guide": (("bc", "plain"), ("qtopt", "plain"), ("qtopt", "guided")),
    "sac": (("sac_dgql", "replay"),),
}


def job_hyperparams(job: Job, preset: Preset, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """Every YAML entry a job reads (with the preset's overrides), as it reads back from a job file.

    Stored in the job file; a finished job whose entries have changed since is not skipped silently.
    """
    entries = {}
    for algo, which in METHOD_ENTRIES[job.method]:
        env_id = entry_id(preset, which)
        entries[f"{algo}.yml {env_id}"] = hyperparams(preset, algo, env_id, folder)
    return json.loads(json.dumps(entries, default=str))  # type: ignore[no-any-return]


def observation_kwargs(preset: Preset, folder: Path = HYPERPARAMS_DIR) -> dict[str, Any]:
    """The env kwargs of the observation every method gets: those of ``qtopt.yml``'s plain entry.

    Every env a job makes gets them (training, true-start evaluation, the demos' observations, the
    guide's inner env), so methods differ in what they learn, not in what they see.

    Raises:
        ValueError: an entry the suite reads sets other env kwargs (the curriculum's aside).
    """
    reference = dict(hyperparams(preset, "qtopt", preset.plain_id, folder).get("env_kwargs", {}))
    for algo, which in sorted({entry for entries in METHOD_ENTRIES.values() for entry in entries}):
        if which == "guided":  # only its curriculum is read: the guide's env sees what the plain entry says
            continue
        env_id = entry_id(preset, which)
        kwargs = hyperparams(preset, algo, env_id, folder).get("env_kwargs", {})
        seen = {key: value for key, value in kwargs.items() if key not in CURRICULUM_KWARGS}
        if seen != reference:
            raise ValueError(
                f"hyperparams/{algo}.yml {env_id} sets env_kwargs {seen}, but every method of the comparison must "
                f"see the observation of qtopt.yml {preset.plain_id}: {reference}"
            )
    return reference


def preset_record(preset: Preset) -> dict[str, Any]:
    """The preset as it reads back from a job file (JSON: tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(preset)))  # type: ignore[no-any-return]


#: Preset fields that say which jobs a suite runs, not how a job runs: a job file or checkpoint written
#: before its preset gained conditions (the ``nearest*`` ones) still belongs to it.
SUITE_FIELDS = ("conditions", "suite")


def _holds(current: list[Any], recorded: list[Any]) -> bool:
    """Whether every condition (or suite block) of ``recorded`` is one of ``current``'s."""
    return all(item in current for item in recorded)


def preset_matches(recorded: dict[str, Any], preset: Preset) -> bool:
    """Whether a job file's recorded preset is ``preset``.

    A field the preset gained after the file was written (absent from ``recorded``) matches when the
    preset holds that field's default: the job ran as the default says (e.g. the ``cpu`` suite's jobs
    from before ``suite`` and ``final_eval_scenes`` existed). The :data:`SUITE_FIELDS` match when the
    preset still holds every condition and suite block recorded (it may have gained more).
    """
    current = preset_record(preset)
    defaults = {f.name: f.default for f in dataclasses.fields(Preset) if f.default is not dataclasses.MISSING}
    if any(key not in current for key in recorded):
        return False
    for key, value in current.items():
        if key in SUITE_FIELDS:
            if key in recorded and not _holds(value, recorded[key]):
                return False
        elif key in recorded:
            if recorded[key] != value:
                return False
        elif key not in defaults or json.loads(json.dumps(defaults[key])) != value:
            return False
    return True


def job_identity(identity: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's identity without its preset's :data:`SUITE_FIELDS` (what two checkpoints of one job share)."""
    preset = identity.get("preset")
    if not isinstance(preset, dict):
        return identity
    return {**identity, "preset": {k: v for k, v in preset.items() if k not in SUITE_FIELDS}}
