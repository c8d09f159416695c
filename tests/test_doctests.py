"""The examples in the docstrings of every dgql module run as written (from the repository root)."""

import doctest
import importlib
import pkgutil

import pytest

import dgql_envs
import dgql_sb3

#: Modules that import robosuite when imported (the probes import BinGrasp's modules).
ROBOT_MODULES = ("dgql_envs.bingrasp.", "dgql_sb3.experiments.probes.")


def _modules() -> list:
    names = []
    for package in (dgql_envs, dgql_sb3):
        names.append(package.__name__)
        names += [info.name for info in pkgutil.walk_packages(package.__path__, prefix=package.__name__ + ".")]
    return [pytest.param(name, marks=pytest.mark.robot) if name.startswith(ROBOT_MODULES) else name for name in names]


@pytest.mark.parametrize("name", _modules())
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), raise_on_error=False, verbose=False)
    assert result.failed == 0


def test_the_core_modules_have_examples():
    modules = (
        "dgql_envs.replay", "dgql_envs.wrappers", "dgql_envs.shipped", "dgql_envs.guide", "dgql_sb3.qlearning.qlearning"
    )  # fmt: skip
    for module in modules:
        assert doctest.testmod(importlib.import_module(module)).attempted > 0, module
