"""What the daemon holds of an arm: commands in, status out, who holds it — one interface whether
the arm's runtime (arms/runtime.py) runs in the daemon's interpreter (:class:`LocalArmHandle`, the
mock and in-process simulators' shape) or in a process of its own (:class:`ProcessArmHandle`, the
default for a robot reached over a wire protocol). Both speak the typed messages of
arms/messages.py to the same runtime; the daemon reads the arm's :class:`ArmStatus`, never its
telemetry view.

Commands that the state machine may refuse (target, standby, resume, hold, …) are awaited: the
answer comes from the state machine itself, so a refusal is a 409 that names the state or the
holder, and a command that was accepted is one the loop has taken. An estop is fire-and-forget:
it is sent the moment it is asked and needs no answer to be obeyed. Waiting for an arm to reach
its target is one awaitable (:meth:`ArmHandle.wait_reached`), woken by the arm's transitions.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from drivers.base import ArmSample, DriverContext
from planner.kinematics import ArmKinematics

from ..arm import OPERATOR, Arm, ArmState, CommandRefused, build_kinematics
from ..config import ArmmConfig
from ..events import EventLog
from ..health import Health
from ..worker import Worker, kinematics_spec
from .blocks import ArmBlocks
from .messages import (
    Acquire,
    ArmStatus,
    CheckTarget,
    Command,
    Diagnose,
    Estop,
    Event,
    Failed,
    Fault,
    Order,
    Ready,
    Release,
    Reply,
    Request,
    ResetDiagnostics,
    ResetEstop,
    Resume,
    SetTarget,
    Standby,
    StatusUpdate,
    Stop,
    Stopped,
)
from .process import ArmProcessSpec
from .runtime import ArmRuntime, build_arm
from .view import TELEMETRY_ONLY

log = logging.getLogger("armm.arms")


class ArmLeft(Exception):
    """The arm will not reach the target a caller waits for: another target, a stop, a fault."""


class ArmHandle(ABC):
    """The daemon's side of an arm: the arm's last status (the typed :class:`ArmStatus`) and the
    commands, as one interface whichever runtime hosts the arm."""

    mode: str  # "in_process" | "process"

    def __init__(self, name: str, config: ArmmConfig, events: EventLog, health: Health, worker: Worker) -> None:
        self.name = name
        self.config = config.arms[name]
        self.component = f"arm:{name}"
        self.events = events
        self.health = health
        self.worker = worker  # the daemon's planning worker: IK off the event loop
        self._kin = build_kinematics(self.config)
        self._kin.update(np.array(self.config.initial_q_rad))
        self._status: ArmStatus | None = None
        self._state = ArmState.IDLE
        self._reason = "not started"
        self._changes = 0
        self._changed = asyncio.Event()
        health.register(self.component, max_silence_s=1.0)

    # ---- the arm's status -----------------------------------------------------------------------

    def _take_status(self, status: ArmStatus) -> None:
        self._status = status
        self._state, self._reason = self._state_of(status)
        self.health.beat(self.component)
        self._notify()

    def _state_of(self, status: ArmStatus) -> tuple[ArmState, str]:
        """The state and reason the daemon takes from a status (the status's own, here)."""
        return ArmState(status.state), status.reason

    @property
    @abstractmethod
    def alive(self) -> bool:
        """The arm's runtime is running (an arm process that exited is not)."""

    @property
    def state(self) -> ArmState:
        return self._state

    @property
    def reason(self) -> str:
        return self._reason

    @property
    def target_seq(self) -> int:
        return 0 if self._status is None else self._status.target_seq

    @property
    def owner(self) -> str | None:
        return None if self._status is None else self._status.owner

    @property
    def target(self) -> dict | None:
        """The target as the client gave it (mm, rad), or None."""
        return None if self._status is None else self._status.target

    @property
    def sample(self) -> ArmSample | None:
        status = self._status
        if status is None or status.q is None or status.qd is None:
            return None
        return ArmSample(np.array(status.q), np.array(status.qd), 0.0, status.sample_ns)

    @property
    def q(self) -> np.ndarray:
        sample = self.sample
        return np.array(self.config.initial_q_rad) if sample is None else sample.q

    @property
    def kin(self) -> ArmKinematics:
        """The arm's kinematics at its latest measured joints (for IK and poses)."""
        self._kin.update(self.q)
        return self._kin

    @property
    def hand_distance(self) -> float:
        return float("inf") if self._status is None else self._status.hand_distance_m

    @property
    def stream_silent(self) -> bool:
        return self._status is not None and self._status.stream_silent

    @property
    def realtime(self) -> dict | None:
        return None if self._status is None else self._status.realtime

    def separation_dict(self) -> dict:
        """The hand's protective separation distance S_p, term by term (ISO/TS 15066)."""
        return {} if self._status is None else self._status.separation

    @property
    def stop_acceleration(self) -> float:
        return self.config.stop_acceleration_rad_s2

    @property
    def is_still(self) -> bool:
        sample = self.sample
        return sample is None or float(np.max(np.abs(sample.qd))) <= 1e-4

    def link(self) -> dict:
        if self._status is not None and self.alive:
            return self._status.link
        last = {} if self._status is None else dict(self._status.link)
        last.update({"state": "lost" if self._status is not None else "disconnected",
                     "last_error": f"control process not running ({self._reason})"})
        return last

    def telemetry(self) -> dict:
        """The arm's telemetry view (mm, rounded), with the daemon's knowledge of its state."""
        if self._status is None:
            return {"name": self.name, "model": self.config.model, "tool": self.config.tool.kind,
                    "state": str(self._state), "reason": self._reason, "link": self.link()}
        out = dict(self._status.view)
        out["state"], out["reason"] = str(self._state), self._reason
        if not self.alive:
            out["link"] = self.link()
        return out

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.telemetry().items() if k not in TELEMETRY_ONLY}
        out["process"] = self.process_view()
        return out

    @abstractmethod
    def process_view(self) -> dict:
        """Where the arm's loop runs: its mode, process, scheduling."""

    # ---- commands -------------------------------------------------------------------------------

    @abstractmethod
    async def _request(self, command: Command) -> Any:
        """The command carried out by the arm's runtime, and its answer (CommandRefused: why not)."""

    @abstractmethod
    def _order(self, order: Estop | Fault) -> bool:
        """The order handed to the arm's runtime now; False when there is no runtime to take it."""

    async def set_target(self, p_g: np.ndarray, R_g: np.ndarray, max_speed: float | None,
                         requester: str = OPERATOR) -> int:
        return await self._request(SetTarget(np.asarray(p_g, dtype=float), np.asarray(R_g, dtype=float),
                                             max_speed, requester))

    async def check_target_allowed(self, requester: str = OPERATOR) -> None:
        await self._request(CheckTarget(requester))

    async def standby(self, reason: str = "standby requested") -> None:
        await self._request(Standby(reason))

    async def resume(self, requester: str = OPERATOR) -> None:
        await self._request(Resume(requester))

    async def reset_estop(self) -> None:
        if self.alive:
            await self._request(ResetEstop())

    async def acquire(self, owner: str, purpose: str) -> None:
        await self._request(Acquire(owner, purpose))

    async def release(self, owner: str) -> None:
        if self.alive:
            await self._request(Release(owner))

    def estop(self, reason: str, requested_ns: int | None = None) -> None:
        """Stop now, whoever holds the arm; ``requested_ns``: when the estop was asked (monotonic)."""
        self._order(Estop(reason, time.monotonic_ns() if requested_ns is None else requested_ns))

    def fault(self, reason: str) -> None:
        self._order(Fault(reason))

    async def diagnostics(self) -> dict:
        if not self.alive:
            return {"stats": None, "frame_to_command_ms": None, "skipped_samples": 0, "qp_failures": 0,
                    "link": self.link(), "estop_to_stop_ms": None, "realtime": None, "pid": None}
        return await self._request(Diagnose())

    async def reset_diagnostics(self) -> None:
        if self.alive:
            await self._request(ResetDiagnostics())

    async def restart(self) -> None:
        raise CommandRefused(f"arm {self.name} runs in the daemon's process: restart the daemon", state=str(self.state))

    async def solve_reachability(self, p_g: np.ndarray, R_g: np.ndarray) -> np.ndarray | None:
        """IK from the current configuration, then the standard seeds, in the planning worker's
        process (a hard target costs ≈ 20 ms of IK: never on the event loop)."""
        return await self.worker.reachability_of(kinematics_spec(self.config), self.kin.q.copy(), p_g, R_g)

    # ---- waiting ------------------------------------------------------------------------------

    def _notify(self) -> None:
        self._changes += 1
        changed, self._changed = self._changed, asyncio.Event()
        changed.set()

    async def changed(self) -> None:
        """Until the arm's state next changes (a transition, a new status)."""
        await self._changed.wait()

    async def wait_reached(self, target_seq: int, timeout_s: float, still: Callable[[], None] | None = None) -> None:
        """Until the arm has reached target number ``target_seq``; ArmLeft if it will not (another
        target, a stop, a fault), TimeoutError after ``timeout_s``. ``still`` is called at every
        change, to let the caller abort (by raising) for reasons of its own."""
        async with asyncio.timeout(timeout_s):
            while True:
                if self.target_seq != target_seq:
                    raise ArmLeft(f"{self.name} was given another target")
                state = self.state
                if state == ArmState.REACHED:
                    return
                if state not in (ArmState.MOVING, ArmState.IDLE):
                    raise ArmLeft(f"{self.name} is {state} ({self.reason})")
                if still is not None:
                    still()
                await self.changed()

    # ---- lifetime -----------------------------------------------------------------------------

    @abstractmethod
    async def start(self) -> None:
        """Bring the arm up: its driver connected (an arm process: spawned, and its driver connected)."""

    def control_loop(self) -> Callable[[], Awaitable[None]] | None:
        """The loop the daemon runs and supervises on its event loop (None: it runs elsewhere)."""
        return None

    @abstractmethod
    async def stop(self, reason: str, timeout_s: float = 2.0) -> None:
        """Shutdown: decelerate the arm and wait (bounded) until it stands still."""

    @abstractmethod
    async def close(self) -> None:
        """After the stop: close the driver (an arm process exits), release what the handle holds."""

    def release_memory(self) -> None:  # noqa: B027 - an arm process maps the blocks in its own address space
        """Unmap the shared blocks this handle's runtime maps here (before the daemon unlinks them)."""


