"""Every kind of refusal the running daemon gives has the one shape of docs/api.md ("Errors"):
``{"detail": str, "field"?, "limit"?, "state"?, "holder"?}``, and changes nothing.

One daemon per test (starting one takes a while on a shared machine), many refusals each.
"""

from __future__ import annotations

import json

import httpx
import numpy as np

from tests.conftest import lifespan_client, lifespan_daemon

DOWN = [3.14159265, 0.0, 0.0]
SHAPE = {"detail", "field", "limit", "state", "holder"}


def refused(response: httpx.Response, status: int, extras: frozenset[str] = frozenset()) -> dict:
    """The body of a refusal, after checking its status and its shape (only ``extras`` besides)."""
    assert response.status_code == status, response.text
    body = response.json()
    assert isinstance(body, dict), body
    assert isinstance(body.get("detail"), str) and body["detail"], body
    assert set(body) <= SHAPE | extras, set(body) - SHAPE
    for key in ("field", "state", "holder"):
        assert key not in body or isinstance(body[key], str), body  # known, or absent: never null
    assert "limit" not in body or isinstance(body["limit"], str | int | float), body
    return body


async def post_json(client: httpx.AsyncClient, path: str, raw: str | bytes) -> httpx.Response:
    return await client.post(path, content=raw, headers={"content-type": "application/json"})


async def test_arm_refusals_404_409_422_have_the_shape_and_change_nothing(config) -> None:
    async with lifespan_client(config) as (client, _):
        before = {a["name"]: (a["state"], a["target"]) for a in (await client.get("/api/v1/arms")).json()}

        unknown = refused(await client.get("/api/v1/arms/ur3"), 404)
        assert unknown["field"] == "name" and "'ur3'" in unknown["detail"] and "ur10, ur5" in unknown["detail"]
        for path in ("target", "standby", "resume"):
            body = {"position_mm": [300, 0, 300], "rotvec_rad": DOWN} if path == "target" else None
            assert refused(await client.post(f"/api/v1/arms/ur3/{path}", json=body), 404)["field"] == "name"

        nan = refused(await post_json(client, "/api/v1/arms/ur5/target",
                                      b'{"position_mm": [300, -250, NaN], "rotvec_rad": [3.14, 0, 0]}'), 422,
                      frozenset({"errors"}))
        assert nan["field"] == "position_mm" and "limit" not in nan
        assert nan["detail"] == "position_mm[2]: Input should be a finite number"
        short = refused(await client.post("/api/v1/arms/ur5/target", json={"position_mm": [300, 0],
                                                                           "rotvec_rad": DOWN}), 422,
                        frozenset({"errors"}))
        assert (short["field"], short["limit"]) == ("position_mm", 3) and "exactly 3" in short["detail"]
        far = refused(await client.post("/api/v1/arms/ur5/target", json={"position_mm": [1400, 0, 100],
                                                                         "rotvec_rad": DOWN}), 422)
        assert (far["field"], far["limit"]) == ("position_mm", 1300.0)
        assert far["detail"].startswith("position_mm: ") and "beyond the workspace radius 1300 mm" in far["detail"]
        fast = refused(await client.post("/api/v1/arms/ur5/target", json={"position_mm": [300, 0, 300],
                                                                          "rotvec_rad": DOWN, "max_speed_mm_s": 900}),
                       422)
        assert (fast["field"], fast["limit"]) == ("max_speed_mm_s", 250.0) and "limit 250 mm/s" in fast["detail"]
        unreachable = refused(await client.post("/api/v1/arms/ur5/target", json={"position_mm": [-1000, 0, 300],
                                                                                 "rotvec_rad": DOWN}), 422)
        assert unreachable["field"] == "position_mm" and "not reachable" in unreachable["detail"]

        idle = refused(await client.post("/api/v1/arms/ur5/resume"), 409)
        assert idle["state"] == "idle" and "resume needs standby" in idle["detail"] and "field" not in idle

        after = {a["name"]: (a["state"], a["target"]) for a in (await client.get("/api/v1/arms")).json()}
        assert after == before == {"ur10": ("idle", None), "ur5": ("idle", None)}


async def test_state_refusals_name_the_state(config) -> None:
    async with lifespan_client(config) as (client, _):
        not_latched = refused(await client.post("/api/v1/estop/reset"), 409)
        assert not_latched == {"detail": "estop is not latched", "state": "released"}
        no_run = refused(await client.delete("/api/v1/registration/workspace/auto"), 409)
        assert no_run == {"detail": "no automatic registration is running", "state": "idle"}

        assert (await client.post("/api/v1/estop")).status_code == 200
        target = refused(await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 250, 400],
                                                                             "rotvec_rad": DOWN}), 409)
        assert target["state"] == "estop" and "target refused" in target["detail"]
        assert refused(await client.post("/api/v1/arms/ur10/standby"), 409)["state"] == "estop"
        resume = refused(await client.post("/api/v1/arms/ur10/resume"), 409)
        assert resume == {"detail": "estop is latched: reset it first", "state": "estop"}
        auto = refused(await client.post("/api/v1/registration/workspace", json={"auto": True}), 409)
        assert auto["state"] == "estop"
        deflect = refused(await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0}), 409)
        assert "estop is latched" in deflect["detail"] and "field" not in deflect  # "state" is no request field
        insert = refused(await client.post("/api/v1/catheter/insert", json={"length_mm": 5, "speed_mm_s": 2}), 409)
        assert "estop is latched" in insert["detail"]
        assert (await client.get("/api/v1/registration/workspace")).json()["auto"]["state"] == "idle"
        assert (await client.get("/api/v1/catheter")).json()["plan"] is None
        assert [a["target"] for a in (await client.get("/api/v1/arms")).json()] == [None, None]


