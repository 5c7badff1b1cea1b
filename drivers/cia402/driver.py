"""The coil amplifier driver: a CiA 402 drive in a torque (current) mode, over CANopen or EtherCAT.

A thread of its own runs the cycle at ``cycle_hz`` — never the event loop: transports block (SDO
round trips; EtherCAT needs its process data exchanged on time). Each cycle it reads the drive's
state, writes the controlword one step towards operation enabled, and moves the current setpoint
towards the target at the slew limit: a current is ramped, never stepped, up and down.

A cycle whose exchange fails is counted in ``link.missed`` (and logged, at most every 10 s) and
tried again with the setpoint held; no exchange for :data:`LOST_AFTER_S` and at least two failures in
a row make the transport one that stops answering (a thread denied the GIL for a moment costs a
cycle, not the coil current; a reply that comes after its request timed out is read as the next
request's and that transfer is tried again, costing nothing; over CANopen each failure waits out
its 0.1 s SDO timeout, so a silent drive is lost on the second, 0.2 s after its last answer).

Faults: a drive in fault, a transport that stops answering, ``ramp_to_zero`` (estop) or
``close`` (shutdown) all put the target at 0 A, and a fault also drops the setpoint to 0 (the
drive's output stage is off). After a fault the drive is reset and re-enabled, but the current
stays at 0 A — and the fault stays in the status — until a new current is asked for: a fault never
ends in current coming back by itself.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

from drivers.base import AmplifierStatus, CoilAmplifierDriver, DriverContext, LinkHealth, LinkState
from drivers.cia402 import statemachine as sm
from drivers.cia402.transport import ERRORS, CANopenTransport, Cia402Transport, EtherCATTransport, TransportError
from drivers.config import Cia402AmplifierDriverConfig

log = logging.getLogger("armm.drivers.cia402")

CLOSED_BELOW_A = 0.02  # close() disables the drive once the measured current is below this
LOST_AFTER_S = 0.05  # without a successful exchange (and two failures in a row): the drive is not answering
MISS_LOG_INTERVAL_S = 10.0


class Cia402AmplifierDriver(CoilAmplifierDriver):
    def __init__(self, config: Cia402AmplifierDriverConfig, context: DriverContext | None = None,
                 transport: Cia402Transport | None = None) -> None:
        self.config = config
        self.link = LinkHealth()
        if transport is None:
            if config.transport == "canopen":
                transport = CANopenTransport(config.interface, config.channel, config.node_id, config.bitrate,
                                             port=config.port)
            else:
                transport = EtherCATTransport(config.ifname, config.slave_position)
        self.transport = transport
        self.mode = sm.CYCLIC_SYNCHRONOUS_TORQUE if config.mode == "cst" else sm.PROFILE_TORQUE
        self._lock = threading.Lock()
        self._target_a = 0.0
        self._setpoint_a = 0.0
        self._status = AmplifierStatus(0.0, 0.0, False)
        self.state: sm.State | None = None
        self.fault: str | None = None
        self.cycles = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._controlword = 0

    # ---- CoilAmplifierDriver ---------------------------------------------------------------------

    async def connect(self) -> None:
        import asyncio

        self.link.set(LinkState.CONNECTING)
        try:
            await asyncio.to_thread(self.transport.open)
        except TransportError as exc:
            self.link.set(LinkState.DISCONNECTED, str(exc))
            raise ConnectionError(str(exc)) from exc
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cia402-cycle", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.config.enable_timeout_s
        while self.state != sm.State.OPERATION_ENABLED:
            if time.monotonic() > deadline:
                raise ConnectionError(f"drive not enabled within {self.config.enable_timeout_s:g} s "
                                      f"(state {self.state}, {self.fault or 'no fault'})")
            await asyncio.sleep(0.01)
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        """Ramp to 0 A, wait (bounded) until the drive measures it, disable the drive, disconnect."""
        import asyncio

        self.ramp_to_zero()
        deadline = time.monotonic() + abs(self._setpoint_a) / self.config.slew_a_s + 1.0
        while ((abs(self._setpoint_a) > 0.0
                or (abs(self._status.current_a) > CLOSED_BELOW_A and self.link.state == LinkState.CONNECTED))
               and time.monotonic() < deadline and self._alive()):
            await asyncio.sleep(0.01)
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
            self._thread = None
        self.link.set(LinkState.DISCONNECTED)

    def set_current(self, amps: float) -> None:
        limit = self.config.current_limit_a
        if not abs(amps) <= limit:
            raise ValueError(f"coil current {amps} A is above the driver's limit of {limit} A")
        with self._lock:
            self._target_a = float(amps)
            self.fault = None  # a fault stays reported until the next current is asked for

    def ramp_to_zero(self) -> None:
        with self._lock:
            self._target_a = 0.0

    def status(self) -> AmplifierStatus:
        return self._status

    def reset_fault(self) -> str | None:
        """The cycle resets a faulted drive and enables it again by itself (at 0 A); this clears the
        fault it still reports, once the drive is back in operation enabled."""
        if self.link.state != LinkState.CONNECTED:
            return f"the drive is not connected ({self.link.state})"
        if self.state != sm.State.OPERATION_ENABLED:
            return f"the drive is still {self.state} ({self.fault or 'no fault'}): it did not come back"
        with self._lock:
            self.fault = None
            status = self._status
            self._status = AmplifierStatus(status.current_a, status.target_current_a, status.enabled, None)
        return None

    # ---- the cycle (driver thread) -----------------------------------------------------------------

    def _alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        period = 1.0 / self.config.cycle_hz
        deadline = time.monotonic()
        reading = None
        misses = 0
        last_ok = time.monotonic()
        logged_miss = -MISS_LOG_INTERVAL_S
        while not self._stop.is_set():
            deadline += period
            held = self._setpoint_a
            try:
                reading = self._cycle(reading, period)
                misses = 0
                last_ok = time.monotonic()
                if self.link.state == LinkState.LOST:
                    self.link.set(LinkState.CONNECTED)
                    log.info("coil amplifier answers again")
            except TransportError as exc:
                self._setpoint_a = held  # the drive never got this cycle's step: the ramp goes on from there
                misses += 1
                self.link.missed += 1
                now = time.monotonic()
                if misses >= 2 and now - last_ok >= LOST_AFTER_S:
                    self._lost(str(exc))
                    reading = None
                elif self.link.state == LinkState.CONNECTED and now - logged_miss >= MISS_LOG_INTERVAL_S:
                    logged_miss = now
                    log.info("coil amplifier: an exchange failed (%s); trying again (%d missed so far)", exc,
                             self.link.missed)
            except Exception as exc:  # never let the thread die silently: 0 A, report, keep trying
                log.exception("coil amplifier cycle failed")
                self._lost(f"{type(exc).__name__}: {exc}")
                reading = None
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                deadline = time.monotonic()
        # leaving: disable the drive (its output is already ramped to 0 by close())
        with contextlib.suppress(TransportError):
            self.transport.exchange(sm.SHUTDOWN, 0, self.mode)
        self.transport.close()

    def _cycle(self, reading, period: float):
        state = sm.state_of(reading.statusword) if reading is not None else None
        self.state = state
        if state in (sm.State.FAULT, sm.State.FAULT_REACTION_ACTIVE):
            code = reading.error_code
            fault = f"drive fault 0x{code:04X} ({ERRORS.get(code, 'see the drive manual')})"
            if fault != self.fault:
                self.fault = fault
                self.link.last_error = fault
                log.warning("coil amplifier: %s; current to 0 A", fault)
            with self._lock:
                self._target_a = 0.0
            self._setpoint_a = 0.0
        enabled = state == sm.State.OPERATION_ENABLED
        with self._lock:
            target = self._target_a if enabled else 0.0
        step = self.config.slew_a_s * period
        if not enabled:
            self._setpoint_a = 0.0
        else:
            self._setpoint_a += max(-step, min(step, target - self._setpoint_a))
        controlword = sm.controlword_towards(state or sm.State.SWITCH_ON_DISABLED, sm.State.OPERATION_ENABLED,
                                             self._controlword)
        self._controlword = controlword
        rated = self.transport.rated_current_a
        permille = round(self._setpoint_a / rated * 1000.0)
        reading = self.transport.exchange(controlword, permille, self.mode)
        self.cycles += 1
        self.link.received += 1
        self.link.sent += 1
        self._status = AmplifierStatus(reading.current_permille / 1000.0 * rated, target,
                                       sm.state_of(reading.statusword) == sm.State.OPERATION_ENABLED, self.fault)
        return reading

    def _lost(self, error: str) -> None:
        with self._lock:
            self._target_a = 0.0
        self._setpoint_a = 0.0
        if self.link.set(LinkState.LOST, error):
            log.warning("coil amplifier not answering: %s; current to 0 A", error)
        self._status = AmplifierStatus(self._status.current_a, 0.0, False, f"not answering: {error}")
