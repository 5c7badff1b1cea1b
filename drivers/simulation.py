"""What the daemon asks of a simulated room, whichever runs it: :class:`Simulation`.

Two implement it: the simulation on the daemon's own event loop (``simulators.embedded``'s
``EmbeddedSimulation``, ``simulation.process: in_daemon``) and the daemon's handle on the same
simulation run in a child process (``simulators.remote``'s ``RemoteSimulation``, the default). The
daemon names neither (its import contracts keep it from the simulators); it loads one by import
string (drivers/registry.py) and speaks to it through this protocol only. The ``serve_*`` calls
are the plan of what to serve, made before :meth:`Simulation.run`; the room's calls that the API
makes while it runs (bodies, the truths of an experiment) go through :meth:`Simulation.ask`, which
a simulation in a child process answers over its pipe.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from .base import ArmSpec


@runtime_checkable
class Simulation(Protocol):
    #: where it runs: ``in_daemon`` (the daemon's event loop) or ``separate`` (a child process)
    process: str

    @property
    def responsive(self) -> bool:
        """Heard from lately (a simulation on the daemon's loop always is)."""
        ...

    # ---- the plan (before run) ------------------------------------------------------------------

    def serve_ur(self, spec: ArmSpec, host: str, ports: tuple[int, int, int] = (30004, 30002, 29999)) -> object:
        """A UR controller for this arm at ``host`` (RTDE, secondary interface, dashboard)."""
        ...

    def serve_natnet(self, host: str, command_port: int = 1510, data_port: int = 1511, rate_hz: float = 120.0,
                     options: dict | None = None, multicast_group: str | None = None) -> object:
        """The tracked room over NatNet at ``host`` (``options``: the tracker model and its parameters)."""
        ...

    def serve_amplifier(self, interface: str, channel: str, node_id: int, resistance_ohm: float,
                        inductance_h: float, rated_current_a: float, trip_current_a: float,
                        continuous_current_a: float, i2t_limit_a2s: float, life_guard_s: float = 1.0,
                        port: int | None = None) -> object:
        """A CiA 402 coil drive on a python-can bus."""
        ...

    def serve_cid(self, link: str, servo_id: int = 1) -> object:
        """The CID's servo (Dynamixel 2.0) on a pty linked at ``link``."""
        ...

    def serve_ultrasound(self, host: str, port: int, rate_hz: float, arm: str, imaging: dict | None = None,
                         phantom: dict | None = None, catheter: dict | None = None,
                         image_to_probe: list | None = None, device: str = "Image") -> object:
        """The probe on ``arm`` as a scanner serving B-mode frames over OpenIGTLink IMAGE."""
        ...

    def simulate_mockup(self, geometry: dict, catheter: dict, coil_arm: str, field_map: str) -> None:
        """The catheter in the arterial mockup, bent by the coil on ``coil_arm``."""
        ...

    # ---- running --------------------------------------------------------------------------------

    async def run(self) -> None:
        """Serve and tick every device until cancelled; raises why if it cannot go on."""
        ...

    async def wait_ready(self) -> None:
        """Until every server listens."""
        ...

    async def ask(self, method: str, *args: Any) -> Any:
        """One of the room's calls (add_body, remove_body, bodies, reserved_body_names,
        catheter_truth, ultrasound_truth), answered by the room."""
        ...

    async def ask_loop_stats(self) -> dict[str, dict]:
        """Each simulated loop's pacing, with the process it runs in."""
        ...
