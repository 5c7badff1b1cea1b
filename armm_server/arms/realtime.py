"""Real-time scheduling of an arm's control process, where the operating system allows it.

The arm loop must answer each robot state within its 2 ms period whatever the daemon, the
telemetry clients or the simulators are doing. On Linux that takes: SCHED_FIFO (the loop runs
before every normal task the moment its state arrives), optionally a CPU of its own, its memory
locked (no page fault in the middle of a step) and the garbage collector out of the loop (the
process freezes what it built at start and collects young objects only between cycles).

Each of those needs a privilege a container or an unprivileged user may lack (CAP_SYS_NICE or an
``rtprio`` limit for SCHED_FIFO, CAP_IPC_LOCK or ``memlock`` for mlockall). A refusal is not an
error: the loop carries on at normal priority, and what was and was not granted is reported
once — in the log, in the arm's events and in ``/ready`` — with how to grant it
(docs/architecture.md, "Real-time scheduling").
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
import threading
from dataclasses import dataclass, field

from drivers.threads import NORMAL_PRIORITY, renice_threads

_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass
class RealtimeStatus:
    """What the arm process asked of the OS and what it got."""

    requested: bool
    policy: str = "SCHED_OTHER"
    priority: int = 0
    cpus: list[int] | None = None
    nice: int = 0  # without SCHED_FIFO: the niceness it runs at
    memory_locked: bool = False
    gc_frozen: bool = False
    refused: list[str] = field(default_factory=list)  # one sentence per refusal, with the fix

    @property
    def granted(self) -> bool:
        return self.requested and not self.refused

    def as_dict(self) -> dict:
        # (read at the status rate: dataclasses.asdict deep-copies each field)
        return {"requested": self.requested, "policy": self.policy, "priority": self.priority,
                "cpus": None if self.cpus is None else list(self.cpus), "nice": self.nice,
                "memory_locked": self.memory_locked, "gc_frozen": self.gc_frozen,
                "refused": list(self.refused), "granted": self.granted}


def apply(enabled: bool, priority: int, cpus: list[int] | None, lock_memory: bool, nice: int = 0) -> RealtimeStatus:
    """Ask for SCHED_FIFO at ``priority``, the CPUs, locked memory; freeze the heap. Without
    SCHED_FIFO (not asked for, or refused), ``nice``: below 0 the loop still goes before the host's
    ordinary work when the cores are busy (a browser starting, a build), which at normal priority can
    keep it waiting past the robot's watchdog. Never raises."""
    status = RealtimeStatus(requested=enabled)
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            status.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as exc:
            status.refused.append(f"CPU affinity {cpus}: {exc}")
    # The collector is kept out of the cycle: everything built so far lives as long as the process.
    # The full collection runs first, at the priority the process was started with: it takes
    # ≈ 0.1–0.15 s on a busy 2-core host, and two arm processes doing it at SCHED_FIFO as the daemon
    # starts held both cores long enough for the simulated tracker to fall silent for 50 ms.
    gc.collect()
    gc.freeze()
    status.gc_frozen = True
    if enabled:
        if lock_memory:  # (faulting every page in is work too: before the policy, for the same reason)
            status.memory_locked = _mlockall(status)
        _fifo(priority, status)
    if status.policy != "SCHED_FIFO" and nice:
        try:
            renice_threads(nice)  # every thread: one left behind holding the GIL would hold the loop
        except OSError as exc:
            status.refused.append(f"niceness {nice}: {exc} (grant CAP_SYS_NICE, or a nice limit in "
                                  "/etc/security/limits.conf)")
        status.nice = os.getpriority(os.PRIO_PROCESS, 0)
    # A thread of the process (the outbox) must not hold the GIL for the default 5 ms.
    sys.setswitchinterval(0.0005)
    return status


def apply_to_daemon(priority: int) -> tuple[RealtimeStatus, list[tuple[int, int, int]]]:
    """SCHED_FIFO at ``priority`` for the daemon's threads, once its device threads and processes
    have started: the event loop's (the calling thread), then every other live one but those that
    asked to stay at normal priority (drivers.threads) — a device thread left at normal priority,
    preempted while it holds the GIL, would keep the real-time loop waiting. The processes it
    starts set their own policy. The daemon's loop carries the tracked world to the arm processes
    and an estop to them; at normal priority it waits behind every other busy process for a core
    (bench/control_loop.py: its lag p99 15 ms at 500 Hz, 3 ms with its threads at SCHED_FIFO, in
    the same conditions). Never raises. Returns the status and, per thread changed, (native id,
    policy, priority) as they were, for :func:`restore`."""
    status = RealtimeStatus(requested=True)
    me = threading.get_native_id()
    before = [(me, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)]
    _fifo(priority, status)
    if status.refused:
        return status, []
    for thread in threading.enumerate():
        tid = thread.native_id
        if tid is None or tid == me or tid in NORMAL_PRIORITY:
            continue
        with contextlib.suppress(OSError):
            was = (tid, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            before.append(was)
    return status, before


def restore(before: list[tuple[int, int, int]]) -> None:
    """The threads' policies as :func:`apply_to_daemon` found them (those still alive)."""
    for tid, policy, priority in before:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(tid, policy, os.sched_param(priority))


def _fifo(priority: int, status: RealtimeStatus) -> None:
    """SCHED_FIFO at ``priority`` for the calling thread, into ``status``: granted, or why not and how to grant it."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        status.policy, status.priority = "SCHED_FIFO", priority
    except (OSError, AttributeError) as exc:
        status.refused.append(
            f"SCHED_FIFO priority {priority}: {exc} (grant CAP_SYS_NICE, e.g. docker run --cap-add SYS_NICE "
            "--ulimit rtprio=99, or an rtprio limit in /etc/security/limits.conf)")


def _mlockall(status: RealtimeStatus) -> bool:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError as exc:
        status.refused.append(f"mlockall: {exc}")
        return False
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        status.refused.append(f"mlockall: {os.strerror(err)} (grant CAP_IPC_LOCK or raise the memlock limit, "
                              "e.g. docker run --cap-add IPC_LOCK --ulimit memlock=-1)")
        return False
    return True

