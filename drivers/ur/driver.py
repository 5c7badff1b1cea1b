"""The UR arm driver: RTDE state in, speedj through the control program's input registers out.

At connect: the dashboard powers the arm up if asked (power on, brake release), RTDE is set up
(one output recipe at the controller's rate, one input recipe for the command registers), the
control program (drivers/ur/script.py) goes to the secondary interface, and the driver waits
until the program reports ready. Then one task reads every state package and hands the newest to
the arm's control task; commands are written from the control task without waiting.

Between the daemon's commands the driver sends nothing of its own, except a speed stop when no
command has come for half the watchdog period (see :meth:`URArmDriver._stop_if_idle`).

When the link breaks (socket closed, reset, a malformed package) the link becomes ``lost`` and
the driver reconnects in the background with a doubling wait capped at ``reconnect_max_s``,
redoing the whole handshake and resending the program. Motion never resumes by itself: the
controller's watchdog has stopped the program, the first command after a reconnect is whatever
the daemon decides on the fresh state (the arm's control task puts a moving arm in standby
when its state stream goes silent, and only a resume moves it again).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

import numpy as np

from drivers.base import ArmDriver, ArmSample, ArmSpec, DriverContext, LinkHealth, LinkState
from drivers.config import URArmDriverConfig
from drivers.latest import Latest, LatestReader
from drivers.reconnect import Backoff
from drivers.ur import rtde
from drivers.ur.client import DashboardClient, RTDEClient, URConnectionError, send_program
from drivers.ur.script import INPUT_RECIPE, READY, SPEED_STOP, SPEEDJ, STOP_SCRIPT, control_program

log = logging.getLogger("armm.drivers.ur")

_ZEROS = (0.0,) * 8

OUTPUT_RECIPE = ["timestamp", "actual_q", "actual_qd", "target_qd", "robot_mode", "safety_mode",
                 "safety_status_bits", "runtime_state", "speed_scaling", "output_int_register_0"]


class _Offsets:
    """Where the fields the driver reads sit in a state package's flat values."""

    __slots__ = ("q", "qd", "register", "runtime", "safety_bits", "speed_scaling", "timestamp")

    def __init__(self, offsets: dict[str, int]) -> None:
        self.timestamp, self.q, self.qd = offsets["timestamp"], offsets["actual_q"], offsets["actual_qd"]
        self.runtime, self.register = offsets["runtime_state"], offsets["output_int_register_0"]
        self.safety_bits, self.speed_scaling = offsets["safety_status_bits"], offsets["speed_scaling"]


def why_stopped(state: dict) -> str:
    """The likeliest reason the control program stopped, from the state that showed it stopped: a
    protective stop shows in the safety status; with the robot's safety normal, the RTDE watchdog
    (this host sent no command for a watchdog period) or a stop on the controller."""
    bits = int(state.get("safety_status_bits", 0))  # type: ignore[call-overload]
    if int(state.get("safety_mode", 0)) == rtde.SAFETY_PROTECTIVE_STOP or bits & rtde.SAFETY_BIT_PROTECTIVE_STOP:  # type: ignore[call-overload]
        return "protective stop"
    return "RTDE watchdog or a program stop on the controller; safety normal"


