"""The embedded simulation in a process of its own (``simulation.process: separate``, the default run).

In the daemon's interpreter, the simulated UR controllers (RTDE at 500 Hz each), the NatNet server
over the camera rig (120 Hz), the CiA 402 drive and the CID's pty take the daemon's event loop and
its GIL: every tick of theirs is a tick the daemon's own loop waits for. A real room is other
machines. Here the daemon holds :class:`RemoteSimulation`, a stand-in with the interface the
daemon uses of :class:`simulators.embedded.EmbeddedSimulation`, and the simulation itself runs in
a child process (``python -m simulators.remote``) that builds an ``EmbeddedSimulation`` and serves
the devices on their real transports, as ``armm-sim all`` does.

Why a subprocess, not multiprocessing: the daemon has threads (CAN notifiers, the CID's driver, the
arm processes' outboxes), so never a plain fork; ``subprocess`` forks and execs at once (no Python
runs between the two, so the threads do not matter), the child is the daemon's own (its pidfd is
the supervision), and it starts a clean interpreter that imports only the simulators — multiprocessing's
'spawn' would also re-import the daemon's ``__main__`` (the whole daemon, or pytest) into it, and
'forkserver' would share the one server whose preload the arm processes and the worker already
set. The simulation starts once per daemon, so its ~2 s of imports is paid once.

What crosses the pipe (a socketpair, pickled messages of ``multiprocessing.connection``):

- daemon → child: the plan first (the ``serve_*`` calls recorded here, replayed there), then
  calls (``add_body``, ``remove_body``, ``bodies``, ``reserved_body_names``, ``loop_stats``,
  ``ultrasound_truth``) and
  ``stop``;
- child → daemon: ``ready`` (every server listens) or ``failed`` (why not), each call's reply (a
  value, or the exception it raised, re-raised here: a ``KeyError`` for an unknown body, as in
  process), the simulators' log records (into the daemon's logging, so its log reads as before),
  a heartbeat every 0.1 s, and ``crashed`` (why the simulation ended by itself).

The calls are synchronous, as the API makes them of the in-process simulation: each blocks the
daemon's loop for one round trip (sub-millisecond when the child is idle; at most
``call_timeout_s``, then ``TimeoutError``). They are rare (the sim-bodies API, the loop
diagnostics), never on a control path.

Lifetime: the child ends when the daemon asks (``stop``, after the daemon closed its devices), on
SIGTERM, or when the pipe reads EOF (the daemon is gone, even killed). SIGINT is ignored: a Ctrl-C
reaches the whole process group, and the daemon, which owns the shutdown order, ends the
simulation last. A child that ends by itself ends :meth:`RemoteSimulation.run` with a
``RuntimeError`` saying why (its exit code or signal, and what it said), which the daemon's
supervisor turns into a faulted ``sim`` component and an event.

Not here: restarting a dead simulation (a daemon restart does), the ``kind: sim`` drivers (they
call their models directly, so they need the simulation in the daemon: ``in_daemon``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import itertools
import logging
import os
import pickle
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from drivers.base import ArmSpec
from drivers.simulation import Simulation
from drivers.threads import normal_priority, renice_threads

log = logging.getLogger("armm.sim.process")

#: What the daemon may ask of the child's simulation (the rest of it stays there).
CALLS = frozenset({"add_body", "remove_body", "bodies", "reserved_body_names", "loop_stats", "ultrasound_truth",
                   "catheter_truth"})
HEARTBEAT_S = 0.1
PARENT_GONE_EXIT = 3
_ROOT = Path(__file__).resolve().parent.parent  # where the ``simulators`` package is importable from


def _fail(future: asyncio.Future, error: BaseException) -> None:
    """Resolve a future that may never be awaited again (no 'exception never retrieved')."""
    if not future.done():
        future.set_exception(error)
        future.exception()


def _settle(future: asyncio.Future, ok: bool, value: Any) -> None:
    if not future.done():
        future.set_result((ok, value))


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
        return f"killed by signal {-code}"
    return f"exited with code {code}"


class RemoteSimulation(Simulation):
    """The daemon's handle on the simulation in a child process (drivers/simulation.py's protocol).

    ``serve_*`` record what to serve (before :meth:`run`); :meth:`run` starts the child, hands it
    the plan and supervises it until cancelled (then stops it, bounded) or until it dies (then
    raises why); :meth:`wait_ready` returns once every server listens. The body and statistics
    calls are answered by the child (see the module's docstring).
    """

    process = "separate"

    def __init__(self, tracker_to_global: Any = None, *, ur_processes: bool = False, ur_realtime_priority: int = 0,
                 nice: int = 0, call_timeout_s: float = 2.0, stop_timeout_s: float = 5.0,
                 responsive_s: float = 2.0) -> None:
        self.ur_processes = ur_processes
        self.ur_realtime_priority = ur_realtime_priority
        self.nice = nice  # the child's niceness (below 0: served before the daemon's other processes)
        self.tracker_to_global = None if tracker_to_global is None else [list(map(float, row))
                                                                         for row in tracker_to_global]
        self.call_timeout_s = call_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.responsive_s = responsive_s
        self.calls: list[tuple[str, tuple, dict]] = []  # the serve_* calls, replayed in the child
        self.served: dict[str, str] = {}  # what the child said it serves
        self.exit_code: int | None = None
        self._process: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._pidfd: int | None = None
        self._poller: asyncio.Task | None = None  # where there is no pidfd
        self._ready: asyncio.Future[None] | None = None
        self._exit: asyncio.Future[int] | None = None
        self._stopping = False
        self._said: str | None = None  # why the child says it ended
        self._last_heard = 0.0
        self._ids = itertools.count(1)
        self._lock = threading.Lock()  # one call on the pipe at a time, from whichever thread
        self._asked: dict[int, asyncio.Future] = {}  # ask()'s calls waiting for their replies
        self.dropped_logs = 0

    # ---- the plan ------------------------------------------------------------------------------

    def serve_ur(self, spec: ArmSpec, host: str, ports: tuple[int, int, int] = (30004, 30002, 29999)) -> None:
        """Simulate this arm's UR controller at ``host`` (see EmbeddedSimulation.serve_ur)."""
        self._record("serve_ur", spec, host, tuple(ports))

    def serve_natnet(self, host: str, command_port: int = 1510, data_port: int = 1511, rate_hz: float = 120.0,
                     options: dict | None = None, multicast_group: str | None = None) -> None:
        """Stream the simulated room over NatNet at ``host`` (see EmbeddedSimulation.serve_natnet)."""
        self._record("serve_natnet", host, command_port, data_port, rate_hz, dict(options or {}), multicast_group)

    def serve_amplifier(self, interface: str, channel: str, node_id: int, resistance_ohm: float,
                        inductance_h: float, rated_current_a: float, trip_current_a: float,
                        continuous_current_a: float, i2t_limit_a2s: float, life_guard_s: float = 1.0,
                        port: int | None = None) -> None:
        """A CiA 402 coil drive on a python-can bus that reaches other processes (not ``virtual``)."""
        if interface == "virtual":
            raise ValueError("python-can's virtual bus reaches no other process: the coil drive simulated apart "
                             "needs coil.driver.interface udp_multicast (or simulation.process: in_daemon)")
        self._record("serve_amplifier", interface, channel, node_id, resistance_ohm, inductance_h, rated_current_a,
                     trip_current_a, continuous_current_a, i2t_limit_a2s, life_guard_s, port)

    def serve_cid(self, link: str, servo_id: int = 1) -> None:
        """The CID's servo on a pty linked at ``link``."""
        self._record("serve_cid", link, servo_id)

    def serve_ultrasound(self, host: str, port: int, rate_hz: float, arm: str, imaging: dict | None = None,
                         phantom: dict | None = None, catheter: dict | None = None,
                         image_to_probe: list | None = None, device: str = "Image") -> None:
        """The probe's scanner over OpenIGTLink IMAGE (see EmbeddedSimulation.serve_ultrasound)."""
        self._record("serve_ultrasound", host, port, rate_hz, arm, imaging, phantom, catheter, image_to_probe, device)

    def simulate_mockup(self, geometry: dict, catheter: dict, coil_arm: str, field_map: str) -> None:
        """The catheter in the arterial mockup (see EmbeddedSimulation.simulate_mockup)."""
        self._record("simulate_mockup", geometry, catheter, coil_arm, field_map)

    def _record(self, method: str, *args: Any) -> None:
        if self._process is not None:
            raise RuntimeError(f"{method}: the simulation process already runs; serve before run()")
        self.calls.append((method, args, {}))

    # ---- the process ---------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def alive(self) -> bool:
        return self._process is not None and self._exit is not None and not self._exit.done()

    @property
    def responsive(self) -> bool:
        """The child was heard from (any message, a heartbeat every 0.1 s) within ``responsive_s``;
        while it starts (imports, builds the rig: silent), alive is enough — the start is bounded."""
        if not self.alive:
            return False
        starting = self._ready is not None and not self._ready.done()
        return starting or time.monotonic() - self._last_heard < self.responsive_s

    def _futures(self) -> tuple[asyncio.Future[None], asyncio.Future[int]]:
        loop = asyncio.get_running_loop()
        if self._ready is None:
            self._ready = loop.create_future()
        if self._exit is None:
            self._exit = loop.create_future()
        return self._ready, self._exit

    async def wait_ready(self) -> None:
        """Until every server of the child listens; raises why not if the child failed or died."""
        ready, _ = self._futures()
        await asyncio.shield(ready)

    async def run(self) -> None:
        """Start the child and supervise it until cancelled (the child is then stopped: asked, then
        killed after ``stop_timeout_s``, and reaped); a child that ends by itself raises why."""
        ready, exited = self._futures()
        try:
            try:
                self._start()
            except Exception as exc:
                _fail(ready, RuntimeError(f"the simulation process did not start: {type(exc).__name__}: {exc}"))
                raise
            await asyncio.shield(exited)
        finally:
            await self._stop()
        reason = f"simulation process {self.pid} {_exit_reason(self.exit_code)}"
        if self._said:
            reason += f": {self._said}"
        _fail(ready, RuntimeError(reason))
        raise RuntimeError(reason)

    def _start(self) -> None:
        loop = asyncio.get_running_loop()
        ours, theirs = socket.socketpair()
        child_fd = theirs.detach()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH")) if p)
        try:
            # fork + exec at once (no Python in between): safe in a daemon with threads. The daemon's
            # cwd (relative paths in the plan mean the same there); -P: this tree's simulators, not a cwd's
            self._process = subprocess.Popen([sys.executable, "-P", "-m", "simulators.remote", "--fd", str(child_fd)],
                                             pass_fds=(child_fd,), stdin=subprocess.DEVNULL, env=env)
        finally:
            os.close(child_fd)
        self._conn = Connection(ours.detach())
        self._last_heard = time.monotonic()
        level = logging.getLogger("armm.sim").getEffectiveLevel()
        self._conn.send(("plan", {"calls": self.calls, "tracker_to_global": self.tracker_to_global,
                                  "ur_processes": self.ur_processes,
                                  "ur_realtime_priority": self.ur_realtime_priority,
                                  "nice": self.nice, "log_level": level}))
        loop.add_reader(self._conn.fileno(), self._on_readable)
        try:
            self._pidfd = os.pidfd_open(self._process.pid)
            loop.add_reader(self._pidfd, self._on_exit)
        except (AttributeError, OSError):  # no pidfd (not Linux ≥ 5.3): look every 50 ms
            self._pidfd = None
            self._poller = loop.create_task(self._poll_exit(), name="sim:process-exit")
        log.info("simulation process %d started", self._process.pid)

    async def _poll_exit(self) -> None:
        while self._process is not None and self._process.poll() is None:
            await asyncio.sleep(0.05)
        self._on_exit()

    def _on_readable(self) -> None:
        conn = self._conn
        if conn is None or not self._lock.acquire(blocking=False):
            return  # a call in progress (another thread) reads what arrives
        try:
            while conn.poll():
                self._dispatch(conn.recv())
        except (EOFError, OSError):
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(conn.fileno())
        finally:
            self._lock.release()

    def _dispatch(self, message: tuple) -> None:
        self._last_heard = time.monotonic()
        kind = message[0]
        if kind == "log":
            _, name, level, text, created = message
            logger = logging.getLogger(name)
            if logger.isEnabledFor(level):
                logger.handle(logging.makeLogRecord({
                    "name": name, "levelno": level, "levelname": logging.getLevelName(level), "msg": text,
                    "args": None, "created": created, "msecs": (created % 1) * 1000,
                    "process": self.pid, "processName": "armm-sim"}))
        elif kind == "ready":
            self.served = dict(message[1].get("served", {}))
            if self._ready is not None and not self._ready.done():
                self._ready.set_result(None)
            log.info("simulation process %d serving %s", self.pid, ", ".join(sorted(self.served)))
        elif kind in ("failed", "crashed"):
            self._said = message[1]
        elif kind == "dropped":
            self.dropped_logs = message[1]
        elif kind == "reply":  # an ask()'s (else a stale one: its call timed out)
            future = self._asked.pop(message[1], None)
            if future is not None:  # resolved on its own loop: a blocking _call may read it in another thread
                future.get_loop().call_soon_threadsafe(_settle, future, message[2], message[3])
        # "beat" only refreshes _last_heard

    def _on_exit(self) -> None:
        loop = asyncio.get_running_loop()
        if self._pidfd is not None:
            with contextlib.suppress(Exception):
                loop.remove_reader(self._pidfd)
            os.close(self._pidfd)
            self._pidfd = None
        with contextlib.suppress(Exception):
            self._on_readable()  # what it said before it went
        process = self._process
        assert process is not None
        self.exit_code = process.wait()  # it has exited: reaped at once
        if self._conn is not None:
            with contextlib.suppress(Exception):
                loop.remove_reader(self._conn.fileno())
        if self._exit is not None and not self._exit.done():
            self._exit.set_result(self.exit_code)
        for future in list(self._asked.values()):
            _fail(future, RuntimeError(f"the simulation process {_exit_reason(self.exit_code)}"))
        self._asked.clear()
        if self._ready is not None:
            why = f"simulation process {process.pid} {_exit_reason(self.exit_code)} while starting"
            _fail(self._ready, RuntimeError(why + (f": {self._said}" if self._said else "")))
        if not self._stopping:
            log.error("simulation process %d %s%s", process.pid, _exit_reason(self.exit_code),
                      f": {self._said}" if self._said else "")
        else:
            log.info("simulation process %d stopped (%s)", process.pid, _exit_reason(self.exit_code))

    async def _stop(self) -> None:
        """Ask the child to stop; kill it if it has not within ``stop_timeout_s``; reap it."""
        self._stopping = True
        process, exited = self._process, self._exit
        if self._ready is not None:
            _fail(self._ready, RuntimeError("the simulation was stopped before it was ready"))
        if process is None or exited is None:
            return
        try:
            if not exited.done():
                with contextlib.suppress(OSError, ValueError):
                    assert self._conn is not None
                    self._conn.send(("stop",))
                try:
                    async with asyncio.timeout(self.stop_timeout_s):
                        await asyncio.shield(exited)
                except TimeoutError:
                    log.warning("simulation process %d did not stop in %.1f s: killed", process.pid,
                                self.stop_timeout_s)
                    process.kill()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(2.0):
                            await asyncio.shield(exited)
        finally:
            if process.poll() is None:  # cancelled again while waiting: never leave it behind
                process.kill()
                process.wait(2.0)
            self.exit_code = process.returncode
            if not exited.done():
                exited.set_result(process.returncode)
            if self._pidfd is not None:
                with contextlib.suppress(Exception):
                    asyncio.get_running_loop().remove_reader(self._pidfd)
                os.close(self._pidfd)
                self._pidfd = None
            if self._poller is not None:
                self._poller.cancel()
            if self._conn is not None:
                with contextlib.suppress(Exception):
                    asyncio.get_running_loop().remove_reader(self._conn.fileno())
                self._conn.close()
                self._conn = None

    # ---- the simulated room, answered by the child ---------------------------------------------

    def _call(self, method: str, *args: Any) -> Any:
        conn = self._conn
        if conn is None or not self.alive or self._ready is None or not self._ready.done():
            raise RuntimeError(f"the simulation process is not running ({_exit_reason(self.exit_code)})")
        with self._lock:
            request_id = next(self._ids)
            deadline = time.monotonic() + self.call_timeout_s
            try:
                conn.send(("call", request_id, method, args))
                while True:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0 or not conn.poll(remaining):
                        raise TimeoutError(f"the simulation process did not answer {method} within "
                                           f"{self.call_timeout_s} s")
                    message = conn.recv()
                    if message[0] == "reply" and message[1] == request_id:
                        break
                    self._dispatch(message)
            except TimeoutError:  # (an OSError too, but the child may well be alive: say so)
                raise
            except (EOFError, OSError) as exc:  # it went while we asked (its exit is on the way)
                raise RuntimeError(f"the simulation process is not running ({type(exc).__name__})") from exc
        self._last_heard = time.monotonic()
        _, _, ok, value = message
        if ok:
            return value
        raise value

    async def ask(self, method: str, *args: Any) -> Any:
        """:meth:`_call` without blocking the event loop: the reply, read by the loop's reader,
        resolves a future. The API's simulated-body routes ask this way; RuntimeError (not
        running, or gone while asked) and TimeoutError as :meth:`_call`."""
        conn = self._conn
        if conn is None or not self.alive or self._ready is None or not self._ready.done():
            raise RuntimeError(f"the simulation process is not running ({_exit_reason(self.exit_code)})")
        request_id = next(self._ids)
        future = asyncio.get_running_loop().create_future()
        self._asked[request_id] = future
        try:
            with self._lock:  # the pipe is written by one caller at a time
                conn.send(("call", request_id, method, args))
            async with asyncio.timeout(self.call_timeout_s):
                ok, value = await future
        except TimeoutError:
            raise TimeoutError(f"the simulation process did not answer {method} within "
                               f"{self.call_timeout_s} s") from None
        except (EOFError, OSError) as exc:
            raise RuntimeError(f"the simulation process is not running ({type(exc).__name__})") from exc
        finally:
            self._asked.pop(request_id, None)
        if ok:
            return value
        raise value

    def add_body(self, name: str, position_m: Any, rotvec: Any, markers_m: Any = None, motion: dict | None = None,
                 box_m: tuple | None = None, carried_by: str | None = None) -> Any:
        """Place a body in the child's room (KeyError: the name is taken); the body, pickled back."""
        return self._call("add_body", name, position_m, rotvec, markers_m, motion, box_m, carried_by)

    def remove_body(self, name: str) -> Any:
        """Take a body out of the child's room (KeyError: no such body)."""
        return self._call("remove_body", name)

    def bodies(self) -> list:
        return self._call("bodies")

    def reserved_body_names(self) -> set[str]:
        return self._call("reserved_body_names")

    def loop_stats(self) -> dict[str, dict]:
        """The child's loop statistics (each with its ``pid`` and ``process``); {} from a simulation
        that is not running or does not answer in time (the diagnostics keep answering)."""
        try:
            return self._call("loop_stats")
        except TimeoutError as exc:
            log.warning("simulation loop statistics unavailable: %s", exc)
            return {}
        except RuntimeError:  # not running: its fault is the sim component's, already reported
            return {}

    async def ask_loop_stats(self) -> dict[str, dict]:
        """:meth:`loop_stats` without blocking the event loop for the round trip (the API's way)."""
        try:
            return await self.ask("loop_stats")
        except TimeoutError as exc:
            log.warning("simulation loop statistics unavailable: %s", exc)
            return {}
        except RuntimeError:
            return {}


# ---- the child ---------------------------------------------------------------------------------


class _Outbox:
    """Everything the child sends, from one thread: the loop never blocks on the pipe, and the
    simulators' threads (the CAN notifier, the pty) log through it safely. Bounded: log records
    beyond it are dropped and counted; replies and state messages always queue."""

    LIMIT = 10_000

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._queue: queue.Queue[tuple | None] = queue.Queue()
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="sim-outbox", daemon=True)
        self._thread.start()

    def put(self, message: tuple) -> None:
        self._queue.put(message)

    def put_log(self, message: tuple) -> None:
        if self._queue.qsize() >= self.LIMIT:
            self.dropped += 1
            return
        self._queue.put(message)

    def _run(self) -> None:
        while True:
            message = self._queue.get()
            if message is None:
                return
            try:
                self._conn.send(message)
            except (OSError, ValueError):  # the daemon is gone
                return

    def close(self, timeout_s: float = 2.0) -> None:
        if self.dropped:
            self.put(("dropped", self.dropped))
        self._queue.put(None)
        self._thread.join(timeout_s)


