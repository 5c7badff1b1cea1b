"""The access state across processes: a daemon killed with -9 has lost no acknowledged command
from its audit log, and starts again on the same tokens with a chain that still verifies; a
second daemon on a taken address, and one on a corrupted state file, say so in one line."""

from __future__ import annotations

import signal
import sqlite3
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import yaml

from armm_server.access.audit import verify
from armm_server.access.roles import Role
from armm_server.access.tokens import TokenStore
from armm_server.config import ArmmConfig
from tests.conftest import ROOT, config_with, free_port, mock_config


def write_config(tmp_path: Path, config: ArmmConfig | None = None) -> Path:
    data = (config or mock_config()).model_dump(mode="json")
    data["access"]["state_dir"] = str(tmp_path / "state")
    data["tracking"]["registration"]["store"] = str(tmp_path / "state" / "registration.json")
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def start(config: Path, port: int, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port", str(port),
                             "--log-level", "warning"], cwd=ROOT, stdout=log.open("a"), stderr=subprocess.STDOUT)


def wait_ready(port: int, daemon: subprocess.Popen, log: Path, path: str = "/health") -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert daemon.poll() is None, log.read_text()
        try:
            if httpx.get(f"http://127.0.0.1:{port}{path}", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError("the daemon did not start: " + log.read_text())


def test_kill_9_loses_no_acknowledged_command_and_the_restart_keeps_tokens_and_chain(tmp_path) -> None:
    config, port, log = write_config(tmp_path), free_port(), tmp_path / "daemon.log"
    daemon = start(config, port, log)
    try:
        wait_ready(port, daemon, log)
        token = (tmp_path / "state" / "token").read_text().strip()  # the first start's operator token
        assert f"?token={token}" in log.read_text()  # and the dashboard URL printed with it
        acknowledged: dict[int, str] = {}
        engineer = TokenStore(tmp_path / "state" / "tokens.json").create("eng", Role.engineer)
        pairs = [{"tracker_mm": p, "global_mm": [p[0] + 10.0, p[1], p[2]]}
                 for p in ([0, 0, 0], [200, 0, 0], [0, 200, 0], [0, 0, 200], [200, 200, 200])]
        fitted = httpx.post(f"http://127.0.0.1:{port}/api/v1/registration/workspace", json={"pairs": pairs},
                            headers={"Authorization": f"Bearer {engineer}"}, timeout=30)
        assert fitted.status_code == 200, fitted.text
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}) as client:
            for i in range(40):
                route = "/api/v1/control" if i % 2 == 0 else "/api/v1/catheter/insert"
                response = client.post(route, json=None if i % 2 == 0 else {"length_mm": 1 + i, "speed_mm_s": 2})
                assert response.status_code in (200, 202), response.text
                acknowledged[int(response.headers["x-armm-audit-seq"])] = route
        daemon.kill()  # straight after the last answer
        daemon.wait(10)
        db = tmp_path / "state" / "audit.db"
        with sqlite3.connect(db) as reader:
            rows = dict(reader.execute("SELECT seq, route FROM audit WHERE kind = 'command'").fetchall())
        assert {seq: rows.get(seq) for seq in acknowledged} == acknowledged
        assert verify(db).ok
        daemon = start(config, port, log)
        wait_ready(port, daemon, log)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}) as client:
            again = client.post("/api/v1/control")
            assert again.status_code == 200  # the same token, after the restart
            registration = client.get("/api/v1/registration/workspace").json()
            assert registration["source"].startswith("stored") and registration["T_O_G"][0][3] == 0.01
            assert int(again.headers["x-armm-audit-seq"]) > max(acknowledged)
        verdict = verify(db)
        assert verdict.ok and verdict.last_seq >= int(again.headers["x-armm-audit-seq"])
    finally:
        daemon.kill()
        daemon.wait(10)


