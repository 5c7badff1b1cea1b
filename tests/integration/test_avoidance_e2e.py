"""Obstacle avoidance through the API on the simulated hardware: objects registered from sim
bodies (Algorithm 1), a static box between TCP and target, a breathing box, the hand, a lost body."""

from __future__ import annotations

import asyncio
import re

import numpy as np
import pytest

from armm_server.arm import ArmState
from armm_server.config import ArmmConfig
from tests.conftest import config_with, lifespan_client
from tests.integration.test_api import DOWN, wait_for

R1_MM = 30.0


class Clearance:
    """The smallest distance any pair of arm ``name`` reached, every control cycle, as its loop
    records it (``min_clearance_mm`` of its telemetry, from the diagnostics reset on)."""

    def __init__(self, system, name: str) -> None:
        self.system, self.name = system, name

    async def reset(self) -> None:
        await self.system.arms[self.name].reset_diagnostics()

    def __getitem__(self, key: str) -> float:
        assert key == "min"
        value = self.system.arms[self.name].telemetry()["min_clearance_mm"]
        return float("inf") if value is None else value

    def __repr__(self) -> str:
        return f"Clearance(min={self['min']} mm)"


async def track_clearance(system, name: str) -> Clearance:
    clearance = Clearance(system, name)
    await clearance.reset()
    return clearance


async def add_body(client, name: str, position_mm, motion=None) -> None:
    body = {"name": name, "position_mm": position_mm}
    if motion is not None:
        body["motion"] = motion
    assert (await client.post("/api/v1/sim/bodies", json=body)).status_code == 201

    async def seen():
        world = (await client.get("/api/v1/world")).json()
        return any(b["name"] == name and b["valid"] for b in world["bodies"])

    await wait_for(seen)


async def test_objects_api(config: ArmmConfig) -> None:
    async with lifespan_client(config) as (client, _system):
        await add_body(client, "OBS", [118, 337, 550])
        response = await client.post("/api/v1/objects", json={"label": "OBS", "body": "OBS",
                                                                "dims_mm": [160, 60, 300], "kind": "static"})
        assert response.status_code == 201, response.text
        created = response.json()
        vertices = np.array(created["obb_vertices_mm"])
        assert vertices.shape == (8, 3)
        np.testing.assert_allclose(vertices.min(axis=0), [-42, 277, 250], atol=1.5)  # tracker noise ~0.1 mm
        np.testing.assert_allclose(vertices.max(axis=0), [118, 337, 550], atol=1.5)
        assert created["sphere"]["radius_mm"] == pytest.approx(np.linalg.norm([80, 30, 150]) + 20, abs=0.1)
        again = await client.post("/api/v1/objects", json={"label": "OBS", "body": "OBS", "dims_mm": [1, 1, 1],
                                                            "kind": "static"})
        assert again.status_code == 409
        unknown = await client.post("/api/v1/objects", json={"label": "X", "body": "NOPE", "dims_mm": [1, 1, 1],
                                                              "kind": "static"})
        assert unknown.status_code == 404 and "NOPE" in unknown.json()["detail"]
        for dims in ([0, 1, 1], [1, 1, 5000]):
            bad = await client.post("/api/v1/objects", json={"label": "X", "body": "OBS", "dims_mm": dims,
                                                              "kind": "static"})
            assert bad.status_code == 422 and "dims_mm" in bad.json()["detail"]
        bad = await client.post("/api/v1/objects", content=b'{"label": "X", "body": "OBS", "dims_mm": [1, NaN, 1], '
                                b'"kind": "static"}', headers={"content-type": "application/json"})
        assert bad.status_code == 422
        bad = await client.post("/api/v1/objects", json={"label": "X", "body": "OBS", "dims_mm": [1, 1, 1],
                                                          "kind": "wobbly"})
        assert bad.status_code == 422 and "kind" in bad.json()["detail"]
        assert [o["label"] for o in (await client.get("/api/v1/objects")).json()] == ["OBS"]
        assert (await client.get("/api/v1/objects/OBS")).json()["kind"] == "static"
        assert (await client.get("/api/v1/objects/NOPE")).status_code == 404
        assert [o["label"] for o in (await client.get("/api/v1/world")).json()["objects"]] == ["OBS"]
        assert (await client.delete("/api/v1/objects/OBS")).status_code == 200
        assert (await client.delete("/api/v1/objects/OBS")).status_code == 404
        safety = (await client.get("/api/v1/safety")).json()
        assert safety["arms"]["ur10"]["separation"]["total_m"] > 0.3


@pytest.mark.parametrize(
    ("kind", "motion"),
    [("static", None), ("dynamic", {"kind": "sine", "axis": [0, 0, 1], "amplitude_mm": 5, "period_s": 4})],
    ids=["static", "breathing"],
)
async def test_arm_goes_around_an_obstacle_and_reaches_its_target(config: ArmmConfig, kind: str, motion) -> None:
    async with lifespan_client(config) as (client, system):
        # the box (built from its corner towards {G}) sits 10 mm to +x of the straight path: the short
        # way round is unambiguous (centred on the path, tracker noise would pick the side)
        await add_body(client, "OBS", [128, 337, 550], motion=motion)
        obstacle = {"label": "OBS", "body": "OBS", "dims_mm": [160, 60, 300], "kind": kind}
        assert (await client.post("/api/v1/objects", json=obstacle)).status_code == 201
        clearance = await track_clearance(system, "ur10")
        target = {"position_mm": [38, 450, 467], "rotvec_rad": DOWN}
        assert (await client.post("/api/v1/arms/ur10/target", json=target)).status_code == 202

        async def reached():
            return (await client.get("/api/v1/arms/ur10")).json()["state"] == "reached"

        await wait_for(reached, timeout=30)
        assert clearance["min"] >= R1_MM - 2.0, clearance
        assert system.arms["ur10"].telemetry()["planner"]["qp_failures"] == 0