class LocalArmHandle(ArmHandle):
    """The arm's runtime on the daemon's event loop (mock and in-process simulated drivers, unit
    tests, scenes): the same runtime as an arm process's, handed its messages in memory."""

    mode = "in_process"

    def __init__(self, name: str, config: ArmmConfig, events: EventLog, health: Health, worker: Worker,
                 context: DriverContext, blocks: ArmBlocks, status_rate_hz: float = 30.0) -> None:
        super().__init__(name, config, events, health, worker)
        self.runtime = ArmRuntime(build_arm(config, name, events, context), config, blocks, status_rate_hz)
        self.runtime.on_status = self._take_status
        self._closed = False
        self._take_status(self.runtime.status())

    @property
    def arm(self) -> Arm:
        """The state machine itself (the scenes and the benches step it directly)."""
        return self.runtime.arm

    @property
    def alive(self) -> bool:
        return not self._closed

    def process_view(self) -> dict:
        return {"mode": self.mode, "pid": os.getpid(), "alive": self.alive, "starts": 1, "exit_code": None,
                "realtime": None}

    async def _request(self, command: Command) -> Any:
        result = self.runtime.execute(command)
        self._take_status(self.runtime.status())
        return result

    def _order(self, order: Estop | Fault) -> bool:
        if isinstance(order, Estop):
            self.runtime.estop(order)
        else:
            self.runtime.fault(order)
        return True

    async def start(self) -> None:
        await self.arm.driver.connect()
        self._take_status(self.runtime.status())

    def control_loop(self) -> Callable[[], Awaitable[None]]:
        return self.runtime.run

    async def stop(self, reason: str, timeout_s: float = 2.0) -> None:
        self.runtime.stop(Stop(reason))
        await self.runtime.until_still(timeout_s)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            await self.arm.driver.close()
        except Exception:
            log.exception("closing the %s driver failed", self.name)
        self.runtime.close()
        self.health.stopped(self.component)

    def release_memory(self) -> None:
        self.runtime.close()


