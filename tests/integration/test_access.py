"""Who may command the robots: tokens and roles, the control lease and presence, the audit log,
the transport's guards; against the daemon through its API (in process, or served on a socket)."""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
import stat
import time
from pathlib import Path

import pytest
import websockets

from armm_server.access.audit import verify
from armm_server.access.roles import Role
from armm_server.access.service import FailedAuthentications
from armm_server.access.tokens import TokenStore, local_token
from armm_server.cli import main as cli_main
from armm_server.config import AuditConfig
from tests.conftest import (
    TEST_ACTOR,
    config_with,
    headers_for,
    lifespan_daemon,
    mock_config,
    served,
    token_for,
    until,
)

TARGET = {"position_mm": [320.0, -260.0, 330.0], "rotvec_rad": [3.14159265, 0.0, 0.0]}
OPERATOR_ROUTES = [("POST", "/api/v1/arms/ur5/target", TARGET), ("POST", "/api/v1/arms/ur5/standby", None),
                   ("POST", "/api/v1/arms/ur5/resume", None), ("POST", "/api/v1/arms/ur5/restart", None),
                   ("POST", "/api/v1/estop/reset", None), ("POST", "/api/v1/control", None),
                   ("DELETE", "/api/v1/control", None),
                   ("POST", "/api/v1/catheter/deflect", {"angle_deg": 20}),
                   ("POST", "/api/v1/catheter/deflect/preview", {"angle_deg": 20}),
                   ("POST", "/api/v1/catheter/insert", {"length_mm": 5, "speed_mm_s": 2}),
                   ("POST", "/api/v1/objects", {"label": "B", "body": "OBS", "kind": "static", "dims_mm": [9, 9, 9]}),
                   ("DELETE", "/api/v1/objects/B", None), ("POST", "/api/v1/diagnostics/loops/reset", None),
                   ("DELETE", "/api/v1/registration/workspace/auto", None)]
ENGINEER_ROUTES = [("POST", "/api/v1/registration/workspace", {"auto": True}),
                   ("POST", "/api/v1/sim/bodies", {"name": "X", "position_mm": [0, 300, 300]}),
                   ("DELETE", "/api/v1/sim/bodies/X", None), ("POST", "/api/v1/catheter/cid/reboot", None),
                   ("GET", "/api/v1/config/schema", None), ("GET", "/api/v1/audit", None)]


@pytest.fixture
def config():
    return mock_config()


async def test_without_a_valid_token_only_health_and_ready_answer(config) -> None:
    async with lifespan_daemon(config) as (client, daemon):
        anonymous = {"Authorization": ""}
        for path in ("/health", "/ready"):
            assert (await client.get(path, headers=anonymous)).status_code in (200, 503)
        for method, path in (("GET", "/api/v1/arms"), ("POST", "/api/v1/estop"), ("GET", "/api/v1/nothing"),
                             ("GET", "/api/v1/world")):
            refused = await client.request(method, path, headers=anonymous)
            assert refused.status_code == 401, (method, path, refused.text)
            assert refused.headers["www-authenticate"] == 'Bearer realm="armm"'
            assert "bearer token is needed" in refused.json()["detail"]
        bad = await client.get("/api/v1/arms", headers={"Authorization": "Bearer armm.000000000000." + "A" * 43})
        assert bad.status_code == 401 and 'error="invalid_token"' in bad.headers["www-authenticate"]
        # a token revoked by another process (the CLI) is refused from its next request on
        viewer = headers_for(config, Role.viewer, "soon-revoked")
        assert (await client.get("/api/v1/arms", headers=viewer)).status_code == 200
        assert TokenStore(Path(config.access.state_dir) / "tokens.json").revoke("soon-revoked")
        assert (await client.get("/api/v1/arms", headers=viewer)).status_code == 401
        assert not daemon.system.estop_latched  # the refused estop changed nothing