class URArmDriver(ArmDriver):
    def __init__(self, spec: ArmSpec, config: URArmDriverConfig, context: DriverContext | None = None) -> None:
        self.spec = spec
        self.config = config
        self.link = LinkHealth()
        self._samples: Latest[ArmSample] = Latest()
        self._reader = LatestReader(self._samples, self.link)
        self._rtde: RTDEClient | None = None
        self._input: rtde.Recipe | None = None
        self._task: asyncio.Task | None = None
        self._period = 1.0 / spec.control_rate_hz
        self._command: dict[str, object] = {name: 0.0 for name in INPUT_RECIPE}
        self._flat: tuple | None = None  # the last state package, its values in recipe order
        self._at = _Offsets(rtde.Recipe(1, tuple(OUTPUT_RECIPE), tuple(rtde.OUTPUT_FIELDS[n] for n in OUTPUT_RECIPE)
                                        ).offsets())
        self.reconnects = 0
        self.idle_stops = 0  # speed stops the driver sent because the daemon had gone quiet
        self._last_command_s = 0.0
        self._ready = False  # the control program runs and takes commands
        self._closing = False
        self.dropped_commands = 0  # commands that found no link to go out on
        self._handler: Callable[[ArmSample], None] | None = None
        self.last_sample: ArmSample | None = None  # the newest handed to the handler
        self._backoff = Backoff(config.reconnect_min_s, config.reconnect_max_s)

    # ---- ArmDriver -------------------------------------------------------------------------------

    async def connect(self) -> None:
        """The first connection must succeed (a wrong address is a start-up error); later losses
        are handled in the background."""
        await self._connect_once()
        self._task = asyncio.create_task(self._keep(), name=f"ur:{self.spec.name}")

    async def close(self) -> None:
        self._closing = True
        if self._rtde is not None:
            with contextlib.suppress(Exception):
                self._write(SPEED_STOP, 4.0)
                self._write(STOP_SCRIPT)
                await asyncio.sleep(2 * self._period)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        await self._drop_rtde()
        self.link.set(LinkState.DISCONNECTED)

    async def next_sample(self) -> ArmSample:
        return await self._reader.next()

    def sample_waiting(self) -> bool:
        # (with a handler, a state is handled as it is read: one that came during a step waits in
        # the socket, and is counted skipped when the next read brings a newer one with it)
        return self._handler is None and self._reader.waiting()

    def command_velocity(self, qd: np.ndarray, acceleration: float) -> None:
        q0, q1, q2, q3, q4, q5 = qd.tolist() if isinstance(qd, np.ndarray) else qd
        self._write(SPEEDJ, q0, q1, q2, q3, q4, q5, float(acceleration), self._period)

    def stop(self, acceleration: float) -> None:
        self._write(SPEED_STOP, float(acceleration))

    # ---- link ------------------------------------------------------------------------------------

    def _write(self, command: int, *doubles: float) -> None:
        """One command in the control program's input registers (the int, then up to 8 doubles):
        one package packed by the recipe's own struct, every cycle of the control loop."""
        client, recipe = self._rtde, self._input
        if client is None or recipe is None or not self._ready:
            self.dropped_commands += 1
            return
        try:
            client.send_raw(recipe.pack_values(command, *doubles, *_ZEROS[len(doubles):]))
            self.link.sent += 1
            self._last_command_s = time.monotonic()
        except URConnectionError:
            self.dropped_commands += 1

    async def _connect_once(self) -> None:
        c = self.config
        self.link.set(LinkState.CONNECTING if self.link.state == LinkState.DISCONNECTED else LinkState.RECONNECTING)
        if c.power_up:
            dashboard = DashboardClient(c.host, c.dashboard_port, c.timeout_s)
            try:
                await dashboard.connect()
                if await dashboard.safety_status() == "PROTECTIVE_STOP":
                    log.warning("%s: in protective stop; not unlocking it by itself", self.spec.name)
                await dashboard.power_up()
            finally:
                await dashboard.close()
        client = RTDEClient(c.host, c.rtde_port, c.timeout_s)
        try:
            await client.connect()
            await client.handshake(OUTPUT_RECIPE, c.frequency_hz, [INPUT_RECIPE])
            self._input = next(iter(client.inputs.values()))
            self._at = _Offsets(client.output.offsets())  # type: ignore[union-attr]
            self._rtde = client
            # no pending command in the registers before the program starts reading them
            self._command.update({name: 0.0 for name in INPUT_RECIPE})
            self._command["input_int_register_0"] = 0
            client.send(self._input, self._command)
            program = control_program(c.watchdog_hz, self._period, 4.0)
            await send_program(c.host, c.secondary_port, program, c.timeout_s)
            await self._wait_ready(client)
            self._ready = True
            self._write(SPEED_STOP, 4.0)  # the program's watchdog counts from this first command
        except BaseException:
            await client.close()
            self._rtde = None
            raise
        self.link.set(LinkState.CONNECTED)

    async def _wait_ready(self, client: RTDEClient) -> None:
        """The program is running and says ready (output_int_register_0 = 1), within 5 s."""
        deadline = time.monotonic() + 5.0
        at = self._at
        while time.monotonic() < deadline:
            for flat in await asyncio.wait_for(client.receive_flat(), self.config.timeout_s):
                self._publish(flat, controllable=False)  # commands are dropped until the program runs
                if flat[at.runtime] == rtde.RUNTIME_PLAYING and flat[at.register] == READY:
                    return
        raise URConnectionError(f"{self.spec.name}: control program not running within 5 s")

    @property
    def state(self) -> dict[str, object]:
        """The last state package, as decoded (by field name)."""
        if self._flat is None or self._rtde is None or self._rtde.output is None:
            return {}
        recipe = self._rtde.output
        out, i = {}, 1
        for name, kind in zip(recipe.names, recipe.types, strict=True):
            n = 6 if kind.startswith("VECTOR6") else (3 if kind == "VECTOR3D" else 1)
            out[name] = self._flat[i] if n == 1 else tuple(self._flat[i:i + n])
            i += n
        return out

    def _publish(self, flat: tuple, controllable: bool = True, superseded: int = 0) -> None:
        """A state package's sample to the control task; ``superseded``: the older packages of the
        same read, which it will never see (counted as skipped)."""
        at = self._at
        self._flat = flat
        self.link.received += 1 + superseded
        q, qd = at.q, at.qd
        protective = bool(flat[at.safety_bits] & rtde.SAFETY_BIT_PROTECTIVE_STOP)
        sample = ArmSample(np.array(flat[q:q + 6]), np.array(flat[qd:qd + 6]), flat[at.timestamp],
                           time.monotonic_ns(), protective, flat[at.speed_scaling], controllable)
        handler = self._handler
        if handler is None:
            self._samples.publish(sample, superseded)
            return
        self.link.skipped += superseded
        self.last_sample = sample
        handler(sample)

    async def _keep(self) -> None:
        """Read states while the link holds; reconnect with capped backoff when it breaks. An
        unexpected exception does not end the task silently: the link is lost with it as the
        reason, it is logged, and reconnecting goes on."""
        backoff = Backoff(self.config.reconnect_min_s, self.config.reconnect_max_s)
        while True:
            try:
                if not await self._keep_once(backoff):
                    return
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                if self._closing:
                    return
                log.exception("%s: RTDE reader failed", self.spec.name)
                self.link.set(LinkState.LOST, f"{type(exc).__name__}: {exc}")
                await self._drop_rtde()
                await asyncio.sleep(backoff.next())

    async def _keep_once(self, backoff: Backoff) -> bool:
        """One reading of the link until it breaks, then one reconnect attempt after the wait;
        False once the driver is closing."""
        client = self._rtde
        if client is not None:
            try:
                self._backoff = backoff
                await client.stream(self._on_states)
            except (URConnectionError, rtde.ProtocolError, OSError) as exc:
                if self._closing:
                    return False
                self.link.set(LinkState.LOST, str(exc))
                log.warning("%s: RTDE link lost: %s", self.spec.name, exc)
            await self._drop_rtde()
        await asyncio.sleep(backoff.next())
        try:
            await self._connect_once()
            self.reconnects += 1
            log.info("%s: reconnected", self.spec.name)
        except (URConnectionError, rtde.ProtocolError, OSError) as exc:
            self.link.set(LinkState.RECONNECTING, str(exc))
        return True

    def _on_states(self, states: list[tuple]) -> None:
        """A read's state packages (from the socket's callback): the newest goes to the control
        task, or to the sample handler right here; one that shows the program stopped ends the
        stream (URConnectionError)."""
        runtime = self._at.runtime
        for k, flat in enumerate(states):
            running = flat[runtime] == rtde.RUNTIME_PLAYING
            if not running or k == len(states) - 1:
                self._publish(flat, controllable=running, superseded=k)
                if not running:
                    raise URConnectionError(f"control program stopped ({why_stopped(self.state)})")
                break
        self._stop_if_idle()
        self._backoff.reset()

    def set_sample_handler(self, handler: Callable[[ArmSample], None] | None) -> None:
        """Call ``handler(sample)`` with each newest state as it arrives, from the socket's own
        callback, instead of waking a task for :meth:`next_sample` (an arm process's loop: one
        state → one step → one command, with no task switch between them). It must not raise."""
        self._handler = handler

    def _stop_if_idle(self) -> None:
        """No command from the daemon for half the watchdog period (before its control task runs,
        or when it has gone quiet while the event loop still turns): command a speed stop. That
        keeps the program alive and the arm still; a loop that stalls entirely sends nothing, and
        the controller's watchdog stops the program."""
        if self._ready and time.monotonic() - self._last_command_s > 0.5 / self.config.watchdog_hz:
            self.idle_stops += 1
            self._write(SPEED_STOP, 4.0)

    async def _drop_rtde(self) -> None:
        self._ready = False
        client, self._rtde, self._input = self._rtde, None, None
        if client is not None:
            await client.close()
