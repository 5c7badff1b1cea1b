"""The catheter insertion device: an MX-64(2.0) Dynamixel servo feeding the catheter through a gear
of radius r, in extended-position mode, driven through dynamixel-sdk.

dynamixel-sdk blocks and busy-polls the serial line, so a thread of its own owns the port: it
polls the present position, the moving flag and (when a status carries the Alert bit) the
hardware error status at ``poll_hz``, and writes the goal position and the profile velocity when
a move is asked for. Insertion length = (ticks − ticks at connect) / 4096 · 2πr.

Faults: a hardware error (overload, overheating, electrical shock) is reported; the servo has
already disabled its torque, and only a reboot clears it. A servo that stops answering (no reply to
:data:`MISSES_BEFORE_LOST` polls in a row: a single reply lost to line noise, or to a simulator whose
process was busy for a moment, is counted in ``link.missed`` and asked again) makes the link
``lost`` and the status say so; the driver keeps asking and, when the servo answers again,
commands it to hold where it is: a move interrupted by a fault is not resumed by itself.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time

from drivers.base import DriverContext, InsertionDeviceDriver, InsertionStatus, LinkHealth, LinkState
from drivers.config import DynamixelCIDDriverConfig
from drivers.dynamixel import protocol as dx
from drivers.threads import keep_normal_priority, release_normal_priority

log = logging.getLogger("armm.drivers.dynamixel")

MISSES_BEFORE_LOST = 3  # polls in a row without a reply (150 ms at the default 20 Hz) before it is lost

HARDWARE_ERRORS = {dx.HW_OVERLOAD: "overload", dx.HW_OVERHEATING: "overheating",
                   dx.HW_ELECTRICAL_SHOCK: "electrical shock", 1: "input voltage", 1 << 3: "motor encoder"}


class ServoError(ConnectionError):
    pass


class DynamixelCIDDriver(InsertionDeviceDriver):
    def __init__(self, config: DynamixelCIDDriverConfig, context: DriverContext | None = None) -> None:
        self.config = config
        self.link = LinkHealth()
        self._metres_per_tick = 2 * math.pi * config.gear_radius_mm * 1e-3 / dx.TICKS_PER_REV
        # one unit of the servo's profile velocity: the slowest it moves
        self.min_speed_m_s = dx.RPM_PER_UNIT / 60.0 * 2 * math.pi * config.gear_radius_mm * 1e-3
        self._lock = threading.Lock()
        self._request: tuple[int, int] | None = None  # (goal ticks, profile velocity units)
        self._status = InsertionStatus(0.0, 0.0, False)
        self._zero_ticks = 0
        self._target_m = 0.0
        self._fault: str | None = None
        self._reboot = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._port = None
        self._packets = None
        self.polls = 0

    # ---- InsertionDeviceDriver -------------------------------------------------------------------

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTING)
        try:
            await asyncio.to_thread(self._open)
        except ServoError as exc:
            self.link.set(LinkState.DISCONNECTED, str(exc))
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="dynamixel-cid", daemon=True)
        self._thread.start()
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.stop()
        await asyncio.sleep(2.0 / self.config.poll_hz)
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
            self._thread = None
        if self._port is not None:
            self._port.closePort()
            self._port = None
        self.link.set(LinkState.DISCONNECTED)

    def move_to(self, length_m: float, speed_m_s: float) -> None:
        if not (math.isfinite(length_m) and math.isfinite(speed_m_s) and speed_m_s > 0):
            raise ValueError("length and speed must be finite, the speed positive")
        ticks = self._zero_ticks + round(length_m / self._metres_per_tick)
        rpm = speed_m_s / (2 * math.pi * self.config.gear_radius_mm * 1e-3) * 60.0
        units = max(1, min(435, round(rpm / dx.RPM_PER_UNIT)))
        with self._lock:
            self._target_m = length_m
            self._request = (ticks, units)

    def stop(self) -> None:
        """Hold where it is now (the goal becomes the present position)."""
        with self._lock:
            self._request = (-1, 0)  # resolved to the present position by the thread
            self._target_m = self._status.length_m

    def status(self) -> InsertionStatus:
        """The last poll, with the commanded length as of now (a move asked for shows at once)."""
        status = self._status
        with self._lock:
            target = self._target_m
        return InsertionStatus(status.length_m, target, status.moving, status.fault)

    def reboot(self) -> None:
        """REBOOT the servo (its only way out of a hardware error), in the driver thread: torque
        comes back on where it stands, the insertion length carries on from where it was (a
        reboot may drop the multi-turn count, so the zero is re-based), and it holds still."""
        with self._lock:
            self._reboot = True

    # ---- the servo (driver thread) ---------------------------------------------------------------

    def _open(self) -> None:
        keep_normal_priority()  # an executor thread, polling for the servo's first answers (see _run)
        from dynamixel_sdk import PacketHandler, PortHandler

        port = PortHandler(self.config.port)
        try:
            if not port.openPort():
                raise ServoError(f"cannot open {self.config.port}")
        except Exception as exc:  # pyserial's SerialException
            raise ServoError(f"cannot open {self.config.port}: {exc}") from exc
        if not port.setBaudRate(self.config.baudrate):
            port.closePort()
            raise ServoError(f"{self.config.port}: baud rate {self.config.baudrate} refused")
        # The SDK opens the line with timeout=0 and spins on it while it waits for a reply; a short
        # blocking timeout makes it wait in select() instead, with the GIL released, so the wait
        # costs the daemon's control loops nothing (a spinning thread takes the GIL every 5 ms).
        port.ser.timeout = 0.002
        self._port, self._packets = port, PacketHandler(2.0)
        try:
            model = self._call("ping")
            if model != dx.MODEL_MX64_2:
                raise ServoError(f"servo {self.config.servo_id} is model {model}, "
                                 f"not an MX-64(2.0) ({dx.MODEL_MX64_2})")
            self._write(dx.TORQUE_ENABLE, 0)
            self._write(dx.OPERATING_MODE, dx.EXTENDED_POSITION_MODE)
            self._zero_ticks = self._read(dx.PRESENT_POSITION)
            self._write(dx.GOAL_POSITION, self._zero_ticks)
            self._write(dx.TORQUE_ENABLE, 1)
        except ServoError:
            port.closePort()
            self._port = None
            raise

    def _call(self, what: str, *args):
        try:
            return self._sdk(what, *args)
        except ServoError:
            raise
        except Exception as exc:  # the SDK indexes short or garbled replies without checking them
            raise ServoError(f"servo {self.config.servo_id}: garbled reply ({type(exc).__name__}: {exc})") from exc

    def _sdk(self, what: str, *args):
        sid = self.config.servo_id
        p, port = self._packets, self._port
        if what == "ping":
            value, comm, error = p.ping(port, sid)
        elif what == "reboot":
            comm, error = p.reboot(port, sid)
            value = None
        elif what == "read":
            address, size = args
            method = {1: p.read1ByteTxRx, 2: p.read2ByteTxRx, 4: p.read4ByteTxRx}[size]
            value, comm, error = method(port, sid, address)
        else:
            address, size, data = args
            method = {1: p.write1ByteTxRx, 2: p.write2ByteTxRx, 4: p.write4ByteTxRx}[size]
            comm, error = method(port, sid, address, data & ((1 << 8 * size) - 1))
            value = None
        if comm != 0:
            raise ServoError(f"servo {sid}: {p.getTxRxResult(comm)}")
        self._alert = bool(error & dx.ALERT)
        if error & 0x7F:
            raise ServoError(f"servo {sid}: {p.getRxPacketError(error)}")
        return value

    def _read(self, field: tuple[int, int]) -> int:
        value = self._call("read", *field)
        size = field[1]
        if value >= 1 << (8 * size - 1) and field in (dx.PRESENT_POSITION, dx.PRESENT_VELOCITY, dx.GOAL_POSITION):
            value -= 1 << 8 * size  # signed
        return value

    def _write(self, field: tuple[int, int], value: int) -> None:
        self._call("write", field[0], field[1], value)

    def _run(self) -> None:
        # The SDK waits for a status packet by polling the port in a loop: never real-time (it would
        # keep the servo's own simulator, or anything else on that core, from answering)
        keep_normal_priority()
        try:
            self._poll_forever()
        finally:
            release_normal_priority()

    def _poll_forever(self) -> None:
        period = 1.0 / self.config.poll_hz
        misses = 0
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self._poll()
                misses = 0
                if self.link.state == LinkState.LOST:
                    self.link.set(LinkState.CONNECTED)
                    log.info("CID servo answers again; holding where it is")
                    with self._lock:
                        self._request = (-1, 0)
            except ServoError as exc:
                misses += 1
                self.link.missed += 1
                if misses >= MISSES_BEFORE_LOST:
                    self._lost(str(exc))
            except Exception as exc:  # never let the thread die silently: report, and keep trying
                log.exception("CID driver cycle failed")
                self._lost(f"{type(exc).__name__}: {exc}")
            time.sleep(max(0.0, period - (time.monotonic() - started)))

    def _do_reboot(self) -> None:
        length = self._status.length_m
        self._call("reboot")
        deadline = time.monotonic() + 2.0
        while True:  # the servo is back when it answers a ping
            try:
                self._call("ping")
                break
            except ServoError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self._write(dx.TORQUE_ENABLE, 0)
        self._write(dx.OPERATING_MODE, dx.EXTENDED_POSITION_MODE)
        ticks = self._read(dx.PRESENT_POSITION)
        self._zero_ticks = ticks - round(length / self._metres_per_tick)
        self._write(dx.GOAL_POSITION, ticks)
        self._write(dx.TORQUE_ENABLE, 1)
        self._fault = None
        self._target_m = length
        self.link.last_error = None
        log.info("CID servo rebooted; holding at %.3f mm", length * 1e3)

    def _poll(self) -> None:
        with self._lock:
            reboot, self._reboot = self._reboot, False
        if reboot:
            self._do_reboot()
        self._alert = False
        ticks = self._read(dx.PRESENT_POSITION)
        moving = bool(self._read(dx.MOVING))
        if self._alert:
            error = self._read(dx.HARDWARE_ERROR)
            names = [name for bit, name in HARDWARE_ERRORS.items() if error & bit] or [f"0x{error:02X}"]
            fault = f"servo hardware error: {', '.join(names)} (torque off until a reboot)"
            if fault != self._fault:
                log.warning("CID: %s", fault)
                self.link.last_error = fault
            self._fault = fault
        with self._lock:
            request, self._request = self._request, None
        if request is not None and self._fault is None:
            goal, units = request
            try:
                if goal == -1:
                    goal = ticks
                else:
                    self._write(dx.PROFILE_VELOCITY, units)
                self._write(dx.GOAL_POSITION, goal)
            except ServoError:
                with self._lock:  # not lost: it goes out with the next poll, unless a newer one came
                    if self._request is None:
                        self._request = request
                raise
        self.polls += 1
        self.link.received += 1
        length = (ticks - self._zero_ticks) * self._metres_per_tick
        self._status = InsertionStatus(length, self._target_m, moving, self._fault)

    def _lost(self, error: str) -> None:
        with self._lock:  # a move pending when the link went is void: it holds where it is when it answers
            self._request = (-1, 0)
            self._target_m = self._status.length_m
        s = self._status
        # the fault first, then the link: a reader that sees the link lost also sees why (a test
        # caught the link lost with no fault yet, between the two)
        self._status = InsertionStatus(s.length_m, s.length_m, False, f"not answering: {error}")
        if self.link.set(LinkState.LOST, error):
            log.warning("CID servo not answering: %s", error)