class _Forward(logging.Handler):
    """The child's ``armm`` log records, formatted, into the daemon's logging."""

    def __init__(self, outbox: _Outbox) -> None:
        super().__init__()
        self.outbox = outbox

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            self.outbox.put_log(("log", record.name, record.levelno, text, record.created))
        except Exception:  # a record that cannot be formatted must not stop the simulation
            self.handleError(record)


def _renice(nice: int) -> None:
    """This process (and the controller processes it starts) at ``nice``: the simulated devices stand
    for hardware with CPUs of its own, so on a shared host they are served before the daemon's
    other work, as the real ones never wait for it. A refusal (no CAP_SYS_NICE) is logged, not fatal."""
    if nice == 0:
        return
    try:
        renice_threads(nice)  # the outbox's thread too: holding the GIL at the old niceness, it would hold the loop
    except OSError as exc:
        log.warning("simulation process: niceness %d refused (%s); it runs at %d", nice, exc,
                    os.getpriority(os.PRIO_PROCESS, 0))


def _describe(error: BaseException | None) -> str:
    """What went wrong, in a line: the leaves of an exception group, not the group."""
    if error is None:
        return "the simulation ended"
    if isinstance(error, BaseExceptionGroup):
        return "; ".join(_describe(e) for e in error.exceptions)
    return f"{type(error).__name__}: {error}"


