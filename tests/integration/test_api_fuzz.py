"""Every route of the OpenAPI document fuzzed against a running daemon with auth on (schemathesis,
property-based): no 5xx, every answer documented and shaped as its schema says, and every body
the schema calls invalid refused with a 4xx.

The daemon runs on mock devices in a process of its own, on a real socket; the fuzzer holds an
engineer token (every route open to it) and, in a second pass, no token (every route but /health
and /ready must be a documented 401). Deeper runs: ``ARMM_FUZZ_EXAMPLES=500 pytest -k fuzz``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import schemathesis
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode, checks

from armm_server.access.roles import Role
from armm_server.access.tokens import TokenStore
from armm_server.app import create_app
from tests.conftest import ROOT, free_port, mock_config

EXAMPLES = int(os.environ.get("ARMM_FUZZ_EXAMPLES", "25"))
CHECKS = [checks.not_a_server_error, checks.status_code_conformance, checks.content_type_conformance,
          checks.response_schema_conformance, checks.negative_data_rejection]


def _serve(tmp: Path) -> tuple[str, str, subprocess.Popen]:
    data = mock_config().model_dump(mode="json")
    data["access"]["state_dir"] = str(tmp / "state")
    # the fuzzer's negative cases drop or mangle the token on purpose: answered at once here (the
    # slowing of failed authentications is tested on its own, test_access.py)
    data["access"]["failed_auth_delay_s"] = data["access"]["failed_auth_max_delay_s"] = 0.001
    config = tmp / "config.yaml"
    config.write_text(yaml.safe_dump(data))
    token = TokenStore(tmp / "state" / "tokens.json").create("fuzzer", Role.engineer)
    port = free_port()
    log = (tmp / "daemon.log").open("w")
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port",
                               str(port), "--log-level", "warning"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert daemon.poll() is None, (tmp / "daemon.log").read_text()
        try:
            if httpx.get(base + "/health", timeout=2).status_code == 200:
                return base, token, daemon
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    daemon.kill()
    raise RuntimeError("the fuzzed daemon did not start")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    base, token, process = _serve(tmp_path_factory.mktemp("fuzz"))
    yield base, token
    process.terminate()
    process.wait(20)


# The document as the daemon serves it (the routes do not depend on the devices).
SCHEMA = schemathesis.openapi.from_dict(create_app(mock_config()).openapi())
OPERATIONS = [result.ok() for result in SCHEMA.get_all_operations()]


def _fuzz(operation, mode: GenerationMode, examples: int, call) -> None:
    strategy = operation.as_strategy(generation_mode=mode)

    @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
              database=None)
    @given(data=st.data())
    def run(data) -> None:
        call(data.draw(strategy))

    try:
        run()
    except Unsatisfiable:
        if mode is GenerationMode.NEGATIVE:  # a route without inputs has no invalid request to send
            pytest.skip(f"{operation.label} takes no input to make invalid")
        raise


@pytest.mark.parametrize("operation", OPERATIONS, ids=lambda o: o.label)
@pytest.mark.parametrize("mode", list(GenerationMode), ids=lambda m: m.value)
def test_fuzz_every_route_with_an_engineer_token(operation, mode, daemon) -> None:
    base, token = daemon
    headers = {"Authorization": f"Bearer {token}"}
    # /health and /ready are 503 by design on mock devices (no robot state stream): their shape is checked
    checks = CHECKS if operation.path not in ("/health", "/ready") else CHECKS[1:]
    _fuzz(operation, mode, EXAMPLES,
          lambda case: case.call_and_validate(base_url=base, headers=headers, checks=checks, timeout=30))


@pytest.mark.parametrize("operation", OPERATIONS, ids=lambda o: o.label)
def test_fuzz_every_route_without_a_token_is_a_401(operation, daemon) -> None:
    base, _token = daemon

    def call(case) -> None:
        response = case.call(base_url=base, timeout=30)
        if case.path in ("/health", "/ready"):
            assert response.status_code in (200, 503)
        else:  # whatever the body, not JSON even: who is asking comes first
            assert response.status_code == 401, (case.method, case.formatted_path, response.text)
            assert response.headers["www-authenticate"][0].startswith("Bearer")  # (a list, in schemathesis)

    _fuzz(operation, GenerationMode.POSITIVE, 5, call)