_context: Any = None


def process_context() -> Any:
    """forkserver: the daemon has threads (CAN notifiers, the CID's driver), so no plain fork; the
    server preloads the arm process's and the planning worker's imports once, so an arm or the
    worker (re)starts in ≈ 0.1 s, not 2 s. Every user of the server must get it from here: the
    preload list is the process's, set before the server starts."""
    global _context
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        # the planning worker forks from the same server (armm_server/worker.py). '__main__': the
        # server imports the daemon's main module once (armm-server's script, or pytest's), and a
        # child forked from it finds it there instead of importing it again (≈ 0.3 s a child)
        _context.set_forkserver_preload(["__main__", "armm_server.arms.process", "armm_server.worker"])
    return _context


class ProcessArmHandle(ArmHandle):
    """The arm's runtime in a process of its own (armm_server/arms/process.py), supervised here."""

    mode = "process"

    def __init__(self, name: str, config: ArmmConfig, events: EventLog, health: Health, worker: Worker,
                 spec: ArmProcessSpec, startup_timeout_s: float = 30.0, call_timeout_s: float = 5.0) -> None:
        super().__init__(name, config, events, health, worker)
        self.spec = spec
        self.startup_timeout_s = startup_timeout_s
        self.call_timeout_s = call_timeout_s
        self._process: Any = None
        self._conn: Any = None
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future] = {}
        self._ready: asyncio.Future | None = None
        self._stopping = False
        self._estop_sent = False
        self._exit: asyncio.Future | None = None
        self.exit_code: int | None = None
        self.starts = 0

    # ---- the process --------------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        return self._process is not None and self._exit is not None and not self._exit.done()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def process_view(self) -> dict:
        return {"mode": self.mode, "pid": self.pid, "alive": self.alive, "starts": self.starts,
                "exit_code": self.exit_code, "realtime": self.realtime}

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        context = process_context()
        if self._conn is not None:  # a restart: the dead process's pipe goes
            self._conn.close()
        parent, child = context.Pipe(duplex=True)
        process = context.Process(target=_process_main, args=(self.spec, child), name=f"armm-arm-{self.name}",
                                  daemon=True)
        self._stopping = False
        self._ready = loop.create_future()
        self._exit = loop.create_future()
        process.start()
        child.close()
        self._process, self._conn = process, parent
        self.starts += 1
        loop.add_reader(parent.fileno(), self._on_readable)
        loop.add_reader(process.sentinel, self._on_exit)
        try:
            async with asyncio.timeout(self.startup_timeout_s):
                await self._ready
        except BaseException:
            self._kill()
            raise
        self.health.restore(self.component)
        log.info("arm %s: control process %d running", self.name, process.pid)

    def _kill(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._process.kill()

    def _on_readable(self) -> None:
        conn = self._conn
        try:
            while conn.poll():
                self._dispatch(conn.recv())
        except (EOFError, OSError):
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(conn.fileno())

    def _dispatch(self, message: object) -> None:
        match message:
            case StatusUpdate(status):
                self._take_status(status)
            case Event(source, kind, text, level, data):
                self.events.emit(source, kind, text, level, **data)
            case Reply(request_id, result, refusal, status):
                self._take_status(status)
                future = self._pending.pop(request_id, None)
                if future is not None and not future.done():
                    if refusal is None:
                        future.set_result(result)
                    elif refusal.kind == "refused":
                        future.set_exception(CommandRefused(refusal.message, state=refusal.state,
                                                            holder=refusal.holder))
                    else:
                        future.set_exception(RuntimeError(f"arm {self.name}: {refusal.message}"))
            case Ready(status):
                self._take_status(status)
                self._say_realtime(status.realtime or {})
                if self._ready is not None and not self._ready.done():
                    self._ready.set_result(None)
            case Failed(error_text):
                error = RuntimeError(f"arm {self.name}: control process failed: {error_text}")
                if self._ready is not None and not self._ready.done():
                    self._ready.set_exception(error)
                else:
                    log.error("%s", error)
            case Stopped(_, status):
                self._take_status(status)
            case _:
                log.error("arm %s: not a message from an arm process: %r", self.name, message)

    def _say_realtime(self, realtime: dict) -> None:
        if realtime.get("refused"):  # SCHED_FIFO asked for, or the niceness without it
            self.events.emit(self.component, "realtime", f"{self.name}: scheduling not granted: "
                             + "; ".join(realtime["refused"]), logging.WARNING, **realtime)
        elif realtime.get("granted"):  # what was asked and given: the log's, and /ready's
            log.info("%s: control process at %s priority %s", self.name, realtime["policy"], realtime["priority"])

    def _state_of(self, status: ArmStatus) -> tuple[ArmState, str]:
        state = ArmState(status.state)
        if self._estop_sent and state not in (ArmState.ESTOP, ArmState.FAULT):
            return self._state, self._reason  # a status sent before the loop had the estop: the estop stands
        self._estop_sent = False
        return state, status.reason

    def _on_exit(self) -> None:
        loop = asyncio.get_running_loop()
        process = self._process
        with contextlib.suppress(Exception):
            loop.remove_reader(process.sentinel)
        with contextlib.suppress(Exception):
            self._on_readable()  # what it said before it went
        with contextlib.suppress(Exception):
            loop.remove_reader(self._conn.fileno())
        process.join(0.1)
        self.exit_code = process.exitcode
        for future in self._pending.values():
            if not future.done():
                future.set_exception(CommandRefused(f"arm {self.name}: control process exited", state="fault"))
        self._pending.clear()
        if self._ready is not None and not self._ready.done():
            self._ready.set_exception(RuntimeError(f"arm {self.name}: control process exited with code "
                                                   f"{self.exit_code} while starting"))
        if self._exit is not None and not self._exit.done():
            self._exit.set_result(self.exit_code)
        if not self._stopping:
            crashed = self._reason if self._state == ArmState.FAULT and "crashed" in self._reason else None
            reason = (f"control process exited with code {self.exit_code}"
                      + (f" ({crashed})" if crashed else "; the robot's watchdog stops it"))
            self.health.fault(self.component, reason)
            self.events.emit(self.component, "fault", f"{self.name}: {reason} — POST /api/v1/arms/{self.name}/restart",
                             logging.ERROR, arm=self.name, exit_code=self.exit_code)
            previous = self._state
            self._state, self._reason = ArmState.FAULT, reason
            self.events.emit(self.component, "transition", f"{self.name}: {previous} → fault ({reason})",
                             logging.ERROR, arm=self.name, previous=str(previous), state="fault", reason=reason)
            self._notify()

    async def _request(self, command: Command) -> Any:
        if not self.alive:
            raise CommandRefused(f"arm {self.name} is in state {self._state} ({self._reason}): "
                                 f"POST /api/v1/arms/{self.name}/restart first", state=str(self._state))
        if isinstance(command, ResetEstop):
            self._estop_sent = False
        request_id = next(self._ids)
        future = asyncio.get_running_loop().create_future()
        self._pending[request_id] = future
        try:
            self._conn.send(Request(request_id, command))
            async with asyncio.timeout(self.call_timeout_s):
                return await future
        finally:
            self._pending.pop(request_id, None)

    def _send(self, message: Order) -> bool:
        if not self.alive:
            return False
        try:
            self._conn.send(message)
            return True
        except (OSError, ValueError):
            return False

    def _order(self, order: Estop | Fault) -> bool:
        if not self._send(order):
            return False
        if isinstance(order, Estop):
            if self._state != ArmState.FAULT:
                self._state, self._reason = ArmState.ESTOP, order.reason  # the loop has it; its status follows
                self._estop_sent = True
        else:
            self._state, self._reason = ArmState.FAULT, order.reason
        self._notify()
        return True

    async def stop(self, reason: str, timeout_s: float = 5.0) -> None:
        """Shutdown: the arm stands by, waits until still, closes its driver and exits."""
        if not self.alive:
            return
        self._stopping = True
        self._send(Stop(reason))
        try:
            async with asyncio.timeout(timeout_s):
                await asyncio.shield(self._exit)  # type: ignore[arg-type]
        except TimeoutError:
            log.warning("arm %s: control process did not stop in %.1f s: killed", self.name, timeout_s)
            self._kill()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await asyncio.shield(self._exit)  # type: ignore[arg-type]

    async def close(self) -> None:
        await self.stop("daemon shutting down")
        self.health.stopped(self.component)
        if self._conn is not None:
            self._conn.close()

    async def restart(self) -> None:
        """Bring a faulted arm's control process back: idle, no target, nothing resumed."""
        if self.alive and self._state != ArmState.FAULT:
            raise CommandRefused(f"arm {self.name} is in state {self._state} ({self._reason}): restart is for a "
                                 "faulted arm", state=str(self._state))
        if self.alive:
            await self.stop("restart requested")
        self.events.emit(self.component, "lifecycle", f"{self.name}: restarting its control process", arm=self.name)
        await self.start()


def _process_main(spec: ArmProcessSpec, conn: Any) -> None:
    from .process import main

    main(spec, conn)