async def test_a_viewer_may_read_and_stop_and_nothing_else(config) -> None:
    async with lifespan_daemon(config) as (client, daemon):
        viewer = headers_for(config, Role.viewer)
        for method, path, body in OPERATOR_ROUTES + ENGINEER_ROUTES:
            refused = await client.request(method, path, json=body, headers=viewer)
            assert refused.status_code == 403, (method, path, refused.text)
            assert refused.json()["role"] == "viewer" and refused.json()["role_needed"] in ("operator", "engineer")
            assert refused.json()["role_needed"] in refused.json()["detail"]
        assert all(arm.as_dict()["target"] is None for arm in daemon.system.arms.values())
        assert daemon.access.lease.holder.name == TEST_ACTOR  # the viewer's DELETE took nothing
        assert (await client.get("/api/v1/arms", headers=viewer)).status_code == 200
        # a viewer may say it has seen the alarms: an event, with who
        ack = await client.post("/api/v1/alarms/ack", json={"through_seq": daemon.system.events.last_seq},
                                headers=viewer)
        assert ack.status_code == 200 and ack.json()["by"] == "test-viewer"
        assert daemon.system.events.recent(1)[0].kind == "alarm ack"
        beyond = await client.post("/api/v1/alarms/ack", json={"through_seq": 10**9}, headers=viewer)
        assert beyond.status_code == 422 and beyond.json()["field"] == "through_seq"
        stop = await client.post("/api/v1/estop", headers=viewer)  # stopping never needs elevation
        assert stop.status_code == 200 and daemon.system.estop_latched
        operator = headers_for(config, Role.operator)
        for method, path, body in ENGINEER_ROUTES:
            refused = await client.request(method, path, json=body, headers=operator)
            assert refused.status_code == 403 and refused.json()["role_needed"] == "engineer", (path, refused.text)
        assert (await client.post("/api/v1/estop/reset", headers=operator)).status_code == 200  # no lease needed
        me = (await client.get("/api/v1/access/me", headers=operator)).json()
        assert me == {"name": "test-operator", "role": "operator", "roles": ["viewer", "operator"]}


async def test_who_is_asking_comes_before_what_is_wrong_with_the_request(config) -> None:
    """A body that is not JSON (or not text) and an unknown query parameter are refused before a
    route's dependencies run: the caller's 401 or 403 still comes first."""
    async with lifespan_daemon(config) as (client, daemon):
        target = "/api/v1/arms/ur5/target"
        broken = {"content": b"{not json", "headers": {"content-type": "application/json"}}
        not_text = {"content": b"\xff\xfe{", "headers": {"content-type": "application/json"}}
        for request in (broken, not_text):
            anonymous = await client.post(target, content=request["content"],
                                          headers={**request["headers"], "Authorization": ""})
            assert anonymous.status_code == 401 and anonymous.headers["www-authenticate"].startswith("Bearer")
            viewer = await client.post(target, content=request["content"],
                                       headers={**request["headers"], **headers_for(config, Role.viewer)})
            assert viewer.status_code == 403 and viewer.json()["role_needed"] == "operator"
            engineer = await client.post(target, content=request["content"], headers=request["headers"])
            assert engineer.status_code == 422 and engineer.json()["field"] == "body"
        assert (await client.get("/api/v1/audit?sinse=1", headers={"Authorization": ""})).status_code == 401
        refused = await client.get("/api/v1/audit?sinse=1", headers=headers_for(config, Role.operator))
        assert refused.status_code == 403 and refused.json()["role_needed"] == "engineer"
        misspelt = await client.get("/api/v1/audit?sinse=1")
        assert misspelt.status_code == 422 and misspelt.json()["field"] == "sinse"
        assert all(arm.as_dict()["target"] is None for arm in daemon.system.arms.values())


