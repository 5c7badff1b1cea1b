"""Every endpoint of docs/api.md with httpx against the app with its lifespan running (embedded sim)."""

from __future__ import annotations

import asyncio

import httpx
import pytest

from armm_server.config import ArmmConfig
from tests.conftest import config_with, lifespan_client

DOWN = [3.14159265, 0.0, 0.0]  # tool z pointing down


async def wait_for(predicate, timeout: float = 5.0, interval: float = 0.02):
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        value = await predicate()
        if value:
            return value
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(interval)


@pytest.fixture
async def api(config: ArmmConfig):
    async with lifespan_client(config) as (client, system):
        yield client, system


@pytest.fixture
async def api_in_daemon():
    """The simulators on the daemon's loop: for a test that reads a controller model itself."""
    async with lifespan_client(config_with(simulation={"process": "in_daemon"})) as (client, system):
        yield client, system


async def test_list_and_get_arms(api) -> None:
    client, _ = api
    arms = (await client.get("/api/v1/arms")).json()
    assert [a["name"] for a in arms] == ["ur10", "ur5"]
    for arm in arms:
        assert set(arm) >= {"name", "model", "state", "reason", "q_rad", "qd_rad_s", "tcp", "target",
                            "min_distance_mm"}
        assert arm["state"] == "idle" and len(arm["q_rad"]) == 6 and len(arm["tcp"]["position_mm"]) == 3
    one = (await client.get("/api/v1/arms/ur5")).json()
    assert one["model"] == "ur5" and one["tool"] == "us_probe"
    missing = await client.get("/api/v1/arms/ur3")
    assert missing.status_code == 404 and "ur3" in missing.json()["detail"] and missing.json()["field"] == "name"


async def test_target_is_accepted_and_followed(api) -> None:
    client, _ = api
    response = await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 250, 400], "rotvec_rad": DOWN})
    assert response.status_code == 202, response.text
    body = response.json()
    assert body["state"] == "moving" and body["target"]["position_mm"] == [-300.0, 250.0, 400.0]

    async def reached():
        arm = (await client.get("/api/v1/arms/ur10")).json()
        return arm if arm["state"] == "reached" else None

    arm = await wait_for(reached, timeout=15)
    assert all(abs(a - b) <= 1.0 for a, b in zip(arm["tcp"]["position_mm"], [-300, 250, 400], strict=True))


async def test_quaternion_target_and_speed_limit_accepted(api) -> None:
    client, _ = api
    body = {"position_mm": [300, -250, 300], "quat_wxyz": [0, 1, 0, 0], "max_speed_mm_s": 50}
    response = await client.post("/api/v1/arms/ur5/target", json=body)
    assert response.status_code == 202, response.text
    assert response.json()["target"]["max_speed_mm_s"] == 50.0


