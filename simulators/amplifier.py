"""A coil amplifier on the bus: a CiA 402 drive (canopen LocalNode) on a python-can bus, driving an
R-L coil through a current loop, with an I²t thermal limit and injectable faults.

The drive: the CiA 402 state machine of drivers/cia402/statemachine.py (the drive's side of the
table), modes profile torque (4) and cyclic synchronous torque (10), the target in ‰ of the rated
current (0x6075, mA), the actual current in ‰ (0x6078), the error code (0x603F). Only in
operation enabled does the output stage drive the coil; a fault opens it at once.

The coil: ``L di/dt = v − R i`` with a PI current loop whose voltage is limited by the DC link,
integrated in 0.5 ms steps up to "now" whenever the bus touches the drive (every SDO), so it costs
nothing between accesses and no thread competes with the daemon for the GIL. Faults: over-current
(|i| above the trip level, 0x2310), over-temperature (the I²t integral above its limit, 0x4210), communication loss (no
controlword for ``comm_timeout_s`` while enabled, 0x8130), or any of them injected by a test.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from drivers.cia402 import statemachine as sm
from drivers.cia402.transport import (
    CONTROLWORD,
    CURRENT_ACTUAL,
    ERROR_CODE,
    ERROR_REGISTER,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    RATED_CURRENT,
    STATUSWORD,
    TARGET_TORQUE,
    bus_options,
    object_dictionary,
)

log = logging.getLogger("armm.sim.amplifier")

FAULTS = {"over_current": 0x2310, "over_temperature": 0x4210, "communication_loss": 0x8130}


class CoilDriveSimulator:
    def __init__(self, interface: str = "virtual", channel: str = "armm-coil", node_id: int = 1,
                 resistance_ohm: float = 3.4, inductance_h: float = 0.15, rated_current_a: float = 15.0,
                 dc_link_v: float = 48.0, trip_current_a: float = 16.0, continuous_current_a: float = 8.0,
                 i2t_limit_a2s: float = 200.0, comm_timeout_s: float = 0.3, rate_hz: float = 2000.0,
                 clock=time.monotonic, port: int | None = None) -> None:
        self.interface, self.channel, self.node_id, self.port = interface, channel, node_id, port
        self.R, self.L = resistance_ohm, inductance_h
        self.rated_current_a = rated_current_a
        self.dc_link_v = dc_link_v
        self.trip_current_a = trip_current_a
        self.continuous_current_a = continuous_current_a
        self.i2t_limit = i2t_limit_a2s
        self.comm_timeout_s = comm_timeout_s
        self.dt = 1.0 / rate_hz
        self.state = sm.State.SWITCH_ON_DISABLED
        self.mode = 0
        self.target_permille = 0
        self.current_a = 0.0
        self.i2t = 0.0
        self.error_code = 0
        self.silent = False  # a drive that stops answering (cable, power)
        self.controlword = 0
        self._last_controlword_s = time.monotonic()
        self._integral = 0.0
        self._lock = threading.Lock()
        self._clock = clock
        self._t0 = clock()
        self._advanced_s = self._t0
        self._network = None
        self.history: list[tuple[float, float, float]] = []  # (time, target A, actual A), for tests

    # ---- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        import canopen

        self._network = canopen.Network()
        self._network.NOTIFIER_CYCLE = 0.05  # its notifier thread sees a disconnect this soon, not after 1 s
        self._network.connect(**bus_options(self.interface, self.channel, port=self.port), receive_own_messages=False)
        node = canopen.LocalNode(self.node_id, object_dictionary())
        node.add_read_callback(self._read)
        node.add_write_callback(self._write)
        node.sdo[RATED_CURRENT].raw = int(self.rated_current_a * 1000)
        self._node = self._network.add_node(node)
        self._advanced_s = self._last_controlword_s = self._clock()

    def stop(self) -> None:
        if self._network is not None:
            self._network.disconnect()
            self._network = None

    def inject(self, fault: str) -> None:
        """Put the drive in fault (``over_current``, ``over_temperature``, ``communication_loss``)."""
        with self._lock:
            self._advance()
            self._fault(FAULTS[fault])

    # ---- the object dictionary -----------------------------------------------------------------

    def _read(self, index: int, subindex: int, od):
        if self.silent:
            raise RuntimeError("drive silent")  # canopen then aborts the SDO; the client times out or errors
        with self._lock:
            self._advance()
            if index == STATUSWORD:
                return sm.STATUSWORD[self.state] | (1 << 9)  # remote
            if index == CURRENT_ACTUAL:
                return round(self.current_a / self.rated_current_a * 1000.0)
            if index == MODES_DISPLAY:
                return self.mode
            if index == ERROR_CODE:
                return self.error_code
            if index == ERROR_REGISTER:
                return 1 if self.error_code else 0
        return None

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        if self.silent:
            raise RuntimeError("drive silent")
        value = int.from_bytes(data, "little", signed=index in (TARGET_TORQUE, MODES_OF_OPERATION))
        with self._lock:
            if index == CONTROLWORD:
                # the life guard is judged on the frame's arrival: a write this simulator is late to
                # take (its process was busy) came in time, and the catch-up below does not count
                # its own delay as the master's silence
                self._last_controlword_s = self._clock()
            self._advance()
            if index == CONTROLWORD:
                previous, self.controlword = self.controlword, value
                before = self.state
                self.state = sm.drive_transition(self.state, value, previous)
                if before in (sm.State.FAULT,) and self.state == sm.State.SWITCH_ON_DISABLED:
                    self.error_code = 0
                    self.i2t = 0.0
            elif index == MODES_OF_OPERATION:
                self.mode = value if value in (sm.PROFILE_TORQUE, sm.CYCLIC_SYNCHRONOUS_TORQUE) else self.mode
            elif index == TARGET_TORQUE:
                self.target_permille = max(-1000, min(1000, value))

    # ---- the coil ------------------------------------------------------------------------------

    def _fault(self, code: int) -> None:
        if self.state != sm.State.FAULT:
            log.info("coil drive fault 0x%04X", code)
        self.state = sm.State.FAULT
        self.error_code = code

    def _advance(self) -> None:
        """Integrate the coil and the current loop up to now (called with the lock held)."""
        now = self._clock()
        kp = self.L / (5 * self.dt) * 0.2  # a current loop a few ms fast
        ki = self.R / (5 * self.dt) * 0.2
        steps = min(int((now - self._advanced_s) / self.dt), 4000)  # at most 2 s of catching up
        for _ in range(steps):
            self._advanced_s += self.dt
            enabled = self.state == sm.State.OPERATION_ENABLED and self.mode in (
                sm.PROFILE_TORQUE, sm.CYCLIC_SYNCHRONOUS_TORQUE)
            if enabled and self._advanced_s - self._last_controlword_s > self.comm_timeout_s:
                self._fault(FAULTS["communication_loss"])
                enabled = False
            target = self.target_permille / 1000.0 * self.rated_current_a if enabled else 0.0
            if enabled:
                error = target - self.current_a
                self._integral += error * self.dt
                v = max(-self.dc_link_v, min(self.dc_link_v, kp * error + ki * self._integral))
                self.current_a += (v - self.R * self.current_a) / self.L * self.dt
            else:  # the open stage discharges the coil into the DC link, to 0
                self._integral = 0.0
                di = (self.dc_link_v + self.R * abs(self.current_a)) / self.L * self.dt
                i = self.current_a
                self.current_a = 0.0 if abs(i) <= di else i - math.copysign(di, i)
            self.i2t = max(0.0, self.i2t + (self.current_a**2 - self.continuous_current_a**2) * self.dt)
            if abs(self.current_a) > self.trip_current_a:
                self._fault(FAULTS["over_current"])
            elif self.i2t > self.i2t_limit:
                self._fault(FAULTS["over_temperature"])
            if len(self.history) < 200_000:
                self.history.append((self._advanced_s - self._t0, target, self.current_a))
        if steps == 4000:
            self._advanced_s = now