async def test_one_operator_in_control_and_an_engineer_may_take_over(config) -> None:
    async with lifespan_daemon(config) as (client, daemon):
        await client.delete("/api/v1/control")
        ann = headers_for(config, Role.operator, "ann")
        bob = headers_for(config, Role.operator, "bob")
        free = await client.post("/api/v1/arms/ur5/target", json=TARGET, headers=ann)
        assert free.status_code == 409 and free.json()["state"] == "free" and "POST /api/v1/control" in free.text
        assert (await client.post("/api/v1/control", headers=ann)).json()["holder"] == "ann"
        for method, path, body in (("POST", "/api/v1/control", None), ("POST", "/api/v1/arms/ur5/target", TARGET),
                                   ("POST", "/api/v1/catheter/insert", {"length_mm": 5, "speed_mm_s": 2}),
                                   ("DELETE", "/api/v1/control", None)):
            refused = await client.request(method, path, json=body, headers=bob)
            assert refused.status_code == 409 and refused.json()["holder"] == "ann", (path, refused.text)
        assert daemon.system.arms["ur5"].as_dict()["target"] is None
        assert (await client.post("/api/v1/arms/ur5/standby", headers=bob)).status_code in (202, 409)  # no lease
        assert (await client.post("/api/v1/arms/ur5/target", json=TARGET, headers=ann)).status_code == 202
        taken = await client.post("/api/v1/control")  # the suites' engineer
        assert taken.status_code == 200 and taken.json()["holder"] == TEST_ACTOR
        assert (await client.post("/api/v1/arms/ur5/resume", headers=ann)).status_code == 409
        events = [e for e in daemon.system.events.recent(20) if e.kind == "lease"]
        assert "took control over from ann" in events[-1].message
        rows = await asyncio.to_thread(daemon.access.audit.query, 0, 1000, "access")
        assert any("took control over from ann" in r["detail"] for r in rows)
        assert (await client.delete("/api/v1/control")).json()["holder"] is None


async def test_an_absent_operator_puts_the_moving_arms_in_standby_and_the_coil_to_zero() -> None:
    config = config_with(simulation={"process": "in_daemon"}, operator={"presence_timeout_s": 0.6})
    async with lifespan_daemon(config) as (client, daemon):
        arms = daemon.system.arms
        await until(lambda: all(a.sample is not None for a in arms.values()), 20.0)
        assert (await client.get("/api/v1/control")).json()["presence_timeout_s"] == 0.6
        for _ in range(4):  # renewing keeps it
            await asyncio.sleep(0.3)
            assert (await client.post("/api/v1/control")).status_code == 200
        assert (await client.post("/api/v1/arms/ur5/target", json=TARGET)).status_code == 202
        amplifier = daemon.catheter.amplifier
        amplifier.set_current(1.0)  # as a deflection would have it
        await until(lambda: str(arms["ur5"].state) == "moving", 5.0)
        await until(lambda: str(arms["ur5"].state) == "standby", 3.0)  # no presence for 0.6 s
        assert arms["ur5"].reason == "operator absent"
        assert daemon.access.lease.holder is None
        await until(lambda: amplifier.status().target_current_a == 0.0, 2.0)  # the driver's next cycle
        refused = await client.post("/api/v1/arms/ur5/resume")
        assert refused.status_code == 409 and refused.json()["state"] == "free"


