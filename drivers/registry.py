"""From a device and the config's ``kind`` to a driver class, imported only when asked for.

Like python-can's interface registry: the daemon names no backend module in its imports, so a
lab machine without (say) pysoem still starts a configuration that does not use it. The simulated
drivers are named here by import string only; this is the one place allowed to name a simulator.
"""

from __future__ import annotations

import importlib
from typing import Any

DRIVERS: dict[str, dict[str, str]] = {
    "arm": {"mock": "drivers.mock:MockArm", "sim": "simulators.embedded:SimArmDriver",
            "ur": "drivers.ur.driver:URArmDriver"},
    "tracker": {"mock": "drivers.mock:MockTracker", "sim": "simulators.embedded:SimTrackerDriver",
                "natnet": "drivers.natnet.driver:NatNetTrackerDriver", "replay": "drivers.replay:ReplayTracker"},
    "amplifier": {"mock": "drivers.mock:MockAmplifier", "sim": "simulators.embedded:SimAmplifierDriver",
                  "cia402": "drivers.cia402.driver:Cia402AmplifierDriver"},
    "cid": {"mock": "drivers.mock:MockInsertionDevice", "sim": "simulators.embedded:SimInsertionDevice",
            "dynamixel": "drivers.dynamixel.driver:DynamixelCIDDriver"},
    "ultrasound": {"mock": "drivers.mock:MockUltrasound",
                   "openigtlink": "drivers.openigtlink.image:OpenIGTLinkImageDriver"},
}

#: the simulation on the daemon's event loop (``simulation.process: in_daemon``; ``kind: sim`` drivers need it)
SIMULATION = "simulators.embedded:EmbeddedSimulation"
#: the daemon's stand-in for the same simulation run in a child process (``simulation.process: separate``)
SIMULATION_PROCESS = "simulators.remote:RemoteSimulation"


def load(target: str) -> Any:
    """Import ``package.module:Name`` and return the attribute."""
    module_name, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module_name), attribute)


def driver_class(device: str, kind: str) -> type:
    try:
        target = DRIVERS[device][kind]
    except KeyError:
        known = ", ".join(sorted(DRIVERS.get(device, {})))
        raise LookupError(f"no {device} driver of kind {kind!r} (known: {known})") from None
    return load(target)
