"""The planning worker (armm_server/worker.py): its answers are the inline answers, bit for bit (the
plan, the fit, the IK solution, the coil roll); a worker process that is killed or hangs is replaced
and its call fails with an event, the next call succeeds; closing it leaves no process behind."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import multiprocessing
import os
import signal
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from armm_server.arm import pose_transform
from armm_server.config import ArmmConfig
from armm_server.events import EventLog
from armm_server.services.catheter import ROLLS_RAD, CatheterService
from armm_server.worker import (
    KinematicsSpec,
    Worker,
    WorkerCrashed,
    WorkerError,
    WorkerTimeout,
    WorkerUnavailable,
    choose_roll,
    field_map_spec,
    kinematics_spec,
)
from drivers.latest import Latest
from drivers.mock import MockAmplifier, MockInsertionDevice
from planner.ik import inverse_kinematics
from planner.kinematics import ArmKinematics
from planner.magnetics import DeflectionModel, plan_current
from planner.registration import DegenerateError, fit_registration
from planner.se3 import rotvec_to_matrix


@pytest.fixture
async def worker() -> AsyncIterator[Worker]:
    events = EventLog()
    async with Worker(events, timeout_s=120.0) as started:  # generous: the machine is shared
        yield started


def assert_same(a: object, b: object) -> None:
    """Equal, exactly (arrays bit for bit, NaN where NaN), through dataclasses, tuples and lists."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b)
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, tuple | list):
        assert isinstance(b, tuple | list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b)
    else:
        assert a == b


def planning_catheter(config: ArmmConfig, worker: Worker) -> CatheterService:
    """The catheter service for its plans alone: no arm, inert devices, no job ever started."""

    def no_jobs(*args: object) -> asyncio.Task:
        raise AssertionError("a planning test started a job")

    return CatheterService(config.catheter, config.coil, config.cid, arms={}, amplifier=MockAmplifier(),
                           cid=MockInsertionDevice(), world=Latest(), events=EventLog(), start_job=no_jobs,
                           estop_latched=lambda: False, worker=worker)


def the_model(config: ArmmConfig) -> DeflectionModel:
    c = config.catheter
    return DeflectionModel(c.bending_stiffness_nm2, c.free_length_mm * 1e-3, c.magnet_moment_am2,
                           c.magnet_length_mm * 1e-3)


async def until(condition, what: str) -> None:
    for _ in range(60_000):  # not a timing check: only that it happens at all
        if condition():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"{what} never happened")


# ---- the same answers ---------------------------------------------------------------------------

async def test_a_deflection_plan_in_the_worker_is_the_inline_plan(worker: Worker, config: ArmmConfig) -> None:
    spec = field_map_spec(config.catheter.field_map)
    fit, model, limit = spec.build(), the_model(config), config.coil.current_limit_a
    cases = [(30.0, 0.03), (15.0, 0.03), (-45.0, 0.025), (75.0, 0.02),
             (80.0, 0.19)]  # the last: beyond the current limit, a refusal with where the tip would settle
    for angle_deg, standoff in cases:
        angle = math.radians(angle_deg)
        sign = 1.0 if angle >= 0 else -1.0
        betas = [angle + sign * math.radians(lead) for lead in config.catheter.field_leads_deg]
        inline = plan_current(model, fit, angle, betas, standoff, limit)
        remote = await worker.plan_deflection(spec, model, angle, betas, standoff, limit)
        assert_same(remote, inline)
    assert inline[0] is None  # the refusal case was one


async def test_the_catheter_plans_the_same_in_the_worker_as_on_the_loop(worker: Worker, config: ArmmConfig) -> None:
    with_worker = planning_catheter(config, worker)
    for angle_deg, direction, standoff_mm in [(30.0, None, None), (-20.0, None, 25.0),
                                              (40.0, np.array([0.0, 0.3, 1.0]), None)]:
        here = with_worker.plan_deflection(angle_deg, direction, standoff_mm)  # the search inline
        assert_same(await with_worker.plan_deflection_off_loop(angle_deg, direction, standoff_mm), here)
    with pytest.raises(Exception, match="current limit") as refused:
        await with_worker.plan_deflection_off_loop(80.0, None, 190.0)
    assert refused.value.status == 422  # type: ignore[attr-defined]