async def test_every_command_refusal_and_event_is_in_the_chained_audit_log(config, tmp_path, capsys) -> None:
    async with lifespan_daemon(config) as (client, daemon):
        accepted = await client.post("/api/v1/catheter/insert", json={"length_mm": 5, "speed_mm_s": 2})
        refused = await client.post("/api/v1/arms/ur5/target", json={**TARGET, "position_mm": [9000, 0, 0]})
        unauthorised = await client.post("/api/v1/estop", headers={"Authorization": "Bearer nonsense"})
        assert (accepted.status_code, refused.status_code, unauthorised.status_code) == (202, 422, 401)
        await client.post("/api/v1/estop")
        seqs = [int(r.headers["x-armm-audit-seq"]) for r in (accepted, refused, unauthorised)]
        await until(lambda: daemon.access.audit.rows_written >= seqs[-1] + 3, 5.0)
        rows = {r["seq"]: r for r in await asyncio.to_thread(daemon.access.audit.query, 0, 1000)}
        command, refusal, auth = (rows[s] for s in seqs)
        assert command["kind"] == "command" and command["actor"] == TEST_ACTOR and command["role"] == "engineer"
        assert command["status"] == 202 and command["route"] == "/api/v1/catheter/insert"
        assert '"length_mm":5' in command["body"]
        assert command["address"] == "127.0.0.1" and command["method"] == "POST"
        assert refusal["kind"] == "refusal" and refusal["status"] == 422 and "workspace radius" in refusal["detail"]
        assert auth["kind"] == "auth" and auth["actor"] is None and auth["status"] == 401
        assert any(r["kind"] == "event" and r["route"] == "estop" for r in rows.values())
        # the refusal is an event too (telemetry, the history), and not a second audit row
        refusals = [e for e in daemon.system.events.recent(50) if e.kind == "refusal"]
        assert refusals and "POST /api/v1/arms/ur5/target refused (422)" in refusals[-1].message
        assert not any(r["kind"] == "event" and r["route"] == "refusal" for r in rows.values())
        viewer_query = await client.get("/api/v1/audit", params={"actor": TEST_ACTOR, "limit": 2},
                                        headers=headers_for(config, Role.viewer))
        assert viewer_query.status_code == 403
        mine = (await client.get("/api/v1/audit", params={"actor": TEST_ACTOR, "limit": 2})).json()["rows"]
        assert len(mine) == 2 and all(r["actor"] == TEST_ACTOR for r in mine)
    db = Path(config.access.state_dir) / "audit.db"
    verdict = verify(db)
    assert verdict.ok and verdict.rows >= 6
    assert cli_main(["--state-dir", config.access.state_dir, "audit", "verify"]) == 0
    with sqlite3.connect(db) as tamper:  # someone edits what a row says
        tamper.execute("UPDATE audit SET detail = 'nothing happened' WHERE seq = ?", (seqs[1],))
    broken = verify(db)
    assert not broken.ok and broken.broken_seq == seqs[1] and "content" in broken.reason
    capsys.readouterr()
    assert cli_main(["--state-dir", config.access.state_dir, "audit", "verify"]) == 1
    assert f"BROKEN at row {seqs[1]}" in capsys.readouterr().err
    with sqlite3.connect(db) as tamper:  # or removes one
        tamper.execute("DELETE FROM audit WHERE seq = ?", (seqs[1],))
    assert verify(db).broken_seq == seqs[1] + 1


async def test_a_command_the_audit_log_cannot_record_is_carried_out_answered_503_and_said() -> None:
    config = mock_config().model_copy(update={"audit": AuditConfig(lock_timeout_s=0.2)})
    async with lifespan_daemon(config) as (client, daemon):
        db = Path(config.access.state_dir) / "audit.db"
        locker = sqlite3.connect(db, isolation_level=None)
        locker.execute("BEGIN EXCLUSIVE")  # another process holds the log's write lock
        try:
            stop = await client.post("/api/v1/estop")
        finally:
            locker.execute("ROLLBACK")
            locker.close()
        assert stop.status_code == 503 and daemon.system.estop_latched  # the stop was not held back
        assert "could not record" in stop.json()["detail"] and "carried out, with status 200" in stop.json()["detail"]
        assert "x-armm-audit-seq" not in stop.headers
        said = [e for e in daemon.system.events.recent(50) if e.kind == "write failed"]
        assert said and said[-1].data["route"] == "/api/v1/estop" and said[-1].data["status"] == 200
        # the log takes writes again: the next command is recorded, and so is the one that was not
        reset = await client.post("/api/v1/estop/reset")
        assert reset.status_code == 200 and "x-armm-audit-seq" in reset.headers
        await until(lambda: any(r["route"] == "write failed"
                                for r in daemon.access.audit.query(0, 1000)), 5.0)
    assert verify(db).ok