@pytest.mark.parametrize(
    ("body", "field", "limit", "words"),
    [
        (b'{"position_mm": [300, -250, NaN], "rotvec_rad": [3.14, 0, 0]}', "position_mm", None, "finite"),
        (b'{"position_mm": [300, -250, Infinity], "rotvec_rad": [3.14, 0, 0]}', "position_mm", None, "finite"),
        (b'{"position_mm": [300, -250], "rotvec_rad": [3.14, 0, 0]}', "position_mm", 3, "exactly 3 numbers, not 2"),
        (b'{"position_mm": [1400, 0, 100], "rotvec_rad": [3.14, 0, 0]}', "position_mm", 1300,
         "workspace radius 1300"),
        (b'{"position_mm": [300, 0, -50], "rotvec_rad": [3.14, 0, 0]}', "position_mm", 0, "floor"),
        (b'{"position_mm": [-1000, 0, 300], "rotvec_rad": [3.14, 0, 0]}', "position_mm", None, "not reachable"),
        (b'{"position_mm": [300, 0, 300]}', None, None, "exactly one of rotvec_rad or quat_wxyz"),
        (b'{"position_mm": [300, 0, 300], "rotvec_rad": [3.14, 0, 0], "quat_wxyz": [1, 0, 0, 0]}', None, None,
         "exactly one"),
        (b'{"position_mm": [300, 0, 300], "quat_wxyz": [2, 0, 0, 0]}', "quat_wxyz", "1 ± 0.001", "unit quaternion"),
        (b'{"position_mm": [300, 0, 300], "rotvec_rad": [3.14, 0, 0], "max_speed_mm_s": 900}', "max_speed_mm_s", 250,
         "limit 250"),
        (b'{"position_mm": [300, 0, 300], "rotvec_rad": [3.14, 0, 0], "max_speed_mm_s": -1}', "max_speed_mm_s", 0,
         "greater than 0"),
        (b'{"position_mm": [300, 0, 300], "rotvec_rad": [3.14, 0, 0], "colour": "red"}', "colour", None,
         "not permitted"),
        (b'not json', "body", None, "JSON"),
    ],
)
async def test_invalid_targets_are_refused_and_change_nothing(api, body: bytes, field: str | None, limit,
                                                              words: str) -> None:
    client, system = api
    before = (await client.get("/api/v1/arms/ur5")).json()
    response = await client.post("/api/v1/arms/ur5/target", content=body, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    refusal = response.json()
    detail = refusal["detail"]
    assert isinstance(detail, str) and words in detail
    assert refusal.get("field") == field and refusal.get("limit") == limit  # the docs/api.md error shape
    assert field is None or field in detail.split(":")[0]  # the sentence names the field first
    after = (await client.get("/api/v1/arms/ur5")).json()
    assert after["state"] == before["state"] == "idle" and after["target"] is None
    assert system.arms["ur5"].target is None


async def test_target_for_an_unknown_arm_is_404(api) -> None:
    client, _ = api
    response = await client.post("/api/v1/arms/ur3/target", json={"position_mm": [0, 0, 300], "rotvec_rad": DOWN})
    assert response.status_code == 404
    assert response.json() == {"detail": "unknown arm 'ur3'; known arms: ur10, ur5", "field": "name"}


async def test_standby_resume_cycle(api_in_daemon) -> None:
    client, system = api_in_daemon
    assert (await client.post("/api/v1/arms/ur5/resume")).status_code == 409  # idle: nothing to resume
    await client.post("/api/v1/arms/ur5/target", json={"position_mm": [250, -250, 350], "rotvec_rad": DOWN})
    response = await client.post("/api/v1/arms/ur5/standby")
    assert response.status_code == 202 and response.json()["state"] == "standby"
    await asyncio.sleep(0.006)  # applied at the controller's next cycle
    assert system.sim.world.arms["ur5"].controller.qd_target.tolist() == [0.0] * 6
    response = await client.post("/api/v1/arms/ur5/resume")
    assert response.status_code == 202 and response.json()["state"] == "moving"
    assert (await client.post("/api/v1/arms/ur3/standby")).status_code == 404
    assert (await client.post("/api/v1/arms/ur3/resume")).status_code == 404


async def test_estop_latches_refuses_and_resets(api) -> None:
    client, system = api
    await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 250, 400], "rotvec_rad": DOWN})
    response = await client.post("/api/v1/estop")
    assert response.status_code == 200 and response.json()["arms"] == {"ur10": "estop", "ur5": "estop"}
    for name in ("ur10", "ur5"):
        target = {"position_mm": [0, 0, 500], "rotvec_rad": DOWN}
        refused = await client.post(f"/api/v1/arms/{name}/target", json=target)
        assert refused.status_code == 409 and "estop" in refused.json()["detail"]
        assert refused.json()["state"] == "estop"
        assert (await client.post(f"/api/v1/arms/{name}/standby")).status_code == 409
        assert (await client.post(f"/api/v1/arms/{name}/resume")).status_code == 409
    assert system.amplifier.status().target_current_a == 0.0
    response = await client.post("/api/v1/estop/reset")
    assert response.status_code == 200 and response.json()["arms"] == {"ur10": "standby", "ur5": "standby"}
    assert (await client.post("/api/v1/estop/reset")).status_code == 409
    response = await client.post("/api/v1/arms/ur10/resume")
    assert response.status_code == 202 and response.json()["state"] == "moving"