async def test_hand_intrusion_triggers_emergency_standby_then_auto_resume() -> None:
    config = config_with(hand={"clear_time_s": 0.3, "stopping_time_s": 0.1})
    async with lifespan_client(config) as (client, system):
        arm = system.arms["ur5"]
        tcp = np.array((await client.get("/api/v1/arms/ur5")).json()["tcp"]["position_mm"])
        start = tcp + np.array([0.0, -900.0, 150.0])
        await add_body(client, "HAND", start.tolist(),
                       motion={"kind": "path", "waypoints_mm": [(tcp + np.array([0.0, -150.0, 150.0])).tolist()],
                               "speed_mm_s": 500})
        assert (await client.post("/api/v1/objects", json={"label": "HAND", "body": "HAND", "dims_mm": [100, 100, 100],
                                                            "kind": "dynamic"})).status_code == 201
        async def emergency():
            return arm.state == ArmState.EMERGENCY_STANDBY

        await wait_for(emergency, timeout=10)
        entered = next(e for e in system.events.recent(500)
                       if e.kind == "transition" and e.data.get("arm") == "ur5"
                       and e.data.get("state") == ArmState.EMERGENCY_STANDBY)
        distance = re.match(r"hand (-?\d+) mm from the arm", entered.data["reason"])
        assert distance is not None and int(distance.group(1)) > 0, \
            "the hand's sphere was breached before emergency standby"
        assert (await client.post("/api/v1/arms/ur5/target", json={"position_mm": [300, -250, 300],
                                                                    "rotvec_rad": DOWN})).status_code == 409
        await asyncio.sleep(0.5)
        assert arm.hand_distance > 0.0  # backed away, never touched
        # the hand leaves the room: after clear_time the arm resumes by itself
        assert (await client.delete("/api/v1/objects/HAND")).status_code == 200

        async def resumed():
            return arm.state == ArmState.IDLE

        await wait_for(resumed, timeout=5)
        assert "hand clear" in arm.reason


async def test_a_lost_dynamic_obstacle_near_a_moving_arm_stops_it(config: ArmmConfig) -> None:
    async with lifespan_client(config) as (client, system):
        await add_body(client, "NEEDLE", [118, 337, 550])
        needle = {"label": "NEEDLE", "body": "NEEDLE", "dims_mm": [160, 60, 300], "kind": "dynamic"}
        assert (await client.post("/api/v1/objects", json=needle)).status_code == 201
        target = {"position_mm": [38, 450, 467], "rotvec_rad": DOWN}
        assert (await client.post("/api/v1/arms/ur10/target", json=target)).status_code == 202

        async def near():
            return system.arms["ur10"].telemetry()["min_distance_mm"] is not None

        await wait_for(near, timeout=10)
        assert (await client.delete("/api/v1/sim/bodies/NEEDLE")).status_code == 200  # the tracker loses it

        async def stopped():
            return system.arms["ur10"].state == ArmState.STANDBY

        await wait_for(stopped, timeout=5)
        assert system.arms["ur10"].reason == "tracking_lost"


async def test_explicit_resume_mode_waits_for_the_clinician() -> None:
    config = config_with(hand={"resume": "explicit", "clear_time_s": 0.1, "stopping_time_s": 0.1})
    async with lifespan_client(config) as (client, system):
        arm = system.arms["ur5"]
        tcp = np.array((await client.get("/api/v1/arms/ur5")).json()["tcp"]["position_mm"])
        await add_body(client, "HAND", (tcp + np.array([0.0, -300.0, 150.0])).tolist())
        assert (await client.post("/api/v1/objects", json={"label": "HAND", "body": "HAND", "dims_mm": [100, 100, 100],
                                                            "kind": "dynamic"})).status_code == 201

        async def emergency():
            return arm.state == ArmState.EMERGENCY_STANDBY

        await wait_for(emergency, timeout=5)
        refused = await client.post("/api/v1/arms/ur5/resume")
        assert refused.status_code == 409 and "hand" in refused.json()["detail"]
        assert (await client.delete("/api/v1/objects/HAND")).status_code == 200
        await asyncio.sleep(0.5)
        assert arm.state == ArmState.EMERGENCY_STANDBY  # no automatic resume in this mode
        resumed = await client.post("/api/v1/arms/ur5/resume")
        assert resumed.status_code == 202 and resumed.json()["state"] == "idle"


async def test_the_ur10_reaches_the_middle_of_the_table_beside_the_ur5(config: ArmmConfig) -> None:
    """Targets within r_c of the other arm, with the straight way clear of it: the planner of the
    previous issues stalled 33–45 mm short of six of seven such targets (the other arm's repulsion
    balanced the attraction); the detour is weighted by the straight way's clearance now."""
    async with lifespan_client(config) as (client, system):
        clearance = await track_clearance(system, "ur10")
        for position_mm in ([-100, -100, 200], [-80, -60, 160]):
            target = {"position_mm": position_mm, "rotvec_rad": DOWN}
            assert (await client.post("/api/v1/arms/ur10/target", json=target)).status_code == 202

            async def settled():
                return (await client.get("/api/v1/arms/ur10")).json()["state"] in ("reached", "stalled")

            await wait_for(settled, timeout=30)
            arm = system.arms["ur10"]
            assert arm.state == ArmState.REACHED, (position_mm, arm.reason)
        assert clearance["min"] >= R1_MM - 2.0, clearance
