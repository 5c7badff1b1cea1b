"""A simulated UR controller in a process of its own, as a real one is a box of its own.

In one simulation process, each arm's 500 Hz tick waits for whatever else that process's event
loop and GIL are doing: a camera-rig frame (≈ 4–5 ms of numpy) alone costs two controller
periods, so two arms beside the rig published ≈ 100 of their 500 states a second. Here each
controller ticks in a child (``python -m simulators.ur_process``) on its own loop, serving RTDE,
the secondary interface and the dashboard on its own address exactly as
:class:`simulators.ur.URSimulator` does in process; the simulation's world, which needs the arm's
joints for the tracked tool on it, reads them from a shared-memory block the child writes every
tick (a sequence counter around the record, odd while it is written: a reader never sees a torn
state and retries instead).

Why a subprocess, as for simulators/remote.py: the parent has threads (a CAN notifier, the CID's
pty), so no plain fork; the child imports only the simulators.

Lifetime: the child ends on SIGTERM, on SIGINT, or when its stdin reads EOF (the parent is gone,
even killed): the parent holds the other end of that pipe and nothing else. It says ``ready`` on
stdout once it listens; its log records follow there, one JSON line each, and the parent logs
them again under their own logger (so in the daemon's separate simulation they travel on to the
daemon's log as the in-process simulator's do).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import os
import selectors
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from drivers.base import ArmSpec
from drivers.seqlock import SeqlockBlock
from drivers.threads import normal_priority

# After the block's generation: time_s, q[6], qd[6], protective_stop, ticks, packets_out, packets_in,
# overruns (f64).
_DATA = struct.Struct("<18d")
READY_TIMEOUT_S = 30.0
# A reader here (the simulation's world, at normal priority) may share a core with the writer (this
# controller, at SCHED_FIFO 85): it gives the CPU away after a few tries so the writer can finish.
_YIELD_AFTER = 10
_READ_BUDGET_NS = 2_000_000


class StateBlock:
    """One arm's latest controller state in shared memory (a seqlock block, drivers/seqlock.py),
    written by the controller's process, read by the simulation's. The simulation creates and owns
    it; the controller, a subprocess with a resource tracker of its own, attaches."""

    def __init__(self, name: str | None = None, create: bool = True) -> None:
        self.block = SeqlockBlock(name, _DATA.size, create=create, shares_tracker=False)
        self._last: tuple[float, ...] = (0.0,) * 18
        if create:
            g = self.block.begin_write()
            _DATA.pack_into(self.block.buf, 0, *self._last)
            self.block.end_write(g)

    @property
    def name(self) -> str:
        return self.block.name

    @property
    def torn_reads(self) -> int:
        """Reads that gave up on a record being written and took the last whole one."""
        return self.block.stale_reads

    def write(self, time_s: float, q: list[float], qd: list[float], protective_stop: bool, stats: dict) -> None:
        g = self.block.begin_write()
        _DATA.pack_into(self.block.buf, 0, time_s, *q, *qd, 1.0 if protective_stop else 0.0,
                        float(stats["ticks"]), float(stats["packets_out"]), float(stats["packets_in"]),
                        float(stats["overruns"]))
        self.block.end_write(g)

    def read(self) -> tuple[float, ...]:
        """(time_s, q…, qd…, protective_stop, ticks, packets_out, packets_in, overruns): the
        newest whole record. A writer descheduled mid-write (another process, another core) keeps
        the record torn for as long as it is off the CPU: the reader yields and retries, and after
        a while takes the last whole record it read (one tick old, or the one before)."""
        buf = self.block.buf
        read = self.block.read(lambda: _DATA.unpack_from(buf, 0), _READ_BUDGET_NS, _YIELD_AFTER)
        if read is not None:
            self._last = read[1]
        return self._last

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.block.close()


class RemoteController:
    """The parts of :class:`~simulators.ur_controller.URControllerModel` the simulated world reads
    (the joints, the clock, a protective stop), from the child's state block."""

    def __init__(self, block: StateBlock, q0: np.ndarray, dt: float) -> None:
        self.block = block
        self._q0 = np.array(q0, dtype=float)
        self.dt = dt

    def _record(self) -> tuple[float, ...]:
        return self.block.read()

    @property
    def q(self) -> np.ndarray:
        record = self._record()
        return self._q0.copy() if record[0] == 0.0 else np.array(record[1:7])

    @property
    def qd(self) -> np.ndarray:
        return np.array(self._record()[7:13])

    @property
    def time_s(self) -> float:
        return self._record()[0]

    @property
    def protective_stop(self) -> bool:
        return self._record()[13] != 0.0

    def stats(self) -> dict:
        r = self._record()
        return {"ticks": int(r[14]), "packets_out": int(r[15]), "packets_in": int(r[16]), "overruns": int(r[17])}