def test_sigterm_while_moving_stops_the_robots_and_the_audit_log_has_it_all(tmp_path) -> None:
    """The default run's simulated room (its own process, the arms in theirs), an arm moving, then
    SIGTERM as systemd or docker stop sends it: a clean exit, and the audit log holds the command,
    the arm's way out of moving and the daemon's end, with no link reported lost on the way."""
    config, port, log = write_config(tmp_path, config_with()), free_port(), tmp_path / "daemon.log"
    daemon = start(config, port, log)
    try:
        wait_ready(port, daemon, log, "/ready")
        token = (tmp_path / "state" / "token").read_text().strip()
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"},
                          timeout=10) as client:
            assert client.post("/api/v1/control").status_code == 200
            moved = client.post("/api/v1/arms/ur5/target", json={"position_mm": [320.0, -260.0, 330.0],
                                                                  "rotvec_rad": [3.14159265, 0.0, 0.0]})
            assert moved.status_code == 202, moved.text
            deadline = time.monotonic() + 10
            while client.get("/api/v1/arms/ur5").json()["state"] != "moving":
                assert time.monotonic() < deadline, client.get("/api/v1/arms/ur5").text
                time.sleep(0.05)
        daemon.terminate()
        assert daemon.wait(30) in (0, -signal.SIGTERM), log.read_text()  # uvicorn re-raises it, once shut down
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(10)
    db = tmp_path / "state" / "audit.db"
    with sqlite3.connect(db) as reader:
        rows = reader.execute("SELECT seq, kind, route, detail, status FROM audit ORDER BY seq").fetchall()
    command = next(seq for seq, kind, route, _, status in rows
                   if kind == "command" and route == "/api/v1/arms/ur5/target" and status == 202)
    details = [detail or "" for seq, kind, _, detail, _ in rows if kind == "event" and seq > command]
    assert any(d.startswith("ur5: moving → ") for d in details), details
    assert details[-1] == "daemon stopped", details
    assert not any("lost" in d or "silent" in d for d in details), details  # an end, not a fault
    assert verify(db).ok


def test_a_taken_address_or_a_corrupted_state_file_is_one_line_and_a_non_zero_exit(tmp_path) -> None:
    config, port, log = write_config(tmp_path), free_port(), tmp_path / "daemon.log"
    first = start(config, port, log)
    try:
        wait_ready(port, first, log)
        second = subprocess.run([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port",
                                 str(port)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert second.returncode == 1
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1, second.stderr
        assert f"127.0.0.1:{port} (the API) is already in use by pid {first.pid}" in lines[0]
    finally:
        first.terminate()
        first.wait(20)
    tokens = tmp_path / "state" / "tokens.json"
    tokens.write_text("{not json")
    broken = subprocess.run([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port",
                             str(free_port())], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert broken.returncode == 2 and str(tokens) in broken.stderr and len(broken.stderr.strip().splitlines()) == 1
    assert tokens.read_text() == "{not json"  # nothing overwritten
    tokens.unlink()
    audit = tmp_path / "state" / "audit.db"
    audit.write_bytes(b"garbage" * 100)
    broken = subprocess.run([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port",
                             str(free_port())], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert broken.returncode == 2 and str(audit) in broken.stderr, broken.stderr
    assert audit.read_bytes() == b"garbage" * 100
    assert not tokens.exists()  # nothing created either


def test_tls_serves_https_and_the_printed_url_says_so(tmp_path) -> None:
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True, timeout=60)
    config, port, log = write_config(tmp_path), free_port(), tmp_path / "daemon.log"
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port", str(port),
                               "--ssl-certfile", str(cert), "--ssl-keyfile", str(key), "--log-level", "warning"],
                              cwd=ROOT, stdout=log.open("w"), stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert daemon.poll() is None, log.read_text()
            try:
                trusted = ssl.create_default_context(cafile=str(cert))
                if httpx.get(f"https://127.0.0.1:{port}/health", verify=trusted, timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        assert f"https://127.0.0.1:{port}/?token=armm." in log.read_text()
        with pytest.raises(httpx.TransportError):  # and nothing in the clear
            httpx.get(f"http://127.0.0.1:{port}/health", timeout=2)
    finally:
        daemon.terminate()
        daemon.wait(20)
