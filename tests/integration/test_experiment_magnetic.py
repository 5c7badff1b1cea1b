"""``armm-experiment 1 --quick`` against a served daemon on the simulated hardware, through its
public API only: the mockup on the UR5 (carried, registered as the UR5's payload), the catheter
fed along its aorta, the UR10 taking the coil to two branches' poses while the mockup breathes,
the tip bent there as the simulation has it; the report, its Table 2 and its plots; and the room
as it was afterwards."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path

import httpx

from armm_server.access.roles import Role
from experiments.cli import main
from tests.conftest import config_with, served_daemon, token_for


async def test_the_quick_run_bends_the_tip_into_each_branch_and_reports_it(tmp_path: Path) -> None:
    config = config_with()
    async with served_daemon(config) as (address, _daemon):
        url = f"http://{address}"
        token = token_for(config, Role.engineer)
        async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
            refused = await c.post("/api/v1/sim/bodies", json={"name": "HELD", "position_mm": [0, 0, 50],
                                                               "carried_by": "ur7"})
            assert refused.status_code == 422 and refused.json()["field"] == "carried_by"
            route_before = (await c.get("/api/v1/catheter/route")).json()
            assert (await c.delete("/api/v1/control")).status_code == 200  # the experiment takes the lease itself
        out = Path(os.environ.get("ARMM_EXPERIMENT_OUT", tmp_path)) / "exp1"
        code = await asyncio.to_thread(main, ["1", "--url", url, "--token", token, "--quick", "--out", str(out)])
        report = json.loads((out / "results.json").read_text())
        assert code == 0, report.get("stopped_because")
        async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
            assert (await c.get("/api/v1/catheter/route")).json() == route_before
            assert (await c.get("/api/v1/objects")).json() == []
            assert "MOCKUP" not in {b["name"] for b in (await c.get("/api/v1/sim/bodies")).json()}
            assert abs((await c.get("/api/v1/catheter")).json()["target_current_a"]) == 0.0
    assert report["complete"] and report["simulated"]
    branches = report["branches"]
    assert [b["branch"] for b in branches] == [1, 4] and all(b["refused"] is None for b in branches)
    for b in branches:
        assert b["coil_error_mm"] < 1.0 and b["coil_angle_error_deg"] < 1.0, b
        assert abs(b["predicted_deg"] - b["angle_deg"]) < 1.0, b
        # the mockup breathes 5 mm towards and away from a coil 30 mm off: the true angle swings
        # about the commanded one over the hold; its mean stays near it
        low, high = b["achieved_span_deg"]
        assert low < b["angle_deg"] + 1.0 and high > b["angle_deg"] - 1.0, b
        assert abs(b["angle_error_deg"]) < 8.0, b
        assert 0.5 <= abs(b["current_a"]) <= 6.0 and b["field_at_tip_mt"] > 5.0, b
        assert b["insertion_error_pct"] < 1.0 and abs(b["insertion_mm"] - b["insertion_commanded_mm"]) < 0.5, b
        assert b["min_clearance_mm"] is not None and b["min_clearance_mm"] > 30.0, b
    table = report["summary"]["trajectories"]["2"]
    assert table["tracking_mm"]["n"] > 100 and table["planner_mm"]["n"] > 50
    assert table["tracking_mm"]["mean"] < 5.0 and table["joint_velocity_rad_s"]["rms"] < 0.5, table
    for name in report["plots"]:
        assert (out / name).read_bytes().startswith(b"\x89PNG")
    assert {"figure8-trajectories.png", "figure8-joint2.png", "tip-angles.png"} <= set(report["plots"])
    text = (out / "report.md").read_text()
    assert "beside the paper's Table 2" in text and "INCOMPLETE" not in text
    assert (out / "telemetry.jsonl.gz").stat().st_size > 1000


async def test_an_estop_while_the_coil_is_live_ends_it_incomplete_with_the_coil_at_zero(tmp_path: Path) -> None:
    """The estop mid-run: the coil ramps to 0 A, the arms stop, the report is written marked
    incomplete, and the room is put back as it was (the route, the obstacle, the simulated mockup)."""
    config = config_with()
    async with served_daemon(config) as (address, daemon):
        url = f"http://{address}"
        token = token_for(config, Role.engineer)
        async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
            route_before = (await c.get("/api/v1/catheter/route")).json()
            assert (await c.delete("/api/v1/control")).status_code == 200
            out = tmp_path / "estopped"
            run = asyncio.create_task(asyncio.to_thread(
                main, ["1", "--url", url, "--token", token, "--quick", "--out", str(out)]))
            for _ in range(1200):  # the first branch's current ramped and held
                if (await c.get("/api/v1/catheter")).json()["state"] == "holding" or run.done():
                    break
                await asyncio.sleep(0.05)
            assert abs(daemon.system.amplifier.status().current_a) > 0.5
            assert (await c.post("/api/v1/estop")).status_code == 200
            code = await asyncio.wait_for(run, 60)
            catheter = (await c.get("/api/v1/catheter")).json()
            assert (await c.get("/api/v1/catheter/route")).json() == route_before
            assert (await c.get("/api/v1/objects")).json() == []
            assert "MOCKUP" not in {b["name"] for b in (await c.get("/api/v1/sim/bodies")).json()}
    assert code == 1
    report = json.loads((out / "results.json").read_text())
    assert not report["complete"] and "estop" in report["stopped_because"], report["stopped_because"]
    assert "INCOMPLETE" in (out / "report.md").read_text()
    assert all(str(a.state) == "estop" for a in daemon.system.arms.values())
    assert abs(catheter["coil_current_a"]) < 0.05 and catheter["target_current_a"] == 0.0
