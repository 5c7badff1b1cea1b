"""Shared fixtures: the task-leak check, configurations, and a daemon served on a real socket."""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import inspect
import itertools
import os
import shutil
import socket
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest
import uvicorn

from armm_server.access.roles import Role
from armm_server.access.tokens import TokenStore
from armm_server.app import create_app
from armm_server.config import ArmmConfig, load_config
from armm_server.daemon import Daemon
from armm_server.system import System

pytest_plugins = ["pytester"]

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config.yaml"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # The leak check must run inside the test's event loop, so it is added to coroutine tests only.
    for item in items:
        function = getattr(item, "function", None)
        if function is not None and inspect.iscoroutinefunction(function):
            item.fixturenames.insert(0, "no_leaked_tasks")  # type: ignore[attr-defined]


@pytest.fixture
async def no_leaked_tasks() -> AsyncIterator[None]:
    """Fail a test that leaves asyncio tasks running behind it: every task a test starts, it ends."""
    yield
    await asyncio.sleep(0)
    current = asyncio.current_task()
    leaked = [t for t in asyncio.all_tasks() if t is not current and not t.done()]
    if leaked:
        names = ", ".join(sorted(t.get_name() for t in leaked))
        for task in leaked:
            task.cancel()
        await asyncio.gather(*leaked, return_exceptions=True)
        pytest.fail(f"test left tasks running: {names}")


_STATE_ROOT = Path(tempfile.mkdtemp(prefix="armm-test-state-"))
atexit.register(shutil.rmtree, _STATE_ROOT, True)
_TOKENS: dict[tuple[str, str], str] = {}
#: The name of the engineer token every test client sends (it holds the control lease).
TEST_ACTOR = "test-engineer"


_ROOMS = itertools.count()


def own_room(data: dict) -> dict:
    """Addresses no other room on this host uses: each UR controller, the tracker and the scanner on
    an address of their own in 127.0.0.0/8, the coil's CAN bus on a multicast group and UDP port of
    its own, the CID's pty link in a directory of its own. Chosen anew for every daemon a test
    starts (by this pytest process, and by its xdist worker number), so that two rooms can run at
    once and a user's daemon (on config.yaml's 127.0.0.x) is never in the way."""
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
    room = next(_ROOMS) % 250
    prefix = f"127.{10 + worker}.{1 + room}"
    for i, arm in enumerate(data["arms"].values()):
        if arm["driver"].get("kind") == "ur":
            arm["driver"]["host"] = f"{prefix}.{2 + i}"
    if data["tracking"]["driver"].get("kind") == "natnet":
        data["tracking"]["driver"]["server"] = f"{prefix}.4"
    if data.get("ultrasound", {}).get("driver", {}).get("kind") == "openigtlink":
        data["ultrasound"]["driver"]["host"] = f"{prefix}.8"
    coil = data["coil"]["driver"]
    if coil.get("kind") == "cia402" and coil.get("interface") == "udp_multicast":
        coil["channel"] = f"239.74.{10 + worker}.{1 + room}"
        coil["port"] = 44000 + 250 * worker + room
    cid = data["cid"]["driver"]
    if cid.get("kind") == "dynamixel":
        cid["port"] = str(Path(tempfile.mkdtemp(dir=_STATE_ROOT)) / "cid")
    return data


def _private_store(data: dict) -> dict:
    """Never the user's files nor ports: each test's daemon keeps T_O^G nowhere (or where it says),
    its tokens and audit log in a state directory of its own, its recordings in another, serves
    OpenIGTLink on a free port and its devices on addresses of their own (:func:`own_room`)."""
    own_room(data)
    data["tracking"]["registration"]["store"] = None
    data.setdefault("access", {})["state_dir"] = tempfile.mkdtemp(dir=_STATE_ROOT)
    data.setdefault("openigtlink", {})["port"] = 0  # any free port: a daemon a user runs may hold 18944
    data.setdefault("recording", {})["directory"] = tempfile.mkdtemp(dir=_STATE_ROOT)
    # no ultrasound scanner unless a suite asks for one (its frames cost the host ≈ a tenth of a
    # core; a daemon a user runs may hold the simulated scanner's address)
    data.setdefault("simulation", {})["ultrasound"] = None
    data["ultrasound"] = {**data.get("ultrasound", {}), "enabled": False}
    return data


def token_for(config: ArmmConfig, role: Role = Role.engineer, name: str | None = None) -> str:
    """A token of ``role`` in ``config``'s state directory (made once per directory and name)."""
    name = name or (TEST_ACTOR if role is Role.engineer else f"test-{role}")
    state_dir = Path(config.access.state_dir).expanduser()
    key = (str(state_dir), name)
    if key not in _TOKENS:
        _TOKENS[key] = TokenStore(state_dir / "tokens.json").create(name, role)
    return _TOKENS[key]


def headers_for(config: ArmmConfig, role: Role = Role.engineer, name: str | None = None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token_for(config, role, name)}"}


def client_for(address: str, config: ArmmConfig, role: Role = Role.engineer, **options) -> httpx.AsyncClient:
    """An httpx client of the daemon served at ``address``, sending a token of ``role``."""
    return httpx.AsyncClient(base_url=f"http://{address}", headers=headers_for(config, role), **options)


