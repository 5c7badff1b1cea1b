"""The daemon's real-time sweep of its threads: each live thread made SCHED_FIFO but those that
asked to keep normal priority, and everything put back as it was."""

from __future__ import annotations

import os
import threading

from armm_server.arms.realtime import apply_to_daemon, restore
from drivers.threads import NORMAL_PRIORITY, keep_normal_priority, release_normal_priority


def test_a_real_time_sweep_skips_the_threads_that_keep_normal_priority() -> None:
    ids: dict[str, int] = {}
    ready = threading.Barrier(3)
    done = threading.Event()

    def polling() -> None:  # as the CID's driver thread: it waits by polling a port
        keep_normal_priority()
        ids["polling"] = threading.get_native_id()
        ready.wait()
        done.wait()
        release_normal_priority()

    def plain() -> None:
        ids["plain"] = threading.get_native_id()
        ready.wait()
        done.wait()

    threads = [threading.Thread(target=f, name=f"test:{f.__name__}") for f in (polling, plain)]
    for t in threads:
        t.start()
    ready.wait()
    policy_before = os.sched_getscheduler(0)
    status, before = apply_to_daemon(3)
    try:
        if status.granted:  # root in CI: granted; without CAP_SYS_NICE: refused, and said so
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 3
            assert os.sched_getscheduler(ids["plain"]) == os.SCHED_FIFO
            assert os.sched_getscheduler(ids["polling"]) == os.SCHED_OTHER
        else:
            assert status.refused and "SCHED_FIFO" in status.refused[0] and before == []
    finally:
        restore(before)
        done.set()
        for t in threads:
            t.join(5)
    assert os.sched_getscheduler(0) == policy_before
    assert ids["polling"] not in NORMAL_PRIORITY  # off the list once it ended


def test_the_status_views_carry_every_field_as_dataclasses_would() -> None:
    """The arm process's status views are written out by hand (asdict deep-copies, at the status
    rate): each field of the dataclass, no more, with the same values."""
    import dataclasses

    from armm_server.arms.realtime import RealtimeStatus
    from armm_server.safety import SeparationDistance

    status = RealtimeStatus(requested=True, policy="SCHED_FIFO", priority=80, cpus=[1], nice=-10,
                            memory_locked=True, gc_frozen=True, refused=["no CAP_SYS_NICE"])
    assert status.as_dict() == {**dataclasses.asdict(status), "granted": False}
    assert status.as_dict()["cpus"] is not status.cpus
    separation = SeparationDistance(*(0.1234567 * (k + 1) for k in range(len(dataclasses.fields(SeparationDistance)))))
    assert separation.as_dict() == {k: round(v, 5) for k, v in dataclasses.asdict(separation).items()}
