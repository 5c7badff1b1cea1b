"""One arm's control loop in a process of its own: its driver, kinematics, obstacle-aware step and
state machine, clocked by the robot's state stream (one state → one step → one command).

Why a process: in one interpreter both arms' planners, the tracker, the camera model, telemetry,
REST and a 40 ms deflection plan share one GIL, and 23 % of the 500 Hz states got no fresh command
(bench/control_loop.py). Here the loop owns an interpreter, runs at SCHED_FIFO where allowed
(arms/realtime.py) and reads what it needs of the rest of the room from shared memory
(arms/shm.py): the world the daemon publishes per tracker frame, the other arm's parts its process
publishes per cycle. Nothing is pickled per cycle.

What crosses the pipe to the daemon, both ways, is rare, and typed (arms/messages.py): commands
(target, standby, resume, hold, …) and their replies, orders (estop, fault, stop), events, and a
status at the telemetry rate. The loop itself is the runtime's (arms/runtime.py), the same as an
arm's on the daemon's loop. The sends go
through a thread of normal priority (:class:`Outbox`), so a daemon that stops reading can never
block the loop. The loop ends:

- when the daemon asks (``stop``): the arm decelerates, the driver closes, the process exits 0;
- when the daemon is gone (the pipe reads EOF: it was killed): the stop goes to the robot at once
  (within one event-loop turn, ≪ 50 ms), the driver closes, the process exits 3;
- on SIGTERM, like ``stop``. SIGINT is ignored: a Ctrl-C reaches the whole process group, and the
  daemon, which owns the shutdown, stops its arms in order.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import logging
import signal
import sys
import threading
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from drivers.base import DriverContext
from drivers.threads import normal_priority

from ..arm import CommandRefused
from ..config import ArmmConfig
from .blocks import ArmBlocks
from .messages import (
    Command,
    Diagnose,
    Estop,
    Event,
    Failed,
    Fault,
    Order,
    Ready,
    Refusal,
    Reply,
    Request,
    StatusUpdate,
    Stop,
    Stopped,
)
from .realtime import RealtimeStatus, apply
from .runtime import ArmRuntime, build_arm

log = logging.getLogger("armm.arm_process")

PARENT_GONE_EXIT = 3
CRASHED_EXIT = 4
@dataclass(frozen=True)
class ArmProcessSpec:
    """What the daemon hands a new arm process (picklable; sent once, at spawn)."""

    name: str
    config_json: str  # the daemon's whole ArmmConfig, validated there
    blocks: ArmBlocks
    status_rate_hz: float = 30.0
    realtime: dict[str, Any] = field(default_factory=dict)  # enabled, priority, cpus, lock_memory
    log_level: str = "INFO"


class Outbox:
    """Everything sent to the daemon, from one thread of normal priority. Replies and events are
    queued in order (bounded; an overflow is counted and reported); the status is coalesced, only
    the newest is sent."""

    LIMIT = 10_000

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._lock = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._status: StatusUpdate | None = None
        self._closed = False
        self.overflowed = 0
        self.broken = False
        self._thread = threading.Thread(target=self._run, name="arm:outbox", daemon=True)
        self._thread.start()

    def send(self, message: object, carries_status: bool = False) -> None:
        """Queue ``message``; one that ``carries_status`` (a reply with the status after the
        command) supersedes a status still waiting in the slot: that one is older, and sent after
        the reply it would undo it at the daemon (a target accepted, then shown as none)."""
        with self._lock:
            if len(self._queue) >= self.LIMIT:
                self.overflowed += 1
                return
            self._queue.append(message)
            if carries_status:
                self._status = None
            self._lock.notify()

    def status(self, message: StatusUpdate) -> None:
        with self._lock:
            self._status = message
            self._lock.notify()

    def close(self, timeout_s: float = 1.0) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        normal_priority()
        while True:
            with self._lock:
                while not self._queue and self._status is None and not self._closed:
                    self._lock.wait()
                if self._queue:
                    message = self._queue.popleft()
                elif self._status is not None:
                    message, self._status = self._status, None
                else:
                    return
            try:
                self.conn.send(message)
            except (OSError, ValueError):
                self.broken = True
                return


class ForwardedEvents:
    """Stands in for the daemon's EventLog in the arm process: each event goes to the daemon, which
    numbers it, keeps it in the history and logs it (one JSON line), like its own."""

    def __init__(self, outbox: Outbox) -> None:
        self.outbox = outbox

    def emit(self, source: str, kind: str, message: str, level: int = logging.INFO, **data: Any) -> None:
        self.outbox.send(Event(source, kind, message, level, data))


class ArmProcess:
    """The arm's runtime (arms/runtime.py) behind the pipe: messages in, replies, events and the
    status out through the outbox."""

    def __init__(self, spec: ArmProcessSpec, conn: Connection) -> None:
        self.spec = spec
        self.conn = conn
        self.outbox = Outbox(conn)
        config = ArmmConfig.model_validate_json(spec.config_json)
        arm = build_arm(config, spec.name, ForwardedEvents(self.outbox), DriverContext())
        self.runtime = ArmRuntime(arm, config, spec.blocks, spec.status_rate_hz, collect_young=True)
        self.runtime.on_status = lambda status: self.outbox.status(StatusUpdate(status))
        self.runtime.realtime = RealtimeStatus(requested=bool(spec.realtime.get("enabled")))
        self._stop: asyncio.Future | None = None

    # ---- messages -------------------------------------------------------------------------------

    def _on_readable(self) -> None:
        try:
            while self.conn.poll():
                self._handle(self.conn.recv())
        except (EOFError, OSError):
            self._parent_gone()

    def _handle(self, message: Request | Order) -> None:
        runtime = self.runtime
        match message:
            case Request(request_id, command):
                self._reply(request_id, command)
            case Estop():
                runtime.estop(message)
            case Fault():
                runtime.fault(message)
            case Stop():
                runtime.stop(message)
                if self._stop is not None and not self._stop.done():
                    self._stop.set_result("stopped")
            case _:
                log.error("arm %s: not a message for an arm: %r", runtime.arm.name, message)

    def _reply(self, request_id: int, command: Command) -> None:
        runtime = self.runtime
        refusal = None
        result: Any = None
        try:
            result = runtime.execute(command)
            if isinstance(command, Diagnose):
                result["shared_memory"]["outbox_overflowed"] = self.outbox.overflowed
        except CommandRefused as refused:
            refusal = Refusal("refused", str(refused), refused.state, refused.holder)
        except Exception as exc:  # a bad command must not end the loop
            log.exception("command %r failed", command)
            refusal = Refusal("error", f"{type(exc).__name__}: {exc}")
        self.outbox.send(Reply(request_id, result, refusal, runtime.status()), carries_status=True)

    def _parent_gone(self) -> None:
        """The daemon died: stop the robot now, then end."""
        arm = self.runtime.arm
        with contextlib.suppress(Exception):
            arm.driver.stop(arm.stop_acceleration)
        log.warning("arm %s: the daemon is gone; robot stopped, control process exiting", arm.name)
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.conn.fileno())
        if self._stop is not None and not self._stop.done():
            self._stop.set_result("parent-gone")

    # ---- the process's life ---------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._stop = loop.create_future()
        runtime = self.runtime
        arm = runtime.arm
        # Scheduling, locked memory and the frozen heap before the robot's program starts: its
        # watchdog runs from then on, and a full collection (≈ 0.15 s on a busy 2-core host) after
        # it would leave the program without a command for longer than the watchdog allows.
        rt = self.spec.realtime
        runtime.realtime = apply(bool(rt.get("enabled")), int(rt.get("priority", 80)), rt.get("cpus"),
                                 bool(rt.get("lock_memory", True)), int(rt.get("nice", 0)))
        gc.disable()  # frozen here; the young generation is collected between cycles
        try:
            await arm.driver.connect()
        except Exception as exc:
            self.outbox.send(Failed(f"{type(exc).__name__}: {exc}"))
            self.outbox.close()
            return 2
        loop.add_reader(self.conn.fileno(), self._on_readable)
        loop.add_signal_handler(signal.SIGTERM, self._handle, Stop("arm process terminated"))
        self.outbox.send(Ready(runtime.status()))
        control = loop.create_task(self._control(), name=f"arm:{arm.name}:control")
        try:
            outcome = await self._stop
            if outcome not in ("parent-gone", "crashed"):
                await runtime.until_still(2.0)
        finally:
            control.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await control
            with contextlib.suppress(Exception):
                loop.remove_reader(self.conn.fileno())
            try:
                await arm.driver.close()
            except Exception:
                log.exception("closing the %s driver failed", arm.name)
            runtime.close()
        if outcome == "parent-gone":
            return PARENT_GONE_EXIT
        self.outbox.send(Stopped(outcome, runtime.status()))
        self.outbox.close()
        return CRASHED_EXIT if outcome == "crashed" else 0

    async def _control(self) -> None:
        """The runtime's loop; one that raised has faulted the arm (its stop went out) and told the
        daemon why, and the process ends (exit 4): a restart is the daemon's to ask for."""
        try:
            await self.runtime.run()
        except asyncio.CancelledError:
            raise
        except Exception:
            if self._stop is not None and not self._stop.done():
                self._stop.set_result("crashed")


def main(spec: ArmProcessSpec, conn: Connection) -> None:
    """The arm process's entry point (multiprocessing target)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from ..logs import configure_logging

    configure_logging(spec.log_level)
    code = 1
    try:
        run = asyncio.run
        with contextlib.suppress(ImportError):  # uvloop (uvicorn's): a turn of the loop costs a fraction of asyncio's
            import uvloop

            run = uvloop.run
        code = run(ArmProcess(spec, conn).run())
    except BaseException:
        traceback.print_exc()
        with contextlib.suppress(Exception):
            conn.send(Failed(traceback.format_exc(limit=5)))
    sys.exit(code)



