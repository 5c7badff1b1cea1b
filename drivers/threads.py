"""Driver threads that must keep the normal scheduling policy, whatever their process runs at.

A daemon that makes its threads real-time (SCHED_FIFO) leaves these alone: a thread that waits by
polling in a loop — dynamixel_sdk's wait for a status packet does — would, real-time, keep
everything at normal priority on its core from running, the device's own simulator included.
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