async def test_the_other_resources_refuse_in_the_same_shape(config) -> None:
    async with lifespan_daemon(config) as (client, daemon):
        transform = daemon.registration.T.copy()
        pairs = [{"tracker_mm": [float("nan"), 0, 0], "global_mm": [0, 0, 0]}] * 3
        nan = refused(await post_json(client, "/api/v1/registration/workspace",
                                      json.dumps({"pairs": pairs}, allow_nan=True)), 422, frozenset({"errors"}))
        assert nan["field"] == "pairs.0.tracker_mm" and nan["detail"].startswith("pairs.0.tracker_mm[0]: ")
        assert {e["field"] for e in nan["errors"]} == {"pairs.0.tracker_mm", "pairs.1.tracker_mm",
                                                       "pairs.2.tracker_mm"}
        two = [{"tracker_mm": [0, 0, 0], "global_mm": [0, 0, 0]}] * 2
        few = refused(await client.post("/api/v1/registration/workspace", json={"pairs": two}), 422,
                      frozenset({"errors"}))
        assert (few["field"], few["limit"]) == ("pairs", 3)
        collinear = [{"tracker_mm": [k * 10.0, 0, 0], "global_mm": [k * 10.0, 0, 0]} for k in range(6)]
        fit = refused(await client.post("/api/v1/registration/workspace", json={"pairs": collinear}), 422,
                      frozenset({"figures", "T_O_G_in_force"}))
        assert fit["field"] == "pairs" and fit["detail"].startswith("pairs: degenerate point pairs")
        assert fit["T_O_G_in_force"] == transform.round(9).tolist()
        assert np.array_equal(daemon.registration.T, transform) and daemon.registration.source == "config"

        angle = refused(await client.post("/api/v1/catheter/deflect", json={"angle_deg": 150.0}), 422)
        assert angle["field"] == "angle_deg" and angle["detail"].startswith("angle_deg: 150° exceeds")
        speed = refused(await client.post("/api/v1/catheter/insert", json={"length_mm": 5, "speed_mm_s": 50}), 422)
        assert speed["field"] == "speed_mm_s" and ", 10] mm/s (the CID's slowest and fastest)" in speed["detail"]
        nan_angle = refused(await post_json(client, "/api/v1/catheter/deflect", b'{"angle_deg": NaN}'), 422,
                            frozenset({"errors"}))
        assert nan_angle["field"] == "angle_deg" and "finite" in nan_angle["detail"]
        assert (await client.get("/api/v1/catheter")).json()["plan"] is None

        no_body = refused(await client.post("/api/v1/objects", json={"label": "X", "body": "NOPE",
                                                                     "dims_mm": [1, 1, 1], "kind": "static"}), 404)
        assert "'NOPE'" in no_body["detail"]
        dims = refused(await client.post("/api/v1/objects", json={"label": "X", "body": "UR5", "dims_mm": [1, 1, 0],
                                                                  "kind": "static"}), 422, frozenset({"errors"}))
        assert (dims["field"], dims["limit"]) == ("dims_mm", 1) and dims["detail"].startswith("dims_mm[2]: ")
        assert refused(await client.get("/api/v1/objects/NOPE"), 404) == {"detail": "unknown object 'NOPE'",
                                                                         "field": "label"}
        assert refused(await client.delete("/api/v1/objects/NOPE"), 404)["detail"] == "unknown object 'NOPE'"
        assert (await client.get("/api/v1/objects")).json() == []

        body = {"name": "OBS", "position_mm": [0, 300, 200]}
        assert (await client.post("/api/v1/sim/bodies", json=body)).status_code == 201
        taken = refused(await client.post("/api/v1/sim/bodies", json=body), 409)
        assert taken == {"detail": "body 'OBS' already exists; DELETE it first", "field": "name"}
        gone = refused(await client.delete("/api/v1/sim/bodies/NOPE"), 404)
        assert gone == {"detail": "unknown simulated body 'NOPE'", "field": "name"}
        kind = refused(await client.post("/api/v1/sim/bodies", json={**body, "name": "B", "motion": {"kind": "spin"}}),
                       422, frozenset({"errors"}))
        assert kind["field"] == "motion.kind" and kind["limit"] == "'static', 'sine' or 'path'"

        since = refused(await client.get("/api/v1/events", params={"since": -1}), 422, frozenset({"errors"}))
        assert (since["field"], since["limit"]) == ("since", 0)
        not_json = refused(await post_json(client, "/api/v1/arms/ur5/target", b"not json"), 422, frozenset({"errors"}))
        assert not_json["detail"].startswith("request body: JSON decode error") and not_json["field"] == "body"
        assert refused(await client.get("/api/v1/nothing-here"), 404) == {"detail": "Not Found"}


async def test_an_unhealthy_daemon_answers_503_with_a_detail_naming_the_component(config) -> None:
    async with lifespan_client(config) as (client, system):
        system.health.register("test:probe")
        system.health.fault("test:probe", "it broke")
        response = await client.get("/health")
        assert response.status_code == 503
        body = response.json()
        assert not body["healthy"] and body["components"]["test:probe"]["error"] == "it broke"
        assert "test:probe (fault: it broke)" in body["detail"]
        ready = await client.get("/ready")
        assert ready.status_code == 503 and isinstance(ready.json()["detail"], str)
