"""The examples in the docstrings of the core modules run as written (from the repository root)."""

import doctest

import pytest

import dgql_envs.replay
import dgql_envs.wrappers
import dgql_sb3.qlearning.qlearning


@pytest.mark.parametrize("module", [dgql_envs.replay, dgql_envs.wrappers, dgql_sb3.qlearning.qlearning])
def test_docstring_examples(module):
    result = doctest.testmod(module, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
