"""The fault matrix: each fault, injected at the simulated device while an arm moves, ends in the
safe state (the arm still, the coil's target 0 A, where the fault calls for it), is an event, and
is a row of the audit log.
(The behaviour of each fault is tested with its driver; here, that none of them goes unrecorded.)"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from tests.conftest import config_with, lifespan_daemon, until

DOWN = [3.14159265, 0.0, 0.0]


def controller_of(system, name: str):
    return system.sim.world.arms[name].controller


def tracker_silent(system) -> None:
    system.sim.natnet.paused = True


def rtde_link_cut(system) -> None:
    for session in list(system.sim.ur_servers["ur5"].sessions):
        session.writer.transport.abort()  # the cable is pulled: the controller's watchdog stops the arm


def protective_stop(system) -> None:
    controller_of(system, "ur5").trigger_protective_stop("fault matrix")


def amplifier_fault(system) -> None:
    system.sim.amplifier.inject("over_current")


def cid_overload(system) -> None:
    system.sim.cid.inject_overload()


def crashed_task(system) -> None:
    def broken(*args: object) -> None:
        raise RuntimeError("injected planner failure")

    system.local_arms["ur5"]._track = broken


FAULTS = [  # (inject, the event's kind, words of its message)
    (tracker_silent, "link", "tracker silent"),
    (rtde_link_cut, None, "ur5: moving → standby (link lost)"),
    (protective_stop, None, "protective"),
    (amplifier_fault, "fault", "0x2310"),
    (cid_overload, "fault", "CID"),
    (crashed_task, "fault", "injected planner failure"),
]


@pytest.mark.parametrize(("inject", "kind", "words"), FAULTS, ids=[f[0].__name__ for f in FAULTS])
async def test_each_fault_ends_safe_with_an_event_and_an_audit_row(inject, kind, words) -> None:
    in_process = inject is crashed_task  # the injected planner failure needs the Arm on this loop
    config = config_with(simulation={"process": "in_daemon"},
                         control={"arm_process": "in_process" if in_process else "separate"})
    async with lifespan_daemon(config) as (client, daemon):
        system = daemon.system
        await until(lambda: all(a.sample is not None for a in system.arms.values()), 20.0)
        system.amplifier.set_current(1.0)
        moved = await client.post("/api/v1/arms/ur5/target", json={"position_mm": [320.0, -260.0, 330.0],
                                                                    "rotvec_rad": DOWN})
        assert moved.status_code == 202
        ur5 = controller_of(system, "ur5")
        await until(lambda: np.abs(ur5.qd).max() > 0.05, 5.0)
        seen = system.events.last_seq
        inject(system)

        def the_event():
            events, _ = system.events.since(seen)
            return next((e for e in events if words in e.message and (kind is None or e.kind == kind)), None)

        event = await until(the_event, 5.0, why=lambda: [e.message for e in system.events.since(seen)[0]])
        if inject in (amplifier_fault, crashed_task):
            await until(lambda: system.amplifier.status().target_current_a == 0.0, 2.0)
        if inject in (rtde_link_cut, protective_stop, crashed_task):
            await until(lambda: np.abs(ur5.qd).max() < 1e-9, 3.0, why=lambda: ur5.qd)  # still
        # (a silent tracker stops an arm only where a lost dynamic obstacle is near it: docs/algorithms.md: optical
        # tracking,
        # tested with the avoidance; here there is none, and the arm goes on to its target)

        def the_row():
            rows = daemon.access.audit.query(0, 1000)
            return next((r for r in rows if r["kind"] == "event" and r["detail"] == event.message), None)

        row = await until(lambda: asyncio.to_thread(the_row), 5.0)
        assert row["actor"] == event.source and row["route"] == event.kind