class URProcess:
    """The parent's handle on one simulated UR controller process."""

    def __init__(self, spec: ArmSpec, host: str, ports: tuple[int, int, int], realtime_priority: int = 0) -> None:
        self.spec = spec
        self.realtime_priority = realtime_priority  # SCHED_FIFO priority of the child's tick (0: normal)
        self.host = host
        self.ports = ports
        self.block = StateBlock()
        self.controller = RemoteController(self.block, np.array(spec.initial_q), 1.0 / spec.control_rate_hz)
        self.process: subprocess.Popen | None = None

    @property
    def stats(self) -> dict:
        return self.controller.stats()

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    async def start(self) -> None:
        """Start the child and wait until it listens (or say why it did not)."""
        plan = {"spec": {"name": self.spec.name, "model": self.spec.model, "initial_q": list(self.spec.initial_q),
                         "control_rate_hz": self.spec.control_rate_hz, "base": list(self.spec.base),
                         "tool": list(self.spec.tool)},
                "host": self.host, "ports": list(self.ports), "block": self.block.name,
                "realtime_priority": self.realtime_priority,
                "log_level": logging.getLogger("armm.sim").getEffectiveLevel()}
        self.process = subprocess.Popen(
            [sys.executable, "-P", "-m", "simulators.ur_process", json.dumps(plan)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=os.getcwd(), env={**os.environ, "PYTHONPATH": _root()})
        assert self.process.stdout is not None
        loop = asyncio.get_running_loop()
        try:
            line = await asyncio.wait_for(loop.run_in_executor(None, self.process.stdout.readline), READY_TIMEOUT_S)
        except TimeoutError:
            line = b""
        if line.strip() != b"ready":
            code = self.process.poll()
            await self.stop()
            raise RuntimeError(f"the simulated UR controller {self.spec.name} at {self.host} did not start "
                               f"(exit {code}, said {line[:200]!r})")
        threading.Thread(target=_relog, args=(self.process.stdout,), name=f"sim:ur:{self.spec.name}:log",
                         daemon=True).start()

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    async def stop(self, timeout_s: float = 2.0) -> None:
        process = self.process
        if process is not None:
            if process.poll() is None:
                process.terminate()
            deadline = time.monotonic() + timeout_s
            while process.poll() is None and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            if process.poll() is None:
                process.kill()
                process.wait(2.0)
            for pipe in (process.stdin, process.stdout):
                with contextlib.suppress(Exception):
                    pipe.close()  # type: ignore[union-attr]
            self.process = None
        self.block.close()


def _relog(stream) -> None:
    """The child's log records, one JSON line each, into this process's logging (until EOF)."""
    for line in iter(stream.readline, b""):
        try:
            record = json.loads(line)
            logging.getLogger(record["name"]).log(int(record["level"]), "%s", record["message"])
        except (ValueError, KeyError, TypeError):
            logging.getLogger("armm.sim.ur").warning("UR simulator said: %s", line[:200])


class _JSONLines(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        try:
            print(json.dumps({"name": record.name, "level": record.levelno, "message": record.getMessage()}),
                  flush=True)
        except Exception:
            self.handleError(record)


def _root() -> str:
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    existing = os.environ.get("PYTHONPATH")
    return here if not existing else f"{here}{os.pathsep}{existing}"


async def _serve(plan: dict) -> int:
    from planner.kinematics import ArmKinematics
    from simulators.ur import URPorts, URSimulator
    from simulators.ur_controller import URControllerModel

    s = plan["spec"]
    kinematics = ArmKinematics(s["model"], np.array(s["base"]), np.array(s["tool"]))
    # a UR's speedj stays in force until its program stops it: no model watchdog behind RTDE
    controller = URControllerModel(s["model"], np.array(s["initial_q"]), s["control_rate_hz"],
                                   kinematics.q_lower, kinematics.q_upper, watchdog_s=1e9)
    server = URSimulator(controller, plan["host"], URPorts(*plan["ports"]), robot_model=s["model"])
    block = StateBlock(plan["block"], create=False)
    loop = asyncio.get_running_loop()
    done = loop.create_future()

    def end(*_: object) -> None:
        if not done.done():
            done.set_result(None)

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, end)

    def on_stdin() -> None:
        if not os.read(sys.stdin.fileno(), 4096):  # EOF: the parent is gone
            loop.remove_reader(sys.stdin.fileno())
            end()

    loop.add_reader(sys.stdin.fileno(), on_stdin)

    def share() -> None:
        block.write(controller.time_s, controller.q_list(), controller.qd_list(), controller.protective_stop,
                    server.stats)

    await server.start()
    share()
    # the full collection before the real-time policy, not under it: two controllers collecting at
    # SCHED_FIFO 85 while the room starts would hold both cores of a 2-core host from everything else
    gc.collect()
    gc.freeze()
    refusal = _realtime(int(plan.get("realtime_priority") or 0))
    print("ready", flush=True)
    root = logging.getLogger()
    root.addHandler(_JSONLines())
    root.setLevel(int(plan.get("log_level", logging.INFO)))
    if refusal:
        logging.getLogger("armm.sim.ur").warning("simulated UR controller %s ticks at normal priority: %s",
                                                 s["name"], refusal)
    ticking = asyncio.create_task(server.tick_forever(share))
    try:
        await done
    finally:
        ticking.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await ticking
        await server.stop()
        block.close()
    return 0


def _realtime(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for this child, as a real controller's loop is real-time; None when
    granted or not asked, else why not (the simulation carries on at normal priority). The
    simulators may not import the daemon, so this is not armm_server.arms.realtime."""
    if priority <= 0:  # normal priority, whatever the process that started this one runs at
        normal_priority()
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO {priority} refused ({exc})"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="one simulated UR controller (a child of the simulation)")
    parser.add_argument("plan", help="JSON: spec, host, ports, block")
    args = parser.parse_args(argv)
    # The controller's clock is the loop's timer, so the loop waits with select(): epoll's (and
    # libuv's) timeouts are whole milliseconds, which at 2 ms a period make a tick late by up to
    # one, then the catch-up tick follows at once: two states within microseconds, the first of
    # them superseded before the daemon's loop reads it (a miss of the simulator's making).
    # select() waits to the microsecond, and a controller watches three sockets.
    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selectors.SelectSelector())) as runner:
        return runner.run(_serve(json.loads(args.plan)))


if __name__ == "__main__":
    sys.exit(main())
