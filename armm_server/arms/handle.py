"""What the daemon holds of an arm: commands in, status out, who holds it — one interface whether
the arm's loop runs in the daemon's interpreter (:class:`LocalArmHandle`, the unit tests' and the
in-process simulators' shape) or in a process of its own (:class:`ProcessArmHandle`, the default
for a robot reached over a wire protocol).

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
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.base import ArmSample
from planner.ik import seeds_for, solve_from_seed
from planner.kinematics import ArmKinematics

from ..arm import OPERATOR, Arm, ArmState, CommandRefused, build_kinematics
from ..config import ArmConfig, ArmmConfig
from ..events import EventLog
from ..health import Health
from ..worker import Worker, kinematics_spec
from .latency import latency_summary_ms
from .process import ArmProcessSpec

log = logging.getLogger("armm.arms")

# Keys of Arm.telemetry() that Arm.as_dict() does not have.
_TELEMETRY_ONLY = ("links_mm", "parts", "base_mm", "closest_pair", "clearances_mm", "hand", "planner", "loop")


class ArmLeft(Exception):
    """The arm will not reach the target a caller waits for: another target, a stop, a fault."""


class ArmHandle(ABC):
    name: str
    config: ArmConfig
    component: str
    mode: str  # "in_process" | "process"

    def __init__(self) -> None:
        self._changes = 0
        self._changed = asyncio.Event()

    # ---- what the daemon reads ---------------------------------------------------------------

    @property
    @abstractmethod
    def state(self) -> ArmState: ...

    @property
    @abstractmethod
    def reason(self) -> str: ...

    @property
    @abstractmethod
    def target_seq(self) -> int: ...

    @property
    @abstractmethod
    def owner(self) -> str | None: ...

    @property
    @abstractmethod
    def sample(self) -> ArmSample | None: ...

    @abstractmethod
    def as_dict(self) -> dict: ...

    @abstractmethod
    def telemetry(self) -> dict: ...

    @abstractmethod
    def link(self) -> dict: ...

    @property
    @abstractmethod
    def kin(self) -> ArmKinematics:
        """The arm's kinematics at its latest measured joints (for IK and poses)."""

    @abstractmethod
    def separation_dict(self) -> dict:
        """The hand's protective separation distance S_p, term by term (ISO/TS 15066)."""

    @property
    def stop_acceleration(self) -> float:
        return self.config.stop_acceleration_rad_s2

    @property
    def is_still(self) -> bool:
        sample = self.sample
        return sample is None or float(np.max(np.abs(sample.qd))) <= 1e-4

    # ---- commands ------------------------------------------------------------------------------

    @abstractmethod
    async def set_target(self, p_g: np.ndarray, R_g: np.ndarray, max_speed: float | None,
                         requester: str = OPERATOR) -> int: ...

    @abstractmethod
    async def check_target_allowed(self, requester: str = OPERATOR) -> None: ...

    @abstractmethod
    async def standby(self, reason: str = "standby requested") -> None: ...

    @abstractmethod
    async def resume(self, requester: str = OPERATOR) -> None: ...

    @abstractmethod
    async def reset_estop(self) -> None: ...

    @abstractmethod
    async def acquire(self, owner: str, purpose: str) -> None: ...

    @abstractmethod
    async def release(self, owner: str) -> None: ...

    @abstractmethod
    def estop(self, reason: str, requested_ns: int | None = None) -> None:
        """Stop now, whoever holds the arm; ``requested_ns``: when the estop was asked (monotonic)."""

    @abstractmethod
    def fault(self, reason: str) -> None: ...

    @abstractmethod
    async def diagnostics(self) -> dict: ...

    @abstractmethod
    async def reset_diagnostics(self) -> None: ...

    async def restart(self) -> None:
        raise CommandRefused(f"arm {self.name} runs in the daemon's process: restart the daemon", state=str(self.state))

    worker: Worker | None = None  # the daemon's planning worker: IK off the event loop

    async def solve_reachability(self, p_g: np.ndarray, R_g: np.ndarray) -> np.ndarray | None:
        """IK from the current configuration, then the standard seeds — in the planning worker's
        process when there is one (a hard target costs ≈ 20 ms of IK), else here, yielding between
        seeds so the event loop keeps serving."""
        if self.worker is not None:
            return await self.worker.reachability_of(kinematics_spec(self.config), self.kin.q.copy(), p_g, R_g)
        kin = self.kin
        current = kin.q.copy()
        for seed in seeds_for(current):
            q = solve_from_seed(kin, p_g, R_g, seed)
            if q is not None:
                return q
            await asyncio.sleep(0)
        return None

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

    async def start(self) -> None:  # noqa: B027 - nothing to do for an arm on the daemon's loop
        """Bring the loop up (an arm process: spawn it and wait until its driver is connected)."""

    @abstractmethod
    async def stop(self, reason: str, timeout_s: float = 2.0) -> None:
        """Shutdown: decelerate the arm (an arm process then closes its driver and exits)."""

    async def close(self) -> None:  # noqa: B027
        """After the stop: release what the handle holds."""


