"""Catheter steering end to end on the simulated hardware, over the real protocols (UR10 over
RTDE, the coil drive over CANopen, the CID over Dynamixel 2.0): deflect, insert, every limit
refused with nothing changed, an estop mid-deflection."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from tests.conftest import config_with, lifespan_client, lifespan_daemon


async def arms_ready(system, timeout: float = 10.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not all(a.sample is not None for a in system.arms.values()):
        assert asyncio.get_running_loop().time() < deadline
        await asyncio.sleep(0.02)


async def until(client, predicate, timeout: float = 60.0) -> dict:
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        state = (await client.get("/api/v1/catheter")).json()
        if predicate(state):
            return state
        assert asyncio.get_running_loop().time() < deadline, state
        await asyncio.sleep(0.05)


async def test_deflect_to_30_degrees_then_insert_20_mm(config) -> None:
    async with lifespan_daemon(config) as (client, daemon):
        system = daemon.system
        await arms_ready(system)
        response = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 30.0})
        assert response.status_code == 202, response.text
        plan = response.json()
        assert abs(plan["current_a"]) <= 6.0 and 20.0 <= plan["standoff_mm"] <= 200.0
        currents: list[float] = []
        times: list[float] = []

        async def record() -> None:  # the measured current, sampled much faster than it ramps
            while True:
                currents.append(system.amplifier.status().current_a)
                times.append(asyncio.get_running_loop().time())
                await asyncio.sleep(0.002)

        recorder = asyncio.create_task(record())
        state = await until(client, lambda s: s["state"] in ("holding", "fault"))
        recorder.cancel()
        assert state["state"] == "holding", state
        # the arm put the coil where the plan says: its TCP on the coil pose, the tip on its axis
        tcp = system.arms["ur10"].kin.tcp_pose()
        np.testing.assert_allclose(tcp[:3, 3] * 1e3, plan["coil"]["position_mm"], atol=1.5)
        assert np.degrees(np.arccos(np.clip(tcp[:3, 2] @ np.array(plan["coil"]["axis"]), -1, 1))) < 0.6
        # the current ramped (never stepped) to the plan and the tip is predicted at 30°
        assert state["coil_current_a"] == pytest.approx(plan["current_a"], abs=0.05)
        between = [c for c in currents if 0.05 < abs(c) < abs(plan["current_a"]) - 0.05]
        assert len(between) >= 3  # it passed through intermediate values
        # 10 A/s, no jump: each change of the measured value (the drive reports it every ≈ 12 ms,
        # its reports reaching the daemon up to a report late) no larger than the slew over the
        # time since the previous change and one report, however late the sampler woke
        values, stamps = np.array(currents), np.array(times)
        changed = np.flatnonzero(np.diff(values)) + 1
        steps, spans = np.abs(np.diff(values[changed])), np.diff(stamps[changed])
        assert len(steps) >= 3 and np.all(steps <= 10.0 * 1.25 * (spans + 0.015) + 0.02), (steps.max(), spans.min())
        assert state["predicted_angle_deg"] == pytest.approx(30.0, abs=0.5)
        assert state["field_mt"] > 0 and len(state["force_mn"]) == 3
        # the bend drawn: from the segment's base along the catheter, ending past the predicted tip
        # (the magnet's centre, half a magnet from the far end) turned through 30°
        shape = np.array(state["predicted_shape_mm"])
        np.testing.assert_allclose(shape[0], plan["base_mm"], atol=0.01)
        np.testing.assert_allclose(shape[-1], plan["shape_mm"][-1], atol=1.0)  # the current reached: the plan's bend
        assert np.linalg.norm(shape[-2] - plan["tip_mm"]) < 6.0  # the arc's end, ≤ half a magnet + 1 % of L
        along = (shape[1] - shape[0]) / np.linalg.norm(shape[1] - shape[0])
        assert along @ np.array(plan["base_direction"]) > 0.99
        last = (shape[-1] - shape[-2]) / np.linalg.norm(shape[-1] - shape[-2])
        assert np.degrees(np.arccos(np.clip(last @ plan["tip_direction"], -1, 1))) < 1.0
        start = state["insertion_length_mm"]
        response = await client.post("/api/v1/catheter/insert", json={"length_mm": 20.0, "speed_mm_s": 10.0})
        assert response.status_code == 202, response.text
        state = await until(client, lambda s: not s["cid_moving"] and s["insertion_error_pct"] is not None, 20.0)
        assert state["insertion_length_mm"] - start == pytest.approx(20.0, abs=0.1)
        assert state["commanded_length_mm"] == pytest.approx(start + 20.0, abs=1e-6)
        assert state["insertion_error_pct"] < 0.5
        frame = daemon.telemetry.frame()
        assert frame["catheter"]["predicted_angle_deg"] is not None


@pytest.mark.parametrize(("path", "body", "field"), [
    ("deflect", {"angle_deg": 150.0}, "angle_deg"),
    ("deflect", {"angle_deg": 30.0, "standoff_mm": 250.0}, "standoff_mm"),
    ("deflect", {"angle_deg": 30.0, "standoff_mm": 5.0}, "standoff_mm"),
    ("deflect", {"angle_deg": 80.0, "standoff_mm": 190.0}, "current limit"),
    ("deflect", {"angle_deg": float("nan")}, "angle_deg"),
    ("deflect", {"angle_deg": 30.0, "direction": [1.0, 0.0, 0.0]}, "direction"),
    ("insert", {"length_mm": 20.0, "speed_mm_s": 50.0}, "speed_mm_s"),
    ("insert", {"length_mm": -20.0, "speed_mm_s": 5.0}, "length_mm"),
    ("insert", {"length_mm": 20.0, "speed_mm_s": 0.0}, "speed_mm_s"),
])
async def test_every_limit_is_a_422_naming_it_and_changes_nothing(config, path: str, body: dict, field: str) -> None:
    async with lifespan_client(config) as (client, _):
        before = (await client.get("/api/v1/catheter")).json()
        ur10 = (await client.get("/api/v1/arms/ur10")).json()
        response = await client.post(f"/api/v1/catheter/{path}", content=json.dumps(body, allow_nan=True),
                                     headers={"content-type": "application/json"})
        assert response.status_code == 422, response.text
        assert field in json.dumps(response.json())
        await asyncio.sleep(0.1)
        after = (await client.get("/api/v1/catheter")).json()
        assert after["plan"] is None and after["state"] == before["state"]
        assert after["target_current_a"] == 0.0 and after["commanded_length_mm"] == before["commanded_length_mm"]
        assert (await client.get("/api/v1/arms/ur10")).json()["state"] == ur10["state"]


async def test_an_estop_while_the_coil_is_live_ramps_the_current_to_zero() -> None:
    config = config_with()
    async with lifespan_client(config) as (client, system):
        await arms_ready(system)
        assert (await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0})).status_code == 202
        await until(client, lambda s: s["state"] in ("energising", "holding", "fault"))
        await until(client, lambda s: abs(s["coil_current_a"]) > 0.2 or s["state"] == "fault")
        assert (await client.post("/api/v1/estop")).status_code in (200, 202)
        state = await until(client, lambda s: abs(s["coil_current_a"]) < 0.01, 10.0)
        assert state["target_current_a"] == 0.0
        refused = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0})
        assert refused.status_code == 409 and "estop" in refused.json()["detail"]


async def test_the_coil_goes_dead_when_the_arm_leaves_its_pose() -> None:
    async with lifespan_client(config_with()) as (client, system):
        await arms_ready(system)
        assert (await client.post("/api/v1/catheter/deflect", json={"angle_deg": 25.0})).status_code == 202
        await until(client, lambda s: s["state"] in ("holding", "fault"))
        assert abs(system.amplifier.status().current_a) > 0.5
        assert (await client.post("/api/v1/arms/ur10/standby")).status_code == 202
        state = await until(client, lambda s: abs(s["coil_current_a"]) < 0.01, 10.0)
        assert state["state"] == "fault" and "left the coil pose" in state["reason"]
        assert any("deflection failed" in e.message for e in system.events.recent())


async def test_while_the_coil_is_live_the_ur10_takes_no_other_target_nor_a_registration() -> None:
    async with lifespan_client(config_with()) as (client, system):
        await arms_ready(system)
        assert (await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0})).status_code == 202
        await until(client, lambda s: s["state"] in ("holding", "fault"))
        target = await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 200, 400],
                                                                      "rotvec_rad": [3.14159, 0, 0]})
        assert target.status_code == 409 and "holds the coil" in target.json()["detail"]
        auto = await client.post("/api/v1/registration/workspace", json={"auto": True})
        assert auto.status_code == 409
        assert (await client.get("/api/v1/catheter")).json()["state"] == "holding"
        assert (await client.post("/api/v1/arms/ur5/target", json={"position_mm": [320, -260, 330],
                                                                   "rotvec_rad": [3.14159, 0, 0]})).status_code == 202


async def test_the_route_says_where_the_catheter_runs_and_its_base_follows_the_insertion() -> None:
    """PUT /api/v1/catheter/route: the segment's base on a tracked body, advancing with the
    insertion; a route that is no frame is a 422 naming its field, an unknown body a 404, and
    neither changes the route."""
    async with lifespan_client(config_with()) as (client, system):
        await arms_ready(system)
        before = (await client.get("/api/v1/catheter/route")).json()
        assert before["anchor_body"] is None and before["segment_length_mm"] == pytest.approx(60.0)
        good = {"anchor_position_mm": [-300.0, -180.0, 150.0], "base_direction": [0.0, 2.0, 0.0],
                "bending_normal": [1.0, 0.0, 0.0], "follows_insertion": True}
        for change, status, field in [({"base_direction": [0.0, 0.0, 0.0]}, 422, "base_direction"),
                                      ({"bending_normal": [0.0, 1.0, 0.1]}, 422, "bending_normal"),
                                      ({"anchor_position_mm": [0.0, float("nan"), 0.0]}, 422, "anchor_position_mm"),
                                      ({"anchor_body": "NOBODY"}, 404, "anchor_body")]:
            response = await client.put("/api/v1/catheter/route", content=json.dumps({**good, **change},
                                                                                       allow_nan=True),
                                        headers={"content-type": "application/json"})
            assert response.status_code == status, response.text
            assert field in json.dumps(response.json())
            assert (await client.get("/api/v1/catheter/route")).json() == before
        set_to = (await client.put("/api/v1/catheter/route", json=good)).json()
        assert set_to["base_direction"] == [0.0, 1.0, 0.0] and set_to["follows_insertion"] is True
        length = (await client.get("/api/v1/catheter")).json()["insertion_length_mm"]
        preview = (await client.post("/api/v1/catheter/deflect/preview", json={"angle_deg": 20.0})).json()
        assert preview["base_mm"] == pytest.approx([-300.0, -180.0 + length, 150.0], abs=0.01)
        assert (await client.post("/api/v1/catheter/insert", json={"length_mm": 30.0, "speed_mm_s": 10.0})
                ).status_code == 202
        await until(client, lambda s: not s["cid_moving"] and abs(s["insertion_length_mm"] - length - 30.0) < 0.2)
        moved = (await client.post("/api/v1/catheter/deflect/preview", json={"angle_deg": 20.0})).json()
        assert moved["base_mm"][1] - preview["base_mm"][1] == pytest.approx(30.0, abs=0.3)


async def test_release_ramps_the_coil_to_zero_and_frees_the_ur10() -> None:
    async with lifespan_client(config_with()) as (client, system):
        await arms_ready(system)
        assert (await client.post("/api/v1/catheter/release")).json()["released"] is False  # nothing to end
        assert (await client.post("/api/v1/catheter/deflect", json={"angle_deg": 25.0})).status_code == 202
        await until(client, lambda s: s["state"] in ("holding", "fault"))
        refused = await client.put("/api/v1/catheter/route", json={
            "anchor_position_mm": [0.0, 0.0, 0.0], "base_direction": [0.0, 1.0, 0.0], "bending_normal": [1.0, 0, 0]})
        assert refused.status_code == 409  # not while the coil is held in the old route's plan
        released = (await client.post("/api/v1/catheter/release")).json()
        assert released == {"released": True, "state": "idle"}
        state = await until(client, lambda s: abs(s["coil_current_a"]) < 0.01, 10.0)
        assert state["target_current_a"] == 0.0
        ur10 = (await client.get("/api/v1/arms/ur10")).json()
        assert ur10["owner"] is None
        target = {"position_mm": ur10["tcp"]["position_mm"], "rotvec_rad": ur10["tcp"]["rotvec_rad"]}
        assert (await client.post("/api/v1/arms/ur10/target", json=target)).status_code == 202


async def test_an_object_carried_by_an_arm_is_refused_for_no_arm_and_as_static() -> None:
    async with lifespan_client(config_with()) as (client, system):
        await arms_ready(system)
        body = {"label": "CARRIED", "body": "UR5", "kind": "dynamic", "dims_mm": [50, 50, 50]}
        for change, words in [({"carried_by": "ur7"}, "no arm 'ur7'"), ({"carried_by": "ur5", "kind": "static"},
                                                                         "dynamic")]:
            response = await client.post("/api/v1/objects", json={**body, **change})
            assert response.status_code == 422 and response.json()["field"] == "carried_by", response.text
            assert words in response.json()["detail"]
        assert (await client.get("/api/v1/objects")).json() == []
        made = await client.post("/api/v1/objects", json={**body, "carried_by": "ur5"})
        assert made.status_code == 201 and made.json()["carried_by"] == "ur5"
