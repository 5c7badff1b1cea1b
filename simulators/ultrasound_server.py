"""The simulated scanner on the wire: B-mode frames as OpenIGTLink IMAGE messages, as PLUS serves them.

A PLUS server with a scanner and a tracker sends IMAGE messages (device ``Image``) at the
scanner's frame rate to every client; the daemon's OpenIGTLink image driver is such a client.
Here each frame is :class:`~simulators.ultrasound.BModeSimulator`'s image of the phantom (a
body of the simulated room, ``phantom_body``) seen from the probe on ``arm`` (its TCP from the
simulated controller's joints: the truth, not the tracker's estimate), with the catheter's tip
where the CID's feed has put it (simulators/catheter.py). The poses are read on the
simulation's loop; the image is computed on a thread (numpy and scipy release the GIL), and only
while a client is connected. A client that does not read falls behind by whole frames, never
with a half-sent one: a frame waits only if its writer's buffer is below ``max_buffered_bytes``.

What it does not model: PLUS's own TRANSFORM messages (the daemon has the probe's pose from the
arm and the tracker), its capture latency, and any image processing (no speckle reduction).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyigtl

from .catheter import VesselCatheter
from .ultrasound import BModeSimulator, Tip
from .world import SimWorld

log = logging.getLogger("armm.sim.ultrasound")

_FAR = np.eye(4)
_FAR[:3, 3] = 1e3  # no phantom in the room: nothing echoes but the noise


@dataclass
class ScannerStats:
    frames: int = 0
    sent: int = 0
    skipped: int = 0  # frames a slow client did not get
    compute_s: float = 0.0  # the last frame's


class UltrasoundScannerSimulator:
    def __init__(self, world: SimWorld, arm: str, simulator: BModeSimulator, catheter: VesselCatheter | None,
                 insertion_ticks: Callable[[], float] | None, host: str, port: int, rate_hz: float,
                 clock: Callable[[], float], device: str = "Image", max_buffered_bytes: int = 1 << 20) -> None:
        self.world = world
        self.arm = arm
        self.simulator = simulator
        self.catheter = catheter
        self.insertion_ticks = insertion_ticks
        self.host, self.port = host, port
        self.rate_hz = rate_hz
        self.clock = clock
        self.device = device
        self.max_buffered_bytes = max_buffered_bytes
        self.stats = ScannerStats()
        self.last_tip: Tip | None = None  # the truth of the last frame, for the tests and the experiments
        self._clients: set[asyncio.StreamWriter] = set()
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for writer in list(self._clients):
                writer.close()
            self._clients.clear()
            self._server = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        try:
            while await reader.read(4096):  # what a client sends (PLUS's commands) is not answered
                pass
        except OSError:
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    def scene(self) -> tuple[np.ndarray, np.ndarray, Tip | None]:
        """(probe pose, phantom pose, tip) now: the truth, read on the simulation's loop."""
        arm = self.world.arms.get(self.arm)
        if arm is None:  # the arm is not simulated here: the probe images nothing
            return _FAR, np.eye(4), None
        probe = arm.kinematics.forward(np.array(arm.controller.q))
        tip = None
        phantom_pose = _FAR
        body = self.catheter and self.world.bodies.get(self.catheter.phantom_body)
        if body:
            t = self.clock()
            phantom_pose = np.eye(4)
            phantom_pose[:3, 3], phantom_pose[:3, :3] = self.world.pose_of(body, t)
            if self.catheter is not None and self.insertion_ticks is not None:
                tip = self.catheter.tip(self.world, self.simulator.phantom, self.insertion_ticks(), t)
        return probe, phantom_pose, tip

    async def tick_forever(self) -> None:
        period = 1.0 / self.rate_hz
        next_at = time.monotonic()
        while True:
            next_at += period
            if self._clients:
                probe, phantom, tip = self.scene()
                started = time.perf_counter()
                image = await asyncio.to_thread(self.simulator.image, probe, phantom, tip)
                self.stats.compute_s = time.perf_counter() - started
                self.last_tip = tip
                self.stats.frames += 1
                data = pyigtl.ImageMessage(image[np.newaxis], timestamp=time.time(), device_name=self.device).pack()
                for writer in list(self._clients):
                    transport = writer.transport
                    if transport.get_write_buffer_size() > self.max_buffered_bytes:
                        self.stats.skipped += 1
                        continue
                    with contextlib.suppress(OSError):
                        writer.write(data)
                        self.stats.sent += 1
            delay = next_at - time.monotonic()
            if delay < -period:  # fell behind (a moving probe's frames cost more): from now on
                next_at = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))
