"""Inputs an outside test of the landed daemon found answered with a 500, accepted as something
else, or echoed back whole: each now a 4xx naming the field and the limit, changing nothing."""

from __future__ import annotations

import pytest

from tests.conftest import config_with, lifespan_client, until


@pytest.fixture
def config():
    return config_with(simulation={"process": "in_daemon"})


async def test_hostile_numbers_names_and_types_are_refused_and_change_nothing(config) -> None:
    async with lifespan_client(config) as (client, system):
        await until(lambda: all(a.sample is not None for a in system.arms.values()), 20.0)
        # a subnormal insert speed underflowed to 0 m/s in the driver: a 500; now below the servo's floor
        insert = await client.post("/api/v1/catheter/insert", json={"length_mm": 10, "speed_mm_s": 5e-324})
        assert insert.status_code == 422 and insert.json()["field"] == "speed_mm_s"
        assert "slowest" in insert.json()["detail"]
        floor = system.cid.min_speed_m_s * 1e3
        slow = await client.post("/api/v1/catheter/insert", json={"length_mm": 10, "speed_mm_s": 0.5 * floor})
        assert slow.status_code == 422  # never silently raised to the floor
        assert not system.cid.status().moving and system.cid.status().target_length_m == 0.0
        # subnormal (or sub-millimetre) dimensions of an object
        body = {"label": "B", "body": "OBS", "kind": "static", "dims_mm": [5e-324, 10, 10]}
        box = await client.post("/api/v1/objects", json=body)
        assert box.status_code == 422 and box.json()["field"] == "dims_mm" and box.json()["limit"] == 1.0
        assert (await client.get("/api/v1/objects")).json() == []
        # booleans and numeric strings are not numbers: [true, …] was the point x = 1 mm
        for x in (True, "300"):
            target = {"position_mm": [x, 300, 300], "rotvec_rad": [3.14159265, 0, 0]}
            refused = await client.post("/api/v1/arms/ur5/target", json=target)
            assert refused.status_code == 422 and refused.json()["field"] == "position_mm", refused.text
        assert system.arms["ur5"].as_dict()["target"] is None
        registration = await client.post("/api/v1/registration/workspace", json={"auto": "yes"})
        assert registration.status_code == 422 and registration.json()["field"] == "auto"
        # collinear markers were accepted (201), then the simulated tracker's next frame raised and
        # took the simulation down, both arms with it
        line = {"name": "LINE", "position_mm": [0, 400, 300], "markers_mm": [[0, 0, 0], [20, 0, 0], [40, 0, 0]]}
        markers = await client.post("/api/v1/sim/bodies", json=line)
        assert markers.status_code == 422 and markers.json()["field"] == "markers_mm", markers.text
        assert markers.json()["limit"] == 5.0 and "collinear" in markers.json()["detail"]
        assert (await client.get("/api/v1/sim/bodies")).json() == []
        assert (await client.get("/health")).status_code == 200
        # an unknown arm's name is echoed, not a payload
        unknown = await client.post("/api/v1/arms/" + "x" * 5000 + "/standby")
        assert unknown.status_code == 404 and len(unknown.json()["detail"]) < 200


async def test_a_wrong_method_on_an_api_path_is_a_405_naming_the_methods_it_takes(config) -> None:
    """The static files mounted at / answered every method on every path with a plain-text 405."""
    async with lifespan_client(config) as (client, _system):
        for method, path, allowed in (("DELETE", "/api/v1/arms", "GET"), ("OPTIONS", "/api/v1/estop", "POST"),
                                      ("PUT", "/api/v1/arms/ur5/target", "POST")):
            response = await client.request(method, path)
            assert response.status_code == 405, (method, path, response.text)
            assert response.headers["allow"] == allowed and allowed in response.json()["detail"]
        unknown = await client.get("/api/v1/nothing-here")
        assert unknown.status_code == 404 and unknown.json() == {"detail": "Not Found"}
        assert (await client.get("/api/v1/arms")).status_code == 200  # the routes themselves, as before
        assert (await client.get("/")).status_code == 200  # and the dashboard


async def test_a_body_that_breaks_the_tracker_frames_is_removed_and_nothing_else_fails(config) -> None:
    """A body the tracker could not compute a frame for raised in its tick, and the simulation's task
    group died with both arms; now the frames are skipped, the body that broke them goes."""
    async with lifespan_client(config) as (client, system):
        await until(lambda: all(a.sample is not None for a in system.arms.values()), 20.0)
        added = await client.post("/api/v1/sim/bodies", json={"name": "BAD", "position_mm": [0, 400, 300]})
        assert added.status_code == 201
        world = system.sim.world

        def broken(t: float):
            raise FloatingPointError("a pose no frame can hold")

        world.bodies["BAD"].position_at = broken
        await until(lambda: "BAD" not in world.bodies, 5.0)
        assert system.sim.natnet.stats["failed_frames"] >= 3
        frames = system.sim.natnet.frame_number
        await until(lambda: system.sim.natnet.frame_number > frames + 10, 2.0)  # streaming again
        assert (await client.get("/health")).status_code == 200


async def test_path_traversal_unicode_and_very_long_names_are_refused_and_change_nothing(config) -> None:
    async with lifespan_client(config) as (client, _system):
        for name in ("../../etc/passwd", "a/b", "ÜNICODE-☢", "x" * 65, "", "nul\x00byte"):
            body = await client.post("/api/v1/sim/bodies", json={"name": name, "position_mm": [0, 400, 300]})
            assert body.status_code == 422 and body.json()["field"] == "name", (name, body.text)
            label = await client.post("/api/v1/objects", json={"label": name, "body": "UR5", "kind": "static",
                                                               "dims_mm": [20, 20, 20]})
            assert label.status_code == 422, (name, label.text)
        for path in ("/api/v1/objects/..%2F..%2Fetc%2Fpasswd", "/api/v1/sim/bodies/..%2Fx",
                     "/api/v1/arms/%E2%98%A2" + "%41" * 3000):
            gone = await client.delete(path) if "arms" not in path else await client.get(path)
            assert gone.status_code in (404, 422), (path, gone.text)
            assert len(gone.text) < 500  # a name is echoed, not a payload
        assert (await client.get("/api/v1/objects")).json() == []
        assert (await client.get("/api/v1/sim/bodies")).json() == []
        assert (await client.get("/health")).status_code == 200