async def test_bodies_beyond_the_cap_are_a_413_and_hosts_are_checked(config) -> None:
    async with lifespan_daemon(config) as (client, _daemon):
        cap = config.access.max_body_bytes
        big = b'{"label": "' + b"x" * cap + b'"}'
        too_big = await client.post("/api/v1/objects", content=big, headers={"content-type": "application/json"})
        assert too_big.status_code == 413 and too_big.json()["limit"] == cap

        async def chunks():  # no Content-Length: counted while read
            for _ in range(cap // 4096 + 2):
                yield b" " * 4096

        streamed = await client.post("/api/v1/objects", content=chunks(), headers={"content-type": "application/json"})
        assert streamed.status_code == 413
        assert (await client.get("/api/v1/objects")).json() == []
        rebinding = await client.get("/api/v1/arms", headers={"Host": "attacker.example:8000"})
        assert rebinding.status_code == 400 and "access.allowed_hosts" in rebinding.json()["detail"]
        assert (await client.get("/health", headers={"Host": "attacker.example"})).status_code == 400
        assert (await client.get("/api/v1/arms", headers={"Host": "localhost:8000"})).status_code == 200
        # CORS is closed: a preflight from another site's page gets no allowance
        preflight = await client.options("/api/v1/estop", headers={"Origin": "http://attacker.example",
                                                                   "Access-Control-Request-Method": "POST"})
        assert "access-control-allow-origin" not in preflight.headers


async def test_cors_opens_only_to_the_configured_origins() -> None:
    config = mock_config().model_copy(update={"access": mock_config().access.model_copy(
        update={"cors_origins": ["https://console.example"]})})
    async with lifespan_daemon(config) as (client, _daemon):
        ok = await client.options("/api/v1/estop", headers={"Origin": "https://console.example",
                                                            "Access-Control-Request-Method": "POST",
                                                            "Access-Control-Request-Headers": "authorization"})
        assert ok.headers["access-control-allow-origin"] == "https://console.example"
        other = await client.options("/api/v1/estop", headers={"Origin": "http://attacker.example",
                                                               "Access-Control-Request-Method": "POST"})
        assert "access-control-allow-origin" not in other.headers


async def test_the_telemetry_socket_needs_a_token_and_a_same_origin_page(config) -> None:
    async with served(config) as (address, _system):
        base = f"ws://{address}/ws/telemetry"
        for url, headers in ((base, {}), (base + "?token=armm.nonsense", {})):
            async with websockets.connect(url, additional_headers=headers) as ws:
                with pytest.raises(websockets.ConnectionClosed) as closed:
                    await ws.recv()
                assert closed.value.rcvd.code == 1008
        token = token_for(config, Role.viewer)
        async with websockets.connect(base, subprotocols=["armm.bearer", token]) as ws:  # as a browser sends it
            assert ws.subprotocol == "armm.bearer"
            assert (await ws.recv()).startswith('{"type":"snapshot"')
        async with websockets.connect(base, additional_headers={"Authorization": f"Bearer {token}"},
                                      origin=f"http://{address}") as ws:
            assert (await ws.recv()).startswith('{"type":"snapshot"')
        with pytest.raises(websockets.InvalidStatus):  # a page of another site
            async with websockets.connect(base + f"?token={token}", origin="http://attacker.example") as ws:
                await ws.recv()


async def test_telemetry_sockets_are_capped_per_token_and_in_total() -> None:
    base = mock_config()
    config = base.model_copy(update={"access": base.access.model_copy(
        update={"websocket_clients_per_token": 2, "websocket_clients_total": 3})})
    async with served(config) as (address, _system):
        url = f"ws://{address}/ws/telemetry?token="
        viewer, operator = token_for(config, Role.viewer), token_for(config, Role.operator)
        async with contextlib.AsyncExitStack() as stack:
            for _ in range(2):
                ws = await stack.enter_async_context(websockets.connect(url + viewer))
                await ws.recv()
            third = await stack.enter_async_context(websockets.connect(url + viewer))
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await third.recv()
            assert closed.value.rcvd.code == 1013 and "cap" in closed.value.rcvd.reason
            other = await stack.enter_async_context(websockets.connect(url + operator))
            await other.recv()  # another token has its own count
            fourth = await stack.enter_async_context(websockets.connect(url + operator))
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await fourth.recv()
            assert closed.value.rcvd.code == 1013 and "at most 3" in closed.value.rcvd.reason
        await asyncio.sleep(0.2)
        async with websockets.connect(url + viewer) as ws:  # closed sockets are counted out
            await ws.recv()


def test_failed_authentications_are_slowed_per_address_and_forgotten_after_a_minute() -> None:
    failures = FailedAuthentications(0.25, 2.0)
    delays = [failures.failed("10.0.0.1", now=100.0 + i) for i in range(7)]
    assert delays == [0.0, 0.0, 0.0, 0.25, 0.5, 1.0, 2.0]
    assert failures.failed("10.0.0.2", now=107.0) == 0.0  # another address is not slowed
    assert failures.failed("10.0.0.1", now=200.0) == 0.0  # a minute later, forgotten
    flood = [failures.failed("10.0.0.3", now=300.0 + i * 1e-3) for i in range(3000)]  # 2 ** 1024 overflowed
    assert flood[-1] == 2.0 and len(failures._recent["10.0.0.3"]) <= 64


def test_tokens_from_the_command_line_and_the_first_start(tmp_path, capsys) -> None:
    state = tmp_path / "state"
    token, created = local_token(state)
    assert created and token.startswith("armm.")
    assert stat.S_IMODE((state / "token").stat().st_mode) == 0o600
    assert stat.S_IMODE((state / "tokens.json").stat().st_mode) == 0o600
    assert (state / "token").read_text().strip() == token
    assert local_token(state) == (token, False)  # the next start offers the same one
    assert token not in (state / "tokens.json").read_text()  # only its hash is kept
    assert cli_main(["--state-dir", str(state), "token", "create", "eve", "--role", "engineer"]) == 0
    eve = capsys.readouterr().out.strip()
    store = TokenStore(state / "tokens.json")
    assert store.verify(eve).role is Role.engineer and store.verify(token).name == "local"
    assert cli_main(["--state-dir", str(state), "token", "create", "eve", "--role", "viewer"]) == 2  # taken
    for bad in ("../evil", "ünï", "x" * 65, ".hidden"):
        assert cli_main(["--state-dir", str(state), "token", "create", bad, "--role", "viewer"]) == 2, bad
    assert cli_main(["--state-dir", str(state), "token", "list"]) == 0
    listed = capsys.readouterr().out
    assert "eve" in listed and "engineer" in listed and "local" in listed and eve not in listed
    assert cli_main(["--state-dir", str(state), "token", "revoke", "eve"]) == 0
    assert store.verify(eve) is None
    assert cli_main(["--state-dir", str(state), "token", "revoke", "eve"]) == 1
    assert store.verify(eve[:-1] + ("A" if eve[-1] != "A" else "B")) is None
    # tokens that expire: refused from then on, even one verified (and remembered) before
    assert cli_main(["--state-dir", str(state), "token", "create", "day", "--role", "viewer",
                     "--expires-days", "1"]) == 0
    day = capsys.readouterr().out.strip()
    assert store.verify(day).name == "day"
    brief = store.create("brief", Role.viewer, expires_s=time.time() + 0.5)
    assert store.verify(brief).name == "brief"
    time.sleep(0.6)
    assert store.verify(brief) is None and store.cached(brief) is None
    assert store.verify(store.create("past", Role.viewer, expires_s=time.time() - 1)) is None
    assert cli_main(["--state-dir", str(state), "token", "list"]) == 0
    assert "(expired)" in capsys.readouterr().out
