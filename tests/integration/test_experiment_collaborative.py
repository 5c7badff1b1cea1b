"""``armm-experiment 2 --quick`` against a served daemon on the simulated hardware, through its
public API only: the needle marks, the probe is placed, the catheter is fed until the tip shows
in the ultrasound image where the simulation has it, a hand sends both arms to emergency standby
and they resume; the report says so. First, while another client holds the lease, it refuses
and moves nothing."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path

import httpx

from armm_server.access.roles import Role
from experiments.cli import main
from tests.conftest import config_with, served_daemon, token_for


def scanner_config():
    return config_with(ultrasound={"enabled": True}, simulation={"ultrasound": {"rate_hz": 15.0}},
                       hand={"clear_time_s": 0.3})


async def test_the_quick_run_completes_and_its_report_holds_every_figure(tmp_path: Path) -> None:
    config = scanner_config()
    async with served_daemon(config) as (address, daemon):  # the suites' engineer holds the lease
        url = f"http://{address}"
        other = token_for(config, Role.operator, name="someone-else")
        refused = tmp_path / "refused"
        args = ["2", "--url", url, "--token", other, "--quick", "--out", str(refused)]
        assert await asyncio.to_thread(main, args) == 2
        assert not refused.exists()
        assert all(str(a.state) == "idle" for a in daemon.system.arms.values())  # nothing moved
        token = token_for(config, Role.engineer)
        async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
            assert (await c.delete("/api/v1/control")).status_code == 200  # the experiment takes the lease itself
        out = Path(os.environ.get("ARMM_EXPERIMENT_OUT", tmp_path)) / "exp2"
        code = await asyncio.to_thread(main, ["2", "--url", url, "--token", token, "--quick", "--out", str(out)])
        report = json.loads((out / "results.json").read_text())
        assert code == 0, report.get("stopped_because")
    assert report["complete"] and report["simulated"]
    summary = report["summary"]
    assert summary["targets"] == 1 and summary["found"] == 1 and summary["reached"] == 1, report["targets"]
    assert summary["detection_error_mm"]["max"] < 1.0
    assert summary["probe_error_mm"]["max"] < 2.0
    for target in report["targets"]:
        assert (out / target["image"]).read_bytes().startswith(b"\x89PNG")
        assert abs(target["insertion_mm"] - target["expected_insertion_mm"]) < 5.0
    episodes = report["episodes"]
    assert {e["arm"] for e in episodes if e["entered"]} == {"ur10", "ur5"}  # both arms stood by
    assert all(e["resumed"] for e in episodes), episodes
    # timed where the hand crossed the separation distance while coming in (it may appear inside an
    # arm's, which grows with the frame-to-command latency on a loaded host: then nothing to time)
    timed = [e["reaction_s"] for e in episodes if e["reaction_s"] is not None]
    assert all(0.0 <= r < 0.5 for r in timed), episodes
    text = (out / "report.md").read_text()
    assert "Beside the paper" in text and "INCOMPLETE" not in text and "target-1.png" in text


async def test_an_estop_mid_run_ends_it_with_the_partial_report_marked_incomplete(tmp_path: Path) -> None:
    config = scanner_config()
    async with served_daemon(config) as (address, daemon):
        url = f"http://{address}"
        token = token_for(config, Role.engineer)
        async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
            assert (await c.delete("/api/v1/control")).status_code == 200
            out = tmp_path / "estopped"
            run = asyncio.create_task(asyncio.to_thread(
                main, ["2", "--url", url, "--token", token, "--quick", "--out", str(out)]))

            async def moving() -> bool:  # the needle on its way to the first mark
                return str(daemon.system.arms["ur10"].state) == "moving"

            for _ in range(300):
                if await moving():
                    break
                await asyncio.sleep(0.05)
            assert (await c.post("/api/v1/estop")).status_code == 200
            code = await asyncio.wait_for(run, 60)
            catheter = (await c.get("/api/v1/catheter")).json()
    assert code == 1
    report = json.loads((out / "results.json").read_text())
    assert not report["complete"] and "estop" in report["stopped_because"]
    assert "INCOMPLETE" in (out / "report.md").read_text()
    assert all(str(a.state) == "estop" for a in daemon.system.arms.values())
    assert abs(catheter["coil_current_a"]) < 0.05
