"""The catheter insertion device's servo on a serial line: an MX-64(2.0) speaking Dynamixel
Protocol 2.0 on a pseudo-terminal (PING, READ, WRITE, SYNC_READ, SYNC_WRITE, REBOOT).

The control-table subset the driver uses (model 311, ID, operating mode, torque enable, hardware
error status, profile velocity, goal / present position, moving, present velocity); the EEPROM
area refuses writes while torque is on (access error), as the servo does. In extended-position
mode the shaft moves towards the goal at the profile velocity (0 means the velocity limit),
integrated whenever the line is read. An overload (injectable) disables torque, raises the Alert
bit of every status and stays until a REBOOT. A thread serves the pty; ``link`` makes a symlink
to its slave side, the name a driver opens.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import struct
import threading
import time
import tty

from drivers.dynamixel import protocol as dx

log = logging.getLogger("armm.sim.cid")

VELOCITY_LIMIT = 435  # × 0.229 rpm


class MX64Simulator:
    def __init__(self, servo_id: int = 1, link: str | None = None, clock=time.monotonic) -> None:
        self.servo_id = servo_id
        self.link = link
        self._clock = clock
        self.table = bytearray(662)
        self._set(dx.MODEL_NUMBER, dx.MODEL_MX64_2)
        self._set(dx.FIRMWARE, 52)
        self._set(dx.ID, servo_id)
        self._set(dx.OPERATING_MODE, 3)
        self.position = 0.0  # ticks (float: the motion is integrated)
        self.silent = False
        self.lost_packets = 0  # the next this many instruction packets are lost on the line (no effect, no reply)
        self.lost_writes = 0  # the same, for WRITE packets only
        self.requests = 0
        self._last = clock()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self.port = ""

    def _set(self, field: tuple[int, int], value: int) -> None:
        address, size = field
        self.table[address:address + size] = (value & ((1 << 8 * size) - 1)).to_bytes(size, "little")

    def _get(self, field: tuple[int, int], signed: bool = False) -> int:
        address, size = field
        return int.from_bytes(self.table[address:address + size], "little", signed=signed)

    # ---- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                if os.path.islink(self.link):
                    os.unlink(self.link)
            os.symlink(self.port, self.link)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="sim-cid", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)

    def inject_overload(self) -> None:
        with self._lock:
            self._advance()
            self._set(dx.HARDWARE_ERROR, self._get(dx.HARDWARE_ERROR) | dx.HW_OVERLOAD)
            self._set(dx.TORQUE_ENABLE, 0)
            log.info("CID servo: overload, torque off")

    @property
    def length_ticks(self) -> int:
        return round(self.position)

    # ---- motion --------------------------------------------------------------------------------

    def _advance(self) -> None:
        now = self._clock()
        dt, self._last = now - self._last, now
        moving = False
        velocity = 0.0
        if self._get(dx.TORQUE_ENABLE) and self._get(dx.OPERATING_MODE) == dx.EXTENDED_POSITION_MODE:
            limit = self._get(dx.PROFILE_VELOCITY) or VELOCITY_LIMIT
            speed = min(limit, VELOCITY_LIMIT) * dx.RPM_PER_UNIT / 60.0 * dx.TICKS_PER_REV  # ticks/s
            error = self._get(dx.GOAL_POSITION, signed=True) - self.position
            step = max(-speed * dt, min(speed * dt, error))
            self.position += step
            moving = abs(error) > 0.5
            velocity = (step / dt if dt > 0 else 0.0) * 60.0 / dx.TICKS_PER_REV / dx.RPM_PER_UNIT
        self._set(dx.PRESENT_POSITION, round(self.position))
        self._set(dx.PRESENT_VELOCITY, round(velocity))
        self._set(dx.MOVING, 1 if moving else 0)

    # ---- the line ------------------------------------------------------------------------------

    def _serve(self) -> None:
        reader = dx.PacketReader()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            for servo_id, instruction, params in reader.feed(data):
                if self.lost_packets > 0:
                    self.lost_packets -= 1
                    continue
                if self.lost_writes > 0 and instruction == dx.WRITE:
                    self.lost_writes -= 1
                    continue
                reply = self._handle(servo_id, instruction, params)
                if reply and not self.silent:
                    os.write(self._master, reply)

    def _handle(self, servo_id: int, instruction: int, params: bytes) -> bytes | None:
        if servo_id not in (self.servo_id, dx.BROADCAST):
            return None
        with self._lock:
            self.requests += 1
            self._advance()
            alert = dx.ALERT if self._get(dx.HARDWARE_ERROR) else 0
            if instruction == dx.PING:
                return dx.status(self.servo_id, alert, struct.pack("<HB", dx.MODEL_MX64_2, self._get(dx.FIRMWARE)))
            if instruction == dx.READ and servo_id == self.servo_id:
                address, size = struct.unpack_from("<HH", params)
                if address + size > len(self.table):
                    return dx.status(self.servo_id, alert | dx.ERR_DATA_RANGE)
                return dx.status(self.servo_id, alert, bytes(self.table[address:address + size]))
            if instruction == dx.WRITE and servo_id == self.servo_id:
                return dx.status(self.servo_id, alert | self._write(struct.unpack_from("<H", params)[0], params[2:]))
            if instruction == dx.SYNC_READ:
                address, size = struct.unpack_from("<HH", params)
                if self.servo_id in params[4:]:
                    return dx.status(self.servo_id, alert, bytes(self.table[address:address + size]))
                return None
            if instruction == dx.SYNC_WRITE:
                address, size = struct.unpack_from("<HH", params)
                for k in range(4, len(params), size + 1):
                    if params[k] == self.servo_id:
                        self._write(address, params[k + 1:k + 1 + size])
                return None
            if instruction == dx.REBOOT and servo_id == self.servo_id:
                self._set(dx.HARDWARE_ERROR, 0)
                self._set(dx.TORQUE_ENABLE, 0)
                log.info("CID servo rebooted")
                return dx.status(self.servo_id, 0)
            return dx.status(self.servo_id, alert | dx.ERR_INSTRUCTION) if servo_id == self.servo_id else None

    def _write(self, address: int, data: bytes) -> int:
        if address + len(data) > len(self.table) or address in (0, 1, 6, 70):
            return dx.ERR_ACCESS if address + len(data) <= len(self.table) else dx.ERR_DATA_RANGE
        if address < dx.EEPROM_END and self._get(dx.TORQUE_ENABLE):
            return dx.ERR_ACCESS
        if address == dx.TORQUE_ENABLE[0] and data[:1] == b"\x01" and self._get(dx.HARDWARE_ERROR):
            return dx.ERR_RESULT_FAIL  # a shutdown error holds torque off until a reboot
        self.table[address:address + len(data)] = data
        return 0
