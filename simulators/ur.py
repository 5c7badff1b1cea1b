"""A UR controller on the wire: RTDE (30004), the secondary and real-time interfaces (30002 and
30003, both take URScript) and the dashboard server (29999), over the kinematic controller model
of simulators/ur_controller.py.

Faithful where clients depend on it (protocols.md §1): RTDE v2 setup with NOT_FOUND / IN_USE,
output recipes at any frequency up to the controller rate (125 Hz CB3, 500 Hz e-Series),
inputs that keep their last value, a trailing comma in name lists tolerated, TCP_NODELAY, no
unsolicited text messages during setup. Power and brakes (POWER_OFF → IDLE → RUNNING through the
dashboard), protective stop on a joint-limit violation (unlocked from the dashboard), speed
scaling. It does not interpret URScript: a program whose text defines ``armm_control`` or ur_rtde's
``rtde_control`` runs the register protocol both share (command word in input_int_register_0:
9 speedj, 15 speed stop, 255 stop; ready/done in output_int_register_0), including the RTDE
watchdog the program arms (``rtde_set_watchdog("input_int_register_0", f, "stop")``): fewer than f
writes of that register a second stop the program and the arm. The secondary interface sends no
robot-state packets.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.ur import rtde
from simulators.clock import PeriodCounter, paced
from simulators.ur_controller import URControllerModel

log = logging.getLogger("armm.sim.ur")

_WATCHDOG = re.compile(r'rtde_set_watchdog\(\s*"input_int_register_(\d+)"\s*,\s*([0-9.eE+-]+)\s*,\s*"(\w+)"')
_PROGRAM = re.compile(r"^def\s+(\w+)\s*\(\s*\)\s*:", re.MULTILINE)
KNOWN_PROGRAMS = ("armm_control", "rtde_control")

MODES = {3: "POWER_OFF", 4: "POWER_ON", 5: "IDLE", 7: "RUNNING"}
SAFETY = {1: "NORMAL", 3: "PROTECTIVE_STOP"}


_DOUBLE_REGISTERS = tuple(f"input_double_register_{i}" for i in range(8))
_INT_REGISTERS = tuple(f"input_int_register_{i}" for i in range(48))


@dataclass(frozen=True)
class URPorts:
    rtde: int = 30004
    secondary: int = 30002
    dashboard: int = 29999
    realtime: int = 30003  # also takes URScript (ur_rtde's ScriptClient sends its program here)


@dataclass
class _Program:
    name: str
    watchdog_register: int | None = None
    watchdog_hz: float = 0.0
    watchdog_action: str = "pause"


@dataclass
class _Session:
    """One RTDE client connection."""

    writer: asyncio.StreamWriter
    outputs: dict[int, tuple[rtde.Recipe, int]] = field(default_factory=dict)  # id → (recipe, tick divisor)
    inputs: dict[int, rtde.Recipe] = field(default_factory=dict)
    started: bool = False


class URSimulator:
    def __init__(self, controller: URControllerModel, host: str = "127.0.0.1", ports: URPorts | None = None,
                 robot_model: str | None = None, serial: str = "20235500001", powered: bool = False,
                 tcp_pose=None) -> None:
        self.controller = controller
        self.host = host
        self.ports = ports or URPorts()
        self.rate_hz = 1.0 / controller.dt
        e_series = self.rate_hz > 200.0
        self.version = (5, 11, 1, 108318) if e_series else (3, 15, 7, 106331)
        self.robot_model = (robot_model or controller.model).upper()
        self.serial = serial
        self.robot_mode = rtde.ROBOT_MODE_RUNNING if powered else rtde.ROBOT_MODE_POWER_OFF
        self.program: _Program | None = None
        self.inputs: dict[str, object] = {name: 0 for name in rtde.INPUT_FIELDS}
        self.outputs: dict[str, object] = {name: 0 for name in rtde.OUTPUT_FIELDS
                                           if name.startswith("output_")}
        for name in self.outputs:
            if "double" in name:
                self.outputs[name] = 0.0
        self.owner: dict[str, _Session] = {}  # input field → the session that set it up
        self.sessions: list[_Session] = []
        self.watchdog_writes_s = 0.0  # controller time of the last write of the watched register
        self.tcp_pose = tcp_pose  # optional callable q → (6,) pose for actual_TCP_pose
        self.events: list[str] = []
        self._servers: list[asyncio.AbstractServer] = []
        self._connections: set[asyncio.StreamWriter] = set()  # every client connection, to close at stop
        self._pending_mode: tuple[float, int] | None = None
        self._recipe_ids = 0
        self.stats = {"ticks": 0, "packets_out": 0, "packets_in": 0, "overruns": 0}

    # ---- lifecycle -----------------------------------------------------------------------------

    async def start(self) -> None:
        """Listen on the three ports (fixed by UR, so each simulated arm takes its own address)."""
        for port, handler in ((self.ports.rtde, self._rtde_client), (self.ports.secondary, self._secondary_client),
                              (self.ports.realtime, self._secondary_client),
                              (self.ports.dashboard, self._dashboard_client)):
            self._servers.append(await asyncio.start_server(handler, self.host, port, reuse_address=True))

    async def stop(self) -> None:
        for server in self._servers:
            server.close()
        for writer in list(self._connections):
            writer.close()
        for server in self._servers:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 1.0)
        self._servers.clear()

    async def run(self) -> None:
        """Serve and tick at the controller rate until cancelled."""
        await self.start()
        try:
            await self.tick_forever()
        finally:
            await self.stop()

    async def tick_forever(self, after_tick: Callable[[], None] | None = None) -> None:
        """Tick on an absolute schedule at the controller rate. A tick that comes late (the host
        is busy) publishes one state but moves the arm through the periods that passed, as the
        real controller would have (up to 50: see :class:`PeriodCounter`): the robot's time and
        motion keep to the wall clock, only the states of the missed periods are lost.
        ``after_tick`` runs after each (simulators/ur_process.py shares the state from there)."""
        elapsed = PeriodCounter(self.controller.dt)

        def tick() -> None:
            self.tick(elapsed())
            if after_tick is not None:
                after_tick()

        await paced(self.controller.dt, tick, overrun=self._overrun)

    def _overrun(self) -> None:
        self.stats["overruns"] += 1

    # ---- the controller cycle ------------------------------------------------------------------

    def tick(self, periods: int = 1) -> None:
        """One controller cycle (``periods`` of motion when it came late): the program reads its
        registers, the arm moves, states go out."""
        c = self.controller
        now = c.time_s
        if periods > 1:
            # the periods this simulator missed published no state, and a client clocked by the
            # states had nothing to answer: they do not count against its watchdog
            self.watchdog_writes_s += (periods - 1) * c.dt
        if self._pending_mode is not None and now >= self._pending_mode[0]:
            self.robot_mode = self._pending_mode[1]
            self._pending_mode = None
        if self.program is not None:
            self._run_program(now)
        if self.robot_mode != rtde.ROBOT_MODE_RUNNING:
            c.stopj()
        was_stopped = c.protective_stop
        c.advance(periods)
        if c.protective_stop and not was_stopped:
            self._event(f"protective stop: {c.protective_stop_reason}")
        if c.protective_stop:  # the motion's own, or one triggered from outside between ticks
            self._stop_program("protective stop")
        self.stats["ticks"] += 1
        self._publish()

    def _run_program(self, now: float) -> None:
        program = self.program
        assert program is not None
        # (the program's start counts as a write: watchdog_writes_s is set when it starts)
        if program.watchdog_hz > 0 and now - self.watchdog_writes_s > 1.0 / program.watchdog_hz:
            self._event(f"RTDE watchdog: input_int_register_{program.watchdog_register} not written at "
                        f"{program.watchdog_hz:g} Hz (last {now - self.watchdog_writes_s:.3f} s before)",
                        logging.WARNING)
            self._stop_program("watchdog")
            return
        inputs = self.inputs
        command = int(inputs["input_int_register_0"])  # type: ignore[call-overload]
        doubles = [float(inputs[name]) for name in _DOUBLE_REGISTERS]  # type: ignore[arg-type]
        if command == 9:
            if self.robot_mode == rtde.ROBOT_MODE_RUNNING:
                self.controller.speedj(doubles[:6], doubles[6] if doubles[6] > 0 else 1.4)
            self.outputs["output_int_register_0"] = 1
        elif command == 15:
            self.controller.stopj(doubles[0] if doubles[0] > 0 else None)
            self.outputs["output_int_register_0"] = 2
        elif command == 255:
            self._stop_program("stop script")
        elif command in (35, 11, 16):  # ur_rtde's set watchdog / servoJ / servo stop: acknowledged
            self.outputs["output_int_register_0"] = 2 if command != 11 else 1
        else:
            self.outputs["output_int_register_0"] = 1

    def _stop_program(self, why: str) -> None:
        if self.program is None:
            return
        # a program the controller stops itself (watchdog, protective stop) is worth a warning
        self._event(f"program {self.program.name} stopped ({why})",
                    logging.WARNING if why in ("watchdog", "protective stop") else logging.INFO)
        self.program = None
        self.controller.stopj()
        self.outputs["output_int_register_0"] = 0

    def _event(self, text: str, level: int = logging.INFO) -> None:
        self.events.append(text)
        log.log(level, "%s %s: %s", self.robot_model, self.host, text)

    def values(self, names: set[str] | None = None) -> dict[str, object]:
        """The output fields (all, or ``names``) as a controller would report them now."""
        c = self.controller
        protective = c.protective_stop
        running = self.program is not None
        status_bits = (rtde.STATUS_BIT_POWER_ON if self.robot_mode in (4, 5, 7) else 0) | (
            rtde.STATUS_BIT_PROGRAM_RUNNING if running else 0)
        safety_bits = (rtde.SAFETY_BIT_PROTECTIVE_STOP | (1 << 10)) if protective else 1
        q = c.q_list()
        wanted = rtde.OUTPUT_FIELDS.keys() if names is None else names
        out: dict[str, object] = {name: self.outputs.get(name, _ZEROS.get(name)) for name in wanted}
        out.update({
            "timestamp": c.time_s, "actual_q": q, "target_q": q, "actual_qd": c.qd_list(),
            "target_qd": c.qd_target_list(), "robot_mode": self.robot_mode,
            "safety_mode": rtde.SAFETY_PROTECTIVE_STOP if protective else rtde.SAFETY_NORMAL,
            "safety_status": rtde.SAFETY_PROTECTIVE_STOP if protective else rtde.SAFETY_NORMAL,
            "safety_status_bits": safety_bits, "robot_status_bits": status_bits,
            "runtime_state": rtde.RUNTIME_PLAYING if running else rtde.RUNTIME_STOPPED,
            "speed_scaling": c.speed_scaling, "target_speed_fraction": c.speed_scaling,
            "joint_mode": [253] * 6, "actual_execution_time": 0.1, "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0, "actual_joint_voltage": [48.0] * 6,
        })
        if self.tcp_pose is not None and ("actual_TCP_pose" in wanted or "target_TCP_pose" in wanted):
            out["actual_TCP_pose"] = list(self.tcp_pose(c.q))  # (its kinematics only when a recipe asks)
            out["target_TCP_pose"] = out["actual_TCP_pose"]
        return out

    def _publish(self) -> None:
        ticks = self.stats["ticks"]
        due = [(session, recipe) for session in self.sessions if session.started
               for recipe, divisor in session.outputs.values() if not ticks % divisor]
        if not due:
            return
        values = self.values({name for _, recipe in due for name in recipe.names})
        for session, recipe in due:
            transport = session.writer.transport
            if transport.is_closing():
                continue
            if transport.get_write_buffer_size() > 256 * 1024:
                continue  # a client that stopped reading: drop its packages (the controller would drop it)
            session.writer.write(recipe.pack(values))
            self.stats["packets_out"] += 1

    # ---- RTDE ----------------------------------------------------------------------------------

    async def _rtde_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        _nodelay(writer)
        self._connections.add(writer)
        session = _Session(writer)
        self.sessions.append(session)
        packets = rtde.PacketReader()
        try:
            while data := await reader.read(65536):
                for kind, payload in packets.feed(data):
                    reply = self._rtde_request(session, kind, payload)
                    if reply:
                        writer.write(reply)
        except (ConnectionError, rtde.ProtocolError) as exc:
            log.info("RTDE client on %s dropped: %s", self.host, exc)
        finally:
            self._connections.discard(writer)
            self.sessions.remove(session)
            for name in [n for n, s in self.owner.items() if s is session]:
                del self.owner[name]
            writer.close()

    def _rtde_request(self, session: _Session, kind: int, payload: bytes) -> bytes | None:
        if kind == rtde.REQUEST_PROTOCOL_VERSION:
            version = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else 0
            return rtde.accepted(kind, version in (1, 2))
        if kind == rtde.GET_URCONTROL_VERSION:
            return rtde.controller_version(*self.version)
        if kind == rtde.CONTROL_PACKAGE_SETUP_OUTPUTS:
            frequency, names = rtde.parse_setup_outputs(payload)
            types = [rtde.OUTPUT_FIELDS.get(n, rtde.NOT_FOUND) for n in names]
            if not names or rtde.NOT_FOUND in types:
                return rtde.setup_reply(kind, 0, types)
            self._recipe_ids += 1
            recipe_id = self._recipe_ids % 255 + 1
            divisor = max(1, round(self.rate_hz / frequency)) if frequency > 0 else 1
            session.outputs[recipe_id] = (rtde.Recipe(recipe_id, tuple(names), tuple(types)), divisor)
            return rtde.setup_reply(kind, recipe_id, types)
        if kind == rtde.CONTROL_PACKAGE_SETUP_INPUTS:
            names = rtde.parse_setup_inputs(payload)
            types = []
            for n in names:
                owner = self.owner.get(n)
                types.append(rtde.INPUT_FIELDS.get(n, rtde.NOT_FOUND) if owner in (None, session) else rtde.IN_USE)
            if not names or rtde.NOT_FOUND in types or rtde.IN_USE in types:
                return rtde.setup_reply(kind, 0, types)
            for n in names:
                self.owner[n] = session
            recipe_id = len(session.inputs) + 1
            session.inputs[recipe_id] = rtde.Recipe(recipe_id, tuple(names), tuple(types))
            return rtde.setup_reply(kind, recipe_id, types)
        if kind == rtde.CONTROL_PACKAGE_START:
            session.started = bool(session.outputs) or bool(session.inputs)
            return rtde.accepted(kind, session.started)
        if kind == rtde.CONTROL_PACKAGE_PAUSE:
            session.started = False
            return rtde.accepted(kind, True)
        if kind == rtde.DATA_PACKAGE:
            self.stats["packets_in"] += 1
            recipe = session.inputs.get(rtde.recipe_id_of(payload))
            if recipe is None:
                return rtde.text_message(f"unknown input recipe {payload[0]}", "RTDE", 1)
            values = recipe.unpack(payload)
            self.inputs.update(values)
            watched = self.program.watchdog_register if self.program is not None else 0
            if watched is not None and _INT_REGISTERS[watched] in values:
                self.watchdog_writes_s = self.controller.time_s
            return None
        if kind == rtde.TEXT_MESSAGE:
            return None
        return rtde.text_message(f"unknown package type {kind}", "RTDE", 1)

    # ---- secondary interface: URScript programs ------------------------------------------------

    async def _secondary_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        _nodelay(writer)
        self._connections.add(writer)
        text = ""
        try:
            while data := await reader.read(65536):
                text += data.decode(errors="replace")
                while (end := _program_end(text)) is not None:
                    self._load_program(text[:end])
                    text = text[end:]
        except ConnectionError:
            pass
        finally:
            self._connections.discard(writer)
            writer.close()

    def _load_program(self, text: str) -> None:
        match = _PROGRAM.search(text)
        if match is None:
            return
        name = match.group(1)
        if self.program is not None:
            self._stop_program(f"replaced by {name}")
        if name not in KNOWN_PROGRAMS:
            self._event(f"program {name} received; not one this simulator runs")
            return
        if self.robot_mode != rtde.ROBOT_MODE_RUNNING or self.controller.protective_stop:
            self._event(f"program {name} refused: robot not running")
            return
        program = _Program(name)
        watchdog = _WATCHDOG.search(text)
        if watchdog is not None:
            program.watchdog_register = int(watchdog.group(1))
            program.watchdog_hz = float(watchdog.group(2))
            program.watchdog_action = watchdog.group(3)
        self.program = program
        self.watchdog_writes_s = self.controller.time_s
        self.inputs["input_int_register_0"] = 0  # a fresh program starts without a pending command
        self.outputs["output_int_register_0"] = 1
        self._event(f"program {name} running" + (f", watchdog {program.watchdog_hz:g} Hz" if watchdog else ""))

    # ---- dashboard -----------------------------------------------------------------------------

    async def _dashboard_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        _nodelay(writer)
        self._connections.add(writer)
        writer.write(b"Connected: Universal Robots Dashboard Server\n")
        try:
            while line := await reader.readline():
                command = line.decode(errors="replace").strip()
                if not command:
                    continue
                reply = self.dashboard(command)
                writer.write(reply.encode() + b"\n")
                if command == "quit":
                    break
        except ConnectionError:
            pass
        finally:
            self._connections.discard(writer)
            writer.close()

    def dashboard(self, command: str) -> str:
        """The dashboard server's answer to one command line."""
        c = self.controller
        now = c.time_s
        lower = command.lower()
        if lower == "power on":
            if self.robot_mode == rtde.ROBOT_MODE_POWER_OFF:
                self.robot_mode = rtde.ROBOT_MODE_POWER_ON
                self._pending_mode = (now + 0.1, rtde.ROBOT_MODE_IDLE)
            return "Powering on"
        if lower == "power off":
            self._stop_program("power off")
            self.robot_mode = rtde.ROBOT_MODE_POWER_OFF
            self._pending_mode = None
            return "Powering off"
        if lower == "brake release":
            if self.robot_mode in (rtde.ROBOT_MODE_IDLE, rtde.ROBOT_MODE_POWER_ON):
                self._pending_mode = (now + 0.1, rtde.ROBOT_MODE_RUNNING)
            return "Brake releasing"
        if lower == "unlock protective stop":
            if c.protective_stop:
                c.unlock_protective_stop()
                self._event("protective stop unlocked")
            return "Protective stop releasing"
        if lower == "close safety popup":
            return "closing safety popup"
        if lower == "restart safety":
            return "Restarting safety"
        if lower == "robotmode":
            return f"Robotmode: {MODES.get(self.robot_mode, 'IDLE')}"
        if lower in ("safetymode", "safetystatus"):
            label = "Safetymode" if lower == "safetymode" else "Safetystatus"
            return f"{label}: {SAFETY[3 if c.protective_stop else 1]}"
        if lower == "programstate":
            return f"PLAYING {self.program.name}" if self.program else "STOPPED <unnamed>"
        if lower == "running":
            return f"Program running: {'true' if self.program else 'false'}"
        if lower == "polyscopeversion":
            major, minor, bugfix, build = self.version
            return f"URSoftware {major}.{minor}.{bugfix}.{build} (Mar 22 2021)"
        if lower == "is in remote control":
            return "true"
        if lower == "get serial number":
            return self.serial
        if lower == "get robot model":
            return self.robot_model
        if lower == "stop":
            self._stop_program("dashboard stop")
            return "Stopped"
        if lower == "play":
            return "Failed to execute: play"  # no loaded program: control programs come over 30002
        if lower == "pause":
            return "Failed to execute: pause"
        if lower == "quit":
            return "Disconnected"
        if lower.startswith("load "):
            return f"File not found: {command[5:]}"
        return f"could not understand: '{command}'"


def _program_end(text: str) -> int | None:
    """Where the first complete program (``def …():`` … a closing ``end`` at column 0) ends."""
    match = _PROGRAM.search(text)
    if match is None:
        return None
    closing = re.compile(r"^end\s*$\n?", re.MULTILINE).search(text, match.end())
    return None if closing is None else closing.end()


def _zero(kind: str) -> object:
    n = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}.get(kind)
    if n is not None:
        return [0.0 if kind.endswith("D") else 0] * n
    return 0.0 if kind == "DOUBLE" else (False if kind == "BOOL" else 0)


_ZEROS = {name: _zero(kind) for name, kind in rtde.OUTPUT_FIELDS.items()}


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