class LocalArmHandle(ArmHandle):
    """The arm's loop in the daemon's interpreter (mock and in-process simulated drivers, unit
    tests, scenes): a thin wrapper; anything else (``planner``, ``collision``, ``driver``) is
    reached on the Arm itself."""

    mode = "in_process"

    def __init__(self, arm: Arm) -> None:
        super().__init__()
        self._estop_latencies: list[int] = []
        self.arm = arm
        self.name = arm.name
        self.config = arm.config
        self.component = arm.component
        arm.on_transition = self._notify

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["arm"], name)

    @property
    def state(self) -> ArmState:
        return self.arm.state

    @property
    def reason(self) -> str:
        return self.arm.reason

    @property
    def target_seq(self) -> int:
        return self.arm.target_seq

    @property
    def owner(self) -> str | None:
        return self.arm.owner

    @property
    def sample(self) -> ArmSample | None:
        return self.arm.sample

    @property
    def kin(self) -> ArmKinematics:
        return self.arm.kin

    def as_dict(self) -> dict:
        out = self.arm.as_dict()
        out["process"] = {"mode": self.mode}
        return out

    def telemetry(self) -> dict:
        return self.arm.telemetry()

    def separation_dict(self) -> dict:
        return self.arm.separation.as_dict()

    def link(self) -> dict:
        return self.arm.driver.link.as_dict()

    async def set_target(self, p_g: np.ndarray, R_g: np.ndarray, max_speed: float | None,
                         requester: str = OPERATOR) -> int:
        return self.arm.set_target(p_g, R_g, max_speed, requester)

    async def check_target_allowed(self, requester: str = OPERATOR) -> None:
        self.arm.check_target_allowed(requester)

    async def standby(self, reason: str = "standby requested") -> None:
        self.arm.standby(reason)

    async def resume(self, requester: str = OPERATOR) -> None:
        self.arm.resume(requester)

    async def reset_estop(self) -> None:
        self.arm.reset_estop()

    async def acquire(self, owner: str, purpose: str) -> None:
        self.arm.acquire(owner, purpose)

    async def release(self, owner: str) -> None:
        self.arm.release(owner)

    def estop(self, reason: str, requested_ns: int | None = None) -> None:
        self.arm.estop(reason)
        if requested_ns is not None:
            self._estop_latencies.append(time.monotonic_ns() - requested_ns)

    def fault(self, reason: str) -> None:
        self.arm.fault(reason)

    async def solve_reachability(self, p_g: np.ndarray, R_g: np.ndarray) -> np.ndarray | None:
        if self.worker is not None:
            return await super().solve_reachability(p_g, R_g)
        return await self.arm.solve_reachability(p_g, R_g)

    async def diagnostics(self) -> dict:
        arm = self.arm
        return {"stats": arm.stats.summary(), "frame_to_command_ms": arm.latency_summary(),
                "skipped_samples": arm.driver.link.skipped, "qp_failures": arm.qp_failures,
                "link": arm.driver.link.as_dict(),
                "estop_to_stop_ms": latency_summary_ms(np.array(self._estop_latencies[-1024:])),
                "realtime": None, "pid": os.getpid()}

    async def reset_diagnostics(self) -> None:
        self.arm.stats.reset()
        self.arm.driver.link.skipped = 0
        self.arm.min_clearance_m = float("inf")
        self._estop_latencies.clear()

    async def stop(self, reason: str, timeout_s: float = 2.0) -> None:
        arm = self.arm
        if arm.state in (ArmState.MOVING, ArmState.REACHED):
            arm.standby(reason)
        else:
            arm.driver.stop(arm.stop_acceleration)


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
    """The arm's loop in a process of its own (armm_server/arms/process.py), supervised here."""

    mode = "process"

    def __init__(self, name: str, config: ArmmConfig, events: EventLog, health: Health, spec: ArmProcessSpec,
                 startup_timeout_s: float = 30.0, call_timeout_s: float = 5.0) -> None:
        super().__init__()
        self.name = name
        self.config = config.arms[name]
        self.component = f"arm:{name}"
        self.events = events
        self.health = health
        self.spec = spec
        self.startup_timeout_s = startup_timeout_s
        self.call_timeout_s = call_timeout_s
        self._kin = build_kinematics(self.config)
        self._kin.update(np.array(self.config.initial_q_rad))
        self._status: dict | None = None
        self._state = ArmState.IDLE
        self._reason = "not started"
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
        health.register(self.component, max_silence_s=1.0)

    # ---- the process --------------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        return self._process is not None and self._exit is not None and not self._exit.done()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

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

    def _dispatch(self, message: tuple) -> None:
        kind = message[0]
        if kind == "status":
            self._take_status(message[1])
        elif kind == "event":
            _, source, event_kind, text, level, data = message
            self.events.emit(source, event_kind, text, level, **data)
        elif kind == "reply":
            _, request_id, ok, result, error, status = message
            self._take_status(status)
            future = self._pending.pop(request_id, None)
            if future is not None and not future.done():
                if ok:
                    future.set_result(result)
                elif error[0] == "refused":
                    future.set_exception(CommandRefused(error[1], state=error[2], holder=error[3]))
                else:
                    future.set_exception(RuntimeError(f"arm {self.name}: {error[1]}"))
        elif kind == "ready":
            self._take_status(message[1])
            realtime = message[1].get("realtime") or {}
            if realtime.get("refused"):  # SCHED_FIFO asked for, or the niceness without it
                self.events.emit(self.component, "realtime", f"{self.name}: scheduling not granted: "
                                 + "; ".join(realtime["refused"]), logging.WARNING, **realtime)
            elif realtime.get("granted"):  # what was asked and given: the log's, and /ready's
                log.info("%s: control process at %s priority %s", self.name, realtime["policy"], realtime["priority"])
            if self._ready is not None and not self._ready.done():
                self._ready.set_result(None)
        elif kind == "failed":
            error = RuntimeError(f"arm {self.name}: control process failed: {message[1]}")
            if self._ready is not None and not self._ready.done():
                self._ready.set_exception(error)
            else:
                log.error("%s", error)
        elif kind == "stopped":
            self._take_status(message[2])

    def _take_status(self, status: dict) -> None:
        self._status = status
        telemetry = status["telemetry"]
        state, reason = ArmState(telemetry["state"]), telemetry["reason"]
        self.health.beat(self.component)
        if self._estop_sent and state not in (ArmState.ESTOP, ArmState.FAULT):
            state, reason = self._state, self._reason  # a status sent before the loop had the estop
        else:
            self._estop_sent = False
        self._state, self._reason = state, reason
        self._notify()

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

    async def _call(self, method: str, *args: Any) -> Any:
        if not self.alive:
            raise CommandRefused(f"arm {self.name} is in state {self._state} ({self._reason}): "
                                 f"POST /api/v1/arms/{self.name}/restart first", state=str(self._state))
        request_id = next(self._ids)
        future = asyncio.get_running_loop().create_future()
        self._pending[request_id] = future
        try:
            self._conn.send(("call", request_id, method, args))
            async with asyncio.timeout(self.call_timeout_s):
                return await future
        finally:
            self._pending.pop(request_id, None)

    def _send(self, message: tuple) -> bool:
        if not self.alive:
            return False
        try:
            self._conn.send(message)
            return True
        except (OSError, ValueError):
            return False

    async def stop(self, reason: str, timeout_s: float = 5.0) -> None:
        """Shutdown: the arm stands by, waits until still, closes its driver and exits."""
        if not self.alive:
            return
        self._stopping = True
        self._send(("stop", None, reason))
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

    # ---- views --------------------------------------------------------------------------------

    @property
    def state(self) -> ArmState:
        return self._state

    @property
    def reason(self) -> str:
        return self._reason

    @property
    def target_seq(self) -> int:
        return 0 if self._status is None else int(self._status["telemetry"]["target_seq"])

    @property
    def owner(self) -> str | None:
        owner = None if self._status is None else self._status["telemetry"].get("owner")
        return None if owner is None else owner["holder"]

    @property
    def target(self) -> dict | None:
        return None if self._status is None else self._status["telemetry"]["target"]

    @property
    def sample(self) -> ArmSample | None:
        if self._status is None or self._status["sample"] is None:
            return None
        q, qd, arrival_ns = self._status["sample"]
        return ArmSample(np.array(q), np.array(qd), 0.0, arrival_ns)

    @property
    def q(self) -> np.ndarray:
        sample = self.sample
        return np.array(self.config.initial_q_rad) if sample is None else sample.q

    @property
    def kin(self) -> ArmKinematics:
        self._kin.update(self.q)
        return self._kin

    @property
    def hand_distance(self) -> float:
        return float("inf") if self._status is None else float(self._status["hand_distance_m"])

    def separation_dict(self) -> dict:
        return {} if self._status is None else self._status["separation"]

    def telemetry(self) -> dict:
        if self._status is None:
            return {"name": self.name, "model": self.config.model, "tool": self.config.tool.kind,
                    "state": str(self._state), "reason": self._reason, "link": self.link()}
        out = dict(self._status["telemetry"])
        out["state"], out["reason"] = str(self._state), self._reason
        if not self.alive:
            out["link"] = self.link()
        return out

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.telemetry().items() if k not in _TELEMETRY_ONLY}
        out["process"] = {"mode": self.mode, "pid": self.pid, "alive": self.alive, "starts": self.starts,
                          "exit_code": self.exit_code,
                          "realtime": None if self._status is None else self._status.get("realtime")}
        return out

    def link(self) -> dict:
        if self._status is not None and self.alive:
            return self._status["telemetry"]["link"]
        last = {} if self._status is None else dict(self._status["telemetry"]["link"])
        last.update({"state": "lost" if self._status is not None else "disconnected",
                     "last_error": f"control process not running ({self._reason})"})
        return last

    # ---- commands ------------------------------------------------------------------------------

    async def set_target(self, p_g: np.ndarray, R_g: np.ndarray, max_speed: float | None,
                         requester: str = OPERATOR) -> int:
        return await self._call("set_target", np.asarray(p_g, dtype=float).tolist(),
                                np.asarray(R_g, dtype=float).tolist(), max_speed, requester)

    async def check_target_allowed(self, requester: str = OPERATOR) -> None:
        await self._call("check_target_allowed", requester)

    async def standby(self, reason: str = "standby requested") -> None:
        await self._call("standby", reason)

    async def resume(self, requester: str = OPERATOR) -> None:
        await self._call("resume", requester)

    async def reset_estop(self) -> None:
        if self.alive:
            self._estop_sent = False
            await self._call("reset_estop")

    async def acquire(self, owner: str, purpose: str) -> None:
        await self._call("acquire", owner, purpose)

    async def release(self, owner: str) -> None:
        if self.alive:
            await self._call("release", owner)

    def estop(self, reason: str, requested_ns: int | None = None) -> None:
        requested_ns = time.monotonic_ns() if requested_ns is None else requested_ns
        if self._send(("estop", reason, requested_ns)) and self._state != ArmState.FAULT:
            self._state, self._reason = ArmState.ESTOP, reason  # the loop has it; its status follows
            self._estop_sent = True
            self._notify()

    def fault(self, reason: str) -> None:
        if self._send(("fault", reason)):
            self._state, self._reason = ArmState.FAULT, reason
            self._notify()

    async def diagnostics(self) -> dict:
        if not self.alive:
            return {"stats": None, "frame_to_command_ms": None, "skipped_samples": 0, "qp_failures": 0,
                    "link": self.link(),
                    "estop_to_stop_ms": None, "realtime": None, "pid": None}
        return await self._call("diagnostics")

    async def reset_diagnostics(self) -> None:
        if self.alive:
            await self._call("reset_diagnostics")


def _process_main(spec: ArmProcessSpec, conn: Any) -> None:
    from .process import main

    main(spec, conn)
