"""Workspace registration through the API on the simulated hardware: from pairs (accepted,
refused and kept, persisted across a restart), and automatically with the UR10 visiting its
reference points while the camera rig tracks its tool."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from planner.se3 import transform_from_rotvec
from tests.conftest import config_with, lifespan_client, lifespan_daemon, until

TRUTH = transform_from_rotvec(np.array([0.12, -0.08, 0.05]), np.array([0.02, -0.03, 0.4]))


def pairs(n: int = 20, noise_mm: float = 0.1, seed: int = 0, outlier_mm: float = 0.0) -> list[dict]:
    rng = np.random.default_rng(seed)
    g = rng.uniform([-600, -300, 200], [-100, 300, 600], (n, 3))
    R, t = TRUTH[:3, :3], TRUTH[:3, 3] * 1e3
    o = (g - t) @ R  # T_O^G maps o onto g
    o += rng.normal(0, noise_mm / np.sqrt(3), o.shape)
    o[0, 0] += outlier_mm
    return [{"tracker_mm": list(a), "global_mm": list(b)} for a, b in zip(o, g, strict=True)]


def store_config(tmp_path, make=config_with, **tracking):
    registration = {"store": str(tmp_path / "registration.json"), **tracking.pop("registration", {})}
    return make(tracking={"registration": registration, **tracking})


async def test_pairs_are_fitted_applied_and_kept_across_a_restart(tmp_path) -> None:
    config = store_config(tmp_path)
    async with lifespan_client(config) as (client, system):
        response = await client.post("/api/v1/registration/workspace", json={"pairs": pairs()})
        assert response.status_code == 200, response.text
        fit = response.json()
        np.testing.assert_allclose(np.array(fit["T_O_G"]), TRUTH, atol=5e-4)
        assert 0.03 < fit["rms_mm"] < 0.2 and fit["max_mm"] >= fit["rms_mm"]
        assert fit["loo_tre_rms_mm"] > fit["rms_mm"]  # FRE flatters; the left-out points show it
        assert fit["rotation_error_deg"] > 0 and fit["pairs"] == 20
        np.testing.assert_allclose(system.tracking.T_O_G, fit["T_O_G"], atol=1e-9)
        state = (await client.get("/api/v1/registration/workspace")).json()
        assert state["source"] == "pairs" and state["figures"]["rms_mm"] == fit["rms_mm"]
        assert any("registration accepted" in e.message for e in system.events.recent())
    assert (tmp_path / "registration.json").exists()
    async with lifespan_client(config) as (client, system):  # a restart: the stored transform is in force
        np.testing.assert_allclose(system.tracking.T_O_G, fit["T_O_G"], atol=1e-9)
        state = (await client.get("/api/v1/registration/workspace")).json()
        assert state["source"].startswith("stored")


@pytest.mark.parametrize(("body", "needle"), [
    ({"pairs": pairs(outlier_mm=15.0)}, "exceeds the limit"),
    ({"pairs": [{"tracker_mm": [k * 10.0, 0, 0], "global_mm": [k * 10.0, 0, 0]} for k in range(6)]}, "collinear"),
    ({"pairs": pairs(3)}, "at least 4"),
    ({"pairs": [{"tracker_mm": p, "global_mm": p} for p in ([0, 0, 0], [100, 0, 0], [200, 0, 0], [100, 80, 0])]},
     "nothing checks them"),
])
async def test_a_poor_or_degenerate_fit_is_refused_and_the_old_transform_kept(tmp_path, body, needle) -> None:
    async with lifespan_client(store_config(tmp_path)) as (client, system):
        before = system.tracking.T_O_G.copy()
        response = await client.post("/api/v1/registration/workspace", json=body)
        assert response.status_code == 422
        refusal = response.json()
        assert needle in refusal["detail"] and refusal["detail"].startswith("pairs: ") and refusal["field"] == "pairs"
        assert refusal["T_O_G_in_force"] == before.round(9).tolist() and isinstance(refusal["figures"], dict)
        np.testing.assert_array_equal(system.tracking.T_O_G, before)
        assert not (tmp_path / "registration.json").exists()
        state = (await client.get("/api/v1/registration/workspace")).json()
        assert state["source"] == "config" and needle in state["last_refused"]["error"]


@pytest.mark.parametrize("body", [
    {"pairs": [{"tracker_mm": [float("nan"), 0, 0], "global_mm": [0, 0, 0]}] * 3},
    {"pairs": pairs()[:2]},
    {"pairs": pairs(), "auto": True},
    {},
])
async def test_invalid_requests_are_422_and_change_nothing(body) -> None:
    async with lifespan_client(config_with()) as (client, system):
        before = system.tracking.T_O_G.copy()
        response = await client.post("/api/v1/registration/workspace", content=_json(body),
                                     headers={"content-type": "application/json"})
        assert response.status_code == 422
        np.testing.assert_array_equal(system.tracking.T_O_G, before)


def _json(body: dict) -> str:
    import json

    return json.dumps(body, allow_nan=True)


async def test_automatic_registration_with_the_ur10_recovers_the_rooms_transform(tmp_path) -> None:
    """The simulated room's true T_O^G differs from the daemon's (identity): the UR10 visits six
    reference points, the simulated tracker (its noise model: beside the camera rig's reconstruction
    a 2-core host let the UR10's state stream go silent) reports its tool, and the fit recovers
    the truth."""
    points = [[-450, -200, 300], [-250, -200, 450], [-350, 250, 300], [-250, 150, 350], [-450, 150, 450],
              [-350, 0, 380]]
    config = store_config(tmp_path, registration={"reference_points_mm": points, "speed_mm_s": 250.0, "samples": 6,
                                                  "settle_s": 0.5})
    config = config.model_copy(update={"simulation": config.simulation.model_copy(
        update={"tracker_to_global": TRUTH.tolist()})})
    async with lifespan_client(config) as (client, _):
        response = await client.post("/api/v1/registration/workspace", json={"auto": True})
        assert response.status_code == 202, response.text
        again = await client.post("/api/v1/registration/workspace", json={"auto": True})
        assert again.status_code == 409
        for _ in range(1200):
            state = (await client.get("/api/v1/registration/workspace")).json()
            if state["auto"]["state"] != "running":
                break
            await asyncio.sleep(0.05)
        assert state["auto"]["state"] == "done", state["auto"]
        assert len(state["auto"]["pairs"]) == len(points)
        T = np.array(state["T_O_G"])
        assert np.linalg.norm(T[:3, 3] - TRUTH[:3, 3]) < 2e-3
        angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3] @ TRUTH[:3, :3].T) - 1) / 2, -1, 1)))
        assert angle < 0.3
        assert state["figures"]["rms_mm"] < 1.0
        arm = (await client.get("/api/v1/arms/ur10")).json()
        assert arm["state"] == "standby"  # it stops where it is; nothing moves by itself afterwards
        assert arm["owner"] is None  # and the run let go of it


async def test_a_shutdown_during_an_automatic_run_ends_it_and_leaves_the_arm_stopped(tmp_path) -> None:
    """The run is cancelled as by the clinician (the test's task-leak check fails one left behind);
    what had not been fitted is not applied."""
    async with lifespan_daemon(store_config(tmp_path)) as (client, daemon):
        assert (await client.post("/api/v1/registration/workspace", json={"auto": True})).status_code == 202
        await asyncio.sleep(0.3)
    assert daemon.registration.auto.state == "cancelled" and daemon.registration.source == "config"
    assert daemon.system.arms["ur10"].state.value == "standby"
    assert not (tmp_path / "registration.json").exists()


async def test_an_automatic_run_can_be_cancelled_and_stops_the_arm(tmp_path) -> None:
    async with lifespan_client(store_config(tmp_path)) as (client, _):
        assert (await client.delete("/api/v1/registration/workspace/auto")).status_code == 409
        assert (await client.post("/api/v1/registration/workspace", json={"auto": True})).status_code == 202
        await asyncio.sleep(0.3)
        assert (await client.delete("/api/v1/registration/workspace/auto")).status_code == 200
        await asyncio.sleep(0.1)
        state = (await client.get("/api/v1/registration/workspace")).json()
        assert state["auto"]["state"] == "cancelled" and state["source"] == "config"
        assert (await client.get("/api/v1/arms/ur10")).json()["state"] == "standby"
        # and the run let go of the arm: the operator moves it again
        response = await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 250, 400],
                                                                        "rotvec_rad": [3.14159265, 0, 0]})
        assert response.status_code == 202, response.text


@pytest.mark.parametrize("stored", ["{not json",
                                    '{"T_O_G": [[1, 0, 0, 50.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
                                    '{"T_O_G": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}'],
                         ids=["corrupted", "implausible", "not-rigid"])
async def test_an_unusable_stored_registration_keeps_the_daemon_not_ready_until_one_is_accepted(tmp_path,
                                                                                              stored) -> None:
    """It was skipped with an event, and the daemon ran on the config's transform with /ready 200:
    the obstacles would have been placed wrongly near a patient."""
    store = tmp_path / "registration.json"
    store.write_text(stored)
    async with lifespan_client(store_config(tmp_path)) as (client, system):
        await until(lambda: all(a.sample is not None for a in system.arms.values()), 20.0)
        ready = await client.get("/ready")
        assert ready.status_code == 503 and str(store) in ready.json()["detail"]
        assert ready.json()["registration"]["unusable"] is not None
        assert store.read_text() == stored  # nothing overwritten by the start
        accepted = await client.post("/api/v1/registration/workspace/config")
        assert accepted.status_code == 200 and accepted.json()["source"] == "config (accepted)"
        assert (await client.get("/ready")).json()["registration"]["unusable"] is None

        async def ready() -> bool:  # the registration no longer holds it (a loaded host's link may flicker)
            return (await client.get("/ready")).status_code == 200

        await until(ready, 10.0)
        assert [p.name for p in tmp_path.glob("registration.json.unusable-*")]  # kept beside, for a look
        assert json.loads(store.read_text())["source"] == "config (accepted)"


async def test_a_store_that_cannot_be_written_is_a_503_and_the_transform_in_force_stays(tmp_path) -> None:
    (tmp_path / "registration.json").mkdir()  # was a 500
    async with lifespan_client(store_config(tmp_path)) as (client, _system):
        before = (await client.get("/api/v1/registration/workspace")).json()["T_O_G"]
        pairs = [{"tracker_mm": p, "global_mm": p} for p in ([0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100],
                                                               [100, 100, 100])]
        refused = await client.post("/api/v1/registration/workspace", json={"pairs": pairs})
        assert refused.status_code == 503 and "cannot be written" in refused.json()["detail"], refused.text
        assert (await client.get("/api/v1/registration/workspace")).json()["T_O_G"] == before