async def test_a_registration_fit_in_the_worker_is_the_inline_fit(worker: Worker) -> None:
    rng = np.random.default_rng(7)
    R = rotvec_to_matrix(np.array([0.2, -0.4, 1.1]))
    for n in (4, 20, 200):
        source = rng.uniform(-0.5, 0.5, (n, 3))
        target = source @ R.T + np.array([0.1, -0.3, 0.8]) + rng.normal(0.0, 2e-4, (n, 3))
        assert_same(await worker.fit_registration(source, target, 0.01), fit_registration(source, target, 0.01))
    line = np.outer(np.linspace(0, 1, 6), [1.0, 2.0, 0.5])
    with pytest.raises(DegenerateError):  # what the fit raises in the worker is raised here, as itself
        await worker.fit_registration(line, line, 0.01)


async def test_reachability_in_the_worker_is_the_arms_ik(worker: Worker, config: ArmmConfig) -> None:
    arm = config.arms["ur10"]
    base = pose_transform(arm.base.position_mm, arm.base.rotvec_rad)
    tool = pose_transform(arm.tool.offset_mm, arm.tool.rotvec_rad)
    lower, upper = np.array(arm.joint_lower_limits_rad), np.array(arm.joint_upper_limits_rad)
    kin = ArmKinematics(arm.model, base, tool, lower, upper)  # what Arm builds
    assert kinematics_spec(arm) == KinematicsSpec.of(arm.model, base, tool, lower, upper)
    rng = np.random.default_rng(3)
    q_current = np.array(arm.initial_q_rad)
    found = 0
    for k in range(12):
        if k < 9:  # a pose the arm reaches (from a random configuration), else one beyond its reach
            pose = kin.forward(q_current + rng.uniform(-1.2, 1.2, 6))
        else:
            pose = kin.forward(q_current)
            pose[:3, 3] = kin.base[:3, 3] + np.array([1.5 + 0.2 * k, 0.4, 0.3])
        inline = inverse_kinematics(kin, pose[:3, 3], pose[:3, :3], q_current)
        remote = await worker.reachability(arm.model, base, tool, lower, upper, q_current, pose[:3, 3],
                                           pose[:3, :3])
        assert_same(remote, inline)
        found += inline is not None
    assert 0 < found < 12


async def test_the_coil_roll_search_in_the_worker_is_the_catheters(worker: Worker, config: ArmmConfig) -> None:
    arm_config = config.arms["ur10"]
    spec = kinematics_spec(arm_config)
    kin = spec.build()
    q_current = np.array(arm_config.initial_q_rad)

    kin.update(q_current)  # where the arm is: what the coil's turn is measured from

    def search_here(coil: np.ndarray) -> tuple[float, np.ndarray] | None:
        """The search written out: each roll about the coil's axis, the arm's IK from q_current, the choice."""
        candidates = []
        for roll in ROLLS_RAD:
            R = rotvec_to_matrix(roll * coil[:3, 2]) @ coil[:3, :3]
            q = inverse_kinematics(kin, coil[:3, 3], R, q_current)
            if q is not None:
                candidates.append((roll, R, q))
        best = choose_roll(candidates, kin.forward(q_current)[:3, :3], kin.q_lower, kin.q_upper)
        return None if best is None else best[:2]

    service = planning_catheter(config, worker)
    for angle_deg, standoff_mm in ((20.0, None), (45.0, None), (65.0, 20.0)):
        plan = service.plan_deflection(angle_deg, None, standoff_mm)
        here = search_here(plan.coil)
        remote = await worker.roll_search(spec, q_current, plan.coil, ROLLS_RAD)
        assert here is not None and remote is not None
        assert_same(remote[:2], here)
        np.testing.assert_array_equal(remote[2], inverse_kinematics(kin, plan.coil[:3, 3], here[1], q_current))


# ---- failures -----------------------------------------------------------------------------------

