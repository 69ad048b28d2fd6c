"""Fixtures of the multi-host tests: they run where network namespaces can be made (root, iproute2), skip with the
reason elsewhere, and fail instead of skipping under COOP_REQUIRE_NETNS=1 (set by .ci/run, which runs as root)."""

from __future__ import annotations

import os

import pytest

from tests.multihost.netns import netns_problem

# What the scenario measured, printed at the end of the session (`pytest_terminal_summary`): name -> text.
MEASURED: dict[str, str] = {}


@pytest.fixture(scope="session")
def netns_possible() -> None:
    problem = netns_problem()
    if problem is None:
        return
    if os.environ.get("COOP_REQUIRE_NETNS") == "1":
        pytest.fail(f"COOP_REQUIRE_NETNS=1 but {problem}")
    pytest.skip(problem)


def pytest_terminal_summary(terminalreporter) -> None:
    if MEASURED:
        terminalreporter.section("multihost measurements")
        for name, text in MEASURED.items():
            terminalreporter.write_line(f"{name}: {text}")
