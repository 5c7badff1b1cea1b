"""The composition root: the System and the services over it, built from one configuration and
wired together here, the one place that knows both.

The System (system.py) builds the drivers and runs the tasks; it knows no service. The services
(services/) are each given the handles and holders they use, never the System. This module
builds both, hands each service its part of the System, and hooks the services on to it: the
catheter ends its deflection on an estop, both it and the registration end what they started at
shutdown (before the arms stop), telemetry, the OpenIGTLink and the Foxglove live servers run as the
System's supervised tasks. The
app's lifespan (app.py) runs a :class:`Daemon`; the API reaches the services through
``app.state`` (api/deps.py), not through the System.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator

import numpy as np

from drivers.registry import driver_class

from .access.lease import OPERATOR_ABSENT
from .access.service import Access
from .arm import TRACKING_STATES, ArmState
from .config import ArmmConfig
from .services.catheter import CatheterService
from .services.foxglove_live import FoxgloveLive
from .services.igtlink import OpenIGTLinkServer
from .services.metrics import Metrics
from .services.recording import Recorder, file_contents
from .services.recording_topics import group_topics
from .services.registration import WorkspaceRegistration
from .services.telemetry import Telemetry
from .services.ultrasound import UltrasoundService
from .system import System


class Daemon:
    def __init__(self, config: ArmmConfig) -> None:
        self.config = config
        self.system = system = System(config)
        self.catheter = CatheterService(
            config.catheter, config.coil, config.cid, arms=system.arms, amplifier=system.amplifier, cid=system.cid,
            world=system.tracking.world, events=system.events, start_job=system.start_job,
            estop_latched=lambda: system.estop_latched, worker=system.worker)
        self.registration = WorkspaceRegistration(
            config.tracking.registration, np.array(config.tracking.tracker_to_global), arms=system.arms,
            tracking=system.tracking, objects=system.objects, events=system.events, start_job=system.start_job,
            coil_live=self._coil_live, worker=system.worker)
        system.tracking.add_users(self.catheter.bodies_used)
        system.tracking.add_users(self.registration.bodies_used)
        system.tracking.set_registration(self.registration.T)  # a stored registration outranks the config's
        ws = config.workspace
        self.telemetry = Telemetry(
            config.telemetry.rate_hz, self._sample,
            {"workspace": {"center_mm": list(ws.center_mm), "radius_mm": ws.radius_mm, "floor_z_mm": ws.floor_z_mm},
             "cameras": system.camera_rig},
            system.events, system.health)
        system.on_estop(self.catheter.stop)  # the coil current ramps to 0, the CID stops, a deflection ends
        system.on_shutdown(self.catheter.close)
        system.on_shutdown(self.registration.close)
        system.add_task("telemetry", "telemetry", self.telemetry.run)
        self.access = Access(config, system.events, self._operator_absent)
        system.add_task("access:lease", "access", self.access.lease.watch)
        self.metrics = Metrics(arms=system.arms, devices=system.devices, tracking=system.tracking,
                               events=system.events, lag=system.lag, estop_latched=lambda: system.estop_latched,
                               telemetry=self.telemetry, catheter=self.catheter)
        self.foxglove: FoxgloveLive | None = None
        if config.foxglove.enabled:
            self.foxglove = FoxgloveLive(config.foxglove, [t for group in config.foxglove.topics
                                                           for t in group_topics(group, list(system.arms))],
                                         system.events)
            system.add_task("foxglove", None, self.foxglove.run)
        self.recorder = Recorder(config.recording, rings=system.blocks.cycles, arms=system.arms,
                                 tracking=system.tracking,
                                 telemetry=self.telemetry, catheter=self.catheter, events=system.events,
                                 file_contents=file_contents(config.model_dump_json(), self.registration.as_dict,
                                                             system.camera_rig), live=self.foxglove)
        self.access.audit.subscribe(self.recorder.on_command)
        system.add_world_listener(self.recorder.on_world)
        system.add_task("recording", None, self.recorder.run)
        system.on_shutdown(self.recorder.close)  # the open file finished before the devices close
        self.ultrasound: UltrasoundService | None = None
        if config.ultrasound.enabled:
            us = config.ultrasound
            scanner = driver_class("ultrasound", us.driver.kind)(us.driver, system.context)
            self.ultrasound = UltrasoundService(us, scanner, system.arms, self.catheter.tip_pose, system.events)
            system.add_task("ultrasound", None, self.ultrasound.run)
        self.igtlink: OpenIGTLinkServer | None = None
        if config.openigtlink.enabled:
            self.igtlink = OpenIGTLinkServer(config.openigtlink, world=system.tracking.world, arms=system.arms,
                                             catheter_tip=self.catheter.tip_pose, state=self._state_summary,
                                             events=system.events)
            system.add_task("openigtlink", None, self.igtlink.run)

    def _state_summary(self) -> dict:
        """What the daemon is doing, in a few words per part (OpenIGTLink's state STRING)."""
        catheter = self.catheter
        return {"estop": self.system.estop_latched,
                "arms": {name: {"state": str(arm.state), "reason": arm.reason}
                         for name, arm in self.system.arms.items()},
                "catheter": {"state": catheter.state, "reason": catheter.reason}}

    def _operator_absent(self, reason: str = OPERATOR_ABSENT) -> None:
        """The lease holder's presence lapsed: every arm that follows a target holds still, the
        coil ramps to 0, an automatic registration ends."""
        self.catheter.stop(reason)
        self.registration.cancel_auto()
        for name, arm in self.system.arms.items():
            if arm.state in TRACKING_STATES or arm.state == ArmState.EMERGENCY_STANDBY:
                self.system.start_job(f"access:absent:{name}", None, lambda arm=arm: arm.standby(reason))

    def _coil_live(self, arm: str) -> bool:
        """Whether a deflection keeps the coil on ``arm`` live (the registration must not take it)."""
        return self.catheter.live and self.catheter.arm_name == arm

    def _sample(self) -> dict:
        """A telemetry frame's body: everything's latest state."""
        system = self.system
        return {"estop": system.estop_latched, "arms": [arm.telemetry() for arm in system.arms.values()],
                "world": system.world_dict(), "catheter": self.catheter.status()}

    @contextlib.asynccontextmanager
    async def running(self) -> AsyncIterator[Daemon]:
        """The System running (its devices connected, its tasks and the services' started), until exit."""
        self.access.start()
        try:
            async with self.system.running():
                yield self
        finally:
            self.access.close()
