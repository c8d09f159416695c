"""Shared fixtures."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture
def line_demos(tmp_path):
    """A shortest-path demo set for a short line grid (length 6, 5 actions), saved to a file."""
    from dgql_envs.make_demos import gridworld_demo_set

    return gridworld_demo_set("DGQL/LineGrid-v0", env_kwargs={"length": 6}).save(tmp_path / "line6.npz")


@pytest.fixture(scope="session", autouse=True)
def _sb3_logs_in_pytests_temp(tmp_path_factory):
    """SB3's ``learn()`` without TensorBoard makes a folder ``/tmp/SB3-<date>`` per call unless ``SB3_LOGDIR``
    names one: the suite's (and its subprocesses') go into pytest's temporary folder instead."""
    os.environ.setdefault("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3_logs")))


@pytest.fixture(autouse=True)
def _robot_tests_are_marked(request):
    """A test without the ``robot`` marker must not import robosuite (``make test-fast`` runs it without)."""
    import sys

    had_robosuite = "robosuite" in sys.modules
    yield
    if not had_robosuite and "robosuite" in sys.modules and request.node.get_closest_marker("robot") is None:
        pytest.fail(f"{request.node.nodeid} imports robosuite: mark it @pytest.mark.robot")


@pytest.fixture
def one_ray_at_a_time(tmp_path_factory):
    """Hold a lock shared by the suite's processes (``make test`` runs ``pytest -n 2``) while a test runs
    its own local Ray: two local Ray clusters at once would compete for the 2 cores and see each
    other's worker processes."""
    import fcntl

    lock = tmp_path_factory.getbasetemp().parent / "dgql-ray.lock"
    with open(lock, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