async def test_world_reports_the_tool_bodies(api) -> None:
    client, _ = api

    async def bodies():
        world = (await client.get("/api/v1/world")).json()
        names = {b["name"] for b in world["bodies"]}
        return world if {"UR10", "UR5"} <= names else None

    world = await wait_for(bodies)
    assert world["objects"] == [] and world["stamp_ns"] > 0
    body = next(b for b in world["bodies"] if b["name"] == "UR5")
    assert body["valid"] and not body["lost"] and len(body["velocity_mm_s"]) == 3 and body["in_use"] == []
    # the suites' tracker is the noise model, without cameras, and no rig file is configured
    assert (await client.get("/api/v1/world/cameras")).json() == []


async def test_sim_bodies_lifecycle(api) -> None:
    client, _ = api
    body = {"name": "OBS", "position_mm": [0, 300, 200],
            "motion": {"kind": "sine", "axis": [0, 0, 1], "amplitude_mm": 5, "period_s": 4}}
    created = await client.post("/api/v1/sim/bodies", json=body)
    assert created.status_code == 201, created.text
    assert created.json()["motion"]["amplitude_mm"] == pytest.approx(5.0)
    assert (await client.post("/api/v1/sim/bodies", json=body)).status_code == 409
    reserved = await client.post("/api/v1/sim/bodies", json={"name": "UR10", "position_mm": [0, 0, 0]})
    assert reserved.status_code == 409
    bad = await client.post("/api/v1/sim/bodies", json={"name": "X", "position_mm": [0, 0, 0],
                                                        "motion": {"kind": "sine", "axis": [0, 0, 0]}})
    assert bad.status_code == 422 and "axis" in bad.json()["detail"] and bad.json()["field"] == "motion"
    bad = await client.post("/api/v1/sim/bodies", content=b'{"name": "X", "position_mm": [0, 0, Infinity]}',
                            headers={"content-type": "application/json"})
    assert bad.status_code == 422

    async def seen():
        world = (await client.get("/api/v1/world")).json()
        return next((b for b in world["bodies"] if b["name"] == "OBS"), None)

    obs = await wait_for(seen)
    assert abs(obs["position_mm"][1] - 300) < 2
    assert [b["name"] for b in (await client.get("/api/v1/sim/bodies")).json()] == ["OBS"]
    assert (await client.delete("/api/v1/sim/bodies/OBS")).status_code == 200
    assert (await client.delete("/api/v1/sim/bodies/OBS")).status_code == 404


async def test_health_ready_docs_schema_events_catheter_dashboard(api) -> None:
    client, _ = api
    await asyncio.sleep(0.2)
    health = await client.get("/health")
    assert health.status_code == 200 and health.json()["healthy"]
    assert set(health.json()["components"]) >= {"tracking", "arm:ur10", "arm:ur5", "telemetry", "sim"}
    ready = await client.get("/ready")
    assert ready.status_code == 200 and ready.json()["devices"]["arm:ur10"]["state"] == "connected"
    assert (await client.get("/docs")).status_code == 200
    assert "/api/v1/arms/{name}/target" in (await client.get("/openapi.json")).json()["paths"]
    assert "properties" in (await client.get("/api/v1/config/schema")).json()
    events = (await client.get("/api/v1/events")).json()["events"]
    # the daemon's lifecycle opens with its start (a device may report before it: on a loaded host the
    # simulated tracker can fall silent while the daemon starts, and that is an event too)
    lifecycle = [e["message"] for e in events if (e["source"], e["kind"]) == ("system", "lifecycle")]
    assert lifecycle[:1] == ["daemon started"]
    assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)
    assert (await client.get("/api/v1/events", params={"since": -1})).status_code == 422
    catheter = (await client.get("/api/v1/catheter")).json()
    assert set(catheter) >= {"coil_current_a", "field_mt", "predicted_angle_deg", "insertion_length_mm",
                             "commanded_length_mm", "state"}
    page = await client.get("/")
    assert page.status_code == 200 and "ARMM" in page.text