async def test_a_killed_worker_is_restarted_its_call_fails_and_the_next_call_succeeds(worker: Worker) -> None:
    events = worker.events
    assert events is not None
    (first,) = worker.pids
    call = asyncio.create_task(worker.call(time.sleep, 600.0, what="a long call"))
    await until(lambda: worker.calls == 1, "the call's submission")
    os.kill(first, signal.SIGKILL)
    with pytest.raises(WorkerCrashed, match="a long call"):
        await call
    source = np.eye(4, 3) + np.array([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.2], [0.3, 0.0, 0.0]])
    fit = await worker.fit_registration(source, source + 1.0, 0.01)  # waits for the restart, then runs
    assert fit.rms < 1e-12
    (second,) = worker.pids
    assert second != first and worker.crashes == 1 and worker.restarts == 1 and worker.state == "ready"
    messages = [e.message for e in events.recent() if e.source == "worker"]
    assert any("a long call failed" in m for m in messages)
    assert any(f"{first} died" in m for m in messages) and any("restarted" in m for m in messages)
    # killed while idle: noticed and replaced without a call, and the next call succeeds
    os.kill(second, signal.SIGKILL)
    await until(lambda: worker.restarts == 2 and worker.state == "ready", "the idle worker's replacement")
    assert (await worker.fit_registration(source, source, 0.01)).rms < 1e-12
    assert second not in worker.pids and not Path(f"/proc/{second}").exists()  # reaped, not a zombie


async def test_a_call_over_its_time_bound_fails_and_the_busy_worker_is_replaced(worker: Worker) -> None:
    (first,) = worker.pids
    with pytest.raises(WorkerTimeout, match=r"did not finish in 0\.5 s"):
        await worker.call(time.sleep, 600.0, timeout_s=0.5)
    source = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])
    assert (await worker.fit_registration(source, source, 0.01)).rms < 1e-12
    assert worker.pids != [first] and worker.timeouts == 1 and worker.restarts == 1
    assert not Path(f"/proc/{first}").exists()
    assert any("did not finish" in e.message for e in worker.events.recent())  # type: ignore[union-attr]


# ---- lifecycle ----------------------------------------------------------------------------------

def children() -> set[int]:
    """This process's child processes (zombies included), but multiprocessing's resource tracker,
    which is multiprocessing's own and lives as long as this process."""
    me, out = os.getpid(), set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == me:
                pid = int(stat.parent.name)
                if "resource_tracker" not in (stat.parent / "cmdline").read_bytes().decode(errors="replace"):
                    out.add(pid)
        except (OSError, IndexError, ValueError):
            continue
    return out


async def test_closing_leaves_no_worker_process_even_one_busy() -> None:
    before = children()
    worker = Worker(EventLog(), max_workers=2, close_timeout_s=0.2)
    await worker.start()
    pids = worker.pids
    assert len(pids) == 2 and set(pids) <= children()
    busy = asyncio.create_task(worker.call(time.sleep, 600.0))
    await until(lambda: worker.calls == 1, "the call's submission")
    await worker.close()  # the busy process does not end in 0.2 s: it is killed
    with pytest.raises(WorkerError):
        await busy
    assert worker.state == "closed" and worker.pids == []
    assert children() <= before
    assert not any(Path(f"/proc/{pid}").exists() for pid in pids)
    assert not [p for p in multiprocessing.active_children() if p.pid in pids]
    with pytest.raises(WorkerUnavailable):
        await worker.fit_registration(np.eye(3), np.eye(3))
    await worker.close()  # twice: nothing more to do


async def test_a_worker_never_started_refuses_calls_and_fork_is_refused() -> None:
    worker = Worker()
    with pytest.raises(WorkerUnavailable, match="not started"):
        await worker.fit_registration(np.eye(3), np.eye(3))
    await worker.close()
    with pytest.raises(ValueError, match="fork"):
        Worker(start_method="fork")


async def test_a_failed_worker_call_refuses_the_deflection_with_503(config: ArmmConfig) -> None:
    class Crashing:
        def preload(self, spec: object) -> None:
            pass

        async def plan_deflection(self, *args: object, **kwargs: object) -> None:
            raise WorkerCrashed("deflection plan: the planning worker process died during the call")

    service = planning_catheter(config, Crashing())
    with pytest.raises(Exception, match="could not be planned now") as refused:
        await service.plan_deflection_off_loop(30.0)
    assert refused.value.status == 503  # type: ignore[attr-defined]