def telemetry_url(address: str, config: ArmmConfig) -> str:
    return f"ws://{address}/ws/telemetry?token={token_for(config)}"


def _test_base(data: dict) -> dict:
    """config.yaml as the suites run it: the tracker simulated by its noise model, not the camera
    rig, and the simulated UR controllers in the simulation's process. The rig's reconstruction
    takes ≈ 5 ms of a core per 120 Hz frame on a 2-core CI machine, beside two arm processes, the
    daemon and pytest; the suites that are about the rig or need
    its labelling through the daemon (the simulated bodies seen by it) ask for it with
    :func:`camera_rig_config`."""
    data = _private_store(data)
    data["simulation"]["tracker"] = {"model": "noise"}
    # the simulated controllers on the simulation's loop, where a test reads their models (two
    # processes fewer per daemon; tests/integration/test_sim_process.py runs them apart)
    data["simulation"]["ur_process"] = False
    # The daemon at normal priority: here it shares its process with pytest, and the test's own code
    # and every process it starts would run at the daemon's SCHED_FIFO too, ahead of the simulated
    # room's process (seen: a coil drive's SDO reply timed out, a Slicer client's imports silenced
    # the arms' streams). tests/integration/test_arm_process.py tests the daemon's priority itself.
    data["control"]["realtime"]["daemon_priority"] = 0
    return data


@pytest.fixture
def config() -> ArmmConfig:
    return ArmmConfig.model_validate(_test_base(load_config(CONFIG).model_dump()))


def camera_rig_config(**changes: object) -> ArmmConfig:
    """config.yaml exactly as the daemon runs it by default (the 8-camera rig), with ``changes``."""
    return _with(_private_store(load_config(CONFIG).model_dump()), changes)


def config_with(**changes: object) -> ArmmConfig:
    """The suites' config.yaml (see :func:`_test_base`) with top-level sections replaced (dicts are
    merged one level deep)."""
    return _with(_test_base(load_config(CONFIG).model_dump()), changes)


def mock_config() -> ArmmConfig:
    """The suites' config.yaml with every device an inert mock and nothing simulated."""
    mock = {"kind": "mock"}
    return config_with(arms={name: {**arm, "driver": mock} for name, arm in config_with().model_dump()["arms"].items()},
                       tracking={"driver": mock}, coil={"driver": mock}, cid={"driver": mock},
                       simulation={"ur_arms": [], "tracker": None, "amplifier": None, "cid": False})


def _with(base: dict, changes: dict) -> ArmmConfig:
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    return ArmmConfig.model_validate(base)


@contextlib.asynccontextmanager
async def lifespan_daemon(config: ArmmConfig) -> AsyncIterator[tuple[httpx.AsyncClient, Daemon]]:
    """The app with its lifespan running, an httpx client talking to it in process, and the daemon
    (its System, and the services over it: ``daemon.catheter``, ``.registration``, ``.telemetry``)."""
    app = create_app(config)
    headers = headers_for(config)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50000))
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1", headers=headers) as client:
            (await client.post("/api/v1/control")).raise_for_status()  # the suites' client is in control
            yield client, app.state.daemon


@contextlib.asynccontextmanager
async def lifespan_client(config: ArmmConfig) -> AsyncIterator[tuple[httpx.AsyncClient, System]]:
    """:func:`lifespan_daemon`, for a test that needs the System only."""
    async with lifespan_daemon(config) as (client, daemon):
        yield client, daemon.system


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.asynccontextmanager
async def served_daemon(config: ArmmConfig) -> AsyncIterator[tuple[str, Daemon]]:
    """The daemon served by uvicorn on a real loopback socket, in this event loop; the suites'
    engineer token (:func:`headers_for`) holds the control lease."""
    app = create_app(config)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="on", ws="websockets-sansio"))
    task = asyncio.create_task(server.serve(), name="test:uvicorn")
    try:
        # the lifespan starts the simulation process and the arm processes first: seconds, on a busy machine
        for _ in range(6000):
            if server.started:
                break
            if task.done():
                task.result()
            await asyncio.sleep(0.01)
        else:
            raise RuntimeError("uvicorn did not start")
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", headers=headers_for(config)) as client:
            (await client.post("/api/v1/control")).raise_for_status()  # the suites' token is in control
        yield f"127.0.0.1:{port}", app.state.daemon
    finally:
        server.should_exit = True
        await asyncio.wait_for(task, 10)


@contextlib.asynccontextmanager
async def served(config: ArmmConfig) -> AsyncIterator[tuple[str, System]]:
    """:func:`served_daemon`, for a test that needs the System only."""
    async with served_daemon(config) as (address, daemon):
        yield address, daemon.system


async def cancel_tasks(tasks: list[asyncio.Task]) -> None:
    """Cancel a test's helper tasks and wait until each has ended."""
    for task in tasks:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def until(predicate, timeout: float = 5.0, interval: float = 0.01, why=None):
    """Until ``predicate()`` (a plain or an async function) is true; AssertionError after
    ``timeout``, with ``why()`` in the message when given."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time" + ("" if why is None else f": {why()}"))
        await asyncio.sleep(interval)
