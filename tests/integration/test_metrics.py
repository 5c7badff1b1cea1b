"""GET /metrics on the daemon with its simulated room, read with prometheus_client's own parser."""

from __future__ import annotations

import asyncio

import websockets
from prometheus_client.parser import text_string_to_metric_families

from armm_server.config import ArmmConfig
from tests.conftest import client_for, served_daemon, telemetry_url, until


def parse(text: str) -> dict[str, dict]:
    """{family name: {(sample name, sorted labels): value}}"""
    out: dict[str, dict] = {}
    for family in text_string_to_metric_families(text):
        out[family.name] = {(s.name, tuple(sorted(s.labels.items()))): s.value for s in family.samples}
    return out


async def test_metrics_expose_the_loops_links_tracker_coil_clients_and_events(config: ArmmConfig) -> None:
    async with served_daemon(config) as (address, daemon):
        system = daemon.system
        async with client_for(address, config) as client:
            await until(lambda: all(a.link()["state"] == "connected" for a in system.arms.values()), 15.0)
            async with websockets.connect(telemetry_url(address, config)) as ws:
                await ws.recv()
                refused = await client.post("/api/v1/arms/ur10/target",
                                            json={"position_mm": [5000, 0, 0], "rotvec_rad": [3.14159, 0, 0]})
                assert refused.status_code == 422
                first = await client.get("/metrics")
                assert first.status_code == 200
                assert first.headers["content-type"].startswith("text/plain; version=0.0.4")
                await asyncio.sleep(0.5)
                m = parse((await client.get("/metrics")).text)
            before = parse(first.text)
            for arm in ("ur10", "ur5"):
                label = (("arm", arm),)
                period = m["armm_arm_loop_period_seconds"]
                count = period[("armm_arm_loop_period_seconds_count", label)]
                assert count > before["armm_arm_loop_period_seconds"][("armm_arm_loop_period_seconds_count", label)]
                buckets = sorted((float(dict(k[1])["le"]), v) for k, v in period.items()
                                 if k[0] == "armm_arm_loop_period_seconds_bucket" and dict(k[1])["arm"] == arm)
                assert [v for _, v in buckets] == sorted(v for _, v in buckets)  # cumulative
                assert buckets[-1] == (float("inf"), count) and buckets[0][1] < count
                assert m["armm_arm_step_seconds"][("armm_arm_step_seconds_count", label)] >= count
                assert m["armm_arm_state"][("armm_arm_state", (("arm", arm), ("state", "idle")))] == 1.0
                assert m["armm_arm_state"][("armm_arm_state", (("arm", arm), ("state", "fault")))] == 0.0
                assert ("armm_arm_deadline_misses_total", label) in m["armm_arm_deadline_misses"]
                assert m["armm_link_up"][("armm_link_up", (("device", f"arm:{arm}"),))] == 1.0
            for device in ("tracker", "amplifier", "cid"):
                assert m["armm_link_up"][("armm_link_up", (("device", device),))] == 1.0
                assert m["armm_link_reconnects"][("armm_link_reconnects_total", (("device", device),))] == 0
            assert m["armm_tracker_frame_rate_hertz"][("armm_tracker_frame_rate_hertz", ())] > 60
            assert m["armm_tracker_bodies"][("armm_tracker_bodies", (("state", "visible"),))] >= 2
            assert m["armm_coil_current_amperes"][("armm_coil_current_amperes", ())] == 0.0
            assert m["armm_websocket_clients"][("armm_websocket_clients", ())] == 1
            assert m["armm_estop_latched"][("armm_estop_latched", ())] == 0.0
            refusals = [v for (name, labels), v in m["armm_events"].items() if ("kind", "refusal") in labels]
            assert refusals and sum(refusals) >= 1


async def test_metrics_need_a_token_when_the_daemon_asks_for_one(config: ArmmConfig) -> None:
    async with served_daemon(config) as (address, _daemon), client_for(address, config) as client:
        client.headers.pop("Authorization")
        assert (await client.get("/metrics")).status_code == 401
