"""Driver threads that must keep the normal scheduling policy, whatever their process runs at;
and a process's niceness, given to every one of its threads.

A daemon that makes its threads real-time (SCHED_FIFO) leaves these alone: a thread that waits by
polling in a loop — dynamixel_sdk's wait for a status packet does — would, real-time, keep
everything at normal priority on its core from running, the device's own simulator included.

On Linux a niceness belongs to a thread, not to the process: ``setpriority`` on the process reaches
the calling thread only. A thread left at the old niceness (an outbox, a bus notifier) that is
preempted while it holds the GIL keeps the niced loop waiting as long as the busy host makes it
wait: an arm process at −10 whose outbox stayed at 0 took 127 ms over one step with a browser
drawing on the same cores, past the robot's watchdog. :func:`renice_threads` sets them all.
"""

from __future__ import annotations

import contextlib
import os
import threading

#: native ids of the live threads that asked to stay at normal priority
NORMAL_PRIORITY: set[int] = set()


def normal_priority() -> None:
    """The calling thread (a process's first: the process) back to SCHED_OTHER, whatever it
    inherited from the thread or process that started it. Never raises."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def keep_normal_priority() -> None:
    """Called by such a thread, first thing: back to SCHED_OTHER (a thread inherits its creator's
    policy), and on the list that a real-time sweep of the process skips."""
    normal_priority()
    NORMAL_PRIORITY.add(threading.get_native_id())


def release_normal_priority() -> None:
    """Called by such a thread as it ends (its id may be reused)."""
    NORMAL_PRIORITY.discard(threading.get_native_id())


def renice_threads(nice: int) -> None:
    """Every live thread of this process at ``nice`` (those it starts from now on inherit it).
    Raises OSError (no CAP_SYS_NICE) if the calling thread's is refused; another thread that
    ends meanwhile is skipped."""
    os.setpriority(os.PRIO_PROCESS, 0, nice)
    for task in os.listdir("/proc/self/task"):
        with contextlib.suppress(OSError, ValueError):
            os.setpriority(os.PRIO_PROCESS, int(task), nice)