async def test_loop_diagnostics_count_cycles_and_reset(api) -> None:
    client, _ = api

    async def counted():  # however slowly this shared machine lets the simulated controllers stream
        loops = (await client.get("/api/v1/diagnostics/loops")).json()
        return loops if all(loops["arms"][n]["cycles"] > 50 for n in ("ur10", "ur5")) else None

    loops = await wait_for(counted, timeout=10)
    for name in ("ur10", "ur5"):
        arm = loops["arms"][name]
        assert arm["cycles"] > 50 and arm["nominal_period_ms"] == 2.0
        # in milliseconds, about the 2 ms of the controller: never faster than it streams; slower by
        # as much as this shared machine is loaded at the moment (a units slip would be ×1000 off)
        assert arm["period_ms"]["p50"] is not None and 1.0 < arm["period_ms"]["p50"] < 50.0
        assert arm["deadline_misses"] == arm["skipped_samples"] + arm["answered_late"]
        assert arm["late_periods"] >= 0 and arm["robot_missed_periods"] >= 0
    assert loops["simulators"]["arm:ur10"]["ticks"] > 50
    assert (await client.post("/api/v1/diagnostics/loops/reset")).status_code == 200

    async def restarted():  # the arm process's next status carries the count since the reset
        return (await client.get("/api/v1/diagnostics/loops")).json()["arms"]["ur10"]["cycles"] < 50

    await wait_for(restarted, timeout=5, interval=0.005)


async def test_sim_endpoints_are_404_without_the_embedded_simulation() -> None:
    mock = {"kind": "mock"}
    config = config_with(arms={name: {**arm, "driver": mock} for name, arm in
                               config_with().model_dump()["arms"].items()},
                         tracking={"driver": mock}, coil={"driver": mock}, cid={"driver": mock},
                         simulation={"ur_arms": [], "tracker": None, "amplifier": None, "cid": False})
    async with lifespan_client(config) as (client, system):
        assert system.sim is None
        response = await client.get("/api/v1/sim/bodies")
        assert response.status_code == 404
        assert response.json() == {"detail": "the daemon is not running its embedded simulators"}
        assert isinstance(client, httpx.AsyncClient)


def test_every_route_and_dependency_runs_on_the_event_loop() -> None:
    """Plain ``def`` routes run in a worker thread and would race the control tasks."""
    import inspect

    from fastapi.routing import APIRoute, APIWebSocketRoute

    from armm_server.api import arms, objects, sim, system, world, ws

    routes = [r for m in (arms, objects, sim, system, world, ws) for r in m.router.routes
              if isinstance(r, APIRoute | APIWebSocketRoute)]
    assert len(routes) > 15
    for route in routes:
        assert inspect.iscoroutinefunction(route.endpoint), route.path
        for dependency in route.dependant.dependencies:
            assert inspect.iscoroutinefunction(dependency.call), (route.path, dependency.call)


async def test_arms_on_the_thread_clock_reach_their_target() -> None:
    arms = config_with().model_dump()["arms"]
    for arm in arms.values():
        arm["driver"] = {"kind": "sim", "clock": "thread"}  # the in-process simulated driver
    async with lifespan_client(config_with(arms=arms, simulation={"ur_arms": []})) as (client, system):
        target = {"position_mm": [320, -260, 330], "rotvec_rad": DOWN}
        assert (await client.post("/api/v1/arms/ur5/target", json=target)).status_code == 202

        async def reached():
            return (await client.get("/api/v1/arms/ur5")).json()["state"] == "reached"

        await wait_for(reached, timeout=15)
        assert system.sim.loop_stats()["arm:ur5"]["ticks"] > 100  # type: ignore[attr-defined]
