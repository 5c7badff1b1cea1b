"""The browser tests' room: config.yaml's, its arms at 125 Hz (a CB3's rate) instead of 500.

Chromium drawing the 3D view in software (no GPU here) takes about a core; beside it, two arm
loops and their simulated controllers at 500 Hz leave the simulated devices short of CPU on a
2-core host, and a stall past the robot's 100 ms watchdog stops an arm the test is watching. The
console is what these tests are about; the loops at 500 Hz are tested without a browser."""

from __future__ import annotations

import pytest

from armm_server.config import ArmmConfig
from drivers.natnet.rig import DEFAULT_RIG
from tests.conftest import config_with

CONSOLE_RATE_HZ = 125
# the control program's watchdog (10 Hz by default): a stall of the room of 100–250 ms while
# Chromium draws would stop the program, and the arm the test watches with it
CONSOLE_WATCHDOG_HZ = 4.0


def console_config(**changes: object) -> ArmmConfig:
    """:func:`tests.conftest.config_with`, the arms at :data:`CONSOLE_RATE_HZ` with their control
    program's watchdog at :data:`CONSOLE_WATCHDOG_HZ`, and the bundled camera rig for the console
    to draw (the suites' simulated tracker is the noise model)."""
    base = config_with().model_dump()
    arms = {name: {**arm, "control_rate_hz": CONSOLE_RATE_HZ,
                   "driver": {**arm["driver"], "watchdog_hz": CONSOLE_WATCHDOG_HZ}}
            for name, arm in base["arms"].items()}
    tracking = {**base["tracking"], "camera_rig_file": str(DEFAULT_RIG)}
    return config_with(**{"arms": arms, "tracking": tracking, **changes})


@pytest.fixture
def config() -> ArmmConfig:
    return console_config()
