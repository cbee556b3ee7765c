"""The SITL binaries these tests fly, from the documented environment variables
(docs/SITL.md §8): each test is skipped, saying so, when its variable is not set."""

from __future__ import annotations

import os

import pytest

from sim.sitl.launch import BINARY_ENV


def sitl_binary(autopilot: str) -> str:
    """The binary of `autopilot` ("ardupilot-sitl", "px4-sitl"), or skip the test."""
    name = BINARY_ENV[autopilot]
    path = os.environ.get(name, "")
    if not path:
        pytest.skip(f"{autopilot}: set ${name} to the SITL binary to run this test "
                    "(docs/SITL.md)")
    return path


# Instance 1 by default (the ports 14541, 14551, 5611 ...): apart from a stand-in demo's
INSTANCE = int(os.environ.get("IBVS_SITL_INSTANCE", "1"))
