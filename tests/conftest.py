"""Shared fixtures: random loopback ports, a repo-root path, hypothesis profiles; the xdist
groups of the modules whose shared fixtures are expensive."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO_ROOT = Path(__file__).resolve().parents[1]

settings.register_profile(
    "ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", max_examples=30, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


def free_tcp_port() -> int:
    """Return a currently free loopback TCP port (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture
def free_port() -> int:
    return free_tcp_port()


@pytest.fixture(autouse=True)
def _private_state_dir(tmp_path_factory: pytest.TempPathFactory,
                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test gets its own state directory (the E-stop latch files live there), so a latch
    one test sets never holds another test's rig, nor the user's."""
    monkeypatch.setenv("STAGELAB_STATE_DIR", str(tmp_path_factory.mktemp("state")))


#: Tests (node id prefixes) whose module- or session-scoped fixtures are expensive: the wheel
#: built and installed (test_install), the records made on the simulated rig (records/, one
#: session fixture for both modules), the identifications (test_identify), the rig processes
#: of test_engine_resume, test_run_cli and the contract classes. `dev.py test` runs the suite
#: on two xdist workers with --dist loadgroup: a group's tests all run on one worker, so its
#: fixtures are made once, not once on each worker. Without xdist the marker does nothing.
SHARED_FIXTURE_GROUPS = {
    "tests/test_install.py": "install",
    "tests/records/": "records",
    "tests/app/test_identify.py": "identify",
    "tests/app/test_engine_resume.py": "engine_resume",
    "tests/app/test_run_cli.py": "run_cli",
    "tests/contract/": "contract",
}


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the markers into node ids
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        for prefix, group in SHARED_FIXTURE_GROUPS.items():
            if item.nodeid.startswith(prefix):
                item.add_marker(pytest.mark.xdist_group(group))
                break