def _picklable(exc: BaseException) -> BaseException:
    try:
        pickle.dumps(exc)
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


async def _serve(conn: Connection) -> int:
    """The child's life: the plan, the simulation, the calls, until stopped or orphaned."""
    kind, plan = conn.recv()
    assert kind == "plan", kind
    outbox = _Outbox(conn)
    armm = logging.getLogger("armm")
    armm.setLevel(plan["log_level"])
    armm.addHandler(_Forward(outbox))
    armm.propagate = False
    _renice(int(plan.get("nice") or 0))
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    why_stopped = ["stopped"]
    try:
        try:
            import numpy as np

            from simulators.embedded import EmbeddedSimulation

            truth = plan["tracker_to_global"]
            sim = EmbeddedSimulation(None if truth is None else np.array(truth, dtype=float),
                                     ur_processes=bool(plan.get("ur_processes")),
                                     ur_realtime_priority=int(plan.get("ur_realtime_priority") or 0))
            sim.process = "separate"
            for method, args, kwargs in plan["calls"]:
                getattr(sim, method)(*args, **kwargs)
        except Exception as exc:
            outbox.put(("failed", _describe(exc)))
            return 1
        runner = asyncio.create_task(sim.run(), name="sim:devices")
        ready = asyncio.create_task(sim.wait_ready(), name="sim:ready")
        await asyncio.wait({runner, ready}, return_when=asyncio.FIRST_COMPLETED)
        if not ready.done():
            ready.cancel()
            outbox.put(("failed", _describe(None if runner.cancelled() else runner.exception())))
            return 1
        served = {f"arm:{name}": server.host for name, server in sim.ur_servers.items()}
        if sim.natnet is not None:
            served["tracker"] = sim.natnet.host
        if sim.amplifier is not None:
            served["amplifier"] = f"{sim.amplifier.interface}:{sim.amplifier.channel}"
        for method, args, _ in plan["calls"]:
            if method == "serve_cid":
                served["cid"] = args[0]
        # As in the daemon: what was built lives as long as the process, out of the collector's sight (a
        # full collection holds the GIL ≈ 0.1 s, past a servo's or a drive's reply timeout), and a
        # device thread (the CID's pty, the drive's CAN notifier) gets the GIL within 0.5 ms, not 5.
        gc.collect()
        gc.freeze()
        sys.setswitchinterval(0.0005)
        outbox.put(("ready", {"pid": os.getpid(), "served": served}))

        def on_readable() -> None:
            try:
                while conn.poll():
                    message = conn.recv()
                    if message[0] == "call":
                        _, request_id, method, args = message
                        try:
                            if method not in CALLS:
                                raise AttributeError(f"the simulation answers no {method!r}")
                            outbox.put(("reply", request_id, True, getattr(sim, method)(*args)))
                        except Exception as exc:
                            outbox.put(("reply", request_id, False, _picklable(exc)))
                    elif message[0] == "stop":
                        stop.set()
            except (EOFError, OSError):
                why_stopped[0] = "orphaned"
                loop.remove_reader(conn.fileno())
                stop.set()

        loop.add_reader(conn.fileno(), on_readable)
        loop.add_signal_handler(signal.SIGTERM, stop.set)

        async def beat() -> None:
            while True:
                outbox.put(("beat",))
                await asyncio.sleep(HEARTBEAT_S)

        heartbeat = asyncio.create_task(beat(), name="sim:heartbeat")
        stopping = asyncio.create_task(stop.wait(), name="sim:stop")
        await asyncio.wait({runner, stopping}, return_when=asyncio.FIRST_COMPLETED)
        heartbeat.cancel()
        stopping.cancel()
        if runner.done():
            outbox.put(("crashed", _describe(None if runner.cancelled() else runner.exception())))
            return 1
        runner.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await runner
        await asyncio.gather(heartbeat, stopping, return_exceptions=True)
        return PARENT_GONE_EXIT if why_stopped[0] == "orphaned" else 0
    finally:
        armm.handlers.clear()
        outbox.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m simulators.remote --fd N``: the child, on the socket the daemon passed it."""
    parser = argparse.ArgumentParser(prog="python -m simulators.remote")
    parser.add_argument("--fd", type=int, required=True, help="the daemon's end of the pipe, inherited")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon ends the simulation, after its devices
    normal_priority()  # a real-time daemon's policy is not the room's
    conn = Connection(args.fd)
    try:
        import uvloop  # the loop the daemon ran the simulators on (uvicorn's choice)

        run = uvloop.run
    except ImportError:
        run = asyncio.run
    try:
        return run(_serve(conn))
    except (EOFError, OSError):  # the daemon went before sending the plan
        return PARENT_GONE_EXIT


if __name__ == "__main__":
    sys.exit(main())
