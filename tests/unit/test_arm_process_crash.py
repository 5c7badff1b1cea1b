"""An arm process whose control loop raises: the arm faults, its robot gets a stop, the daemon is
told why, and the process ends with its crash code, for the daemon to show and restart on request.

The ArmProcess runs here, on this test's event loop, over a real pipe and real shared-memory
blocks, with the mock arm driver (the daemon-side handling of a dead arm process is tested
against real processes in tests/integration/test_arm_process.py)."""

from __future__ import annotations

import asyncio
import gc
import multiprocessing
import signal
import sys

import numpy as np

from armm_server.arm import ArmState
from armm_server.arms.blocks import RoomBlocks
from armm_server.arms.messages import Ready, StatusUpdate, Stopped
from armm_server.arms.process import CRASHED_EXIT, ArmProcess, ArmProcessSpec
from tests.conftest import mock_config


async def test_a_control_loop_that_raises_faults_the_arm_stops_the_robot_and_exits_with_its_code() -> None:
    config = mock_config()
    arm_config = config.arms["ur5"]
    blocks = RoomBlocks(config)
    daemon_end, process_end = multiprocessing.Pipe()
    spec = ArmProcessSpec("ur5", config.model_dump_json(), blocks.for_arm("ur5"))
    process = ArmProcess(spec, process_end)
    arm = process.runtime.arm
    steps = 0
    real_step = arm.on_sample

    def step_then_break(sample) -> None:
        nonlocal steps
        steps += 1
        if steps == 5:
            raise ZeroDivisionError("a bug in the step")
        real_step(sample)

    arm.on_sample = step_then_break  # type: ignore[method-assign]
    switch_interval = sys.getswitchinterval()
    try:
        run = asyncio.create_task(process.run())
        driver = arm.driver
        q = np.array(arm_config.initial_q_rad)
        for k in range(20):
            await asyncio.sleep(0.005)
            driver.push_sample(q, device_time_s=k * arm.dt)  # type: ignore[attr-defined]
            if run.done():
                break
        code = await asyncio.wait_for(run, 5.0)
        assert code == CRASHED_EXIT
        assert steps == 5  # nothing was stepped after the exception: the loop is not trusted again
        assert arm.state == ArmState.FAULT and "control loop crashed: ZeroDivisionError" in arm.reason
        assert driver.commands and driver.commands[-1].stop  # type: ignore[attr-defined]
        messages = []
        while daemon_end.poll(1.0):
            messages.append(daemon_end.recv())
            if isinstance(messages[-1], Stopped):
                break
        assert isinstance(messages[0], Ready) and isinstance(messages[-1], Stopped)
        assert messages[-1].outcome == "crashed"
        faulted = [m.status for m in messages if isinstance(m, StatusUpdate | Stopped) and m.status.state == "fault"]
        assert faulted and "ZeroDivisionError: a bug in the step" in faulted[-1].reason
    finally:  # what the process does to its own interpreter, undone for the rest of the session
        gc.enable()
        gc.unfreeze()
        sys.setswitchinterval(switch_interval)
        asyncio.get_running_loop().remove_signal_handler(signal.SIGTERM)
        daemon_end.close()
        blocks.close()
